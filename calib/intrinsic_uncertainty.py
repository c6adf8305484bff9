"""The camera intrinsics' uncertainty in ``u95_mm`` (issue 13; docs/spec.md §13).

The joint fit treats K and distortion as known. When the session's camera carries a covariance
Σ_K (``camera.covariance``, from ``sortcal intrinsics``), a wrong K moves every sighting and
the fit absorbs part of it into the camera pose, the belt and the encoder scale. Both effects
are captured by refitting: for each column l_i of a factor Σ_K = L Lᵀ the session is fitted
again with the camera moved by ±l_i (the same fit, warm from the same data). At prediction
time the grasp error under each refit is

    e_i± = FK_{θ_i±}(q̂) − target_{θ_i±, K ± l_i}(sighting),     q̂ = IK_θ̂(target_θ̂),

and the intrinsics' contribution to the grasp-error covariance is Σ_i d_i d_iᵀ with
d_i = (e_i+ − e_i−)/2 — the linearised J Σ_K Jᵀ through the whole fit, to first order.

The refits are stored in the calibration file under ``intrinsics_refits`` (a list of
``{"plus": calibration, "minus": calibration, "step": ε}`` without covariances) so ``predict``
needs no session.

Step: a camera moved by a whole ±l_i is not always a lens. The rational and thin-prism models
have strongly correlated, loosely determined coefficients; one σ along a principal direction can
make the distortion non-invertible in image regions the board never covered, and such a camera
would be refused by every reader. The refits then use ±ε·l_i with the largest ε of 1, ½, ¼, …
(≥ 1/64) for which every moved camera passes the readers' invertibility check, and
d_i = (e_i+ − e_i−)/(2ε): the same first-order term, as a smaller central difference. Files
without ``step`` (written before) mean ε = 1.
"""
from __future__ import annotations

import dataclasses
import logging

import numpy as np

log = logging.getLogger(__name__)

EXTRA_KEY = "intrinsics_refits"


def camera_directions(camera) -> list[np.ndarray]:
    """Columns l_i (in ``camera.covariance`` names) of a factor of Σ_K (eigen, rank-revealing)."""
    M = np.asarray(camera.covariance["matrix"], dtype=float)
    lam, V = np.linalg.eigh(M)
    keep = lam > 1e-12 * max(lam.max(), 0.0)
    return [V[:, i] * np.sqrt(lam[i]) for i in np.flatnonzero(keep)]


def add_intrinsic_refits(cal, session, fit) -> None:
    """Refit ``session`` with the camera moved along each direction of its covariance and keep
    the refits in ``cal.extra``. ``fit(session) -> Calibration`` is the fit that made ``cal``."""
    camera = session.camera
    if camera is None or camera.covariance is None:
        return
    names = camera.covariance["names"]
    directions = camera_directions(camera)
    eps = refit_step(camera, directions, getattr(session, "source", None))
    pairs = []
    for step in directions:
        pair = {"step": eps}
        for sign, key in ((1.0, "plus"), (-1.0, "minus")):
            moved = dataclasses.replace(session, camera=camera.moved(names, sign * eps * step))
            c = fit(moved)
            pair[key] = _compact(c)
        pairs.append(pair)
    cal.extra[EXTRA_KEY] = pairs
    log.info("intrinsics: %d refits along the camera covariance (step %g σ) kept for u95",
             2 * len(pairs), eps)


def refit_step(camera, directions, source: str | None = None) -> float:
    """The largest ε of 1, ½, …, 1/64 for which every camera moved by ±ε·l_i inverts over the
    camera's valid region (the whole image when it has none)."""
    from calib.errors import InputError
    from calib.session import _Where, check_camera
    names = camera.covariance["names"]
    eps = 1.0
    while eps >= 1 / 64:
        try:
            for step in directions:
                for sign in (1.0, -1.0):
                    moved = check_camera(camera.moved(names, sign * eps * step), _Where("<refit>"))
                    if camera.valid_radius_px is None and moved.valid_radius_px is not None:
                        raise ValueError("folds inside the image")
            return eps
        except (InputError, ValueError):
            eps /= 2
    raise InputError("the camera covariance is so large that the camera moved by 1/64 σ along "
                     "it is no longer an invertible lens: recalibrate the intrinsics with more views",
                     source=source, field="camera.covariance")


def _compact(cal) -> dict:
    doc = cal.to_dict()
    for key in ("covariance", "residuals", "provenance"):
        doc.pop(key, None)
    doc.get("camera", {}).pop("covariance", None)
    return doc


def refits(cal) -> list:
    """The stored (plus, minus, step) refits, parsed (empty when there are none)."""
    from calib.calfile import calibration_from_dict
    from calib.errors import InputError
    stored = (cal.extra or {}).get(EXTRA_KEY) or []
    out = []
    for i, p in enumerate(stored if isinstance(stored, list) else [stored]):
        where = f"{EXTRA_KEY}[{i}]"
        step = p.get("step", 1.0) if isinstance(p, dict) else None
        if not (isinstance(p, dict) and "plus" in p and "minus" in p
                and isinstance(step, (int, float)) and not isinstance(step, bool) and 0 < step <= 1):
            raise InputError("expected {\"plus\": calibration, \"minus\": calibration, \"step\": 0..1}",
                             field=where)
        out.append((calibration_from_dict(p["plus"], f"<{where}.plus>"),
                    calibration_from_dict(p["minus"], f"<{where}.minus>"), float(step)))
    return out


def intrinsic_covariance(cal, rows) -> np.ndarray:
    """Covariance (N,3,3) mm² of the grasp error caused by the intrinsics' uncertainty."""
    from calib.predict import targets_robot
    pairs = refits(cal)
    n = len(rows.ids)
    cov = np.zeros((n, 3, 3))
    if not pairs:
        return cov
    q = cal.robot.ik(targets_robot(cal, rows))
    for plus, minus, eps in pairs:
        e = [c.robot.fk(q) - targets_robot(c, rows) for c in (plus, minus)]
        d = 0.5 * (e[0] - e[1]) / eps
        cov += d[:, :, None] * d[:, None, :]
    return cov

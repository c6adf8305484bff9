"""The next commissioning step as a ``sortcal-advice/1`` object (docs/spec.md §11).

:func:`advise` reads a session and answers: the current worst 95 % grasp-error bound over the
workspace (null while the session cannot be fitted), the step that lowers it most per touch,
the bound expected after it, and ``done`` once the bound is within the tolerance.

- **Not fittable yet** (fewer than :data:`MIN_TARGETS_TO_FIT` targets both sighted and
  touched, no target touched twice, fewer than :data:`MIN_REDUNDANCY` degrees of freedom, or
  the fit fails): the step is the next one of a greedy design on the nominal model
  (:func:`calib.commission.design.nominal_basis`), one step per target already sighted and
  touched. The design's first step touches its target twice (the belt direction and the
  encoder scale need it).
- **Fitted**: the joint fit (:func:`calib.joint.solve_joint`), its Laplace covariance
  (:func:`calib.uncertainty.context.build_context`), the step of best score on that basis
  (:data:`calib.commission.design.STEP_SCORE`).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from calib.commission.design import (GAUGE_BLOCKS_MM, SIGHTING, STEP_SCORE, Basis, GeometryError, Layout,
                                     Steps, WorkspaceMap, candidate_steps, choose_step, context_basis,
                                     nominal_basis, plan, workspace_map)
from calib.errors import InputError
from calib.layout import DEFAULT_SIGHTINGS, DEFAULT_TOLERANCE_MM

log = logging.getLogger(__name__)

ADVICE_FORMAT = "sortcal-advice/1"
MIN_TARGETS_TO_FIT = 4
MIN_REDUNDANCY = 8        # degrees of freedom of the fit before its noise estimate is used


@dataclass
class Advice:
    """One answer of :func:`advise`; :meth:`document` is the docs/spec.md §11 object."""

    status: str
    worst_u95_mm: float | None
    expected_worst_u95_mm: float | None
    tolerance_mm: float
    place: dict | None
    touch_x_belt_mm: list | None
    why: str
    basis: Basis = field(repr=False, default=None)
    wmap: WorkspaceMap = field(repr=False, default=None)
    n_touches: int = 0
    sight_x_belt_mm: list | None = None

    def document(self) -> dict:
        doc = {"format": ADVICE_FORMAT, "status": self.status,
               "worst_u95_mm": _round(self.worst_u95_mm),
               "expected_worst_u95_mm": _round(self.expected_worst_u95_mm),
               "tolerance_mm": float(self.tolerance_mm)}
        if self.place is not None:
            doc["place"] = self.place
            if self.sight_x_belt_mm is not None:
                doc["sight_x_belt_mm"] = self.sight_x_belt_mm
            doc["touch_x_belt_mm"] = self.touch_x_belt_mm
        doc["why"] = self.why
        return doc


def _round(v):
    return None if v is None else round(float(v), 4)


def completed_targets(session) -> list[int]:
    """Indices of targets with a sighting and at least one touch."""
    touched = set(session.touches.target.tolist())
    seen = set(session.sightings.target.tolist())
    return sorted(touched & seen)


def fit_basis(session) -> Basis | None:
    """The joint fit's basis, or None while the session cannot be fitted (logged why)."""
    from calib.joint import solve_joint
    from calib.uncertainty.context import build_context

    done = completed_targets(session)
    twice = any(len(session.touches_of(k)) >= 2 for k in range(len(session.target_ids)))
    if len(done) < MIN_TARGETS_TO_FIT or not twice:
        return None
    try:
        res = solve_joint(session)
        if not res.solve_info.get("converged", True):
            log.info("the joint fit did not converge: design on the nominal model")
            return None
        ctx = build_context(session, res.calibration)
    except (InputError, ValueError, np.linalg.LinAlgError) as exc:
        log.info("the session cannot be fitted yet (%s): design on the nominal model", exc)
        return None
    if not np.all(np.isfinite(ctx.cov_laplace)):
        return None
    basis = context_basis(ctx, res)
    if not (np.isfinite(res.sigma2_hat) and res.dof >= MIN_REDUNDANCY):
        # too little redundancy to estimate the noise: the assumed noise (docs/spec.md §7) is used
        log.info("the fit has %d degrees of freedom (< %d): assumed noise", res.dof, MIN_REDUNDANCY)
        basis = assumed_noise_basis(ctx, basis)
    return basis


def assumed_noise_basis(ctx, basis: Basis) -> Basis:
    """``basis`` with the covariance of the assumed noise (data information not rescaled)."""
    from dataclasses import replace
    info = ctx.S_data + ctx.lin.prior_J.T @ ctx.lin.prior_J
    Sigma = np.linalg.pinv(info, rcond=1e-15, hermitian=True)
    cal = replace(basis.calibration, covariance={"names": list(ctx.names), "matrix": Sigma},
                  residuals={**(basis.calibration.residuals or {}), "sigma2_hat": 1.0})
    return replace(basis, calibration=cal, Sigma=Sigma, scale2=1.0)


def _step_fields(steps: Steps, k: int) -> tuple[dict, list, list | None]:
    xs = steps.touch_x_mm[k]
    place = {"y_belt_mm": round(float(steps.y_mm[k]), 1),
             "height_mm": round(float(steps.height_mm[k]), 1)}
    sights = (None if steps.sight_x_mm is None
              else [round(float(x), 1) for x in steps.sight_x_mm[k]])
    return place, [round(float(x), 1) for x in xs[np.isfinite(xs)]], sights


def _describe(wmap: WorkspaceMap, basis: Basis, place: dict, xs: list) -> str:
    w = wmap.worst_point()
    where = (f"the worst point of the map is at belt x {w['x_belt_mm']:.0f} mm, "
             f"y {w['y_belt_mm']:.0f} mm, height {w['height_mm']:.0f} mm")
    if not basis.fitted:
        return (f"the session cannot be fitted yet: step of a design on the nominal model "
                f"(layout priors); {where} under those priors")
    return f"{where}; touches at {', '.join(f'{x:.0f}' for x in xs)} mm inform it most"


def advise(session, tolerance_mm: float = DEFAULT_TOLERANCE_MM, heights_mm=GAUGE_BLOCKS_MM,
           layout: Layout | None = None, touches=(1, 2), score: str = STEP_SCORE,
           sighting: str = SIGHTING, sightings: int = DEFAULT_SIGHTINGS) -> Advice:
    """The next step for ``session`` (see the module docstring); ``sightings`` per new target
    (> 1: spread over the view, ``sight_x_belt_mm`` of the advice)."""
    if not tolerance_mm > 0:
        raise InputError(f"the tolerance must be > 0 mm, got {tolerance_mm}", field="tolerance")
    if isinstance(sightings, bool) or not isinstance(sightings, int) or not 1 <= sightings <= 9:
        raise InputError(f"sightings per target must be an integer 1–9, got {sightings!r}",
                         field="sightings")
    layout = layout or Layout.from_session(session)
    n_touch = len(session.touches)
    basis, wmap = fit_basis(session), None
    if basis is not None:
        try:
            wmap = workspace_map(basis, layout)
        except GeometryError as exc:     # a fit that sees no workspace is not to be trusted
            log.info("the fit is not usable (%s): design on the nominal model", exc)
            basis = None
    fitted = basis is not None
    if not fitted:
        basis = nominal_basis(session, layout)
        wmap = workspace_map(basis, layout)
    worst = float(wmap.u95_mm.max()) if fitted else None
    if fitted and worst <= tolerance_mm:
        return Advice("done", worst, worst, tolerance_mm, None, None,
                      f"the worst 95 % grasp-error bound over the workspace, {worst:.3f} mm, "
                      f"is within the tolerance {tolerance_mm} mm", basis, wmap, n_touch)
    steps = candidate_steps(basis, wmap, layout, heights_mm, touches, sighting=sighting,
                            sightings=sightings)
    if fitted:
        k, after = choose_step(wmap, steps, basis.Sigma, score)
    else:
        n_done = len(completed_targets(session))
        twice = any(len(session.touches_of(k)) >= 2 for k in range(len(session.target_ids)))
        # a fit needs a target touched twice: the design's first step is one
        k, after = plan(wmap, steps, basis.Sigma, n_done + 1,
                        several_touches_at={0} if twice else {0, n_done}, score=score)[-1]
    place, xs, sights = _step_fields(steps, k)
    return Advice("continue", worst, after, tolerance_mm, place, xs,
                  _describe(wmap, basis, place, xs), basis, wmap, n_touch, sights)

"""u95 coverage on simulated cells whose camera intrinsics are wrong by a realistic amount
(issue 13; docs/bench-perception.md, "Intrinsic uncertainty downstream").

    python -m studies.bench.intrinsic_u95 [--cells 30] [--level measured|limit]

Σ_K: the covariance ``sortcal intrinsics`` reports for 12 rendered chessboard views through an
800 × 600 camera (:mod:`studies.bench.intrinsics`), carried to the cell's 3333 px camera at the
same relative precision (K entries × f_cell/f_board, distortion unchanged). ``limit`` scales it
to σ(f)/f = 0.5 %, the largest the intrinsics command accepts. Per cell: the session's camera is
the truth moved by δ ~ N(0, Σ_K) and carries Σ_K; the joint fit is scored on the 200 held-out
targets, u95 with and without the intrinsics term, and with the true camera for reference.
"""
from __future__ import annotations

import argparse
import logging
import time

import numpy as np

log = logging.getLogger(__name__)


def realistic_covariance(f_px: float, n_views: int = 12, seed: int = 0) -> dict:
    """Σ_K over fx, fy, cx, cy, k1, k2, p1, p2, k3 for a camera of focal length ``f_px``."""
    from perception.intrinsics import calibrate_views, param_names
    from studies.bench.intrinsics import BOARDS, MILD, synthetic_views
    views, _ = synthetic_views(BOARDS["chessboard"], MILD, n_views, seed)
    rep = calibrate_views(views, model="k3", candidates=("k3",))
    s = f_px / MILD.K[0, 0]
    scale = np.r_[np.full(4, s), np.ones(len(rep.fit.dist))]
    return {"names": param_names("k3"), "matrix": rep.fit.cov * np.outer(scale, scale)}


def run_cell(seed: int, cov: dict, rng) -> dict:
    from calib.intrinsic_uncertainty import add_intrinsic_refits
    from calib.joint import calibrate_joint
    from calib.session import session_from_dict
    from kinematics.camera import Camera
    from studies.cell import make_cell
    from studies.evaluate import physical_errors_mm
    cell = make_cell(seed=seed)
    delta = rng.multivariate_normal(np.zeros(len(cov["names"])), cov["matrix"])
    wrong = cell.camera.moved(cov["names"], delta)
    wrong = Camera(wrong.K, wrong.dist, wrong.image_size, cov)
    out = {"delta_fx_px": float(delta[0])}
    exact = calibrate_joint(session_from_dict(cell.session))
    session = session_from_dict({**cell.session, "camera": wrong.to_dict()})
    cal = calibrate_joint(session)
    for label, c in (("exact", exact), ("without", cal)):
        r = physical_errors_mm(c, cell)
        out[label] = (r["error_mm"], r["u95_mm"])
    add_intrinsic_refits(cal, session, calibrate_joint)
    r = physical_errors_mm(cal, cell)
    out["with"] = (r["error_mm"], r["u95_mm"])
    return out


def level_covariance(level: str) -> dict:
    """Σ_K at ``measured`` precision, or scaled to σ(f)/f = 0.5 % (``limit``)."""
    f_px = 16.0 / 0.0048
    cov = realistic_covariance(f_px)
    M = np.asarray(cov["matrix"])
    if level == "limit":
        M = M * (0.005 / (np.sqrt(M[0, 0]) / f_px)) ** 2
    return {"names": cov["names"], "matrix": M}


def coverage_table(n_cells: int, level: str, show=None) -> dict:
    """Pooled u95 coverage per variant (exact camera, wrong camera without / with the term)."""
    from tqdm import tqdm
    cov = level_covariance(level)
    if show:
        sig = np.sqrt(np.diag(cov["matrix"]))
        text = ", ".join(f"{n} {s:.3g}" for n, s in zip(cov["names"], sig, strict=True))
        show(f"Σ_K ({level}): σ {text}; σ(f)/f = {sig[0] / (16.0 / 0.0048):.3%}")
    rng = np.random.default_rng(2026)
    rows = [run_cell(seed, cov, rng) for seed in tqdm(range(n_cells), desc="cells", disable=not show)]
    out = {}
    for label in ("exact", "without", "with"):
        err = np.concatenate([r[label][0] for r in rows])
        u95 = np.concatenate([r[label][1] for r in rows])
        ok = np.isfinite(err) & np.isfinite(u95)
        out[label] = float(np.mean(err[ok] <= u95[ok]))
        if show:
            per_cell = [np.mean(r[label][0] <= r[label][1]) for r in rows]
            show(f"{label:8s}: coverage {out[label]:.3f} over {ok.sum()} targets "
                 f"(cells: min {min(per_cell):.2f}, median {np.median(per_cell):.2f}); "
                 f"mean error {err[ok].mean():.3f} mm, mean u95 {u95[ok].mean():.3f} mm")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--level", choices=("measured", "limit"), default="measured",
                        help="Σ_K as measured, or scaled to σ(f)/f = 0.5 %%")
    parser.add_argument("--cells", type=int, default=30, help="simulated cells (200 targets each)")
    opts = parser.parse_args(argv)
    started = time.time()
    coverage_table(opts.cells, opts.level, show=print)
    print(f"({time.time() - started:.0f} s, {opts.cells} cells)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

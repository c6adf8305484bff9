"""How few touches could any design need? ``python -m studies.bench.commission_bound``.

A Cramér–Rao argument for issue 16's goal (held-out p95 ≤ 0.4 mm and max ≤ 0.6 mm). On a
default virtual cell, the joint fit of a large session (60 targets, 150 touches) gives the
linearisation at (almost) the truth. Over the advice's candidate steps
(:func:`calib.commission.design.candidate_steps`), a *relaxed* design puts real weights
``w_k ≥ 0`` on the steps with ``Σ w_k s_k = N`` touches (s_k the step's touches): every
integer design, greedy or not, is one of them. Frank–Wolfe finds the weights that minimise the
expected mean-square held-out grasp error ``tr(A Σ(w))`` + sighting noise, with
``Σ(w) = (P₀ + Σ w_k U_k U_kᵀ)⁻¹``, ``P₀`` the Delta priors of the joint fit and ``A`` the
mean of ``Jᵀ J`` over the cell's 200 held-out sightings. For that best covariance, Monte Carlo
draws of the estimate's error and of the held-out sightings' pixel noise give the chance that
one fit with N touches meets the goal. ``--sighting view`` credits each target with the
information of a sighting anywhere along the view (the operator's), which is optimistic.
``--sightings K`` (K ≥ 2) gives each target K sightings spread over the view as the advice
asks for them, ``--correlation ρ`` makes a share ρ of their pixel error variance common to
one target's sightings; ``--known GROUP`` takes a parameter group as exact and
``--touch-scale`` / ``--pixel-scale`` scale the noise: what limits the bound.

Output: one JSON line per cell and N: the mean-square error (mm²), ``P_goal`` and the median
held-out p95 / max (mm) of the draws.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import functools
import json
import logging
import sys

import numpy as np

log = logging.getLogger(__name__)


GROUPS = {"robot": "leg", "belt": "belt.", "camera": "camera.", "encoder": "encoder."}


@functools.lru_cache(maxsize=4)
def cell_basis(seed: int):
    """The joint fit's basis of a large session on cell ``seed``, its map and held-out rows."""
    from calib.commission.advice import fit_basis
    from calib.commission.design import Layout, workspace_map
    from calib.predict import SightingRows
    from calib.session import session_from_dict
    from studies.cell import make_cell

    cell = make_cell(seed=seed, n_targets=60, n_touches=150)
    basis = fit_basis(session_from_dict(cell.session))
    return basis, workspace_map(basis, Layout()), SightingRows.from_dicts(cell.sightings_rows())


def cell_problem(seed: int, sighting: str = "view", sightings: int = 1, correlation: float = 0.0,
                 touch_scale: float = 1.0, pixel_scale: float = 1.0, known: str = "") -> dict:
    """Information factors of the candidate steps and the held-out Jacobians of cell ``seed``.

    ``sightings`` per target spread over the view, their pixel errors correlated by
    ``correlation``; pendant and pixel noise scaled by ``touch_scale``, ``pixel_scale`` (the
    held-out sightings' too); ``known`` a parameter group (:data:`GROUPS`) taken as exact."""
    from dataclasses import replace

    from calib.commission.design import Layout, candidate_steps
    from calib.params import Priors
    from calib.uncertainty.gridmap import error_jacobian, sighting_covariance

    basis, wmap, rows = cell_basis(seed)
    noise = replace(basis.noise, touch_mm=basis.noise.touch_mm * touch_scale,
                    pixel_px=basis.noise.pixel_px * pixel_scale)
    steps = candidate_steps(replace(basis, noise=noise), wmap, Layout(), sighting=sighting,
                            sightings=sightings, pixel_correlation=correlation)
    prior = Priors().sigma()
    J = error_jacobian(basis.calibration, rows)
    Cs = sighting_covariance(basis.calibration, rows) * pixel_scale ** 2
    ok = np.isfinite(J).all(axis=(1, 2))
    P0 = np.diag([prior[n] ** -2 if n in prior else 1e-8 for n in basis.names])
    if known:
        exact = [i for i, n in enumerate(basis.names) if n.startswith(GROUPS[known])]
        P0[exact, exact] = 1e12
    return {"U": steps.U * np.sqrt(basis.scale2), "s": steps.n_touches.astype(float),
            "P0": P0, "J": J[ok], "Cs": Cs[ok]}


def best_covariance(p: dict, n_touches: float, iterations: int = 300) -> np.ndarray:
    """Covariance of the relaxed design of ``n_touches`` with the least mean-square error."""
    U, s, P0, J = p["U"], p["s"], p["P0"], p["J"]
    A = np.einsum("mik,mil->kl", J, J) / len(J)
    UU = np.einsum("knr,kmr->knm", U, U)
    w = np.full(len(s), n_touches / s.sum())
    for it in range(iterations):
        S = np.linalg.inv(P0 + np.einsum("k,knm->nm", w, UU))
        grad = -np.einsum("knr,nm,kmr->k", U, S @ A @ S, U)          # ∂ tr(AΣ) / ∂w_k
        j = int(np.argmin(grad * s))                                  # best per touch
        gamma = 2.0 / (it + 3.0)
        w *= 1 - gamma
        w[j] += gamma * n_touches / s[j]
    return np.linalg.inv(P0 + np.einsum("k,knm->nm", w, UU))


def goal_chance(p: dict, Sigma: np.ndarray, draws: int = 400, seed: int = 0,
                p95_mm: float = 0.4, max_mm: float = 0.6) -> dict:
    """Monte Carlo of one fit with covariance ``Sigma``: the held-out goal's chance."""
    J, Cs = p["J"], p["Cs"]
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((draws, len(Sigma))) @ np.linalg.cholesky(
        Sigma + 1e-15 * np.eye(len(Sigma))).T
    Ls = np.linalg.cholesky(Cs + 1e-12 * np.eye(3))
    e = np.einsum("mij,sj->smi", J, d) + np.einsum("mij,smj->smi", Ls,
                                                   rng.standard_normal((draws, len(J), 3)))
    a = np.linalg.norm(e, axis=2)
    p95, mx = np.percentile(a, 95, axis=1), a.max(axis=1)
    A = np.einsum("mik,mil->kl", J, J) / len(J)
    return {"msq_mm2": float(np.trace(A @ Sigma) + np.mean(np.einsum("mii->m", Cs))),
            "P_goal": float(np.mean((p95 <= p95_mm) & (mx <= max_mm))),
            "p95_median_mm": float(np.median(p95)), "max_median_mm": float(np.median(mx))}


def parse_args(argv=None) -> argparse.Namespace:
    from studies.bench.options import comma_list, names, scale
    ap = argparse.ArgumentParser(prog="python -m studies.bench.commission_bound",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="0,1", type=comma_list(int, 0, 2 ** 32 - 1),
                    help="cells (comma list of integers ≥ 0)")
    ap.add_argument("--touches", default="12,16,20,24,28", type=comma_list(float, 0, 10000, True),
                    help="touches of the relaxed design (comma list, > 0)")
    ap.add_argument("--sighting", default="view", choices=("centre", "view"),
                    help="where the one sighting of a target is credited (with --sightings 1)")
    ap.add_argument("--sightings", default="1", type=comma_list(int, 1, 9),
                    help="sightings per target, spread over the view (comma list, 1–9)")
    ap.add_argument("--correlation", default="0", type=comma_list(float, 0, 1, hi_open=True),
                    help="correlation of one target's sightings' pixel errors (comma list, "
                         "[0, 1))")
    ap.add_argument("--known", default="", type=names(tuple(GROUPS)), help="parameter groups taken as exact, "
                    f"one run each (comma list of {', '.join(GROUPS)})")
    ap.add_argument("--touch-scale", type=scale, default=1.0, help="pendant noise × this (0–100]")
    ap.add_argument("--pixel-scale", type=scale, default=1.0, help="pixel noise × this (0–100]")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    a = parse_args(argv)
    known = [""] + a.known
    for seed in a.seeds:
        for k_sight in a.sightings:
            for rho in a.correlation:
                if k_sight == 1 and rho:
                    continue
                for group in known:
                    p = cell_problem(seed, a.sighting, k_sight, rho, a.touch_scale,
                                     a.pixel_scale, group)
                    for n in a.touches:
                        out = goal_chance(p, best_covariance(p, n), seed=seed)
                        print(json.dumps({"seed": seed, "sighting": a.sighting if k_sight == 1
                                          else "spread", "sightings": k_sight,
                                          "correlation": rho, "known": group or None,
                                          "touch_scale": a.touch_scale,
                                          "pixel_scale": a.pixel_scale, "touches": n,
                                          **{k: round(v, 4) for k, v in out.items()}}),
                              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

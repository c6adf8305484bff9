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

Output: one JSON line per cell and N: the mean-square error (mm²), ``P_goal`` and the median
held-out p95 / max (mm) of the draws.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import logging
import sys

import numpy as np

log = logging.getLogger(__name__)


def cell_problem(seed: int, sighting: str) -> dict:
    """Information factors of the candidate steps and the held-out Jacobians of cell ``seed``."""
    from calib.commission.advice import fit_basis
    from calib.commission.design import Layout, candidate_steps, workspace_map
    from calib.params import Priors
    from calib.predict import SightingRows
    from calib.session import session_from_dict
    from calib.uncertainty.gridmap import error_jacobian, sighting_covariance
    from studies.cell import make_cell

    cell = make_cell(seed=seed, n_targets=60, n_touches=150)
    basis = fit_basis(session_from_dict(cell.session))
    wmap = workspace_map(basis, Layout())
    steps = candidate_steps(basis, wmap, Layout(), sighting=sighting)
    prior = Priors().sigma()
    rows = SightingRows.from_dicts(cell.sightings_rows())
    J = error_jacobian(basis.calibration, rows)
    Cs = sighting_covariance(basis.calibration, rows)
    ok = np.isfinite(J).all(axis=(1, 2))
    return {"U": steps.U * np.sqrt(basis.scale2), "s": steps.n_touches.astype(float),
            "P0": np.diag([prior[n] ** -2 if n in prior else 1e-8 for n in basis.names]),
            "J": J[ok], "Cs": Cs[ok]}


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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m studies.bench.commission_bound",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--touches", default="12,16,20,24,28")
    ap.add_argument("--sighting", default="view", choices=("centre", "view"))
    a = ap.parse_args(argv)
    for seed in (int(v) for v in a.seeds.split(",")):
        p = cell_problem(seed, a.sighting)
        for n in (float(v) for v in a.touches.split(",")):
            out = goal_chance(p, best_covariance(p, n), seed=seed)
            print(json.dumps({"seed": seed, "sighting": a.sighting, "touches": n,
                              **{k: round(v, 4) for k, v in out.items()}}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Tests of calib.uncertainty: the sampler, the marginal likelihood, maps, next best touch."""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np
import pytest

from calib.joint import solve_joint
from calib.session import session_from_dict
from calib.uncertainty.context import build_context
from calib.uncertainty.mcmc import MarginalPosterior, exp_so3_batch, sample
from studies.cell import make_cell


@pytest.fixture(scope="module")
def small():
    cell = make_cell(seed=3, n_targets=12, n_touches=26, n_validation=40)
    session = session_from_dict(cell.session)
    result = solve_joint(session)
    ctx = build_context(session, result.calibration)
    return cell, session, result, ctx


# --- the sampler on toys with known answers ----------------------------------------------
def test_sampler_recovers_a_gaussian_that_is_not_the_laplace_guess():
    """Walkers start from N(0, I); the target is shifted, scaled and correlated: the chain must
    find it (MH is exact whatever the independence proposal)."""
    rng = np.random.default_rng(1)
    d = 6
    A = rng.normal(size=(d, d))
    cov = 0.5 * (A @ A.T) / d + 0.6 * np.eye(d)
    mean = rng.normal(0, 0.6, d)
    P = np.linalg.inv(cov)

    def log_prob(z):
        x = z - mean
        return -0.5 * np.einsum("wi,ij,wj->w", x, P, x)

    run = sample(log_prob, d, n_walkers=24, max_seconds=30, progress=False, seed=2)
    assert run.converged, run.reasons
    s = run.samples
    n_eff = run.diagnostics()["effective_samples"]
    se = np.sqrt(np.diag(cov) / n_eff)
    assert np.all(np.abs(s.mean(0) - mean) < 5 * se + 1e-3)
    assert np.allclose(np.cov(s.T), cov, atol=0.12 * np.max(np.diag(cov)))


def test_linear_gaussian_toy_with_nuisances_matches_analytic_marginal():
    """y = A g + B_j t_j + noise, flat prior on each nuisance t_j: the analytic marginal of g is
    N(ĝ, (Aᵀ A − Σ Aᵀ B (BᵀB)⁻¹ Bᵀ A)⁻¹). The same elimination the Delta posterior uses
    (profile + ½ log det, exact here) must give it, and the sampler must reproduce it."""
    rng = np.random.default_rng(4)
    n_g, T, m = 3, 8, 4
    A = rng.normal(size=(T, m, n_g))
    B = rng.normal(size=(T, m, 2))
    g_true = np.array([0.3, -0.2, 0.5])
    t_true = rng.normal(size=(T, 2))
    y = (np.einsum("tmn,n->tm", A, g_true) + np.einsum("tmk,tk->tm", B, t_true)
         + 0.3 * rng.normal(size=(T, m)))
    D = np.einsum("tmi,tmj->tij", B, B)

    def log_prob(g):
        r0 = y[None] - np.einsum("tmn,wn->wtm", A, g)                # (W,T,m)
        b = np.einsum("tmk,wtm->wtk", B, r0)
        t = np.linalg.solve(D[None], b[..., None])[..., 0]
        r = r0 - np.einsum("tmk,wtk->wtm", B, t)
        return -0.5 * np.sum(r ** 2, axis=(1, 2)) / 0.09  # log det D is constant here

    S = (np.einsum("tmi,tmj->ij", A, A)
         - np.einsum("tmi,tmk,tkl,tnl,tnj->ij", A, B, np.linalg.inv(D), B, A))
    S = S / 0.09
    rhs = (np.einsum("tmi,tm->i", A, y)
           - np.einsum("tmi,tmk,tkl,tnl,tn->i", A, B, np.linalg.inv(D), B, y)) / 0.09
    g_hat = np.linalg.solve(S, rhs)
    cov = np.linalg.inv(S)
    L = np.linalg.cholesky(cov)
    run = sample(lambda z: log_prob(g_hat + z @ L.T), n_g, n_walkers=16, max_seconds=20,
                 progress=False)
    assert run.converged
    g = g_hat + run.samples @ L.T
    assert np.allclose(g.mean(0), g_hat, atol=4 * np.sqrt(np.diag(cov) / 500).max())
    assert np.allclose(np.cov(g.T), cov, rtol=0.12, atol=0.05 * np.max(np.diag(cov)))


def test_exp_so3_batch_matches_calib_params():
    from calib.params import exp_so3
    w = np.random.default_rng(0).normal(0, 0.3, (5, 3))
    w[0] = 0
    R = exp_so3_batch(w)
    for k in range(5):
        assert np.allclose(R[k], exp_so3(w[k]), atol=1e-12)


# --- the marginal posterior of the real model ----------------------------------------------
def test_context_reproduces_the_fit_covariance(small):
    _, _, result, ctx = small
    assert ctx.names == result.names
    assert np.allclose(ctx.cov_laplace, result.covariance, rtol=1e-4,
                       atol=1e-8 * np.max(np.abs(result.covariance)))
    assert abs(ctx.sigma2_hat - result.sigma2_hat) < 1e-6 * result.sigma2_hat


def test_marginal_posterior_is_the_laplace_gaussian_near_the_estimate(small):
    """In whitened coordinates, log p(z) ≈ −½|z|² near z = 0: curvature −1 along every axis
    (within the non-linearity), and no slope."""
    ctx = small[3]
    post = MarginalPosterior(ctx)
    h = 0.05
    n = post.ndim
    E = np.eye(n) * h
    lp = post.log_prob(np.vstack([E, -E, np.zeros((1, n))]))
    curv = (lp[:n] - 2 * lp[-1] + lp[n:2 * n]) / h ** 2
    slope = (lp[:n] - lp[n:2 * n]) / (2 * h)
    assert np.all(np.abs(curv + 1) < 0.1), curv
    assert np.all(np.abs(slope) < 0.15), slope


@pytest.fixture(scope="module")
def small_xyz():
    cell = make_cell(seed=4, n_targets=10, n_touches=22, n_validation=10, sighting="both")
    session = session_from_dict(cell.session)
    return build_context(session, solve_joint(session).calibration)


@pytest.fixture(scope="module")
def only_xyz():
    cell = make_cell(seed=6, n_targets=10, n_touches=22, n_validation=10, sighting="camera_xyz")
    session = session_from_dict(cell.session)
    return build_context(session, solve_joint(session).calibration)


@pytest.mark.parametrize("which", ["pixel", "pixel+camera_xyz", "camera_xyz"])
def test_numpy_likelihood_matches_the_casadi_model(which, small, small_xyz, only_xyz):
    """χ² of the vectorised numpy model (targets profiled) equals the joint problem's own
    residuals (casadi) at the same perturbed globals with targets re-profiled."""
    from calib.uncertainty.context import profile_targets
    ctx = {"pixel": small[3], "pixel+camera_xyz": small_xyz, "camera_xyz": only_xyz}[which]
    post = MarginalPosterior(ctx)
    p = ctx.problem
    z = np.random.default_rng(5).normal(size=(3, post.ndim)) * 2.0
    lp = post.log_prob(z)
    T = ctx.n_targets
    for k in range(3):
        dtheta = post.to_globals(z[k:k + 1])[0]
        st = profile_targets(p, p.retract(ctx.state, dtheta, np.zeros((T, 2))))
        lin = p.linearize(st)
        from calib import lsq
        _, _, _, D, _ = lsq.normal_equations(lin, np.ones(len(lin.r)), T)
        present = np.unique(lin.target)
        logdet = np.sum(np.linalg.slogdet(D[present] / post.scale2)[1])
        expected = (-0.5 * np.sum(lin.r ** 2) / post.scale2 - 0.5 * logdet
                    - 0.5 * np.sum(lin.prior_r ** 2) - post.lp0)
        assert abs(lp[k] - expected) < 1e-4 * max(1.0, abs(expected)), (lp[k], expected)


def test_short_chain_reports_not_converged(small):
    ctx = small[3]
    post = MarginalPosterior(ctx)
    run = sample(post.log_prob, post.ndim, max_steps=200, check_every=100, progress=False)
    assert not run.converged
    assert any("shorter than 50" in r or "still changing" in r for r in run.reasons)


# --- maps and next best touch ------------------------------------------------------------
def test_map_covariance_is_calib_propagate(small):
    from calib.propagate import grasp_error_covariance, radius95
    from calib.uncertainty.gridmap import laplace_map, map_grid
    ctx = small[3]
    grid = map_grid(ctx, step_mm=80.0)
    lap = laplace_map(ctx, grid)
    C = grasp_error_covariance(ctx.calibration_with(ctx.cov_laplace), grid.rows)
    assert np.allclose(lap.u95_mm, radius95(C), rtol=1e-9)
    assert grid.mask.shape[0] == 3 and grid.mask.sum() == len(lap.u95_mm) > 50


def test_map_u95_covers_held_out_targets_like_predict(small):
    """The held-out targets' errors against the Laplace and the MCMC bound (mechanics: one
    small cell, so only a loose check)."""
    from calib.predict import SightingRows
    from calib.uncertainty.gridmap import mcmc_u95
    from studies.evaluate import physical_errors_mm
    cell, _, result, ctx = small
    pe = physical_errors_mm(result.calibration, cell)
    ok = pe["reachable"]
    post = MarginalPosterior(ctx)
    z = np.random.default_rng(0).standard_normal((300, post.ndim))   # Laplace draws
    rows = SightingRows.from_dicts(cell.sightings_rows())
    u_mc = mcmc_u95(ctx, rows, post.to_globals(z))
    assert np.allclose(np.median(u_mc[ok] / pe["u95_mm"][ok]), 1.0, atol=0.1)


def test_rank_update_equals_refit_information(small):
    """The Woodbury update of one candidate equals inverting the information with the
    candidate's rows (target eliminated) added explicitly."""
    from calib.uncertainty.gridmap import map_grid
    from calib.uncertainty.nextbest import candidate_grid, candidate_information
    ctx = small[3]
    grid = map_grid(ctx, step_mm=80.0)
    cand = candidate_information(ctx, candidate_grid(ctx, grid, step_mm=150.0)[:5])
    Sigma = ctx.cov_laplace
    for k in range(len(cand.U)):
        U = cand.U[k]
        upd = Sigma - Sigma @ U @ np.linalg.solve(np.eye(U.shape[1]) + U.T @ Sigma @ U, U.T @ Sigma)
        direct = np.linalg.inv(ctx.information + U @ U.T)
        assert np.allclose(upd, direct, rtol=1e-6, atol=1e-9 * np.max(np.abs(direct)))
        assert U.shape[1] == 3  # pixel (2) + touch (3) − target (2)


def test_worst_case_search_is_exact_and_beats_random(small):
    from calib.propagate import radius95
    from calib.uncertainty.gridmap import laplace_map, map_grid
    from calib.uncertainty.nextbest import (candidate_grid, candidate_information,
                                            next_best_touches, predicted_after, radius95_fast)
    ctx = small[3]
    grid = map_grid(ctx, step_mm=60.0)
    lap = laplace_map(ctx, grid)
    C = np.einsum("nik,kl,njl->nij", lap.J, ctx.cov_laplace, lap.J) + lap.C_sight
    assert np.allclose(radius95_fast(C), radius95(C), rtol=1e-5)
    cand = candidate_information(ctx, candidate_grid(ctx, grid, step_mm=100.0))
    nb = next_best_touches(ctx, lap, grid, 1, candidates=cand)
    brute = [predicted_after(ctx, lap, cand, [k]) for k in range(len(cand.U))]
    assert abs(nb["worst_u95_mm_after"] - min(brute)) < 1e-6
    nb5 = next_best_touches(ctx, lap, grid, 5, candidates=cand)
    rng = np.random.default_rng(0)
    rand = [predicted_after(ctx, lap, cand, rng.choice(len(cand.U), 5, replace=False))
            for _ in range(10)]
    assert nb5["worst_u95_mm_after"] < min(rand)
    assert nb5["worst_u95_mm_after"] < nb5["worst_u95_mm_before"]


def test_interval_flags_fire_on_disagreement_and_not_on_agreement(small):
    from calib.uncertainty.analysis import compare_intervals
    ctx = small[3]
    sd = ctx.laplace_std
    z = np.random.default_rng(0).standard_normal((20000, len(sd)))
    same = compare_intervals(ctx, z * sd, True)
    assert not any(f for p in same for f in p["flags"] if "MCMC" in f)
    z[:, 0] += 0.5          # shifted
    z[:, 1] *= 1.5          # wider
    moved = compare_intervals(ctx, z * sd, False)
    assert any("shifted" in f for f in moved[0]["flags"])
    assert any("× the Laplace width" in f for f in moved[1]["flags"])
    assert abs(moved[1]["width_ratio"] - 1.5) < 0.05
    assert all("not converged" in f for f in moved[0]["flags"] + moved[1]["flags"] if "MCMC" in f)
    prior = [p for p in same if "prior_std" in p]
    assert prior, "the Delta parameters carry priors"


def test_outliers_flagged_by_the_fit_are_left_out_of_the_posterior():
    from calib.uncertainty.analysis import observation_residuals
    cell = make_cell(seed=8, n_targets=12, n_touches=26, n_validation=10, misplaced_touches=2)
    session = session_from_dict(cell.session)
    result = solve_joint(session)
    flagged = {o["observation"] for o in result.calibration.residuals["outliers"]}
    assert flagged == set(cell.misplaced)
    ctx = build_context(session, result.calibration)
    assert int((~ctx.problem.keep).sum()) == 2
    assert np.allclose(ctx.cov_laplace, result.covariance, rtol=1e-4,
                       atol=1e-8 * np.max(np.abs(result.covariance)))
    res = observation_residuals(ctx)
    assert {r["observation"] for r in res if r["outlier"]} == flagged
    post = MarginalPosterior(ctx)
    assert sum(len(k.data) for k in post.kinds.values()) == len(res) - 2

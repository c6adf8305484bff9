"""The block least-squares solver against linear problems with known answers."""
import numpy as np
import pytest

from calib import lsq


def linear_problem(rng, n_targets=12, rows_per_target=5, sigma_true=1.0, sigma_assumed=0.5):
    n = 3
    beta = rng.normal(size=n)
    targets = rng.normal(size=(n_targets, 2))
    tgt = np.repeat(np.arange(n_targets), rows_per_target)
    Xg = rng.normal(size=(len(tgt), n))
    Xt = rng.normal(size=(len(tgt), 2))
    y = Xg @ beta + np.sum(Xt * targets[tgt], axis=1) + rng.normal(0, sigma_true, len(tgt))
    w = 1.0 / sigma_assumed

    def linearize(state):
        b, t = state
        r = (Xg @ b + np.sum(Xt * t[tgt], axis=1) - y) * w
        return lsq.Linearization(r, Xg * w, Xt * w, tgt, np.arange(len(tgt)),
                                 np.ones(len(tgt), int), np.zeros(0), np.zeros((0, n)))

    def retract(state, dg, dt):
        return state[0] + dg, state[1] + dt

    dense = np.zeros((len(tgt), n + 2 * n_targets))
    dense[:, :n] = Xg
    for i, k in enumerate(tgt):
        dense[i, n + 2 * k:n + 2 * k + 2] = Xt[i]
    return linearize, retract, (np.zeros(n), np.zeros((n_targets, 2))), dense * w, y * w, beta


def test_solution_and_covariance_match_dense_least_squares():
    rng = np.random.default_rng(0)
    lin_f, retract, x0, A, b, _ = linear_problem(rng)
    state, lin, _, info = lsq.solve(lin_f, retract, x0, 12)
    assert info.converged
    x_dense = np.linalg.lstsq(A, b, rcond=None)[0]
    assert np.allclose(state[0], x_dense[:3], atol=1e-8)
    assert np.allclose(state[1].ravel(), x_dense[3:], atol=1e-8)
    cov, s2, dof, _ = lsq.laplace_covariance(lin, 12)
    m, p = A.shape
    assert dof == m - p
    rss = np.sum((A @ x_dense - b) ** 2)
    assert s2 == pytest.approx(rss / (m - p), rel=1e-9)
    cov_dense = s2 * np.linalg.inv(A.T @ A)[:3, :3]
    assert np.allclose(cov, cov_dense, rtol=1e-8, atol=1e-12)


def test_sigma_hat_is_unbiased_and_covariance_is_honest():
    """σ̂² estimates (σ_true/σ_assumed)² = 4, and the covariance predicts the scatter."""
    rng = np.random.default_rng(1)
    s2s, errs, covs = [], [], []
    for _ in range(300):
        lin_f, retract, x0, _, _, beta = linear_problem(rng)
        state, lin, _, _ = lsq.solve(lin_f, retract, x0, 12)
        cov, s2, dof, _ = lsq.laplace_covariance(lin, 12)
        s2s.append(s2)
        errs.append(state[0] - beta)
        covs.append(cov)
    s2s = np.array(s2s)
    # σ̂² ~ 4 χ²_dof / dof: standard error of the mean is 4·sqrt(2/dof)/sqrt(300)
    assert abs(s2s.mean() - 4.0) < 3 * 4.0 * np.sqrt(2 / dof) / np.sqrt(300)
    z2 = [e @ np.linalg.solve(c, e) for e, c in zip(errs, covs, strict=False)]
    assert 2.6 < np.mean(z2) < 3.5        # E[χ²₃] = 3 (slightly more: σ̂ is estimated)


def test_huber_downweights_a_gross_outlier():
    rng = np.random.default_rng(2)
    lin_f, retract, x0, A, b, beta = linear_problem(rng, sigma_true=0.5, sigma_assumed=0.5)

    def corrupted(state):
        lin = lin_f(state)
        lin.r = lin.r.copy()
        lin.r[7] += 40.0
        return lin

    s_lin, *_ = lsq.solve(corrupted, retract, x0, 12, lsq.Loss("linear"))
    s_hub, l_hub, w, _ = lsq.solve(corrupted, retract, x0, 12, lsq.Loss("huber"))
    s_cau, _, w_c, _ = lsq.solve(corrupted, retract, x0, 12, lsq.Loss("cauchy"))
    assert w[7] < 0.2 and w_c[7] < 0.05 and np.median(w) == 1.0
    assert np.linalg.norm(s_hub[0] - beta) < np.linalg.norm(s_lin[0] - beta)


def test_leverages_match_the_dense_hat_matrix():
    rng = np.random.default_rng(3)
    lin_f, retract, x0, A, b, _ = linear_problem(rng)
    state, lin, _, _ = lsq.solve(lin_f, retract, x0, 12)
    h = lsq.leverages(lin, 12)
    hat = A @ np.linalg.solve(A.T @ A, A.T)
    assert np.allclose(h, np.diag(hat), atol=1e-10)
    assert h.sum() == pytest.approx(A.shape[1])


def test_a_step_search_that_gives_up_is_not_convergence():
    """A Jacobian of the wrong sign: every step goes uphill, the search gives up far from the
    minimum, and the solver must say so (status −1), not report convergence."""
    rng = np.random.default_rng(4)
    lin_f, retract, x0, *_ = linear_problem(rng)

    def wrong(state):
        lin = lin_f(state)
        lin.Jg, lin.Jt = -lin.Jg, -lin.Jt
        return lin

    _, _, _, info = lsq.solve(wrong, retract, x0, 12)
    assert info.status == -1 and not info.converged
    assert "gave up" in info.message
    _, _, _, good = lsq.solve(lin_f, retract, x0, 12)
    assert good.converged and good.status in lsq.MESSAGES

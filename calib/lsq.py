"""Levenberg–Marquardt for calibration problems with per-target nuisance parameters.

Every observation touches the global parameters and the two belt coordinates of one target,
so the normal equations have an arrow structure: a small dense global block and a 2×2 block
per target. The targets are eliminated by the Schur complement; each iteration costs
O(rows · globals²) + O(globals³), linear in the number of observations.

Robust losses act on whole observations (the whitened residual norm of a touch, a pixel…),
through iteratively re-weighted normal equations.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np

log = logging.getLogger(__name__)


@dataclass
class Linearization:
    """Whitened residuals and Jacobians at the current estimate.

    r (M,), Jg (M, n) wrt the solved globals, Jt (M, 2) wrt the row's target, target (M,)
    target index of each row, block (M,) observation of each row, dof (B,) rows per
    observation; prior_r (P,), prior_J (P, n) Gaussian priors on the globals (whitened).
    """

    r: np.ndarray
    Jg: np.ndarray
    Jt: np.ndarray
    target: np.ndarray
    block: np.ndarray
    block_dof: np.ndarray
    prior_r: np.ndarray
    prior_J: np.ndarray

    def block_sq_norms(self) -> np.ndarray:
        return np.bincount(self.block, weights=self.r ** 2, minlength=len(self.block_dof))


class Loss:
    """Robust loss on an observation's squared whitened norm s²; the threshold is the 99 %
    point of χ² with the observation's degrees of freedom, so a clean observation is in the
    quadratic part 99 % of the time."""

    def __init__(self, kind: str = "huber", quantile: float = 0.99):
        if kind not in ("huber", "cauchy", "linear"):
            raise ValueError(f"unknown loss {kind!r}")
        self.kind, self.quantile = kind, quantile

    def _k2(self, dof):
        dof = np.asarray(dof)
        from calib import chi2            # not scipy.stats: 0.7–1.9 s to import

        values = np.unique(dof)   # a handful of distinct dofs: one ppf each
        return np.asarray(chi2.ppf(self.quantile, values))[np.searchsorted(values, dof)]

    def rho(self, s2, dof):
        if self.kind == "linear":
            return s2
        k2 = self._k2(dof)
        if self.kind == "huber":
            s = np.sqrt(s2)
            k = np.sqrt(k2)
            return np.where(s2 <= k2, s2, 2 * k * s - k2)
        return k2 * np.log1p(s2 / k2)

    def weight(self, s2, dof):
        """ρ'(s²): the weight of the observation in the re-weighted normal equations."""
        if self.kind == "linear":
            return np.ones_like(s2)
        k2 = self._k2(dof)
        if self.kind == "huber":
            return np.where(s2 <= k2, 1.0, np.sqrt(k2 / np.maximum(s2, 1e-300)))
        return 1.0 / (1.0 + s2 / k2)


# Why a solve stopped (scipy.optimize.least_squares' status table is the model): > 0 is success.
MESSAGES = {
    -1: "the step search gave up: no step decreases the cost, yet the gradient is not small",
    0: "the maximum number of iterations was reached",
    1: "the relative decrease of the cost fell below ftol",
    2: "no step decreases the cost any more, and the gradient is below gtol (a minimum)",
}


@dataclass
class SolveInfo:
    """How a solve ended: ``status`` (a key of :data:`MESSAGES`), its message, the iterations,
    the final cost and the scaled gradient ``optimality`` (max |g_i|/√A_ii, whitened units)."""

    iterations: int
    cost: float
    status: int
    optimality: float = float("nan")

    @property
    def converged(self) -> bool:
        return self.status > 0

    @property
    def message(self) -> str:
        return MESSAGES[self.status]


def _target_matrix(lin: Linearization, n_targets: int):
    """Jt as a sparse (M, 2T) matrix: row i holds its two target derivatives in the
    columns of its own target."""
    from scipy.sparse import csr_matrix

    m = len(lin.r)
    cols = np.stack([2 * lin.target, 2 * lin.target + 1], axis=1).ravel()
    rows = np.repeat(np.arange(m), 2)
    return csr_matrix((lin.Jt.ravel(), (rows, cols)), shape=(m, 2 * n_targets))


def normal_equations(lin: Linearization, weights_rows: np.ndarray, n_targets: int):
    """A (n,n), b_g (n,), B (T,n,2), D (T,2,2), b_t (T,2) of the weighted data rows."""
    w = weights_rows
    Jg, r = lin.Jg, lin.r
    Jt = _target_matrix(lin, n_targets)
    wJg = Jg * w[:, None]
    A = wJg.T @ Jg
    b_g = wJg.T @ r
    B = np.asarray((Jt.T @ wJg)).reshape(n_targets, 2, -1).transpose(0, 2, 1)
    wr = w * r
    b_t = np.asarray(Jt.T @ wr).reshape(n_targets, 2)
    wJt = lin.Jt * w[:, None]
    D = np.zeros((n_targets, 2, 2))
    for a in range(2):
        for b in range(2):
            D[:, a, b] = np.bincount(lin.target, weights=wJt[:, a] * lin.Jt[:, b],
                                     minlength=n_targets)
    return A, b_g, B, D, b_t


def _inv2(D):
    """Inverses of 2×2 blocks (T,2,2), regularised so that empty targets stay finite."""
    a, b, c, d = D[:, 0, 0] + 1e-12, D[:, 0, 1], D[:, 1, 0], D[:, 1, 1] + 1e-12
    det = a * d - b * c
    out = np.empty_like(D)
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = d / det, -b / det, -c / det, a / det
    return out


def schur(A, B, D):
    """A − Σ_j B_j D_j⁻¹ B_jᵀ and the D⁻¹ blocks (targets eliminated)."""
    Dinv = _inv2(D)
    BD = np.matmul(B, Dinv)                       # (T, n, 2)
    n = A.shape[0]
    S = A - BD.transpose(1, 0, 2).reshape(n, -1) @ B.transpose(1, 0, 2).reshape(n, -1).T
    return S, Dinv


def _optimality(A, b_g, D, b_t) -> float:
    """Largest scaled gradient component |g_i| / √A_ii over globals and targets: the size of
    the best one-parameter Gauss–Newton step's effect, in whitened residual units."""
    d_g = np.sqrt(np.maximum(np.diag(A), 1e-300))
    d_t = np.sqrt(np.maximum(np.stack([D[:, 0, 0], D[:, 1, 1]], axis=1), 1e-300))
    parts = [np.abs(b_g) / d_g, (np.abs(b_t) / d_t).ravel()]
    return float(max((np.max(p) for p in parts if p.size), default=0.0))


def _lm_step(lin, loss, n_targets):
    """Re-weighted normal equations at ``lin`` (priors added)."""
    wb = loss.weight(lin.block_sq_norms(), lin.block_dof)
    A, b_g, B, D, b_t = normal_equations(lin, wb[lin.block], n_targets)
    return A + lin.prior_J.T @ lin.prior_J, b_g + lin.prior_J.T @ lin.prior_r, B, D, b_t


def _damped_solve(A, b_g, B, D, b_t, lam):
    """The LM step (dg, dt) for damping λ (Marquardt's diagonal scaling), targets eliminated."""
    Ad = A + lam * np.diag(np.maximum(np.diag(A), 1e-12))
    Dd = D + lam * (D * np.eye(2)[None])
    S, Dinv = schur(Ad, B, Dd)
    Db = np.einsum("tkl,tl->tk", Dinv, b_t)
    rhs = b_g - np.einsum("tik,tk->i", B, Db)
    try:
        dg = -np.linalg.solve(S, rhs)
    except np.linalg.LinAlgError:
        dg = -np.linalg.lstsq(S, rhs, rcond=None)[0]
    dt = -np.einsum("tkl,tl->tk", Dinv, b_t + np.einsum("tik,i->tk", B, dg))
    return dg, dt


def solve(linearize: Callable, retract: Callable, state, n_targets: int,
          loss: Loss | None = None, *, max_iterations: int = 100, ftol: float = 1e-10,
          gtol: float = 1e-6, lambda_initial: float = 1e-4, lambda_factor: float = 10.0,
          lambda_min: float = 1e-12, max_step_tries: int = 30):
    """Minimise Σ ρ(s²_obs) + |prior|² by Levenberg–Marquardt over (globals, targets).

    linearize(state) → Linearization; retract(state, dg (n,), dt (T,2)) → new state.
    Returns (state, Linearization at the solution, block weights, :class:`SolveInfo`).

    The constants, and why:

    - ``max_iterations=100``: a calibration from the paper-lsq start converges in 5–30
      iterations; 100 leaves room for a poor start and bounds a hopeless one.
    - ``ftol=1e-10``: stop when one step lowers the cost by less than this fraction; far below
      any change that would move a command by a micrometre.
    - ``gtol=1e-6``: when no step lowers the cost, the point is a minimum only if no single
      parameter could still lower it: the scaled gradient (whitened units, see
      :func:`_optimality`) must be below ``gtol · max(1, √cost)``; otherwise status −1.
    - ``lambda_initial=1e-4``: the start is a least-squares solution, close to the minimum, so
      begin near Gauss–Newton.
    - ``lambda_factor=10``: Marquardt's factor, up after a rejected step, down after a taken one.
    - ``lambda_min=1e-12``: keeps the damped normal matrix well defined after many good steps.
    - ``max_step_tries=30``: λ may grow by 10³⁰ within one iteration, by when the step is a
      vanishing gradient step; if even that does not lower the cost, the search gives up.
    """
    loss = loss or Loss("linear")
    lin = linearize(state)

    def cost_of(at):
        s2 = at.block_sq_norms()
        return float(np.sum(loss.rho(s2, at.block_dof)) + np.sum(at.prior_r ** 2))

    cost = cost_of(lin)
    lam = lambda_initial
    status, iterations, optimality = 0, 0, float("nan")
    for iterations in range(1, max_iterations + 1):  # noqa: B007 (the count is reported)
        A, b_g, B, D, b_t = _lm_step(lin, loss, n_targets)
        improved = False
        for _ in range(max_step_tries):
            dg, dt = _damped_solve(A, b_g, B, D, b_t, lam)
            candidate = retract(state, dg, dt)
            new_lin = linearize(candidate)
            new_cost = cost_of(new_lin)
            if np.isfinite(new_cost) and new_cost < cost:   # a null step is no progress
                improved = True
                break
            lam *= lambda_factor
        if not improved:
            optimality = _optimality(A, b_g, D, b_t)
            status = 2 if optimality <= gtol * max(1.0, np.sqrt(cost)) else -1
            break
        rel = (cost - new_cost) / max(cost, 1e-300)
        state, lin, cost = candidate, new_lin, new_cost
        lam = max(lam / lambda_factor, lambda_min)
        if rel < ftol:
            status = 1
            break
    wb = loss.weight(lin.block_sq_norms(), lin.block_dof)
    return state, lin, wb, SolveInfo(iterations, cost, status, optimality)


def laplace_covariance(lin: Linearization, n_targets: int, keep_blocks=None,
                       redundant_rows: int = 0):
    """Covariance of the globals at the solution, the targets marginalised.

    Data rows are whitened with the assumed noise; their scale is corrected by
    σ̂² = Σ r² / (m − p), m data rows, p free parameters (globals + 2 per target).
    ``redundant_rows``: rows that carry no information of their own (copies of one observation, already
    down-weighted by the caller), taken off the degrees of freedom.
    Returns (cov (n,n), sigma2_hat, dof, S_data (n,n) the data information with targets
    eliminated, in assumed-noise units).
    """
    keep = np.ones(len(lin.r), bool) if keep_blocks is None else keep_blocks[lin.block]
    sub = Linearization(lin.r[keep], lin.Jg[keep], lin.Jt[keep], lin.target[keep],
                        lin.block[keep], lin.block_dof, lin.prior_r, lin.prior_J)
    A, _, B, D, _ = normal_equations(sub, np.ones(int(keep.sum())), n_targets)
    S_data, _ = schur(A, B, D)
    n_free_targets = len(np.unique(sub.target))
    dof = int(keep.sum()) - lin.Jg.shape[1] - 2 * n_free_targets - int(redundant_rows)
    sigma2 = float(np.sum(sub.r ** 2) / dof) if dof > 0 else float("nan")
    info = S_data / (sigma2 if np.isfinite(sigma2) and sigma2 > 0 else 1.0)
    info = info + lin.prior_J.T @ lin.prior_J
    cov = np.linalg.pinv(info, rcond=1e-15, hermitian=True)
    return cov, sigma2, dof, S_data


def leverages(lin: Linearization, n_targets: int) -> np.ndarray:
    """Diagonal of the hat matrix (M,) for the whitened data rows, priors included.

    With u_i = Jg_i − B_j D_j⁻¹ Jt_i (row i of target j): h_i = u_iᵀ S⁻¹ u_i + Jt_iᵀ D_j⁻¹ Jt_i.
    Σ(1 − h_i) over a group of rows is that group's redundancy (its share of the degrees of
    freedom), which variance-component estimation needs.
    """
    u, S_inv, Dinv = _hat_factors(lin, n_targets)
    h = np.einsum("rn,nm,rm->r", u, S_inv, u)
    h += np.einsum("rk,rkl,rl->r", lin.Jt, Dinv[lin.target], lin.Jt)
    return h


def _hat_factors(lin: Linearization, n_targets: int):
    """u (M,n) the rows' global Jacobians with their targets eliminated, S⁻¹ (n,n) and the
    D⁻¹ blocks (T,2,2), of which the hat matrix is made (:func:`leverages`)."""
    A, _, B, D, _ = normal_equations(lin, np.ones(len(lin.r)), n_targets)
    A = A + lin.prior_J.T @ lin.prior_J
    S, Dinv = schur(A, B, D)
    S_inv = np.linalg.pinv(S, hermitian=True)
    BD = np.matmul(B, Dinv)                                   # (T, n, 2)
    u = lin.Jg - np.einsum("rnk,rk->rn", BD[lin.target], lin.Jt)
    return u, S_inv, Dinv


def hat_block(lin: Linearization, n_targets: int, rows: np.ndarray) -> np.ndarray:
    """The hat matrix's block (k,k) over the whitened data rows ``rows`` (k,): its diagonal
    is :func:`leverages`'; off the diagonal, h_ij = u_iᵀ S⁻¹ u_j (+ Jt_iᵀ D_j⁻¹ Jt_j for two
    rows of one target). ``I − H`` there gives the weights of a kind's residual sum of squares
    as a sum of χ²₁ terms (variance components)."""
    u, S_inv, Dinv = _hat_factors(lin, n_targets)
    u, Jt, tgt = u[rows], lin.Jt[rows], lin.target[rows]
    H = u @ S_inv @ u.T
    same = tgt[:, None] == tgt[None, :]
    H += np.where(same, np.einsum("ik,ikl,jl->ij", Jt, Dinv[tgt], Jt), 0.0)
    return H

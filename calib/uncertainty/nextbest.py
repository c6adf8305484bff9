"""Next best observation: which touch most lowers the worst grasp-error bound of the map.

A candidate is the commissioning routine for one more target: put a target at belt
(y, height) under the camera (one pixel sighting at the camera's belt x, or a camera-frame
point for sessions without intrinsics) and touch it once the belt has carried it to belt x.
Its rows (sighting 2–3 + touch 3, whitened with the fit's noise model and σ̂²) bring a new
target nuisance t (2), eliminated by a Schur complement::

    ΔS = Jgᵀ P Jg / σ̂²,   P = I − Jt (Jtᵀ Jt)⁻¹ Jtᵀ      (rank ≤ 3 for pixel + touch)

so ``ΔS = U Uᵀ`` with U (n, r) and the new covariance is a rank-r Woodbury update
``Σ' = Σ − Σ U (I + Uᵀ Σ U)⁻¹ Uᵀ Σ``. Over the map (J_e (N,3,n), C_sight (N,3,3) from
:mod:`calib.uncertainty.gridmap`) the new grasp covariances are
``C' = C − G (I + UᵀΣU)⁻¹ Gᵀ`` with ``G = J_e Σ U`` (N,3,r): each candidate costs O(N n r).

Greedy: choose the candidate with the lowest worst-case u95 (``criterion="worst"``), or the
largest ``log det(I + UᵀΣU)`` (``"dopt"``: D-optimal), update Σ, repeat. Because information only
lowers a bound, the worst-case search evaluates the points of highest current bound first and
stops as soon as the rest cannot exceed it (exact, not a heuristic).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib import model
from calib.layout import GAUGE_BLOCKS_MM
from calib.propagate import radius95
from calib.uncertainty.gridmap import in_view, sighting_rows_for, uses_pixels

CANDIDATE_HEIGHTS_MM = GAUGE_BLOCKS_MM


@dataclass
class Candidates:
    """K candidate touches: ``belt_touch`` (K,3) belt point where touched, ``belt_seen`` (K,3)
    where sighted, ``counts`` (K,) encoder counts between the two, ``joints_deg`` (K,3) touch
    joints (calibrated IK), ``U`` (K, n, r) information factors (ΔS_k = U_k U_kᵀ)."""

    belt_touch: np.ndarray
    belt_seen: np.ndarray
    counts: np.ndarray
    joints_deg: np.ndarray
    U: np.ndarray


def candidate_grid(ctx, grid, step_mm: float = 50.0, heights_mm=CANDIDATE_HEIGHTS_MM,
                   margin_deg: float = 5.0):
    """Belt points (K,3) for touches: x along the reachable span, y across, at gauge heights."""
    cal = ctx.calibration
    xs = np.arange(grid.x_mm.min(), grid.x_mm.max() + 1e-9, step_mm)
    ys = np.linspace(grid.y_mm.min(), grid.y_mm.max(),
                     max(2, int(round(np.ptp(grid.y_mm) / step_mm)) + 1))
    P = np.stack(np.meshgrid(xs, ys, np.asarray(heights_mm, float), indexing="ij"), -1).reshape(-1, 3)
    ok = cal.robot.reachable(cal.belt_to_robot_points(P), margin_deg)
    seen = P.copy()
    seen[:, 0] = float(np.asarray(cal.camera_to_belt)[0, 3])
    ok &= in_view(cal, seen, margin_px=40.0)      # the camera must see the new target
    return P[ok]


def observation_jacobians(cal, state, camera, cols, noise, scale2: float, pixels: bool,
                          belt_seen: np.ndarray, touches: np.ndarray, counts: np.ndarray):
    """Whitened Jacobians of new observations at ``state`` (globals ``cols``, target (x, y)).

    ``belt_seen`` (K,3) where K new targets are sighted (their reference point); ``touches``
    (K,3) belt points where each is touched ``counts`` (K,) encoder counts later. Returns
    ``(Jg_touch (K,3,n), Jt_touch (K,3,2), Jg_sight (K,m,n), Jt_sight (K,m,2))``, m = 2 for
    pixels (else 3), each divided by its noise and by sqrt(``scale2``).
    """
    base = state.base(camera)
    K = len(touches)
    t = belt_seen[:, :2]
    w = 1.0 / np.sqrt(scale2)
    joints = cal.robot.ik(cal.belt_to_robot_points(touches))
    data_touch = np.column_stack([np.radians(joints), np.asarray(counts, float), touches[:, 2]])
    _, Jg_t, Jt_t = model.evaluate("touch", base, t, data_touch)
    touch = (Jg_t[:, :, cols] * (w / noise.touch_mm), Jt_t * (w / noise.touch_mm))
    rows = sighting_rows_for(cal, belt_seen, np.zeros(K), use_pixels=pixels)
    if pixels:
        data_px = np.column_stack([rows.pixel, np.zeros(K), belt_seen[:, 2]])
        _, Jg_p, Jt_p = model.evaluate("pixel", base, t, data_px)
        return touch + (Jg_p[:, :, cols] * (w / noise.pixel_px), Jt_p * (w / noise.pixel_px))
    xyz = rows.camera_xyz
    data_xyz = np.column_stack([xyz, np.zeros(K), belt_seen[:, 2]])
    _, Jg_x, Jt_x = model.evaluate("camera_xyz", base, t, data_xyz)
    Wx = noise.camera_xyz_sqrt_information(xyz) * w
    return touch + (Wx @ Jg_x[:, :, cols], Wx @ Jt_x)


def eliminate_target(Jg: np.ndarray, Jt: np.ndarray) -> np.ndarray:
    """Information factors U (K,n,m−2) of row groups (K,m,·) with their target eliminated:
    ``Uᵀ`` spans the rows' information left once the target's (x, y) is solved for."""
    Qt, _ = np.linalg.qr(Jt, mode="complete")                    # (K, m, m)
    return np.einsum("kmn,kmr->knr", Jg, Qt[:, :, 2:])


def candidate_information(ctx, belt_touch: np.ndarray) -> Candidates:
    """Whitened Jacobians of each candidate's sighting + touch, targets eliminated → U (K,n,r)."""
    cal, st, prob = ctx.calibration, ctx.state, ctx.problem
    x_seen = float(np.asarray(cal.camera_to_belt)[0, 3])
    counts = np.round((belt_touch[:, 0] - x_seen) / st.f).astype(np.int64)
    belt_seen = belt_touch.copy()
    belt_seen[:, 0] = belt_touch[:, 0] - counts * st.f
    Jg_t, Jt_t, Jg_s, Jt_s = observation_jacobians(
        cal, st, prob.camera, prob.solved_idx, prob.noise, ctx._scale2(), uses_pixels(ctx),
        belt_seen, belt_touch, counts)
    U = eliminate_target(np.concatenate([Jg_t, Jg_s], axis=1), np.concatenate([Jt_t, Jt_s], axis=1))
    joints = cal.robot.ik(cal.belt_to_robot_points(belt_touch))
    return Candidates(belt_touch, belt_seen, counts, joints, U)


def rank_update(Sigma: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Covariance (n,n) after adding the information ``U Uᵀ`` (U (n,r)) to ``Sigma⁻¹``."""
    M = np.eye(U.shape[1]) + U.T @ Sigma @ U
    SU = Sigma @ U
    out = Sigma - SU @ np.linalg.solve(M, SU.T)
    return 0.5 * (out + out.T)


_NU = np.linspace(1.0, 3.0, 4001)
_Q95 = None


def radius95_fast(C: np.ndarray) -> np.ndarray:
    """:func:`calib.propagate.radius95` (N,) of covariances (N,3,3) without eigenvalues.

    The same Patnaik match uses only Σλ = tr C and Σλ² = ‖C‖²_F (C symmetric positive
    semi-definite), and χ²₀.₉₅(ν) for ν ∈ [1, 3] from a table (error < 1e-6 relative).
    """
    global _Q95
    if _Q95 is None:
        from scipy.stats import chi2
        _Q95 = chi2.ppf(0.95, _NU)
    s1 = np.einsum("...ii->...", C)
    s2 = np.einsum("...ij,...ij->...", C, C)
    with np.errstate(invalid="ignore", divide="ignore"):
        nu = np.clip(s1 ** 2 / s2, 1.0, 3.0)
        r = np.sqrt(s2 / s1 * np.interp(nu, _NU, _Q95))
    return np.where(s1 > 0, r, 0.0)


def _worst_case_scores(JS, Us, Minv, C, u_now, order, exclude, chunk: int = 256):
    """Worst-case u95 over the map (K,) after each candidate, exact, by branch and bound.

    Points are visited in order of their current bound; a candidate's running maximum is a
    lower bound of its score, exact once it reaches the current bound of the next unvisited
    point (later points can only be lower). Candidates whose lower bound exceeds the best exact
    score are dropped.
    """
    K = len(Us)
    lower = np.full(K, -np.inf)
    open_ = np.ones(K, bool)
    open_[list(exclude)] = False
    exact = np.zeros(K, bool)
    best_exact = np.inf
    for lo in range(0, len(order), chunk):
        idx = order[lo:lo + chunk]
        nxt = u_now[order[lo + chunk]] if lo + chunk < len(order) else -np.inf
        ks = np.flatnonzero(open_)
        if len(ks) == 0:
            break
        P, n, r = len(idx), Us.shape[1], Us.shape[2]
        G = (JS[idx].reshape(P * 3, n) @ Us[ks].transpose(1, 0, 2).reshape(n, -1))
        G = G.reshape(P, 3, len(ks), r).transpose(2, 0, 1, 3)        # (k,P,3,r)
        GM = np.matmul(G, Minv[ks][:, None])                           # (k,P,3,r)
        Cn = C[idx][None] - np.matmul(GM, np.swapaxes(G, 2, 3))
        u = radius95_fast(Cn)
        lower[ks] = np.maximum(lower[ks], u.max(axis=1))
        done = ks[lower[ks] >= nxt]
        exact[done] = True
        open_[done] = False
        if np.any(exact):
            best_exact = min(best_exact, float(lower[exact].min()))
        open_ &= lower < best_exact        # cannot win any more
    scores = np.where(exact, lower, np.inf)
    scores[list(exclude)] = np.inf
    return scores


def next_best_touches(ctx, map_result, grid, n_touches: int = 5, criterion: str = "worst",
                      candidates: Candidates | None = None, progress: bool = False) -> dict:
    """Greedy choice of ``n_touches`` candidate touches; predicted worst u95 after each.

    Returns {"criterion", "before": {...}, "touches": [{belt x/y/height, joints, counts,
    worst_u95_mm_after, gain_mm, ...}], "after_worst_u95_mm"}. ``map_result`` is the Laplace
    map (its ``J`` and ``C_sight``).
    """
    if candidates is None:
        candidates = candidate_information(ctx, candidate_grid(ctx, grid))
    J, Cs = map_result.J, map_result.C_sight
    Sigma = ctx.cov_laplace.copy()
    chosen, history = [], []
    it = range(n_touches)
    if progress:
        from tqdm.auto import tqdm
        it = tqdm(it, desc="next best touch", leave=False)
    C = np.einsum("nik,kl,njl->nij", J, Sigma, J) + Cs
    u_now = radius95(C)
    worst_before = float(u_now.max())
    for _ in it:
        JS = J @ Sigma                                          # (N,3,n)
        order = np.argsort(-u_now)
        Us = candidates.U
        M_all = np.eye(Us.shape[2])[None] + np.einsum("knr,nm,kms->krs", Us, Sigma, Us)
        dopt = np.linalg.slogdet(M_all)[1]
        if criterion == "worst":
            scores = _worst_case_scores(JS, Us, np.linalg.inv(M_all), C, u_now, order, chosen)
        if criterion == "dopt":
            scores = -dopt
            scores[chosen] = np.inf
        k = int(np.argmin(scores))
        Sigma = rank_update(Sigma, candidates.U[k])
        C = np.einsum("nik,kl,njl->nij", J, Sigma, J) + Cs
        u_new = radius95(C)
        history.append({
            "belt_x_mm": float(candidates.belt_touch[k, 0]),
            "belt_y_mm": float(candidates.belt_touch[k, 1]),
            "height_mm": float(candidates.belt_touch[k, 2]),
            "sight_at_belt_x_mm": float(candidates.belt_seen[k, 0]),
            "counts_after_sighting": int(candidates.counts[k]),
            "joints_deg": [float(v) for v in candidates.joints_deg[k]],
            "tcp_robot_mm": [float(v) for v in ctx.calibration.belt_to_robot_points(
                candidates.belt_touch[k:k + 1])[0]],
            "worst_u95_mm_before": float(u_now.max()),
            "worst_u95_mm_after": float(u_new.max()),
            "gain_mm": float(u_now.max() - u_new.max()),
            "p95_u95_mm_after": float(np.percentile(u_new, 95)),
            "log_det_gain": float(dopt[k]),
        })
        chosen.append(k)
        u_now = u_new
    return {"criterion": criterion, "n_candidates": int(len(candidates.U)),
            "candidate_heights_mm": sorted({float(h) for h in candidates.belt_touch[:, 2]}),
            "worst_u95_mm_before": worst_before, "worst_u95_mm_after": float(u_now.max()),
            "touches": history, "chosen_index": chosen, "covariance_after": Sigma}


def predicted_curve(ctx, map_result, candidates: Candidates, picks) -> list:
    """Predicted worst u95 (mm) over the map after 0, 1, … of the candidates ``picks``."""
    Sigma = ctx.cov_laplace.copy()
    J, Cs = map_result.J, map_result.C_sight

    def worst(S):
        return float(radius95_fast(np.einsum("nik,kl,njl->nij", J, S, J) + Cs).max())

    out = [worst(Sigma)]
    for k in picks:
        Sigma = rank_update(Sigma, candidates.U[k])
        out.append(worst(Sigma))
    return out


def predicted_after(ctx, map_result, candidates: Candidates, picks) -> float:
    """Predicted worst u95 (mm) over the map after adding the candidates ``picks`` (indices)."""
    return predicted_curve(ctx, map_result, candidates, picks)[-1]

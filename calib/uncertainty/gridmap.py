"""Grasp-error maps: the 95 % position error of the compensated command over the belt area.

Pipeline::

    grid = map_grid(ctx)                      # belt points (x along, y across) × heights
    lap = laplace_map(ctx, grid)              # u95_mm from calib.propagate (J Σ Jᵀ + sighting)
    mc = mcmc_map(ctx, grid, dtheta_samples)  # u95_mm from posterior samples

Each grid point is a *sighting*: a lump at belt (y, height) seen under the camera (belt x of
the camera centre, encoder reading ``ENCODER_SEEN``) and carried by the belt to belt x, where
the robot grasps it. Its pixel (or camera-frame point, for sessions without intrinsics) comes
from the estimated chain, so it is a :class:`calib.predict.SightingRows` like any held-out
sighting, and :mod:`calib.propagate` gives its grasp-error covariance. Only points the
calibrated robot reaches with every joint ``margin_deg`` inside its range, and that the camera
sees at their height, are kept.

MCMC version: for posterior samples θ_s (local perturbations around the estimate θ̂), the
command made with θ̂ lands at ``e_s = FK_θs(q̂) − target_θs`` from the lump; the sighting noise
(Gaussian, the same as the Laplace version) is added by simulation, and ``u95_mm`` is the 95 %
quantile of ``|e_s + n_s|`` — so a bias of the estimate under the posterior counts too.

Units: mm; belt coordinates of docs/spec.md §1 (x along the travel, y across, z = height).
"""
from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np

from calib.params import perturb
from calib.predict import SightingRows, targets_robot

ENCODER_SEEN = 1_000_000
HEIGHTS_MM = (0.0, 75.0, 150.0)


@dataclass
class MapGrid:
    """Grid points: ``x_mm`` (Nx,) belt x where grasped, ``y_mm`` (Ny,), ``heights_mm`` (H,);
    ``mask`` (H,Ny,Nx) reachable; ``rows`` the N = mask.sum() reachable points as sightings
    (row order = ``np.argwhere(mask)``); ``belt_now`` (N,3) their belt points (estimate)."""

    x_mm: np.ndarray
    y_mm: np.ndarray
    heights_mm: np.ndarray
    mask: np.ndarray
    rows: SightingRows
    belt_now: np.ndarray
    x_seen_mm: float

    def to_image(self, values: np.ndarray) -> np.ndarray:
        """(H,Ny,Nx) array with ``values`` (N,) on reachable points and NaN elsewhere."""
        out = np.full(self.mask.shape, np.nan)
        out[self.mask] = values
        return out


def sighting_rows_for(cal, belt_seen: np.ndarray, counts: np.ndarray, ids=None,
                      use_pixels: bool = True) -> SightingRows:
    """Sightings (N rows) of belt points (N,3) seen at ENCODER_SEEN and grasped ``counts`` later.

    Pixels (or camera-frame points) are computed through ``cal``'s camera chain.
    """
    C = np.asarray(cal.camera_to_belt, dtype=float)
    Rc, tc = C[:3, :3], C[:3, 3]
    pc = (belt_seen - tc) @ np.linalg.inv(Rc).T
    n = len(belt_seen)
    pixel, xyz = np.full((n, 2), np.nan), np.full((n, 3), np.nan)
    if use_pixels and cal.camera is not None:
        pixel = cal.camera.project(pc)
    else:
        xyz = pc
    seen = np.full(n, ENCODER_SEEN, dtype=np.int64)
    now = seen + np.asarray(counts, dtype=np.int64)
    modulus = 1 << int(cal.encoder_bits)
    return SightingRows(ids or [f"M{i:05d}" for i in range(n)], seen % modulus, now % modulus,
                        np.asarray(belt_seen[:, 2], dtype=float), pixel, xyz)


def uses_pixels(ctx) -> bool:
    """Whether the session's sightings are pixels (else camera-frame points): the map and the
    candidate touches are sighted the same way as the session."""
    sg = ctx.session.sightings
    return ctx.session.camera is not None and (len(sg) == 0 or bool(np.any(sg.is_pixel)))


def in_view(cal, belt_pts: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
    """True (N,) where belt points (N,3) project inside the image and the lens's valid region
    (estimated camera); True for sessions without intrinsics (camera_xyz)."""
    if cal.camera is None:
        return np.ones(len(belt_pts), bool)
    C = np.asarray(cal.camera_to_belt, dtype=float)
    pc = (belt_pts - C[:3, 3]) @ np.linalg.inv(C[:3, :3]).T
    return (pc[:, 2] > 0) & cal.camera.in_valid_region(cal.camera.project(pc), margin_px)


MIN_HALF_SPAN_MM = 1200.0


def reach_half_span_mm(robot) -> float:
    """No TCP of ``robot`` is farther from its axis than a leg's base joint radius less the
    platform's, plus both arms and the tool's offset (mm)."""
    g = robot
    return float(np.max(np.asarray(g.base_radius) - np.asarray(g.platform_radius)
                        + np.asarray(g.upper_arm) + np.asarray(g.forearm))
                 + np.hypot(*np.asarray(g.tool, dtype=float)[:2]))


def _x_axis(x0: float, step_mm: float, half_span_mm: float | None, robot) -> np.ndarray:
    """Belt x searched: ±:data:`MIN_HALF_SPAN_MM` about ``x0``, widened by whole steps to the
    robot's reach (:func:`reach_half_span_mm`) unless ``half_span_mm`` is given — the grid
    points of the fixed ±1200 mm span stay where they were (a fixed span cut a large Delta's
    map at its reach, ±1290 mm at 150 mm above a belt 1.4 m below)."""
    half = MIN_HALF_SPAN_MM if half_span_mm is None else half_span_mm
    extra = 0 if half_span_mm is not None else max(
        0, math.ceil((reach_half_span_mm(robot) - MIN_HALF_SPAN_MM) / step_mm))
    lo = x0 - half - extra * step_mm
    return np.arange(lo, x0 + half + extra * step_mm + 1e-9, step_mm)


def map_grid(ctx, heights_mm=HEIGHTS_MM, step_mm: float = 25.0, y_range_mm=None,
             margin_deg: float = 5.0, x_half_span_mm: float | None = None) -> MapGrid:
    """The reachable belt area as a grid of sightings (see the module docstring).

    ``y_range_mm`` (lo, hi) across the belt; default: the span of the session's targets
    (where the data can vouch for the calibration), widened by 5 %. ``x_half_span_mm``: belt
    x searched either side of the robot's axis; default :func:`_x_axis`'s.
    """
    cal, st = ctx.calibration, ctx.state
    if y_range_mm is None:
        ty = st.targets[:, 1]
        lo, hi = float(ty.min()), float(ty.max())
        pad = 0.05 * max(hi - lo, 1.0)
        y_range_mm = (lo - pad, hi + pad)
    H = np.asarray(cal.belt_to_robot, dtype=float)
    x0 = float(-(H[:3, 3] @ H[:3, 0]))             # belt x nearest the robot's z axis
    xs = _x_axis(x0, step_mm, x_half_span_mm, cal.robot)
    n_y = max(2, int(round((y_range_mm[1] - y_range_mm[0]) / step_mm)) + 1)
    ys = np.linspace(y_range_mm[0], y_range_mm[1], n_y)
    hs = np.asarray(heights_mm, dtype=float)
    P = np.stack(np.meshgrid(hs, ys, xs, indexing="ij"), axis=-1).reshape(-1, 3)[:, [2, 1, 0]]
    robot_pts = cal.belt_to_robot_points(P)
    mask = cal.robot.reachable(robot_pts, margin_deg).reshape(len(hs), len(ys), len(xs))
    # only lumps the camera can see (at the camera's belt x, at their height)
    x_seen = float(np.asarray(cal.camera_to_belt)[0, 3])
    seen_yh = np.stack(np.meshgrid(hs, ys, indexing="ij"), -1).reshape(-1, 2)
    visible = in_view(cal, np.column_stack([np.full(len(seen_yh), x_seen), seen_yh[:, 1],
                                            seen_yh[:, 0]]))
    mask &= visible.reshape(len(hs), len(ys), 1)
    keep = np.flatnonzero(mask.ravel())
    xs_keep = np.unique(P[keep, 0]) if len(keep) else xs
    # trim the x axis to the reachable span (plus one cell)
    lo = max(0, np.searchsorted(xs, xs_keep.min()) - 1)
    hi = min(len(xs), np.searchsorted(xs, xs_keep.max()) + 2)
    xs, mask = xs[lo:hi], mask[:, :, lo:hi]
    idx = np.argwhere(mask)
    belt_now = np.column_stack([xs[idx[:, 2]], ys[idx[:, 1]], hs[idx[:, 0]]])
    counts = np.round((belt_now[:, 0] - x_seen) / cal.encoder_scale_mm_per_count).astype(np.int64)
    belt_seen = belt_now.copy()
    belt_seen[:, 0] = belt_now[:, 0] - counts * cal.encoder_scale_mm_per_count
    rows = sighting_rows_for(cal, belt_seen, counts, use_pixels=uses_pixels(ctx))
    return MapGrid(xs, ys, hs, mask, rows, belt_now, x_seen)


# --- propagation ----------------------------------------------------------------------
def error_jacobian(cal, rows: SightingRows) -> np.ndarray:
    """∂e/∂θ (N,3,n) of the grasp error over ``cal.covariance["names"]`` (calib.propagate)."""
    from calib.propagate import error_jacobian
    return error_jacobian(cal, rows, lambda c: targets_robot(c, rows))


def sighting_covariance(cal, rows: SightingRows) -> np.ndarray:
    """Covariance (N,3,3) mm² of the robot-frame target due to the sighting noise alone."""
    from calib.propagate import sighting_covariance
    return sighting_covariance(cal, rows)


@dataclass
class MapResult:
    """``u95_mm`` (N,) per reachable grid point; ``J`` (N,3,n) and ``C_sight`` (N,3,3) kept for
    the next-best-touch rank updates (Laplace only)."""

    u95_mm: np.ndarray
    method: str
    J: np.ndarray | None = None
    C_sight: np.ndarray | None = None

    def summary(self) -> dict:
        u = self.u95_mm[np.isfinite(self.u95_mm)]
        return {"method": self.method, "n_points": int(u.size),
                "worst_u95_mm": float(u.max()), "p95_u95_mm": float(np.percentile(u, 95)),
                "median_u95_mm": float(np.median(u))}


def laplace_map(ctx, grid: MapGrid, cov: np.ndarray | None = None) -> MapResult:
    """u95 (mm) over the grid from the Laplace covariance: radius95(J Σ Jᵀ + C_sight)."""
    from calib.propagate import radius95
    cal = ctx.calibration_with(ctx.cov_laplace if cov is None else cov)
    J = error_jacobian(cal, grid.rows)
    Cs = sighting_covariance(cal, grid.rows)
    Sigma = np.asarray(cal.covariance["matrix"])
    C = np.einsum("nik,kl,njl->nij", J, Sigma, J) + Cs
    return MapResult(radius95(C), "laplace", J, Cs)


def posterior_errors(ctx, rows: SightingRows, dtheta: np.ndarray, progress: bool = False):
    """Grasp errors e_s (S,N,3) mm of the θ̂ command if the cell were θ̂ ⊕ δθ_s, δθ (S, n)."""
    cal = ctx.calibration
    target0 = targets_robot(cal, rows)
    q0 = cal.robot.ik(target0)
    out = np.empty((len(dtheta), len(rows.ids), 3))
    it = range(len(dtheta))
    if progress:
        from tqdm.auto import tqdm
        it = tqdm(it, desc="posterior map", leave=False)
    for s in it:
        moved = perturb(cal, ctx.names, dtheta[s])
        out[s] = moved.robot.fk(q0) - targets_robot(moved, rows)
    return out


def mcmc_u95(ctx, rows: SightingRows, dtheta: np.ndarray, C_sight: np.ndarray | None = None,
             seed: int = 0, progress: bool = False) -> np.ndarray:
    """95 % quantile (N,) mm of |e_s + n_s| over posterior samples, n_s ~ N(0, C_sight)."""
    e = posterior_errors(ctx, rows, dtheta, progress)
    if C_sight is None:
        C_sight = sighting_covariance(ctx.calibration, rows)
    rng = np.random.default_rng(seed)
    Lc = np.linalg.cholesky(C_sight + 1e-12 * np.eye(3)[None])
    noise = np.einsum("nij,snj->sni", Lc, rng.standard_normal(e.shape))
    return np.quantile(np.linalg.norm(e + noise, axis=2), 0.95, axis=0)


def mcmc_map(ctx, grid: MapGrid, dtheta: np.ndarray, C_sight=None, progress=False) -> MapResult:
    return MapResult(mcmc_u95(ctx, grid.rows, dtheta, C_sight, progress=progress), "mcmc")

"""Candidate steps and the choice of the next one.

A **step** puts one new target on the belt at belt y and on a gauge block of height h,
upstream of the camera; the belt carries it through the view (one sighting, or K spread over
the view: :func:`sight_offsets_mm`, docs/spec.md §11 ``sight_x_belt_mm``) and into the
workspace, where the belt is stopped at 1–3 belt x positions (increasing: the belt only
carries it downstream) and the target touched each time.

A step's information about the globals is ``U Uᵀ`` with ``U`` the whitened Jacobian of its
sighting and touches with the new target's (x, y) eliminated (:mod:`calib.uncertainty.nextbest`).
With Σ the current covariance, the covariance after the step is the rank update
``Σ − Σ U (I + Uᵀ Σ U)⁻¹ Uᵀ Σ``, and the 95 % grasp-error bound on every row of the workspace
map after it is computed exactly for every candidate (not a D-optimal surrogate). A step is
scored by :data:`STEP_SCORE` of the map after it: its worst bound plus its mean bound (the
worst alone, minimax, spends touches on the map's corners while the bulk, which sets the
held-out p95, stays high). Steps with more touches lower the score more; they are compared
by the score's log-reduction per touch, so that the cell is good enough with the fewest
touches. The target is assumed sighted at the view's centre (``sighting="centre"``); the
alternative, its information expected over a sighting anywhere along the view
(``"view"``), was measured worse on the default cells (docs/bench-commissioning.md).

**Bases.** Before the session can be fitted, designs are computed on the *nominal* model:
the robot nominal, the belt and camera where the :class:`Layout` says (docs/spec.md §7 defaults, or
the session's optional ``layout`` block), and a covariance from priors: the Delta's
manufacturing tolerances (:class:`calib.params.Priors`) and a tape-measure knowledge of the
belt, the camera and the encoder (:data:`LAYOUT_SIGMA`). Afterwards, the basis is the joint fit
and its Laplace covariance.

Units: mm, rad inside; belt coordinates of docs/spec.md §1.
"""
from __future__ import annotations

import itertools
import logging
import math
from dataclasses import dataclass, field

import numpy as np

from calib.calfile import Calibration
from calib.layout import GAUGE_BLOCKS_MM, Layout  # noqa: F401  (re-exported)
from calib.noise import NoiseModel
from calib.params import GAUGE_FIXED, INDEX, NAMES, Priors
from calib.propagate import radius95
from calib.uncertainty.gridmap import (HEIGHTS_MM, MapGrid, error_jacobian, in_view, map_grid,
                                       sighting_covariance, sighting_rows_for, uses_pixels)
from calib.uncertainty.nextbest import (eliminate_target, observation_jacobians, radius95_fast,
                                        rank_update)
from kinematics.belt import camera_looking_down

log = logging.getLogger(__name__)

MARGIN_DEG = 5.0          # touches and map points stay this far inside the joint range
VIEW_MARGIN_PX = 40.0     # a new target must be seen this far inside the image
# 1σ of what a tape measure and the drawings tell before any fit (mm, rad, relative)
LAYOUT_SIGMA = {"belt.rot_x": math.radians(1.0), "belt.rot_y": math.radians(1.0),
                "belt.rot_z": math.radians(1.0), "belt.offset": 20.0,
                "camera.rot_x": math.radians(2.0), "camera.rot_y": math.radians(2.0),
                "camera.rot_z": math.radians(2.0), "camera.x": 30.0, "camera.y": 30.0,
                "camera.z": 30.0, "encoder.scale": 0.02}


class GeometryError(ValueError):
    """The cell as given has no workspace the camera and the robot share (exit status 3)."""


@dataclass
class Basis:
    """What a design stands on: the estimate (``calibration``, ``state``), the covariance
    ``Sigma`` over ``names`` (columns ``cols`` of the joint model), the noise and its scale."""

    session: object
    calibration: Calibration
    state: object
    names: list
    cols: np.ndarray
    Sigma: np.ndarray
    noise: NoiseModel
    scale2: float
    fitted: bool
    fit: object = field(default=None, repr=False)    # the calib.joint.JointResult, if fitted


def nominal_calibration(session, layout: Layout, covariance=None,
                        noise: NoiseModel | None = None) -> Calibration:
    """The cell as the layout says: nominal robot, the belt where and as it runs, the camera
    upstream of the belt's centre point looking down (:mod:`calib.layout`)."""
    H = layout.belt_to_robot()
    x_c, y_c = layout.centre_in(H)
    C = np.eye(4)
    C[:3, :3] = camera_looking_down(layout.camera_roll_deg)
    C[:3, 3] = [x_c - layout.camera_upstream_mm, y_c, layout.camera_height_mm]
    return Calibration(method="nominal", belt_to_robot=H,
                       encoder_scale_mm_per_count=layout.encoder_mm_per_count,
                       nominal=session.nominal, encoder_bits=session.encoder_bits,
                       encoder_signed=session.encoder_signed, calibrated=session.nominal,
                       camera_to_belt=C, camera=session.camera, covariance=covariance,
                       extra={"noise": (noise or NoiseModel()).to_dict()})


def nominal_basis(session, layout: Layout, priors: Priors | None = None,
                  noise: NoiseModel | None = None) -> Basis:
    """The basis before any fit: the layout's cell and the prior covariance; observations of
    ``noise`` (default docs/spec.md §7's)."""
    from calib.uncertainty.context import state_from_calibration
    names = [n for n in NAMES if n not in GAUGE_FIXED]
    sigma = {**LAYOUT_SIGMA, **(priors or Priors()).sigma()}
    Sigma = np.diag([sigma[n] ** 2 for n in names])
    noise = noise or NoiseModel()
    cal = nominal_calibration(session, layout, {"names": names, "matrix": Sigma}, noise)
    return Basis(session, cal, state_from_calibration(cal, 0), names,
                 np.array([INDEX[n] for n in names]), Sigma, noise, 1.0, fitted=False)


def context_basis(ctx, fit=None) -> Basis:
    """The basis of a fitted session (:class:`calib.uncertainty.context.Context`)."""
    return Basis(ctx.session, ctx.calibration_with(ctx.cov_laplace), ctx.state, list(ctx.names),
                 ctx.problem.solved_idx, ctx.cov_laplace, ctx.problem.noise, ctx._scale2(),
                 fitted=True, fit=fit)


# --- the workspace map -------------------------------------------------------------------
# `done` holds for a batch (docs/spec.md §11): the largest error among BATCH_LUMPS lumps spread
# over the map within the tolerance at BATCH_CONFIDENCE (the benchmarks judge `done` by the
# largest error of 200 held-out lumps); BATCH_DRAWS Monte Carlo draws, BATCH_CHUNK at a time
BATCH_LUMPS = 200
BATCH_CONFIDENCE = 0.95
BATCH_DRAWS = 1000
BATCH_CHUNK = 50
BATCH_SEED = 20261225


@dataclass
class WorkspaceMap:
    """The map's grid and its lumps: each grid point (x, y, height where grasped) is sighted at
    several belt x across the view (``SIGHT_OFFSETS_MM``); ``point`` (M,) the grid point of each
    such sighting row, ``J`` (M,3,n) its error Jacobian, ``Cs`` (M,3,3) its sighting
    covariance; ``u95_mm`` (N,) the 95 % bound per grid point (the worst of its rows)."""

    grid: MapGrid
    point: np.ndarray
    J: np.ndarray
    Cs: np.ndarray
    u95_mm: np.ndarray
    share: np.ndarray | None = None    # (M,) the share of lumps each row stands for (sums to 1)

    def row_bound(self, Sigma: np.ndarray, sighting_scale: float = 1.0) -> np.ndarray:
        return radius95(np.einsum("nik,kl,njl->nij", self.J, Sigma, self.J)
                        + sighting_scale * self.Cs)

    def bound(self, Sigma: np.ndarray, sighting_scale: float = 1.0) -> np.ndarray:
        """u95 (N,) per grid point under ``Sigma``, the lumps' own sighting covariance times
        ``sighting_scale`` (0: the part no calibration lowers left out)."""
        out = np.zeros(len(self.grid.belt_now))
        np.maximum.at(out, self.point, self.row_bound(Sigma, sighting_scale))
        return out

    def batch_bound(self, Sigma: np.ndarray, sighting_scale: float = 1.0,
                    lumps: int = BATCH_LUMPS, confidence: float = BATCH_CONFIDENCE,
                    draws: int = BATCH_DRAWS) -> float:
        """The ``confidence`` point (mm) of the largest grasp error among ``lumps`` lumps
        spread over the map (each a row drawn at random: a place, a height, where it is seen),
        by Monte Carlo under the model: one calibration error δθ ~ N(0, ``Sigma``) shared by
        all of them, each lump's own sighting error drawn apart (covariance × ``sighting_scale``).
        Not the worst row's bound: that holds one grasp at a time, while the calibration's error
        is common to every grasp and the lumps' own sightings are independent draws, so the
        worst of a batch goes past the pointwise 95 % (the large Delta: worst bound 0.547 mm,
        yet 200 held-out lumps held a 0.768 mm error; this bound there 0.64 mm).
        Deterministic (its own seeded draws)."""
        rng = np.random.default_rng(BATCH_SEED)
        lam, V = np.linalg.eigh(0.5 * (Sigma + Sigma.T))
        root = V * np.sqrt(np.clip(lam, 0.0, None))[None]           # Σ = root rootᵀ
        M = len(self.point)
        JR = (self.J.reshape(3 * M, -1) @ root)                      # (3M, n)
        Ls = _roots(sighting_scale * self.Cs)
        worst = np.empty(draws)
        for lo in range(0, draws, BATCH_CHUNK):
            d = min(BATCH_CHUNK, draws - lo)
            calib = (JR @ rng.standard_normal((JR.shape[1], d))).reshape(M, 3, d)
            rows = rng.choice(M, (d, lumps), p=self.share)
            err = np.take_along_axis(calib.transpose(2, 0, 1), rows[:, :, None], axis=1)
            err += np.einsum("dlij,dlj->dli", Ls[rows], rng.standard_normal((d, lumps, 3)))
            worst[lo:lo + d] = np.sqrt(np.einsum("dli,dli->dl", err, err)).max(axis=1)
        return float(np.quantile(worst, confidence))

    def worst_point(self) -> dict:
        k = int(np.argmax(self.u95_mm))
        x, y, h = self.grid.belt_now[k]
        return {"x_belt_mm": float(x), "y_belt_mm": float(y), "height_mm": float(h),
                "u95_mm": float(self.u95_mm[k])}


def _roots(C: np.ndarray) -> np.ndarray:
    """L (M,3,3) with L Lᵀ = C for covariances (M,3,3): Cholesky with a 1e-12 mm² jitter, or,
    where that fails (a rank-deficient C whose rounding leaves it indefinite), from the
    eigen-decomposition with negative eigenvalues clipped."""
    try:
        return np.linalg.cholesky(C + 1e-12 * np.eye(3)[None])
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(C)
        return V * np.sqrt(np.clip(lam, 0.0, None))[:, None, :]


SIGHT_OFFSETS_MM = (-280.0, 0.0, 280.0)   # where in the view a lump is seen (along the belt)


def workspace_map(basis: Basis, layout: Layout, heights_mm=HEIGHTS_MM, step_mm: float = 75.0,
                  sight_offsets_mm=SIGHT_OFFSETS_MM) -> WorkspaceMap:
    """The bound over the belt area the camera sees and the robot reaches, across the belt
    between the layout's edge margins, at ``heights_mm``; lumps seen anywhere in the view."""
    grid = map_grid(basis, heights_mm, step_mm,
                    y_range_mm=layout.y_range(basis.calibration.belt_to_robot),
                    margin_deg=MARGIN_DEG)
    if not grid.mask.any():
        raise GeometryError("no part of the belt is both seen by the camera and reached by the "
                            "robot: check the layout and the robot's joint limits")
    cal = basis.calibration
    f = cal.encoder_scale_mm_per_count
    edges, owner = reach_edges(basis, grid, step_mm)
    now = np.vstack([grid.belt_now, edges])
    owner = np.r_[np.arange(len(grid.belt_now)), owner]
    area = area_shares(grid, now, step_mm)
    points, rows, shares = [], [], []
    for off, off_share in zip(sight_offsets_mm, trapezoid_shares(sight_offsets_mm), strict=True):
        seen = now.copy()
        seen[:, 0] = grid.x_seen_mm + off
        ok = np.flatnonzero(in_view(cal, seen, VIEW_MARGIN_PX))
        counts = np.round((now[ok, 0] - seen[ok, 0]) / f)
        seen = seen[ok]
        seen[:, 0] = now[ok, 0] - counts * f
        points.append(owner[ok])
        shares.append(off_share * area[ok])
        rows.append(sighting_rows_for(cal, seen, counts.astype(np.int64),
                                      use_pixels=uses_pixels(basis)))
    point = np.concatenate(points)
    share = np.concatenate(shares)
    J = np.concatenate([error_jacobian(cal, r) for r in rows])
    Cs = np.concatenate([sighting_covariance(cal, r) for r in rows])
    finite = np.isfinite(J).all(axis=(1, 2)) & np.isfinite(Cs).all(axis=(1, 2))
    if not finite.all():          # the estimate's chain fails there (IK off the workspace)
        log.info("%d map rows left out: not finite under the estimate", int((~finite).sum()))
        point, J, Cs, share = point[finite], J[finite], Cs[finite], share[finite]
    if len(point) == 0:
        raise GeometryError("the estimate gives no finite grasp error anywhere on the map")
    wmap = WorkspaceMap(grid, point, J, Cs, np.zeros(len(grid.belt_now)), share / share.sum())
    wmap.u95_mm = wmap.bound(basis.Sigma)
    return wmap


def trapezoid_weights(nodes, single: float = 1.0) -> np.ndarray:
    """The length of [min, max] of ``nodes`` each node stands for (the trapezoid rule: half
    the interval on either side); a single node stands for ``single``."""
    x = np.asarray(nodes, dtype=float)
    if len(x) == 1:
        return np.full(1, float(single))
    order = np.argsort(x)
    edges = np.r_[x[order[0]], 0.5 * (x[order][1:] + x[order][:-1]), x[order[-1]]]
    out = np.empty(len(x))
    out[order] = np.diff(edges)
    return out


def trapezoid_shares(nodes) -> np.ndarray:
    """:func:`trapezoid_weights` as shares (summing to 1)."""
    w = trapezoid_weights(nodes)
    return w / w.sum()


def area_shares(grid: MapGrid, now: np.ndarray, step_mm: float) -> np.ndarray:
    """The share of lumps spread evenly over the map's area and heights that each of its points
    ``now`` (grid points and reach edges, belt (x, y, h)) stands for: trapezoid weights along
    x within each row (a reach edge 10 mm past the last grid point stands for 5 mm, not a
    cell: counted as a cell, the edges doubled the batch bound's share of the steepest
    points), across y and over the heights."""
    w = np.zeros(len(now))
    wy = dict(zip(grid.y_mm, trapezoid_weights(grid.y_mm), strict=True))
    wh = dict(zip(grid.heights_mm, trapezoid_weights(grid.heights_mm), strict=True))
    keys = np.unique(now[:, 1:], axis=0, return_inverse=True)[1].ravel()
    for k in np.unique(keys):
        row = np.flatnonzero(keys == k)
        y, h = now[row[0], 1], now[row[0], 2]
        w[row] = trapezoid_weights(now[row, 0], step_mm) * wy[y] * wh[h]
    return w / w.sum()


EDGE_STEP_MM = 2.5     # the reach's edge beyond the map's grid is found to this


def reach_edges(basis: Basis, grid: MapGrid, step_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The farthest belt x the robot reaches (every joint :data:`MARGIN_DEG` inside its range)
    beyond the first and the last grid point of each row of the map (a belt y and height),
    within one grid step, to :data:`EDGE_STEP_MM`: the bound grows fastest there, and a grid
    of 75 mm missed it (a small Delta: worst bound 0.57 mm on the grid, 1.2 mm at the edge;
    done at 22 touches with a held-out target at 0.86 mm). (E,3) belt points and the grid
    point (index) each belongs to, the row's end it lies beyond."""
    cal, now = basis.calibration, grid.belt_now
    if len(now) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=int)
    row = np.unique(now[:, 1:], axis=0, return_inverse=True)[1].ravel()
    ends = [(k, sign) for r in np.unique(row) for k, sign in
            ((np.flatnonzero(row == r)[np.argmax(now[row == r, 0])], 1.0),
             (np.flatnonzero(row == r)[np.argmin(now[row == r, 0])], -1.0))]
    steps = np.arange(EDGE_STEP_MM, step_mm, EDGE_STEP_MM)
    k, sign = np.array([e[0] for e in ends]), np.array([e[1] for e in ends])
    P = np.repeat(now[k], len(steps), axis=0)
    P[:, 0] += np.tile(steps, len(k)) * np.repeat(sign, len(steps))
    ok = cal.robot.reachable(cal.belt_to_robot_points(P), MARGIN_DEG).reshape(len(k), len(steps))
    n = np.where(ok.all(axis=1), len(steps), np.argmin(ok, axis=1))    # reached before the first miss
    far = n > 0
    last = np.flatnonzero(far) * len(steps) + n[far] - 1
    return P[last], k[far]


# --- candidate steps ---------------------------------------------------------------------
@dataclass
class Steps:
    """K candidate steps: place at ``y_mm``, ``height_mm`` (K,), touch at ``touch_x_mm``
    (K, s_max; NaN padded, increasing), ``n_touches`` (K,); information factors ``U`` (K,n,r);
    ``sight_x_mm`` (K, k) belt x of the target's k sightings when several are advised, else None."""

    y_mm: np.ndarray
    height_mm: np.ndarray
    touch_x_mm: np.ndarray
    n_touches: np.ndarray
    U: np.ndarray
    x_seen_mm: float
    sight_x_mm: np.ndarray | None = None

    def subset(self, idx) -> "Steps":
        return Steps(self.y_mm[idx], self.height_mm[idx], self.touch_x_mm[idx],
                     self.n_touches[idx], self.U[idx], self.x_seen_mm,
                     None if self.sight_x_mm is None else self.sight_x_mm[idx])


def _touch_positions(basis, wmap, layout, heights_mm, n_y, x_step_mm):
    """Belt points (P,3) where a new target could be touched, with its place (y, h) index."""
    cal = basis.calibration
    x_seen = float(np.asarray(cal.camera_to_belt)[0, 3])
    ys = np.linspace(*layout.y_range(cal.belt_to_robot), n_y)
    yh = np.array([(y, h) for h in heights_mm for y in ys])
    seen = np.column_stack([np.full(len(yh), x_seen), yh])
    yh = yh[in_view(cal, seen, VIEW_MARGIN_PX)]
    gx = wmap.grid.x_mm
    n_x = max(2, int(round((gx.max() - gx.min()) / x_step_mm)) + 1)
    xs = np.linspace(gx.min(), gx.max(), n_x)
    place = np.repeat(np.arange(len(yh)), len(xs))
    P = np.column_stack([np.tile(xs, len(yh)), yh[place]])
    ok = cal.robot.reachable(cal.belt_to_robot_points(P), MARGIN_DEG) & (P[:, 0] > x_seen)
    return yh, P[ok], place[ok], x_seen


# A new target is sighted somewhere along the view, not only at its centre (the operator puts
# it down where it lands; the map assumes the same of lumps, SIGHT_OFFSETS_MM): a step's
# information is its expectation over a sighting uniform on ±SIGHT_OFFSETS_MM's span, by
# 3-point Gauss–Legendre (nodes ±√(3/5) of the half span, weights 5/18, 8/18, 5/18).
_GL_NODES, _GL_WEIGHTS = np.array([-math.sqrt(0.6), 0.0, math.sqrt(0.6)]), np.array([5, 8, 5]) / 18
SIGHTING = "centre"


def _jacobians_seen_at(basis, P, x_seen, off):
    """Whitened Jacobians of touches at belt points ``P`` of targets sighted at camera x +
    ``off``, and whether that sighting is in view (P,)."""
    f = basis.state.f
    counts = np.round((P[:, 0] - x_seen - off) / f)
    seen = P.copy()
    seen[:, 0] = P[:, 0] - counts * f
    jac = observation_jacobians(basis.calibration, basis.state, basis.session.camera, basis.cols,
                                basis.noise, basis.scale2, uses_pixels(basis), seen, P, counts)
    return jac, in_view(basis.calibration, seen, VIEW_MARGIN_PX)


def _expected_factor(Us, ws, extra: int = 2):
    """A factor U (K,n,r) of the expected information Σ_o w_o U_o U_oᵀ (weights ``ws`` (O,K)),
    kept to its ``r = r_o + extra`` largest components."""
    info = sum(w[:, None, None] * (U @ np.swapaxes(U, 1, 2)) for U, w in zip(Us, ws, strict=True))
    lam, V = np.linalg.eigh(info)
    r = min(info.shape[1], Us[0].shape[2] + extra)
    return V[:, :, -r:] * np.sqrt(np.clip(lam[:, -r:], 0.0, None))[:, None, :]


SIGHT_SLACK_MM = 30.0    # advised sightings stay this far inside the view (±20 mm to meet them)


def sight_offsets_mm(basis: Basis, x_seen: float, yh: np.ndarray, n: int) -> np.ndarray:
    """Where in the view (belt x from the view's centre ``x_seen``, mm) the ``n`` ≥ 2 sightings
    of a target placed at each (y, height) of ``yh`` (Y,2) are taken: evenly spread over the
    belt x the camera sees there (:data:`VIEW_MARGIN_PX` inside the image, less
    :data:`SIGHT_SLACK_MM`); over the span the map assumes for lumps (:data:`SIGHT_OFFSETS_MM`)
    without intrinsics. (Y, n), increasing."""
    lo_max, hi_max = min(SIGHT_OFFSETS_MM), max(SIGHT_OFFSETS_MM)
    if basis.calibration.camera is None:
        lo, hi = np.full(len(yh), lo_max), np.full(len(yh), hi_max)
    else:
        offs = np.arange(-1.5 * hi_max, 1.5 * hi_max + 1e-9, 5.0)
        pts = np.column_stack([np.repeat(x_seen + offs[None], len(yh), 0).ravel(),
                               np.repeat(yh, len(offs), axis=0)])
        seen = in_view(basis.calibration, pts, VIEW_MARGIN_PX).reshape(len(yh), len(offs))
        lo = np.array([offs[r].min() if r.any() else 0.0 for r in seen]) + SIGHT_SLACK_MM
        hi = np.array([offs[r].max() if r.any() else 0.0 for r in seen]) - SIGHT_SLACK_MM
        hi = np.maximum(hi, lo)
    return lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, n)[None]


def _sighting_jacobians(basis, seen_ref: np.ndarray, counts: np.ndarray):
    """Whitened Jacobians (globals (P,m,n), target (P,m,2)) of sightings of targets whose
    reference point is ``seen_ref`` (P,3), taken ``counts`` (P,) encoder counts later."""
    from calib import model
    cal, st, nz = basis.calibration, basis.state, basis.noise
    w = 1.0 / math.sqrt(basis.scale2)
    seen = seen_ref.copy()
    seen[:, 0] += counts * st.f
    rows = sighting_rows_for(cal, seen, np.zeros(len(seen)), use_pixels=uses_pixels(basis))
    base = st.base(basis.session.camera)
    if uses_pixels(basis):
        data = np.column_stack([rows.pixel, counts, seen[:, 2]])
        _, Jg, Jt = model.evaluate("pixel", base, seen_ref[:, :2], data)
        return Jg[:, :, basis.cols] * (w / nz.pixel_px), Jt * (w / nz.pixel_px)
    data = np.column_stack([rows.camera_xyz, counts, seen[:, 2]])
    _, Jg, Jt = model.evaluate("camera_xyz", base, seen_ref[:, :2], data)
    W = nz.camera_xyz_sqrt_information(rows.camera_xyz) * w
    return W @ Jg[:, :, basis.cols], W @ Jt


def _correlated_whitening(k: int, m: int, rho: float) -> np.ndarray:
    """(k·m, k·m) matrix turning rows whitened as independent into rows whitened for errors
    correlated by ``rho`` between the ``k`` sightings of one target (per image axis)."""
    R = (1.0 - rho) * np.eye(k) + rho * np.ones((k, k))
    return np.kron(np.linalg.inv(np.linalg.cholesky(R)), np.eye(m))


def candidate_steps(basis: Basis, wmap: WorkspaceMap, layout: Layout,
                    heights_mm=GAUGE_BLOCKS_MM, touches=(1, 2), n_y: int = 5,
                    x_step_mm: float = 150.0, sighting: str = SIGHTING, sightings: int = 1,
                    pixel_correlation: float = 0.0) -> Steps:
    """Every place (``n_y`` across the belt × gauge heights) with every set of ``touches``
    positions from a belt-x grid of ``x_step_mm`` over the reachable span. With one sighting
    per target (``sightings=1``) it is taken at the view's centre (``sighting="centre"``) or,
    in expectation, anywhere along the view (``"view"``); with ``sightings`` > 1 they are
    spread over the view where it is placed (:func:`sight_offsets_mm`), the first one the
    target's reference.
    ``pixel_correlation`` (studies only; the fit assumes 0) correlates the pixel errors of one
    target's sightings."""
    yh, P, place, x_seen = _touch_positions(basis, wmap, layout, heights_mm, n_y, x_step_mm)
    if len(P) == 0:
        raise GeometryError("no place on the belt where a new target can be both seen and "
                            "touched: check the layout and the gauge heights")
    half = 0.5 * (max(SIGHT_OFFSETS_MM) - min(SIGHT_OFFSETS_MM))
    sight_x = None
    if sightings > 1:
        offs = sight_offsets_mm(basis, x_seen, yh, sightings)[place]          # (P, k)
        (Jg_t, Jt_t, Jg_s, Jt_s), ok = _jacobians_seen_at(basis, P, x_seen, offs[:, 0])
        f = basis.state.f
        seen_ref = P.copy()
        seen_ref[:, 0] = P[:, 0] - np.round((P[:, 0] - x_seen - offs[:, 0]) / f) * f
        rows_g, rows_t = [Jg_s], [Jt_s]
        for j in range(1, sightings):
            counts = np.round((offs[:, j] - offs[:, 0]) / f)
            g, t = _sighting_jacobians(basis, seen_ref, counts)
            rows_g.append(g)
            rows_t.append(t)
            later = seen_ref.copy()
            later[:, 0] += counts * f
            ok = ok & in_view(basis.calibration, later, VIEW_MARGIN_PX)
        ok = ok & (P[:, 0] > x_seen + offs[:, -1])      # touched after its last sighting
        Jg_s, Jt_s = np.concatenate(rows_g, axis=1), np.concatenate(rows_t, axis=1)
        if pixel_correlation and uses_pixels(basis):
            W = _correlated_whitening(sightings, 2, pixel_correlation)
            Jg_s, Jt_s = W @ Jg_s, W @ Jt_s
        seen_at, weights = [((Jg_t, Jt_t, Jg_s, Jt_s), ok)], [1.0]
        sight_x = x_seen + offs
    else:
        nodes, weights = (_GL_NODES, _GL_WEIGHTS) if sighting == "view" else ([0.0], [1.0])
        seen_at = [_jacobians_seen_at(basis, P, x_seen, half * node) for node in nodes]
    s_max = max(touches)
    parts = []
    for s in touches:
        combos = [c for j in range(len(yh))
                  for c in itertools.combinations(np.flatnonzero(place == j), s)]
        if not combos:
            continue
        c = np.array(combos)                                  # (K_s, s) row indices
        first = c[:, 0]
        Us, ws = [], []
        for ((Jg_t, Jt_t, Jg_s, Jt_s), ok), w in zip(seen_at, weights, strict=True):
            Jg = np.concatenate([Jg_s[first], Jg_t[c].reshape(len(c), 3 * s, -1)], axis=1)
            Jt = np.concatenate([Jt_s[first], Jt_t[c].reshape(len(c), 3 * s, 2)], axis=1)
            Us.append(eliminate_target(Jg, Jt))
            ws.append(w * ok[first])
        valid = np.sum(ws, axis=0) > 0              # its sightings can be taken
        ws = np.array(ws) / np.maximum(np.sum(ws, axis=0), 1e-12)
        xs = np.full((len(c), s_max), np.nan)
        xs[:, :s] = P[c, 0]
        U = _expected_factor(Us, ws) if len(Us) > 1 else Us[0] * np.sqrt(ws[0])[:, None, None]
        parts.append((yh[place[first]], xs, np.full(len(c), s), U,
                      None if sight_x is None else sight_x[first], valid))
    return _valid_steps(parts, x_seen, sight_x is not None)


def _valid_steps(parts, x_seen: float, several: bool) -> Steps:
    """The candidates of ``parts`` whose sightings can be taken (in view, before the touches);
    GeometryError when none can: a step that cannot be carried out is no advice."""
    r = max(p[3].shape[2] for p in parts)
    U = np.concatenate([np.pad(p[3], ((0, 0), (0, 0), (0, r - p[3].shape[2]))) for p in parts])
    where = np.concatenate([p[0] for p in parts])
    steps = Steps(where[:, 0], where[:, 1], np.concatenate([p[1] for p in parts]),
                  np.concatenate([p[2] for p in parts]), U, x_seen,
                  np.concatenate([p[4] for p in parts]) if several else None)
    valid = np.flatnonzero(np.concatenate([p[5] for p in parts]))
    if len(valid) == 0:
        raise GeometryError("no place on the belt where a new target can be sighted in the "
                            "camera's view and then touched downstream: check the layout")
    return steps.subset(valid)


def _bounds_after(JS, U, Minv, C, chunk: int = 64):
    """u95 (K, M) over the map's M rows after each of K candidate steps (every one evaluated:
    ``C − J Σ U (I + Uᵀ Σ U)⁻¹ Uᵀ Σ Jᵀ`` per row)."""
    K, n, r = U.shape
    P = len(C)
    out = np.empty((K, P))
    for lo in range(0, K, chunk):
        ks = slice(lo, min(K, lo + chunk))
        k = ks.stop - ks.start
        G = (JS.reshape(P * 3, n) @ U[ks].transpose(1, 0, 2).reshape(n, -1))
        G = G.reshape(P, 3, k, r).transpose(2, 0, 1, 3)
        GM = np.matmul(G, Minv[ks][:, None])
        out[ks] = radius95_fast(C[None] - np.matmul(GM, np.swapaxes(G, 2, 3)))
    return out


def bounds_after_each(wmap: WorkspaceMap, Sigma: np.ndarray, U: np.ndarray) -> np.ndarray:
    """u95 (K, M) over the map's rows after each of K steps of information factors ``U``."""
    C = np.einsum("nik,kl,njl->nij", wmap.J, Sigma, wmap.J) + wmap.Cs
    M = np.eye(U.shape[2])[None] + np.einsum("knr,nm,kms->krs", U, Sigma, U)
    return _bounds_after(wmap.J @ Sigma, U, np.linalg.inv(M), C)


STEP_SCORES = {
    "worst": lambda u: u.max(axis=-1),                         # minimax over the map
    "worst+mean": lambda u: u.max(axis=-1) + u.mean(axis=-1),  # the worst and the bulk
    "worst+p95": lambda u: u.max(axis=-1) + np.percentile(u, 95, axis=-1),
}
STEP_SCORE = "worst+mean"


def choose_step(wmap: WorkspaceMap, steps: Steps, Sigma: np.ndarray,
                score: str = STEP_SCORE) -> tuple[int, float]:
    """The step (index) with the largest log-reduction per touch of ``score`` (one of
    :data:`STEP_SCORES`, over the map's rows), and the worst bound after it (mm)."""
    rate = STEP_SCORES[score]
    now = float(rate(wmap.row_bound(Sigma)))
    u = bounds_after_each(wmap, Sigma, steps.U)
    gain = np.log(now / rate(u)) / steps.n_touches
    k = int(np.argmax(gain))
    return k, float(u[k].max())


def plan(wmap: WorkspaceMap, steps: Steps, Sigma: np.ndarray, n_steps: int,
         several_touches_at=(), score: str = STEP_SCORE) -> list:
    """Greedy sequence of ``n_steps`` steps [(index, worst bound after)] from ``Sigma``; the
    steps numbered in ``several_touches_at`` touch their target at least twice."""
    out = []
    several = np.flatnonzero(steps.n_touches >= 2)
    for i in range(n_steps):
        if i in several_touches_at and len(several):
            j, after = choose_step(wmap, steps.subset(several), Sigma, score)
            k = int(several[j])
        else:
            k, after = choose_step(wmap, steps, Sigma, score)
        Sigma = rank_update(Sigma, steps.U[k])
        out.append((k, after))
    return out

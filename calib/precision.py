"""Is a trusted joint calibration precise enough over the workspace? ``sortcal calibrate``'s
last check (docs/spec.md §5, exit 3).

A fit the data pin down can still be too coarse for the line: touches bunched in one half or
one quadrant of the workspace leave the other part to extrapolation (held-out p95 1.3 / 1.9 mm
against the default cell's 0.34), a 2 mm pendant leaves everything at 2 mm. The fit's ``u95``
says so (it covered 97–100 % of those errors), but only where one looks. :func:`assess` looks
where ``sortcal uncertainty`` does: the Laplace grasp-error map
(:mod:`calib.uncertainty.gridmap`) over the belt x the calibrated robot reaches with every joint
5° inside its range, the belt y the user declares (``--belt-y``; default the span of the
session's targets, as ``uncertainty``), heights 0/75/150 mm. The calibration is refused when the
bound at :data:`WORKSPACE_QUANTILE` of the map's points exceeds the tolerance (default the
line's, :data:`calib.layout.LINE_TOLERANCE_MM`, as ``uncertainty``'s go/no-go). The quantile,
not the worst point: the worst point sits at the reach's edge, an extrapolation a trusted large
Delta shows too (2.3–3.2 mm worst, 0.7–0.8 mm at the 95th percentile; the default cell 0.9–1.4
and 0.47–0.52, bunched touches 3.4–5.9 and a 2 mm pendant 2.8–3.1 at the 95th percentile).

What it says names the likely cause: a kind of observation that scatters more than assumed
(its σ re-estimated), or the share of the map's belt area the touches span.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from calib.layout import LINE_TOLERANCE_MM

log = logging.getLogger(__name__)

WORKSPACE_QUANTILE = 95.0      # % of the map's points whose bound must be within the tolerance
MAP_STEP_MM = 25.0             # the map's grid (as sortcal uncertainty's default) …
COARSE_STEP_MM = 50.0          # … or this when the fine one has more than MAP_POINTS points:
MAP_POINTS = 1500              # the quantile moves by ≤ 2 % (default, large Delta, bunched
                               # touches, 2 mm pendant, 2 px camera), 40–120 ms saved per fit
NOISY_RATIO = 2.0              # a kind re-estimated this much above its assumed σ is named
JOINT_METHODS = ("joint", "joint-rigid")
# directions the data leave free (held by the priors alone) are harmless when moving along each
# by 3 prior σ shifts no grasp of the map by more than half the line's tolerance, summed over
# them: touches at one height leave one (forearms + camera x + encoder scale), 0.000 mm on the
# belt plane and 0.45–0.52 mm at 150 mm (held-out p95 0.36–0.54 mm; with forearms drawn at
# 5 mm σ, 2.5 prior σ, 0.43–0.56 mm); collinear targets at one height leave four, 0.45–4.6 mm
# each, 7–10 mm summed (held-out p95 5–107 mm): refused
FREE_DIRECTION_SIGMAS = 3.0
HARMLESS_FREE_MM = 0.5 * LINE_TOLERANCE_MM


@dataclass
class WorkspaceBound:
    """The map's bound: at the quantile, worst, median (mm), the worst point (belt x, y,
    height mm), the belt area mapped and the share of it the touches' bounding box covers."""

    quantile_mm: float
    worst_mm: float
    median_mm: float
    worst_at: tuple
    x_range_mm: tuple
    y_range_mm: tuple
    touched_share: float

    def to_dict(self) -> dict:
        r = lambda v: round(float(v), 4)        # noqa: E731
        return {"quantile_pct": WORKSPACE_QUANTILE, "u95_at_quantile_mm": r(self.quantile_mm),
                "worst_u95_mm": r(self.worst_mm), "median_u95_mm": r(self.median_mm),
                "worst_at_belt_mm": [r(v) for v in self.worst_at],
                "belt_x_mm": [r(v) for v in self.x_range_mm],
                "belt_y_mm": [r(v) for v in self.y_range_mm],
                "touched_share": r(self.touched_share)}


def workspace_bound(session, cal, y_range_mm=None, ctx=None) -> WorkspaceBound | None:
    """The map's bound (see the module docstring); None when no point of it is both seen and
    reached (the verdict's geometry checks speak for such a cell). ``ctx``: the calibration's
    uncertainty context when the caller has it (``calibrate``: the fit's own,
    :func:`calib.uncertainty.context.context_from_fit`), else rebuilt from the session."""
    from calib.uncertainty.context import build_context
    from calib.uncertainty.gridmap import laplace_map, map_grid
    ctx = build_context(session, cal) if ctx is None else ctx
    grid = map_grid(ctx, step_mm=MAP_STEP_MM, y_range_mm=y_range_mm)
    if grid.mask.sum() > MAP_POINTS:         # a large workspace: its quantile needs no 25 mm
        grid = map_grid(ctx, step_mm=COARSE_STEP_MM, y_range_mm=y_range_mm)
    if not grid.mask.any():
        return None
    u = laplace_map(ctx, grid).u95_mm
    ok = np.isfinite(u)
    if not ok.any():
        return None
    k = int(np.nanargmax(u))
    xs, ys = grid.belt_now[:, 0], grid.belt_now[:, 1]
    x_range, y_range = (float(xs.min()), float(xs.max())), (float(ys.min()), float(ys.max()))
    return WorkspaceBound(float(np.percentile(u[ok], WORKSPACE_QUANTILE)), float(u[k]),
                          float(np.median(u[ok])), tuple(float(v) for v in grid.belt_now[k]),
                          x_range, y_range, _touched_share(session, cal, x_range, y_range))


def free_direction_effects(ctx) -> list | None:
    """What each direction the data leave free (:func:`calib.identifiability.free_directions`
    of the fit's data information, in the order of ``unidentified_by_data``) does to the
    grasps: the largest shift of a target over the map's points (:func:`map_grid` on its
    coarse grid) when the estimate moves along it by :data:`FREE_DIRECTION_SIGMAS` of its prior
    σ (the manufacturing tolerances), and the same on the belt plane (height 0). None per
    direction that no prior holds (a camera or belt direction: unbounded), None for all when
    no map point is both seen and reached."""
    from calib.identifiability import free_directions
    from calib.params import INDEX, TYPICAL
    from calib.uncertainty.gridmap import error_jacobian, map_grid
    grid = map_grid(ctx, step_mm=COARSE_STEP_MM)
    if not grid.mask.any():
        return None
    scale = TYPICAL[[INDEX[n] for n in ctx.names]]
    J = error_jacobian(ctx.calibration_with(ctx.cov_laplace), grid.rows)   # (N,3,n) mm/unit
    prior_information = ctx.lin.prior_J.T @ ctx.lin.prior_J
    on_belt = grid.belt_now[:, 2] == 0
    out = []
    for _, vec in free_directions(ctx.S_data, scale):
        w = vec * scale                                    # one typical unit along it
        held = float(w @ prior_information @ w)
        if not held > 0:
            out.append(None)
            continue
        shift = np.linalg.norm(J @ w, axis=1) * FREE_DIRECTION_SIGMAS / np.sqrt(held)
        ok = np.isfinite(shift)
        if not ok.any():
            out.append(None)
            continue
        out.append({"workspace_mm": float(shift[ok].max()),
                    "belt_plane_mm": float(shift[ok & on_belt].max()) if (ok & on_belt).any()
                    else None})
    return out


def _touched_share(session, cal, x_range, y_range) -> float:
    """Share of the mapped belt rectangle that the touches' bounding box covers (belt frame,
    where each touch was made)."""
    t = session.touches
    if not len(t):
        return 0.0
    H = np.asarray(cal.belt_to_robot, dtype=float)
    p = (t.tcp_mm - H[:3, 3]) @ H[:3, :3]
    lo = np.maximum([x_range[0], y_range[0]], p[:, :2].min(axis=0))
    hi = np.minimum([x_range[1], y_range[1]], p[:, :2].max(axis=0))
    area = (x_range[1] - x_range[0]) * (y_range[1] - y_range[0])
    return float(np.prod(np.clip(hi - lo, 0, None)) / area) if area > 0 else 0.0


def problem(session, cal, tolerance_mm: float, y_range_mm=None, ctx=None) -> str | None:
    """The words for a calibration too coarse over the workspace, or None (also for methods
    without a covariance: the paper's). ``ctx``: as :func:`workspace_bound`'s."""
    if cal.method not in JOINT_METHODS or cal.covariance is None:
        return None
    b = workspace_bound(session, cal, y_range_mm, ctx)
    if b is None and y_range_mm is not None:      # judged on no point at all: was exit 0
        from calib.errors import InputError
        raise InputError(f"no belt point between y {y_range_mm[0]:g} and {y_range_mm[1]:g} mm "
                         "is both in the robot's reach and in the camera's view: no workspace "
                         "to judge the calibration on", field="--belt-y")
    if b is None or b.quantile_mm <= tolerance_mm:
        return None
    x, y, h = b.worst_at
    return (f"the 95 % grasp-error bound exceeds the {tolerance_mm:g} mm tolerance over more "
            f"than {100 - WORKSPACE_QUANTILE:g} % of the workspace (belt x "
            f"{b.x_range_mm[0]:.0f}…{b.x_range_mm[1]:.0f} mm the robot reaches, y "
            f"{b.y_range_mm[0]:.0f}…{b.y_range_mm[1]:.0f} mm, heights 0–150 mm): "
            f"{b.quantile_mm:.2f} mm at its {WORKSPACE_QUANTILE:g}th percentile, median "
            f"{b.median_mm:.2f} mm, worst {b.worst_mm:.2f} mm at belt x {x:.0f}, y {y:.0f}, "
            f"height {h:.0f} mm — {_cause(cal, b)}")


NOISE_KINDS = (("touches", "touch_mm", "mm", "--touch-noise"),
               ("pixel sightings", "pixel_px", "px", "--pixel-noise"),
               ("camera_xyz sightings", "xyz_lateral_mm", "mm", "--xyz-noise"))


def noisy_kinds(cal) -> list:
    """[(label, σ re-estimated, σ assumed, unit, option)] of the observation kinds the fit
    re-estimated more than :data:`NOISY_RATIO` times their assumed σ, touches first."""
    res = cal.residuals or {}
    assumed, estimated = res.get("noise_assumed") or {}, res.get("noise_estimated") or {}
    return [(label, float(estimated[k]), float(assumed[k]), unit, option)
            for label, k, unit, option in NOISE_KINDS
            if k in assumed and k in estimated and estimated[k] > NOISY_RATIO * assumed[k]]


def _cause(cal, b: WorkspaceBound) -> str:
    noisy = noisy_kinds(cal)
    if noisy:
        label, est, ass, unit, _ = noisy[0]
        return (f"the {label} scatter by {est:.3g} {unit} (assumed {ass:.3g}): a coarser "
                "instrument than the tolerance allows; measure finer, add observations, or "
                "accept a coarser cell with --tolerance-mm")
    return (f"the touches span {b.touched_share:.0%} of that belt area: touch across the "
            "workspace where `sortcal commission next SESSION` says, or declare the area in "
            "use with --belt-y (or a coarser --tolerance-mm)")

"""``analyse(session, cal)``: the whole uncertainty pipeline, one visible step per line.

    ctx = build_context(session, cal)                    # Laplace at the estimate
    post, run = MarginalPosterior(ctx), sample(...)      # MCMC, targets marginalised
    params = compare_intervals(ctx, post, run)           # Laplace vs MCMC, flags
    grid = map_grid(ctx); lap = laplace_map(ctx, grid)   # grasp-error maps, 0/75/150 mm
    mc = mcmc_map(ctx, grid, δθ samples)
    nbt = next_best_touches(ctx, lap, grid)              # where to touch next
    paper = compare_paper(ctx, grid, lap)                # the paper's methods on the same data
    verdict(...)                                          # "95 % of grasps within X mm"

Returns an :class:`UncertaintyResult`; :func:`calib.uncertainty.report.write_report` turns it
into ``index.html`` + ``summary.json``.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from calib.layout import LINE_TOLERANCE_MM
from calib.params import LABELS, Priors
from calib.uncertainty.context import Context, build_context
from calib.uncertainty.gridmap import (HEIGHTS_MM, MapGrid, MapResult, laplace_map, map_grid,
                                       mcmc_map)
from calib.uncertainty.mcmc import MarginalPosterior, MCMCRun, sample
from calib.uncertainty.nextbest import (candidate_grid, candidate_information,
                                     next_best_touches, predicted_curve)

log = logging.getLogger(__name__)

Z95 = 1.959963984540054
SHIFT_FLAG = 0.25       # MCMC interval centre off the estimate by > 0.25 Laplace σ
WIDTH_FLAG = 0.20       # MCMC interval width off the Laplace width by > 20 %
PRIOR_FLAG = 0.7        # posterior σ > 0.7 prior σ: the data add little, the prior decides


def display_unit(name: str):
    """(unit, factor) to show a local perturbation of ``name`` (mm, deg, or mm/count)."""
    if name.endswith(("rot_x", "rot_y", "rot_z", "azimuth", "joint_offset")):
        return "deg", 180 / math.pi
    if name == "encoder.scale":
        return "ppm", 1e6
    return "mm", 1.0


@dataclass
class UncertaintyResult:
    ctx: Context
    summary: dict
    grid: MapGrid
    laplace_map: MapResult
    mcmc_map: MapResult | None
    run: MCMCRun | None
    post: MarginalPosterior | None
    dtheta_samples: np.ndarray | None       # (S, n) posterior local perturbations
    next_best: dict
    residuals: list
    paper: dict
    timings: dict = field(default_factory=dict)


def compare_intervals(ctx: Context, dtheta: np.ndarray | None, converged: bool) -> list:
    """Per parameter: estimate, Laplace and MCMC 95 % intervals (display units), flags."""
    from calib.params import INDEX, DELTA
    sd = ctx.laplace_std
    prior_sigma = dict(zip(ctx.problem.prior_names, ctx.problem.prior_sigma, strict=False))
    out = []
    for j, name in enumerate(ctx.names):
        unit, k = display_unit(name)
        est = None
        if name in DELTA:
            est = float(ctx.state.delta[INDEX[name] - INDEX[DELTA[0]]])
        elif name == "belt.offset":
            est = float(ctx.state.d)
        elif name.startswith("camera.") and name[-1] in "xyz" and "rot" not in name:
            est = float(ctx.state.t_c["xyz".index(name[-1])])
        elif name == "encoder.scale":
            est = float(ctx.state.f)
        row = {"name": name, "label": LABELS.get(name, name), "unit": unit,
               "estimate": None if est is None else (est * (180 / math.pi) if unit == "deg"
                                                     else est),
               "estimate_unit": "mm/count" if name == "encoder.scale" else unit,
               "laplace_std": float(sd[j] * k),
               "laplace_95": [float(-Z95 * sd[j] * k), float(Z95 * sd[j] * k)],
               "flags": []}
        if dtheta is not None:
            q = np.percentile(dtheta[:, j], [2.5, 50, 97.5])
            row["mcmc_std"] = float(np.std(dtheta[:, j]) * k)
            row["mcmc_95"] = [float(q[0] * k), float(q[2] * k)]
            row["mcmc_median"] = float(q[1] * k)
            centre = 0.5 * (q[0] + q[2])
            width_ratio = (q[2] - q[0]) / (2 * Z95 * sd[j])
            row["width_ratio"] = float(width_ratio)
            row["shift_sigma"] = float(centre / sd[j])
            tag = "" if converged else " (MCMC not converged: provisional)"
            if abs(centre) > SHIFT_FLAG * sd[j]:
                row["flags"].append(f"MCMC interval shifted by {centre / sd[j]:+.2f} σ: "
                                    f"non-linearity or skew{tag}")
            if abs(width_ratio - 1) > WIDTH_FLAG:
                row["flags"].append(f"MCMC interval {width_ratio:.2f}× the Laplace width: "
                                    f"non-linearity{tag}")
        if name in prior_sigma:
            post_sd = row.get("mcmc_std", row["laplace_std"]) / k
            row["prior_std"] = float(prior_sigma[name] * k)
            if post_sd > PRIOR_FLAG * prior_sigma[name]:
                row["flags"].append(f"prior dominates (posterior σ {post_sd / prior_sigma[name]:.2f}"
                                    f" × prior σ): the data hardly constrain it")
        out.append(row)
    return out


def observation_residuals(ctx: Context) -> list:
    """Per observation: index, type, target, residual (mm or px), whitened norm, outlier."""
    from calib import model
    p, st = ctx.problem, ctx.state
    base = st.base(p.camera)
    out, offset = [], 0
    for b in p.blocks:
        r, _, _ = model.evaluate(b.kind, base, st.targets[b.target], b.data)
        Wh = np.asarray(b.whiten, dtype=float)
        rw = r * Wh if Wh.ndim == 0 else np.einsum("nij,nj->ni", Wh, r)
        w = np.linalg.norm(rw, axis=1)
        keep = p.keep[offset:offset + len(r)]
        for k in range(len(r)):
            out.append({"observation": int(b.obs_index[k]), "type": b.kind,
                        "target": ctx.session.target_ids[b.target[k]],
                        "residual": [float(v) for v in r[k]], "norm": float(np.linalg.norm(r[k])),
                        "whitened_norm": float(w[k]), "outlier": bool(not keep[k])})
        offset += len(r)
    out.sort(key=lambda o: o["observation"])
    return out


def compare_paper(ctx: Context, grid: MapGrid, lap: MapResult, truth_cal=None) -> dict:
    """The paper's methods on the same session against the joint calibration.

    - map: ``|cmd_method − cmd_joint|`` (mm) over the grasp-error map, and the share of map
      points where it exceeds the joint's u95 (the paper's command lies outside the joint's
      95 % bound);
    - sighting → touch: each touched target predicted from its first sighting at the touch's
      encoder reading, compared with where the robot was (joint: calibrated FK of the joints;
      paper: the pendant TCP, nominal model), RMS mm — in-sample for every method;
    - with ``truth_cal`` (simulations), the true physical error over the map.
    """
    from calib.errors import InputError
    from calib.paper import calibrate_paper
    from calib.predict import targets_robot
    cal = ctx.calibration
    rows = grid.rows
    cmd_joint = cal.command(targets_robot(cal, rows))
    methods = {"joint": cal}
    notes = {}
    for m in ("paper-lsq", "paper", "traditional"):
        try:
            methods[m] = calibrate_paper(ctx.session, m)
        except Exception as exc:      # the paper's Eq. 15 refuses some sessions: say so
            notes[m] = f"not computed: {exc}"
    out = {"methods": {}, "notes": notes}
    for m, c in methods.items():
        entry = {}
        try:
            cmd = c.command(targets_robot(c, rows))
            diff = np.linalg.norm(cmd - cmd_joint, axis=1)
            ok = np.isfinite(diff)
            entry["map_cmd_diff_mm"] = {"median": float(np.median(diff[ok])),
                                        "p95": float(np.percentile(diff[ok], 95)),
                                        "max": float(np.max(diff[ok]))}
            entry["share_outside_joint_u95"] = float(np.mean(diff[ok] > lap.u95_mm[ok]))
            entry["sight_to_touch_rms_mm"] = _sight_to_touch_rms(ctx, c)
            if truth_cal is not None:
                true_target = targets_robot(truth_cal, rows)
                reached = truth_cal.calibrated.fk(truth_cal.nominal.ik(cmd)) if \
                    truth_cal.calibrated is not None else cmd
                err = np.linalg.norm(reached - true_target, axis=1)
                entry["true_map_error_mm"] = {"median": float(np.nanmedian(err)),
                                              "max": float(np.nanmax(err))}
        except InputError as exc:
            entry["error"] = str(exc)
        out["methods"][m] = entry
    return out


def _sight_to_touch_rms(ctx: Context, c) -> float | None:
    s = ctx.session
    sg, t = s.sightings, s.touches
    if len(sg) == 0 or len(t) == 0 or c.camera_to_belt is None:
        return None
    first = {}
    for k in np.argsort(sg.obs_index):
        first.setdefault(int(sg.target[k]), k)
    idx = [i for i in range(len(t)) if int(t.target[i]) in first]
    if not idx:
        return None
    sk = np.array([first[int(t.target[i])] for i in idx])
    from calib.predict import SightingRows, targets_robot
    rows = SightingRows([str(i) for i in idx], sg.encoder[sk], t.encoder[idx],
                        t.height_mm[idx], sg.pixel[sk], sg.camera_xyz[sk])
    pred = targets_robot(c, rows)
    where = c.robot.fk(t.joints_deg[idx]) if c.calibrated is not None else t.tcp_mm[idx]
    e = np.linalg.norm(pred - where, axis=1)
    return float(np.sqrt(np.nanmean(e ** 2)))


def key_parameters(ctx: Context, lap: MapResult, k: int = 6) -> list:
    """The ``k`` parameters that move the worst map point the most (|∂e/∂θ|·σ)."""
    w = int(np.argmax(lap.u95_mm))
    contrib = np.linalg.norm(lap.J[w], axis=0) * ctx.laplace_std
    return [int(i) for i in np.argsort(-contrib)[:k]]


def analyse(session, cal, *, mcmc: bool = True, n_touches: int = 5,
            tolerance_mm: float = LINE_TOLERANCE_MM, heights_mm=HEIGHTS_MM,
            map_step_mm: float = 25.0, y_range_mm=None,
            max_mcmc_seconds: float = 35.0, n_map_samples: int = 400, seed: int = 0,
            progress: bool = True, truth_cal=None, priors: Priors | None = None,
            criterion: str = "worst", n_random_draws: int = 10) -> UncertaintyResult:
    """Run the pipeline (module docstring). ``tolerance_mm`` decides the go/no-go verdict."""
    timings = {}
    t0 = time.perf_counter()
    ctx = build_context(session, cal, priors)
    timings["context_s"] = time.perf_counter() - t0

    run = post = dtheta = None
    if mcmc:
        t = time.perf_counter()
        post = MarginalPosterior(ctx)
        run = sample(post.log_prob, post.ndim, max_seconds=max_mcmc_seconds, seed=seed,
                     progress=progress)
        dtheta = post.to_globals(run.samples)
        timings["mcmc_s"] = time.perf_counter() - t
    params = compare_intervals(ctx, dtheta, bool(run and run.converged))

    t = time.perf_counter()
    grid = map_grid(ctx, heights_mm, map_step_mm, y_range_mm)
    if not grid.mask.any():
        from calib.errors import InputError
        raise InputError("no point of the map is both seen by the camera and reachable at "
                         f"heights {', '.join(f'{h:g}' for h in heights_mm)} mm"
                         + ("" if y_range_mm is None else
                            f", belt y {y_range_mm[0]:g}…{y_range_mm[1]:g} mm"),
                         field="--heights/--belt-y")
    lap = laplace_map(ctx, grid)
    mc = None
    if dtheta is not None:
        rng = np.random.default_rng(seed)
        pick = rng.choice(len(dtheta), size=min(n_map_samples, len(dtheta)), replace=False)
        mc = mcmc_map(ctx, grid, dtheta[pick], lap.C_sight, progress=progress)
    timings["maps_s"] = time.perf_counter() - t

    t = time.perf_counter()
    cands = candidate_information(ctx, candidate_grid(ctx, grid))
    nbt = next_best_touches(ctx, lap, grid, n_touches, criterion=criterion, candidates=cands,
                            progress=progress)
    other = "dopt" if criterion == "worst" else "worst"
    alt = next_best_touches(ctx, lap, grid, n_touches, criterion=other, candidates=cands)
    nbt[f"{other}_predicted"] = ([alt["worst_u95_mm_before"]]
                                 + [t["worst_u95_mm_after"] for t in alt["touches"]])
    rng = np.random.default_rng(seed + 1)
    nbt["random_predicted"] = [predicted_curve(ctx, lap, cands, rng.choice(
        len(cands.U), size=n_touches, replace=False)) for _ in range(n_random_draws)]
    timings["next_best_s"] = time.perf_counter() - t
    t = time.perf_counter()
    paper = compare_paper(ctx, grid, lap, truth_cal)
    residuals = observation_residuals(ctx)
    timings["paper_and_residuals_s"] = time.perf_counter() - t

    summary = build_summary(ctx, params, grid, lap, mc, run, nbt, paper, residuals,
                            tolerance_mm, criterion)
    res = UncertaintyResult(ctx, summary, grid, lap, mc, run, post, dtheta, nbt, residuals,
                            paper, timings)
    timings["total_s"] = time.perf_counter() - t0
    summary["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    return res


# Why a bound cannot be used for a go/no-go, whatever its size.
RIGID_NOT_VALID = ("a joint-rigid calibration takes the nominal robot for the real one: its "
                   "covariance knows nothing of the robot's geometric errors, so its u95 does not "
                   "bound the grasp error (it covered 16–27 % of the true errors in the studies); "
                   "recalibrate with --method joint")


def _model_check(ctx) -> dict:
    from calib import chi2
    p_fit = float(chi2.sf(ctx.sigma2_hat * ctx.dof, ctx.dof)) if ctx.dof > 0 else float("nan")
    return {"sigma2_hat": ctx.sigma2_hat, "dof": ctx.dof, "p_value": p_fit,
            "ok": bool(not (p_fit < 1e-3))}


def not_valid_because(ctx, model_check) -> list:
    """Reasons the calibration's uncertainty is not valid for its model (empty: valid)."""
    from calib.verdict import assess
    out = [] if ctx.calibration.method == "joint" else [RIGID_NOT_VALID]
    out += assess(ctx.calibration).problems
    out += _flagged_camera(ctx)
    if not model_check["ok"]:
        out.append("the residuals are larger than the noise model allows (see the warning): "
                   "the model misses something; recalibrate with --method joint or fix the "
                   "noise model")
    return out


def _flagged_camera(ctx) -> list:
    """The bound rests on the lens: a camera ``sortcal intrinsics`` flagged (in the session or
    recorded in the calibration) makes it not valid."""
    from calib.calfile import flag_text
    from calib.cli.calibrate import camera_flags
    reasons = camera_flags(ctx.session) or ctx.calibration.provenance.get("camera_flagged")
    if not reasons:
        return []
    return [f"the camera was flagged by sortcal intrinsics (exit 3): {flag_text(reasons)}"]


def _verdict(ctx, u, tolerance_mm, model_check, nbt, source) -> dict:
    """Headline, decision and go of the report: GO only for a valid bound within tolerance."""
    worst = float(np.max(u))
    headline = (f"95 % of grasps within {worst:.2f} mm over the workspace "
                f"(worst map point, {source}; median point {np.median(u):.2f} mm)")
    reasons = not_valid_because(ctx, model_check)
    ok = worst <= tolerance_mm and not reasons
    if reasons:
        headline = "NOT VALID: " + headline
        decision = "NO-GO, the bound is not valid: " + "; ".join(reasons) + "."
    elif ok:
        decision = f"GO: within the {tolerance_mm:g} mm tolerance."
    else:
        t0 = nbt["touches"][0] if nbt["touches"] else None
        decision = (f"NO-GO: above the {tolerance_mm:g} mm tolerance." +
                    (f" Touch next at belt x {t0['belt_x_mm']:.0f} mm, y {t0['belt_y_mm']:.0f} mm,"
                     f" height {t0['height_mm']:g} mm (worst bound → {t0['worst_u95_mm_after']:.2f}"
                     f" mm)." if t0 else ""))
    return {"headline": headline, "decision": decision, "go": bool(ok), "valid": not reasons,
            "not_valid_because": reasons, "worst_u95_mm": worst,
            "median_u95_mm": float(np.median(u)), "p95_u95_mm": float(np.percentile(u, 95)),
            "tolerance_mm": tolerance_mm, "source": source}


def build_summary(ctx, params, grid, lap, mc, run, nbt, paper, residuals, tolerance_mm,
                  criterion) -> dict:
    use_mc = mc is not None and run is not None and run.converged
    chosen = mc if use_mc else lap
    u = chosen.u95_mm
    per_height = {}
    for ih, h in enumerate(grid.heights_mm):
        img = grid.to_image(u)[ih]
        lap_img = grid.to_image(lap.u95_mm)[ih]
        per_height[f"{h:g}"] = {"worst_u95_mm": float(np.nanmax(img)),
                                "median_u95_mm": float(np.nanmedian(img)),
                                "laplace_worst_u95_mm": float(np.nanmax(lap_img)),
                                "n_points": int(np.isfinite(img).sum())}
    model_check = _model_check(ctx)
    warnings = []
    if not model_check["ok"]:
        warnings.append(
            f"The residuals are larger than the noise model allows (σ̂² = {ctx.sigma2_hat:.2f} on "
            f"{ctx.dof} dof, p = {model_check['p_value']:.1e}): the model is probably missing an "
            f"effect (e.g. a joint-rigid calibration of a robot with geometric errors, or a wrong "
            f"noise model). The bounds below assume the model is right and are then optimistic.")
    source = "MCMC posterior" if use_mc else "Laplace approximation"
    verdict = _verdict(ctx, u, tolerance_mm, model_check, nbt, source)
    verdict["per_height_mm"] = per_height
    mcmc_diag = run.diagnostics() if run is not None else None
    mcmc_text = None
    if run is not None:
        d = mcmc_diag
        mcmc_text = (f"MCMC converged: {d['n_steps']} steps × {d['n_walkers']} walkers = "
                     f"{d['steps_per_tau']:.0f} τ (τ = {d['tau_max_steps']:.1f} steps), acceptance "
                     f"{d['acceptance_mean']:.2f}" if run.converged else
                     "MCMC has NOT converged: " + "; ".join(run.reasons) +
                     ". The verdict uses the Laplace approximation.")
    flagged = [p["name"] for p in params if p["flags"]]
    outl = [r for r in residuals if r["outlier"]]
    ident = (ctx.calibration.extra or {}).get("identifiability") or {}
    if run is not None and not run.converged:
        warnings.append("MCMC has not converged: the verdict uses the Laplace approximation.")
    return {
        "format": "sortcal-uncertainty/1",
        "warnings": warnings, "model_check": model_check,
        "verdict": verdict,
        "laplace_map": lap.summary(), "mcmc_map": mc.summary() if mc is not None else None,
        "mcmc": mcmc_diag, "mcmc_text": mcmc_text,
        "parameters": params, "flagged_parameters": flagged,
        "sigma2_hat": ctx.sigma2_hat, "dof": ctx.dof,
        "residuals": {"n_observations": len(residuals), "n_outliers": len(outl),
                      "outliers": [{k: o[k] for k in ("observation", "type", "target",
                                                       "whitened_norm")} for o in outl]},
        "identifiability": {k: ident.get(k) for k in ("condition_number", "directions",
                                                       "unidentified", "prior_dominated",
                                                       "gauge_fixed")},
        "next_best": {k: v for k, v in nbt.items() if k not in ("covariance_after",
                                                                 "chosen_index")},
        "paper_comparison": paper,
        "map": {"heights_mm": [float(h) for h in grid.heights_mm],
                "belt_x_range_mm": [float(grid.x_mm.min()), float(grid.x_mm.max())],
                "belt_y_range_mm": [float(grid.y_mm.min()), float(grid.y_mm.max())],
                "step_mm": float(np.diff(grid.x_mm[:2])[0]) if len(grid.x_mm) > 1 else None,
                "sighting_belt_x_mm": grid.x_seen_mm,
                "reachable_points": int(grid.mask.sum()), "joint_margin_deg": 5.0},
        "notes": list(ctx.notes) + [
            "priors: as stored in the calibration file (calib.params.Priors defaults if absent)",
            "intervals are 95 % intervals of the local perturbation around the estimate "
            "(belt/camera rotations R·Exp(w) in deg, encoder scale in ppm)"],
    }

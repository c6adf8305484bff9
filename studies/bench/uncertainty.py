"""Benchmarks of the uncertainty analysis: ``python -m studies.bench.uncertainty [section ...]``.

Sections (all by default):

- ``coverage``: over ``--cells`` simulated cells (``studies.cell.make_cell(seed=s)``), the share
  of held-out targets whose true physical error (``studies.evaluate.physical_errors_mm``) lies
  within the 95 % bound: ``u95_mm`` of ``predict`` (Laplace; the map uses the same propagation)
  and the MCMC bound (posterior samples, on the first ``--mcmc-cells`` cells). Goal 93–97 %.
- ``timing``: wall time of the full ``sortcal uncertainty`` on a 25-target session (goal ≤ 60 s,
  MCMC converged).
- ``nextbest``: on ``--nb-cells`` cells, 5 next-best touches vs 5 random touches from the same
  candidate grid, both simulated from the truth (sighting + touch with the cell's noise) and
  re-fitted: the worst u95 over the map, the true worst error over the map grid, and the worst
  held-out error, before and after.

Cells run in ``--workers`` processes (default 2). Prints figures; ``--json FILE`` saves them.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time

import numpy as np


# --- coverage ----------------------------------------------------------------------------
def coverage_cell(seed: int, with_mcmc: bool) -> dict:
    from calib.joint import solve_joint
    from calib.predict import SightingRows
    from calib.session import session_from_dict
    from calib.uncertainty.context import build_context
    from calib.uncertainty.gridmap import laplace_map, map_grid, mcmc_map, mcmc_u95
    from calib.uncertainty.mcmc import MarginalPosterior, sample
    from studies.cell import make_cell
    from studies.evaluate import physical_errors_mm

    cell = make_cell(seed=seed)
    session = session_from_dict(cell.session)
    res = solve_joint(session)
    pe = physical_errors_mm(res.calibration, cell)
    ok = pe["reachable"] & np.isfinite(pe["error_mm"])
    out = {"seed": seed, "n": int(ok.sum()),
           "laplace_covered": int(np.sum(pe["error_mm"][ok] <= pe["u95_mm"][ok])),
           "max_error_mm": float(pe["error_mm"][ok].max()),
           "median_u95_mm": float(np.median(pe["u95_mm"][ok]))}
    ctx = build_context(session, res.calibration)
    grid = map_grid(ctx)
    lap = laplace_map(ctx, grid)
    rows = SightingRows.from_dicts(cell.sightings_rows())
    where = _belt_points(res.calibration, rows)
    u_map = map_lookup(grid, lap.u95_mm, where)
    out["map_covered"] = int(np.sum(pe["error_mm"][ok] <= u_map[ok]))
    if with_mcmc:
        post = MarginalPosterior(ctx)
        run = sample(post.log_prob, post.ndim, progress=False, seed=seed, max_seconds=60)
        dth = post.to_globals(run.samples)
        pick = np.random.default_rng(seed).choice(len(dth), min(400, len(dth)), replace=False)
        u = mcmc_u95(ctx, rows, dth[pick], seed=seed)
        mc = mcmc_map(ctx, grid, dth[pick], lap.C_sight)
        u_mc_map = map_lookup(grid, mc.u95_mm, where)
        out.update({"mcmc_covered": int(np.sum(pe["error_mm"][ok] <= u[ok])),
                    "mcmc_map_covered": int(np.sum(pe["error_mm"][ok] <= u_mc_map[ok])),
                    "mcmc_converged": bool(run.converged), "mcmc_seconds": run.seconds,
                    "mcmc_tau_max": float(np.max(run.tau)), "mcmc_steps": run.n_steps})
    return out


def _belt_points(cal, rows):
    """Belt (x, y, height) (N,3) of sightings at their ``encoder_now`` (estimated chain)."""
    from calib.predict import targets_robot
    H = np.asarray(cal.belt_to_robot)
    return (targets_robot(cal, rows) - H[:3, 3]) @ H[:3, :3]


def map_lookup(grid, u95_mm, belt_pts):
    """The map's u95 (N,) at belt points (N,3): linear interpolation over (height, y, x),
    the nearest reachable grid point where a neighbour is unreachable."""
    from scipy.interpolate import RegularGridInterpolator
    img = grid.to_image(u95_mm)
    q = belt_pts[:, [2, 1, 0]]
    lin = RegularGridInterpolator((grid.heights_mm, grid.y_mm, grid.x_mm), img,
                                  bounds_error=False, fill_value=np.nan)(q)
    idx = np.argwhere(grid.mask)
    pts = np.column_stack([grid.heights_mm[idx[:, 0]], grid.y_mm[idx[:, 1]],
                           grid.x_mm[idx[:, 2]]])
    from scipy.spatial import cKDTree
    _, near = cKDTree(pts).query(q)
    return np.where(np.isfinite(lin), lin, u95_mm[near])


def _coverage_job(args):
    return coverage_cell(*args)


def run_coverage(n_cells: int, n_mcmc: int, workers: int, first_seed: int = 0) -> dict:
    jobs = [(s, (s - first_seed) < n_mcmc) for s in range(first_seed, first_seed + n_cells)]
    t0 = time.perf_counter()
    rows = _map(_coverage_job, jobs, workers, "coverage")
    n = sum(r["n"] for r in rows)
    lap = sum(r["laplace_covered"] for r in rows) / n
    per_cell = np.array([r["laplace_covered"] / r["n"] for r in rows])
    mc_rows = [r for r in rows if "mcmc_covered" in r]
    out = {"cells": n_cells, "targets": n, "laplace_coverage": lap,
           "laplace_map_coverage": sum(r["map_covered"] for r in rows) / n,
           "laplace_coverage_binomial_se": math.sqrt(lap * (1 - lap) / n),
           "laplace_cluster_se": float(np.std(per_cell, ddof=1) / math.sqrt(len(per_cell)))
           if len(per_cell) > 1 else float("nan"),
           "laplace_per_cell": {"median": float(np.median(per_cell)),
                                "p10": float(np.percentile(per_cell, 10)),
                                "p90": float(np.percentile(per_cell, 90)),
                                "min": float(per_cell.min())},
           "seconds": time.perf_counter() - t0, "per_cell_rows": rows}
    if mc_rows:
        n_mc = sum(r["n"] for r in mc_rows)
        pc_mc = np.array([r["mcmc_covered"] / r["n"] for r in mc_rows])
        out.update({
            "mcmc_cluster_se": float(np.std(pc_mc, ddof=1) / math.sqrt(len(pc_mc)))
            if len(pc_mc) > 1 else float("nan"),
            "mcmc_cells": len(mc_rows),
            "mcmc_coverage": sum(r["mcmc_covered"] for r in mc_rows) / n_mc,
            "mcmc_map_coverage": sum(r["mcmc_map_covered"] for r in mc_rows) / n_mc,
            "laplace_coverage_same_cells": sum(r["laplace_covered"] for r in mc_rows) / n_mc,
            "mcmc_converged_cells": sum(r["mcmc_converged"] for r in mc_rows),
            "mcmc_seconds_median": float(np.median([r["mcmc_seconds"] for r in mc_rows])),
            "mcmc_tau_max_median": float(np.median([r["mcmc_tau_max"] for r in mc_rows]))})
    return out


# --- timing ------------------------------------------------------------------------------
def run_timing(repeats: int = 2) -> dict:
    out = []
    with tempfile.TemporaryDirectory() as d:
        subprocess.run([sys.executable, "-m", "calib.cli", "simulate", "-o", d], check=True,
                       capture_output=True)
        subprocess.run([sys.executable, "-m", "calib.cli", "calibrate", f"{d}/session.json", "-o",
                        f"{d}/cal.json", "--quiet"], check=True, capture_output=True)
        n_targets = len({o["target"] for o in json.load(open(f"{d}/session.json"))["observations"]})
        for _k in range(repeats):
            t0 = time.perf_counter()
            p = subprocess.run([sys.executable, "-m", "calib.cli", "uncertainty",
                                f"{d}/session.json", f"{d}/cal.json", "--report", f"{d}/rep",
                                "--quiet"], capture_output=True, text=True)
            wall = time.perf_counter() - t0
            s = json.load(open(f"{d}/rep/summary.json"))
            out.append({"wall_s": wall, "exit": p.returncode,
                        "mcmc_converged": s["mcmc"]["converged"],
                        "mcmc_s": s["mcmc"]["seconds"], "tau_max": s["mcmc"]["tau_max_steps"],
                        "steps": s["mcmc"]["n_steps"], "verdict": s["verdict"]["headline"]})
    return {"n_targets": n_targets, "runs": out,
            "max_wall_s": max(r["wall_s"] for r in out),
            "all_converged": all(r["mcmc_converged"] for r in out)}


# --- next best vs random -----------------------------------------------------------------
def simulate_touches(cell, session_doc: dict, belt_touch: np.ndarray, counts: np.ndarray,
                     x_seen_mm: float, rng, prefix: str) -> tuple[dict, int]:
    """Session dict with, per row of ``belt_touch`` (K,3), a new target sighted at belt x
    ``x_seen_mm`` and touched ``counts`` later, simulated from the cell's truth and noise.
    Returns (new session dict, number of touches that could not be made)."""
    cfg = cell.config
    doc = json.loads(json.dumps(session_doc))
    obs = doc["observations"]
    modulus = 1 << cfg.encoder_bits
    enc = max(int(o["encoder"]) for o in obs)
    H = cell.belt_to_robot
    Hinv = np.linalg.inv(cell.camera_to_belt)
    skipped = 0
    for k, (p, c) in enumerate(zip(belt_touch, counts, strict=False)):
        enc += 5000
        seen = np.array([x_seen_mm, p[1], p[2]])
        pc = Hinv[:3, :3] @ seen + Hinv[:3, 3]
        uv = cell.camera.project(pc)[0] + rng.normal(0, cfg.pixel_noise_px, 2)
        now = seen.copy()
        now[0] += cell.encoder_scale_mm_per_count * int(c)
        target = H[:3, :3] @ now + H[:3, 3]
        landed = target + rng.normal(0, cfg.touch_noise_mm, 3)
        joints = cell.true_robot.ik(landed)
        if cfg.joint_resolution_deg > 0:
            joints = np.round(joints / cfg.joint_resolution_deg) * cfg.joint_resolution_deg
        if not (cell.camera.in_image(uv)[0] and cell.nominal.within_limits(joints)
                and np.all(np.isfinite(joints))):
            skipped += 1
            continue
        tid = f"{prefix}{k:02d}"
        obs.append({"type": "sight", "target": tid, "height": float(p[2]),
                    "encoder": enc % modulus, "pixel": [float(uv[0]), float(uv[1])]})
        obs.append({"type": "touch", "target": tid, "height": float(p[2]),
                    "encoder": (enc + int(c)) % modulus,
                    "joints_deg": [float(q) for q in joints],
                    "tcp": [float(v) for v in cell.nominal.fk(joints)]})
        enc += int(c)
    return doc, skipped


def _evaluate_cal(cell, session_doc, y_range, truth_cal):
    from calib.joint import solve_joint
    from calib.predict import targets_robot
    from calib.session import session_from_dict
    from calib.uncertainty.context import build_context
    from calib.uncertainty.gridmap import laplace_map, map_grid
    from studies.evaluate import physical_errors_mm

    session = session_from_dict(session_doc)
    res = solve_joint(session)
    ctx = build_context(session, res.calibration)
    grid = map_grid(ctx, y_range_mm=y_range)
    lap = laplace_map(ctx, grid)
    cal = res.calibration
    cmd = cal.command(targets_robot(cal, grid.rows))
    reached = cell.true_robot.fk(cell.nominal.ik(cmd))
    true_err = np.linalg.norm(reached - targets_robot(truth_cal, grid.rows), axis=1)
    pe = physical_errors_mm(cal, cell)
    ok = pe["reachable"]
    return ctx, grid, lap, {
        "worst_u95_mm": float(lap.u95_mm.max()),
        "true_worst_map_error_mm": float(np.nanmax(true_err)),
        "true_map_covered": float(np.nanmean(true_err <= lap.u95_mm)),
        "worst_heldout_error_mm": float(pe["error_mm"][ok].max()),
        "heldout_coverage": float(np.mean(pe["error_mm"][ok] <= pe["u95_mm"][ok]))}


def nextbest_cell(seed: int, n_touches: int = 5) -> dict:
    from calib.uncertainty.nextbest import (candidate_grid, candidate_information,
                                            next_best_touches, predicted_after)
    from studies.cell import make_cell

    cell = make_cell(seed=seed)
    truth = cell.truth_calibration()
    ctx, grid, lap, before = _evaluate_cal(cell, cell.session, None, truth)
    y_range = (float(grid.y_mm.min()), float(grid.y_mm.max()))
    cand = candidate_information(ctx, candidate_grid(ctx, grid))
    nb = next_best_touches(ctx, lap, grid, n_touches, candidates=cand)
    rng = np.random.default_rng(10_000 + seed)
    rand_idx = rng.choice(len(cand.U), n_touches, replace=False)
    out = {"seed": seed, "before": before, "n_candidates": len(cand.U),
           "predicted_nextbest_mm": nb["worst_u95_mm_after"],
           "predicted_random_mm": predicted_after(ctx, lap, cand, rand_idx)}
    for name, idx in (("nextbest", nb["chosen_index"]), ("random", rand_idx)):
        doc, skipped = simulate_touches(cell, cell.session, cand.belt_touch[idx], cand.counts[idx],
                                        grid.x_seen_mm, np.random.default_rng(seed * 7 + 1),
                                        "NB" if name == "nextbest" else "RN")
        _, _, _, after = _evaluate_cal(cell, doc, y_range, truth)
        after["skipped_touches"] = skipped
        out[name] = after
    return out


def _nb_job(seed):
    return nextbest_cell(seed)


def run_nextbest(n_cells: int, workers: int, first_seed: int = 1000) -> dict:
    t0 = time.perf_counter()
    rows = _map(_nb_job, list(range(first_seed, first_seed + n_cells)), workers, "next best")

    def mean(path):
        vals = [r for r in rows]
        for p in path:
            vals = [v[p] for v in vals]
        return float(np.mean(vals))

    keys = ("worst_u95_mm", "true_worst_map_error_mm", "worst_heldout_error_mm")
    out = {"cells": n_cells, "seconds": time.perf_counter() - t0}
    for k in keys:
        out[k] = {"before": mean(["before", k]), "nextbest": mean(["nextbest", k]),
                  "random": mean(["random", k])}
    out["cells_nextbest_lower_worst_u95"] = int(sum(
        r["nextbest"]["worst_u95_mm"] < r["random"]["worst_u95_mm"] for r in rows))
    out["cells_nextbest_lower_true_worst_map_error"] = int(sum(
        r["nextbest"]["true_worst_map_error_mm"] < r["random"]["true_worst_map_error_mm"]
        for r in rows))
    out["predicted_nextbest_mm"] = float(np.mean([r["predicted_nextbest_mm"] for r in rows]))
    out["predicted_random_mm"] = float(np.mean([r["predicted_random_mm"] for r in rows]))
    out["skipped_touches"] = {"nextbest": sum(r["nextbest"]["skipped_touches"] for r in rows),
                              "random": sum(r["random"]["skipped_touches"] for r in rows)}
    out["per_cell_rows"] = rows
    return out


# --- plumbing ----------------------------------------------------------------------------
def _map(fn, jobs, workers, desc):
    from tqdm.auto import tqdm
    if workers <= 1:
        return [fn(j) for j in tqdm(jobs, desc=desc)]
    import multiprocessing as mp
    with mp.get_context("spawn").Pool(workers) as pool:
        return list(tqdm(pool.imap(fn, jobs), total=len(jobs), desc=desc))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m studies.bench.uncertainty",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("sections", nargs="*", metavar="SECTION",
                    help="coverage, timing, nextbest (default: all)")
    ap.add_argument("--cells", type=int, default=100)
    ap.add_argument("--mcmc-cells", type=int, default=30)
    ap.add_argument("--nb-cells", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--json", help="write the figures to this file")
    a = ap.parse_args(argv)
    a.sections = a.sections or ["coverage", "timing", "nextbest"]
    bad = set(a.sections) - {"coverage", "timing", "nextbest"}
    if bad:
        ap.error(f"unknown section(s) {sorted(bad)}")
    results = {}
    if "coverage" in a.sections:
        c = run_coverage(a.cells, a.mcmc_cells, a.workers)
        results["coverage"] = c
        print(f"coverage over {c['cells']} cells, {c['targets']} held-out targets:")
        print(f"  Laplace (predict u95_mm): {c['laplace_coverage']:.2%} "
              f"(± {c['laplace_cluster_se']:.2%} s.e. over cells; per cell median "
              f"{c['laplace_per_cell']['median']:.2%}, p10 {c['laplace_per_cell']['p10']:.2%}, "
              f"min {c['laplace_per_cell']['min']:.2%})  goal 93–97 %")
        print(f"  Laplace map (u95 interpolated at each target): {c['laplace_map_coverage']:.2%}")
        if "mcmc_coverage" in c:
            print(f"  MCMC on the first {c['mcmc_cells']} cells: {c['mcmc_coverage']:.2%} "
                  f"(± {c['mcmc_cluster_se']:.2%}) "
                  f"(MCMC map {c['mcmc_map_coverage']:.2%}) "
                  f"(Laplace on the same cells {c['laplace_coverage_same_cells']:.2%}); "
                  f"converged {c['mcmc_converged_cells']}/{c['mcmc_cells']}, median "
                  f"{c['mcmc_seconds_median']:.1f} s, τ {c['mcmc_tau_max_median']:.1f} steps")
        print(f"  ({c['seconds']:.0f} s)")
    if "timing" in a.sections:
        t = run_timing()
        results["timing"] = t
        print(f"timing: sortcal uncertainty on a {t['n_targets']}-target session: "
              + ", ".join(f"{r['wall_s']:.1f} s (MCMC {r['mcmc_s']:.1f} s, "
                          f"{'converged' if r['mcmc_converged'] else 'NOT converged'})"
                          for r in t["runs"]) + "  goal ≤ 60 s")
    if "nextbest" in a.sections:
        n = run_nextbest(a.nb_cells, a.workers)
        results["nextbest"] = n
        print(f"next best vs random, 5 touches each, {n['cells']} cells (means):")
        for k in ("worst_u95_mm", "true_worst_map_error_mm", "worst_heldout_error_mm"):
            d = n[k]
            print(f"  {k:26s} before {d['before']:.3f}  next-best {d['nextbest']:.3f}  "
                  f"random {d['random']:.3f}")
        print(f"  predicted worst u95 after: next-best {n['predicted_nextbest_mm']:.3f}, "
              f"random {n['predicted_random_mm']:.3f}")
        print(f"  next-best lower worst u95 than random in {n['cells_nextbest_lower_worst_u95']}"
              f"/{n['cells']} cells; lower true worst map error in "
              f"{n['cells_nextbest_lower_true_worst_map_error']}/{n['cells']}")
        print(f"  touches that could not be simulated: {n['skipped_touches']}  "
              f"({n['seconds']:.0f} s)")
    if a.json:
        from calib.atomic import write_json_atomic
        from calib.calfile import _jsonable
        write_json_atomic(a.json, _jsonable(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())

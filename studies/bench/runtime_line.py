"""Issue 14's benchmarks: the line simulator on the audit's belt scenarios and the scheduler.

``python -m studies.bench.runtime --only line sched [--line-lumps 2000]`` (figures in
docs/bench-runtime.md). Every scenario is a simulated stream (:mod:`studies.stream`) replayed
through the runtime and the virtual line (:mod:`studies.line`), judged against the truth.
"""
from __future__ import annotations

import json
import os
import time

import numpy as np

# the audit's belt conditions (issue 14), as StreamConfig settings
SCENARIOS = {
    "steady_0.5": {},
    "slow_0.02": {"belt_speed_mm_s": 20.0},
    "fast_3.0": {"belt_speed_mm_s": 3000.0},
    "ramps_0.2-1.5": {"belt_speed_mm_s": 200.0, "ramp_to_mm_s": 1500.0, "ramp_period_s": 30.0,
                      "accel_mm_s2": 1500.0},
    "ramps_0.02-3.0": {"belt_speed_mm_s": 20.0, "ramp_to_mm_s": 3000.0, "ramp_period_s": 40.0,
                       "accel_mm_s2": 1500.0},
    "stops": {"stop_every_s": 15.0, "stop_s": 3.0, "accel_mm_s2": 1500.0},
    "reversals_300": {"reverse_every_s": 20.0, "reverse_mm": 300.0, "accel_mm_s2": 1500.0},
    "reversals_700": {"reverse_every_s": 20.0, "reverse_mm": 700.0, "accel_mm_s2": 1500.0},
    "reversals_1500": {"reverse_every_s": 25.0, "reverse_mm": 1500.0, "accel_mm_s2": 1500.0},
    "reversals_2000": {"reverse_every_s": 30.0, "reverse_mm": 2000.0, "accel_mm_s2": 1500.0},
    "glitches_1%": {"p_glitch": 0.01},
}
SATURATED = {"p_gangue": 0.8, "gap_mean_mm": 30.0}
KEYS = ("lumps_seen", "targets", "duplicate_targets", "lost_lumps", "dispatched", "success",
        "miss", "cancelled", "success_rate", "already_picked", "outside_workspace",
        "lump_left_workspace", "picked_lumps", "picked_per_hour", "err_p50_mm", "err_p99_mm",
        "fast_frames", "fps_needed", "glitches", "duration_s")


def stream_of(sim):
    """A simulation as :func:`runtime.replay.read_stream` would parse its CSV."""
    d, fr = sim["det"], sim["frames"]
    starts = np.searchsorted(d["frame"], np.arange(len(fr["encoder"]) + 1))
    return {"frame": fr["frame"], "encoder": fr["encoder"], "starts": starts, "u": d["u"],
            "v": d["v"], "radius_px": d["radius_px"], "height": d["height"], "cls": d["cls"],
            "truth_id": d["truth_id"], "t_s": fr["t_s"], "class_names": ["coal", "gangue"]}


def run_scenario(settings: dict, lumps: int, seed: int = 1, **line_kw) -> dict:
    from studies.line import LineConfig, run_line, summary, truth_of
    from studies.stream import StreamConfig, simulate_stream
    sim = simulate_stream(StreamConfig(lumps=lumps, seed=seed, **settings))
    st, truth = stream_of(sim), truth_of(sim)
    t0 = time.perf_counter()
    res = run_line(sim["cal"], st, truth, LineConfig(**line_kw))
    s = summary(res, truth, st)
    out = {k: s[k] for k in KEYS}
    out["wall_s"] = time.perf_counter() - t0
    out["plan_ms_p50"] = s["plan_ms_p50"]
    return out


def line_bench(lumps: int = 2000, names=None, controllers=("tracking", "ptp")) -> list:
    from tqdm import tqdm
    rows = []
    todo = [(n, c) for n in (names or SCENARIOS) for c in controllers]
    for name, ctrl in tqdm(todo, desc="line scenarios"):
        r = {"scenario": name, "controller": ctrl, "lumps": lumps,
             **run_scenario(SCENARIOS[name], lumps, controller=ctrl)}
        rows.append(r)
        tqdm.write(json.dumps(r))
    return rows


def scheduler_bench(lumps: int = 2000) -> dict:
    """Saturated belt: gangue per hour, urgent vs horizon, 1 and 2 robots; small instances
    against the exact optimum; the decision time."""
    from tqdm import tqdm
    out = {"load_average_1min": os.getloadavg()[0], "saturated": []}
    for sched, robots in tqdm([("urgent", 1), ("horizon", 1), ("urgent", 2), ("horizon", 2)],
                              desc="saturated belt"):
        r = run_scenario(SATURATED, lumps, seed=2, scheduler=sched, robots=robots)
        r.update(scheduler=sched, robots=robots)
        out["saturated"].append(r)
        tqdm.write(json.dumps(r))
    out["small_instances"] = small_instances()
    out["decision"] = decision_time()
    print("sched:", json.dumps({k: v for k, v in out.items() if k != "saturated"}), flush=True)
    return out


def _instance(q, table, rng, n):
    from runtime.scheduler import CycleModel
    x = rng.uniform(-1000, -50, n)
    y = rng.uniform(-20, 420, n)
    h = rng.uniform(20, 150, n)
    return CycleModel(table, x, y, h, q.exit_x(y, h), 500.0, q.dwell_s, 0.05)


def _online(model, n, horizon):
    """The horizon scheduler's decisions played out on a fixed instance (no new arrivals):
    pick the first of the best sequence over the ``horizon`` most urgent, then decide again."""
    from runtime.scheduler import best_sequence
    left, t, picks = list(range(n)), 0.0, 0
    while left:
        fin = model.finish(np.asarray(left), np.full(len(left), t))
        left = [j for j, f in zip(left, fin, strict=True) if np.isfinite(f)]
        if not left:
            break
        urgent = sorted(left, key=lambda j: model.exit[j] - (model.x[j]))[:horizon]
        seq, _ = best_sequence(model.subset(np.asarray(urgent), t), len(urgent))
        if not seq:
            break
        j = urgent[seq[0]]
        t = float(model.finish(np.array([j]), np.array([t]))[0])
        left.remove(j)
        picks += 1
    return picks


def small_instances(count: int = 200, n: int = 12, horizon: int = 6, seed: int = 0) -> dict:
    """Random saturated instances of ``n`` queued targets, robot at rest: picks of the exact
    optimum (DP over all 2**n subsets), of the horizon scheduler played out, and of
    most-urgent-first."""
    from runtime.safety import SafetyGate
    from runtime.scheduler import CycleTable, best_sequence, greedy_sequence
    from runtime.targeting import TargetQueue
    from runtime.transform import FrameTransform
    from studies.stream import truth_calibration
    cal = truth_calibration(0)
    q = TargetQueue(FrameTransform(cal), SafetyGate(cal))
    table = CycleTable(q, (0.0, -300.0, -800.0))
    rng = np.random.default_rng(seed)
    opt, onl, gre = [], [], []
    for _ in range(count):
        m = _instance(q, table, rng, n)
        opt.append(len(best_sequence(m, n)[0]))
        onl.append(_online(m, n, horizon))
        gre.append(len(greedy_sequence(m, n)[0]))
    opt, onl, gre = (np.asarray(a, float) for a in (opt, onl, gre))
    return {"instances": count, "targets": n, "horizon": horizon,
            "optimum_picks_mean": float(opt.mean()), "horizon_picks_mean": float(onl.mean()),
            "greedy_picks_mean": float(gre.mean()),
            "horizon_over_optimum": float(onl.sum() / opt.sum()),
            "horizon_worst_instance_ratio": float((onl / np.maximum(opt, 1)).min()),
            "greedy_over_optimum": float(gre.sum() / opt.sum())}


def decision_time(repeats: int = 300, n: int = 12) -> dict:
    """One scheduling decision (HorizonScheduler.order on a queue of ``n`` targets) and one
    exact optimum over 12, in ms."""
    from runtime.safety import SafetyGate
    from runtime.scheduler import HorizonScheduler
    from runtime.targeting import TargetQueue
    from runtime.transform import FrameTransform
    from studies.stream import truth_calibration
    cal = truth_calibration(0)
    q = TargetQueue(FrameTransform(cal), SafetyGate(cal))
    rng = np.random.default_rng(3)
    q.add(np.arange(n), rng.uniform(-1000, -50, n), rng.uniform(-20, 420, n), rng.uniform(20, 150, n),
          np.ones(n))
    sch = HorizonScheduler()
    sch.prepare(q)
    times = []
    for k in range(repeats):
        t0 = time.perf_counter()
        sch.order(q, 0.5 * (k % 20), 500.0)
        times.append(time.perf_counter() - t0)
    times = np.asarray(times) * 1e3
    return {"queue": n, "horizon": sch.horizon, "decision_ms_median": float(np.median(times)),
            "decision_ms_p99": float(np.percentile(times, 99)),
            "load_average_1min": os.getloadavg()[0]}

"""Belt-motion prediction against the true belt (issue 15): ``python -m studies.bench.belt_prediction``.

For each belt scenario (issue 14's, :data:`studies.bench.runtime_line.SCENARIOS`, plus an encoder
wheel ``slip``) the true belt of :func:`studies.stream.belt_motion_truth` is read at 7 fps with
the stream's latch jitter (10 counts σ, 0.05 mm/count) and its glitches, and one more reading
between frames (a plan call's, as the line simulator's robot takes them). After every reading
:class:`runtime.belt_motion.BeltMotion` predicts the travel over the next 0.1 / 0.25 / 0.5 s
(``predict_travel(t + h) − predict_travel(t)``, what the sorter adds to the reading to get a
pick's ``encoder_grasp``); the error is against the true belt's travel over the same interval.
Figures: RMS, p99 and max |error| (mm) per horizon, and the speed error (mm/s) against the true
speed. ``--against REV``: the same for ``runtime/belt_motion.py`` of a git revision (before/after).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

HORIZONS_S = (0.1, 0.25, 0.5)
F_MM = 0.05                       # mm per count (docs/spec.md §7 cell)
EXTRA = {"slip": {}}              # scenario name → StreamConfig settings (slip: see readings)
SLIP_EVERY_S, SLIP_COUNTS = 10.0, 200     # slip: the counter loses 10 mm once every 10 s


def scenarios() -> dict:
    from studies.bench.runtime_line import SCENARIOS
    return {**SCENARIOS, **EXTRA}


def readings(name: str, settings: dict, seconds: float = 120.0, seed: int = 0):
    """(t, travel read (mm), truth(t) → travel mm) of one scenario: a frame every 1/fps and a
    plan call's reading at a random instant in between, both with the latch jitter."""
    from studies.stream import StreamConfig, belt_motion_truth
    cfg = StreamConfig(seed=seed, **settings)
    t_fine, s_fine = belt_motion_truth(cfg, seconds + 1.0)
    rng = np.random.default_rng(seed)
    frames = np.arange(0.0, seconds, 1.0 / cfg.fps)
    plans = frames + rng.uniform(0.1, 0.9, len(frames)) / cfg.fps
    t = np.sort(np.concatenate([frames, plans]))
    counts = np.interp(t, t_fine, s_fine) / F_MM
    if name == "slip":                  # the wheel slips: the counter falls behind for good
        counts = counts - SLIP_COUNTS * np.floor(t / SLIP_EVERY_S)
        s_fine = s_fine - SLIP_COUNTS * F_MM * np.floor(t_fine / SLIP_EVERY_S)
    x = F_MM * np.round(counts + rng.normal(0.0, cfg.jitter_counts, len(t)))
    if cfg.p_glitch > 0:
        bad = rng.random(len(t)) < cfg.p_glitch
        x[bad] = F_MM * rng.integers(-2**31, 2**31, int(bad.sum()))
    return t, x, lambda tq: np.interp(tq, t_fine, s_fine)


def prediction_errors(motion, t, x, truth, horizons=HORIZONS_S, warmup_s: float = 1.0) -> dict:
    """Feed the readings (t, x) to ``motion`` (a fresh BeltMotion); after each accepted one past
    ``warmup_s``, the predicted travel over each horizon minus the true one (mm), and the speed
    minus the true speed (mm/s). Returns {"h=0.1": errors, …, "speed": errors, "steady": mask
    (the true speed was constant from 1 s before to the longest horizon after), "settled": mask
    (the true acceleration was constant from 0.5 s before: what is left is lag), "unknown": n}."""
    out = {f"h={h:g}": [] for h in horizons}
    speed, steady, settled, unknown, dt = [], [], [], 0, 1e-3
    for ti, xi in zip(t.tolist(), x.tolist(), strict=True):
        if not motion.observe(ti, xi) or ti < warmup_s:
            continue
        if motion.speed_mm_s() is None:
            unknown += 1
            continue
        base = motion.predict_travel(ti)
        s0 = float(truth(ti))
        for h in horizons:
            out[f"h={h:g}"].append(motion.predict_travel(ti + h) - base - (float(truth(ti + h)) - s0))
        grid = ti + np.arange(-1.0, max(horizons) + 0.02, 0.02)
        v = (truth(grid + dt) - truth(grid)) / dt
        speed.append(motion.speed_mm_s() - float(v[50]))
        acc = np.diff(v[25:]) / 0.02               # from 0.5 s before on
        steady.append(float(v.max() - v.min()) < 0.5)
        settled.append(float(acc.max() - acc.min()) < 5.0)
    res = {k: np.asarray(v) for k, v in out.items()}
    res.update(speed=np.asarray(speed), steady=np.asarray(steady), settled=np.asarray(settled),
               unknown=unknown)
    return res


def summarise(errs: dict) -> dict:
    """RMS, p99 and max |error| of each figure, over all predictions, over those where the true
    belt kept its speed (``steady``) and over those where it kept its acceleration (``settled``)."""
    row = {"unknown": errs["unknown"], "predictions": len(errs["speed"]),
           "steady_predictions": int(errs["steady"].sum()),
           "settled_predictions": int(errs["settled"].sum())}
    for k, e in errs.items():
        if k in ("unknown", "steady", "settled") or not len(e):
            continue
        row[k] = _stats(e)
        for part in ("steady", "settled"):
            if errs[part].any():
                row[f"{part} {k}"] = _stats(e[errs[part]])
    return row


def _stats(e) -> dict:
    a = np.abs(e)
    return {"rms": float(np.sqrt(np.mean(e * e))), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


def motion_class(rev: str | None):
    """BeltMotion of this tree, or of ``runtime/belt_motion.py`` at git revision ``rev``."""
    if rev is None:
        from runtime.belt_motion import BeltMotion
        return BeltMotion
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    src = subprocess.run(["git", "-C", root, "show", f"{rev}:runtime/belt_motion.py"],
                         capture_output=True, text=True, check=True).stdout
    path = os.path.join(tempfile.mkdtemp(), "belt_motion_rev.py")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(src)
    spec = importlib.util.spec_from_file_location("belt_motion_rev", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod.BeltMotion


def bench(names=None, seconds: float = 120.0, rev: str | None = None) -> list:
    cls, rows = motion_class(rev), []
    for name, settings in scenarios().items():
        if names and name not in names:
            continue
        t, x, truth = readings(name, settings, seconds)
        rows.append({"scenario": name, "estimator": rev or "this tree",
                     **summarise(prediction_errors(cls(), t, x, truth))})
    return rows


def _line(r) -> str:
    cells = [f"{k} rms {r[k]['rms']:.2f} p99 {r[k]['p99']:.2f} max {r[k]['max']:.2f}"
             for k in r if isinstance(r[k], dict)]
    return f"{r['scenario']:<15} [{r['estimator']}] " + " | ".join(cells)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m studies.bench.belt_prediction",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=None, help="default: all")
    ap.add_argument("--seconds", type=float, default=120.0, help="belt time per scenario")
    ap.add_argument("--against", metavar="REV", help="also measure belt_motion.py of this git revision")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    rows = []
    for rev in ([args.against] if args.against else []) + [None]:
        for r in bench(args.scenarios, args.seconds, rev):
            print(_line(r), flush=True)
            rows.append(r)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

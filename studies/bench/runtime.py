"""Benchmarks of the runtime goals: ``python -m studies.bench.runtime [--lumps N] [--quick]``.

Prints (and with ``--json`` writes) the figures of docs/bench-runtime.md:

1. de-duplication on simulated streams (≥ 10,000 lumps): duplicate / merge / miss rates of our
   tracker and of the paper's Eq. 18 rule on the same streams, side by side (several Δ);
2. fused-position error against single sightings (RMS ratio against truth);
3. one frame of 50 detections through validate + sieve + transform + tracker + queue (+ one
   pick plan), median ms;
4. replay of an hour of 7 fps stream (25,200 frames) from the CSV file, seconds;
5. soak: memory (tracemalloc peak and the tracker / queue tables) over a long run with belt stops
   and spurious blobs;
6. ``line``: the line simulator on the audit's belt scenarios (issue 14), both controllers;
7. ``sched``: the horizon scheduler against most-urgent-first on a saturated belt (1 and 2
   robots), against the exact optimum on small instances, and its decision time
   (:mod:`studies.bench.runtime_line`).

Set OPENBLAS_NUM_THREADS=1 (done here before numpy is imported).
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402

import numpy as np  # noqa: E402


def run_arrays(sim, dedup="track", **sorter_kw):
    """Run a simulated stream (arrays) through a Sorter (recording members, no target queue
    unless ``sorter_kw`` says otherwise); returns (sorter, retired, members: target → the
    truth ids of its detections)."""
    from runtime.pipeline import Sorter
    from studies.stream import frame_inputs
    d = sim["det"]
    s = Sorter(sim["cal"], dedup=dedup, **{"record": True, "with_queue": False, **sorter_kw})
    keys = np.arange(len(d["frame"]))
    retired = []
    for k, (args, rows) in enumerate(frame_inputs(sim)):
        res = s.frame(*args, frame=k, t_s=k / 7.0, keys=keys[rows])
        retired += res.retired
    retired += s.finish()
    from runtime.replay import latest_per_id
    retired = latest_per_id(retired)
    members = {}
    if dedup == "track":
        members = {t.id: [d["truth_id"][j] for j in s.tracker.members[t.id]] for t in retired}
    else:
        for key, lab in s.paper_members:
            members.setdefault(lab, []).append(d["truth_id"][key])
    return s, retired, members


def dedup_bench(n_lumps, seeds, deltas=(5.0, 10.0, 20.0, 40.0)):
    from studies.stream import StreamConfig, evaluate_members, simulate_stream
    rows = []
    for seed in seeds:
        sim = simulate_stream(StreamConfig(lumps=n_lumps, seed=seed))
        n = len(sim["truth"]["lump"])
        sorter, retired, members = run_arrays(sim)
        ev = evaluate_members(members, n, sim["seen"])
        rows.append({"seed": seed, "method": "track", **ev})
        ratio = fused_ratio(sim, retired, members, sorter.tracker.members)
        rows[-1].update(ratio)
        for sieve in ("bbox", "paper") if deltas else ():
            for delta in deltas:
                _, _, m = run_arrays(sim, dedup="paper", sieve=sieve, paper_delta_mm=delta)
                rows.append({"seed": seed, "method": f"paper Δ={delta:g} sieve={sieve}",
                             **evaluate_members(m, n, sim["seen"])})
    return rows


def fused_ratio(sim, retired, members, rows_of):
    """RMS error (mm, belt xy vs truth) of fused targets and of single sightings (each target's
    every sighting, carried to the target's reading)."""
    from runtime.transform import FrameTransform
    from studies.stream import truth_at
    tf = FrameTransform(sim["cal"])
    f = sim["cal"].encoder_scale_mm_per_count
    d, enc = sim["det"], sim["frames"]["encoder"]
    p_all, _ = tf.pixels_to_belt(d["u"], d["v"], d["height"])
    fe, se, fe_first = [], [], []
    for t in retired:
        ids = np.asarray(members[t.id])
        if not (ids >= 0).any():           # a target made of spurious blobs only: no truth
            continue
        lump = np.bincount(ids[ids >= 0]).argmax()
        tx, ty = truth_at(sim, np.array([lump]), np.array([t.encoder]), f)
        fe.append((t.x_belt_mm - tx[0]) ** 2 + (t.y_belt_mm - ty[0]) ** 2)
        js = np.asarray(rows_of[t.id])
        x = p_all[js, 0] + tf.travel_mm(t.encoder, enc[d["frame"][js]])
        err = (x - tx[0]) ** 2 + (p_all[js, 1] - ty[0]) ** 2
        se.extend(err.tolist())
        fe_first.append(err[0])
    rf, rs, r1 = math.sqrt(np.mean(fe)), math.sqrt(np.mean(se)), math.sqrt(np.mean(fe_first))
    return {"fused_rms_mm": rf, "single_rms_mm": rs, "first_sighting_rms_mm": r1,
            "fused_over_first": rf / r1,
            "fused_over_single": rf / rs}


def lattice_stream(cal, n_frames=400, rows=6, pitch_mm=66.0, r_mm=28.0, seed=0):
    """A dense stream: lumps on a jittered lattice, ≈ 50 uncut detections per frame."""
    from runtime.transform import FrameTransform
    rng = np.random.default_rng(seed)
    tf = FrameTransform(cal)
    x_lo, x_hi, y_lo, y_hi = tf.image_belt_extent(0.0)
    ys = np.linspace(y_lo + 60, y_hi - 60, rows * 2)
    step = 500.0 / 7.0
    frames = []
    H_cv = np.linalg.inv(cal.camera_to_belt)
    cols = int((x_hi - x_lo) / pitch_mm) + 2
    for k in range(n_frames):
        T = k * step
        xs = x_lo - pitch_mm + (np.mod(np.arange(cols) * pitch_mm + T, cols * pitch_mm))
        X, Y = np.meshgrid(xs, ys[::2] + (k % 2) * 0.0)
        P = np.stack([X.ravel() + rng.normal(0, 3, X.size), Y.ravel() + rng.normal(0, 3, X.size),
                      np.full(X.size, 25.0), np.ones(X.size)], -1) @ H_cv.T
        uv = cal.camera.project(P[:, :3])
        rp = r_mm * cal.camera.K[0, 0] / P[:, 2]
        w, h = cal.camera.image_size
        inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
        uv, rp = uv[inside], rp[inside]       # a detector only reports blobs in its image
        frames.append((int(round(T / cal.encoder_scale_mm_per_count)), uv[:, 0], uv[:, 1], rp,
                       np.full(len(rp), 25.0), rng.integers(0, 2, len(rp))))
    return frames


def _frame_pass(cal, frames, plan_every=1, backend="auto"):
    from runtime.motion import ScalarIK
    from runtime.pipeline import Sorter
    s = Sorter(cal, pick_classes=[1], backend=backend)
    q = ScalarIK(cal.robot)(0.0, 200.0, -750.0)
    t_frame, t_plan = [], []
    for k, (e, u, v, r, h, c) in enumerate(frames):
        t0 = time.perf_counter()
        s.frame(e, u, v, r, h, c, t_s=k / 7.0)
        t1 = time.perf_counter()
        if k % plan_every == 0:
            s.plan(q, e, k / 7.0)
            t_plan.append(time.perf_counter() - t1)
        t_frame.append(t1 - t0)
    return np.array(t_frame[50:]), np.array(t_plan[10:]), s


def frame_bench(cal, n_frames=600, repeats=5):
    """Per-frame cost: a dense lattice (≈ 55 uncut of 60 detections a frame) and the default
    simulated stream (≈ 6); several passes, the median of each pass (best and median reported).
    Includes validation, sieve, transform, tracker and queue; ``plan`` (intercept + safety gate
    for up to 4 candidates) is timed separately, once per frame. With the tracker's C kernel
    and, as ``dense_numpy`` / ``stream_numpy``, with its numpy fallback."""
    from runtime.sieve import sieve_bbox
    from studies.stream import StreamConfig, frame_inputs, simulate_stream
    dense = lattice_stream(cal, n_frames)
    sim = simulate_stream(StreamConfig(lumps=400, seed=3))
    real = [args for args, _ in frame_inputs(sim)]
    from runtime import native
    out = {"load_average_1min": os.getloadavg()[0]}
    backends = ("c", "numpy") if native.load() is not None else ("numpy",)
    for name, frames, backend in [(n, f, b) for b in backends
                                  for n, f in (("dense", dense), ("stream", real))]:
        meds, plans, both = [], [], []
        for _ in range(repeats):
            tf, tp, s = _frame_pass(sim["cal"] if name == "stream" else cal, frames,
                                    backend=backend)
            meds.append(np.median(tf))
            plans.append(np.median(tp))
            both.append(np.median(tf) + np.median(tp))
        kept = [int(sieve_bbox(u, v, r, cal.camera.image_size).sum()) for _, u, v, r, _, _ in frames]
        out[name if backend == backends[0] else f"{name}_{backend}"] = {
                     "tracker_backend": s.tracker.backend,
                     "detections_in_median": float(np.median([len(f[1]) for f in frames])),
                     "detections_kept_median": float(np.median(kept)),
                     "frame_ms_median_best": 1e3 * float(min(meds)),
                     "frame_ms_median_of_passes": 1e3 * float(np.median(meds)),
                     "plan_ms_median_best": 1e3 * float(min(plans)),
                     "frame_plus_plan_ms_median_best": 1e3 * float(min(both)),
                     "picks_possible": int(s.queue.stats["queued"])}
    return out


def hour_bench():
    """Simulate ≈ 1 h at 7 fps, write the CSV, time ``sortcal replay`` (parse + run + write)."""
    from calib.cli import main as sortcal_main
    from studies.stream import StreamConfig, simulate_stream, write_stream
    # 14,900 lumps give a little over 25,200 frames with the default spacing; trim to 25,200
    sim = simulate_stream(StreamConfig(lumps=14900, seed=99))
    nf = min(25200, len(sim["frames"]["frame"]))
    keep = sim["det"]["frame"] < nf
    sim["det"] = {k: v[keep] for k, v in sim["det"].items()}
    sim["frames"] = {k: v[:nf] for k, v in sim["frames"].items()}
    with tempfile.TemporaryDirectory() as tmp:
        info = write_stream(sim, tmp)
        t0 = time.perf_counter()
        code = sortcal_main(["replay", info["calibration"], info["stream"], "-o", f"{tmp}/t.csv"])
        sec = time.perf_counter() - t0
        n_t = sum(1 for _ in open(f"{tmp}/t.csv")) - 1
    return {"frames": nf, "detections": int(keep.sum()), "replay_s": sec, "exit": code,
            "targets": n_t}


def soak_bench(hours=2.0):
    """Long run with belt stops, a short reversal each minute and spurious blobs; memory."""
    from runtime.motion import ScalarIK
    from runtime.pipeline import Sorter
    from studies.stream import StreamConfig, frame_inputs, simulate_stream
    n_lumps = int(hours * 14600)
    sim = simulate_stream(StreamConfig(lumps=n_lumps, seed=7, stop_every_s=120, stop_s=20,
                                       reverse_every_s=60, reverse_mm=100, spurious_per_frame=0.5))
    frames = frame_inputs(sim)
    s = Sorter(sim["cal"], pick_classes=[1])
    q = ScalarIK(sim["cal"].robot)(0.0, 200.0, -750.0)
    tracemalloc.start()
    samples = []
    busy = 0.0
    for k, (args, _) in enumerate(frames):
        s.frame(*args, frame=k, t_s=k / 7.0)
        if k / 7.0 >= busy:
            p = s.plan(q)
            if p is not None:
                s.queue.done(p.target, True)
                busy = k / 7.0 + p.t_s + 0.35
        if k % 2000 == 0:
            cur, peak = tracemalloc.get_traced_memory()
            samples.append((k, cur, s.tracker.size, s.queue.size))
    cur, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    half = len(samples) // 2
    return {"frames": len(frames), "hours_of_stream": len(frames) / 7.0 / 3600,
            "traced_bytes_first_half_max": int(max(c for _, c, _, _ in samples[:half])),
            "traced_bytes_second_half_max": int(max(c for _, c, _, _ in samples[half:])),
            "traced_peak_bytes": int(peak), "tracks_max": int(max(t for *_, t, _ in samples)),
            "queue_max": int(max(qs for *_, qs in samples)),
            "tracker_table_rows": int(s.tracker.tracks.capacity), "queue_stats": s.queue.stats}


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m studies.bench.runtime", description=__doc__.split("\n\n")[0])
    ap.add_argument("--lumps", type=int, default=12000, help="lumps per dedup stream")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--soak-hours", type=float, default=2.0)
    ap.add_argument("--only", nargs="+", choices=("dedup", "frame", "hour", "soak", "line", "sched"),
                    default=["dedup", "frame", "hour", "soak", "line", "sched"])
    ap.add_argument("--line-lumps", type=int, default=2000, help="lumps per line scenario")
    ap.add_argument("--scenarios", nargs="+", default=None, help="line scenarios (default all)")
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args(argv)
    from studies.stream import truth_calibration
    out = {}
    if "dedup" in args.only:
        out["dedup"] = dedup_bench(args.lumps, args.seeds)
        for r in out["dedup"]:
            extra = (f"  fused {r['fused_rms_mm']:.2f} mm / single {r['single_rms_mm']:.2f} mm "
                     f"= {r['fused_over_single']:.3f}" if "fused_rms_mm" in r else "")
            print(f"seed {r['seed']} {r['method']:<28} lumps {r['lumps']} targets {r['targets']} "
                  f"dup {r['duplicates']} ({100 * r['duplicate_rate']:.2f} %) merge {r['merges']} "
                  f"({100 * r['merge_rate']:.2f} %) miss {r['misses']} ({100 * r['miss_rate']:.2f} %) "
                  f"spurious {r['spurious_targets']}{extra}", flush=True)
    if "frame" in args.only:
        out["frame"] = frame_bench(truth_calibration(0))
        for name, r in out["frame"].items():
            if isinstance(r, dict):
                ok = "met" if r["frame_ms_median_best"] <= 0.2 else "MISSED"
                print(f"frame {name:<13} [{r['tracker_backend']}] {r['detections_in_median']:.0f} in / "
                      f"{r['detections_kept_median']:.0f} kept: {r['frame_ms_median_best']:.3f} ms "
                      f"(median of passes {r['frame_ms_median_of_passes']:.3f}; goal 0.2 ms: {ok}); "
                      f"+ plan {r['plan_ms_median_best']:.3f} ms", flush=True)
        print("frame:", json.dumps(out["frame"]), flush=True)
    if "hour" in args.only:
        out["hour"] = hour_bench()
        print("hour:", json.dumps(out["hour"]), flush=True)
    if "soak" in args.only:
        out["soak"] = soak_bench(args.soak_hours)
        print("soak:", json.dumps(out["soak"]), flush=True)
    if "line" in args.only or "sched" in args.only:
        from studies.bench import runtime_line
        if "line" in args.only:
            out["line"] = runtime_line.line_bench(args.line_lumps, args.scenarios)
        if "sched" in args.only:
            out["sched"] = runtime_line.scheduler_bench(args.line_lumps)
    if args.json:
        from calib.atomic import write_json_atomic
        write_json_atomic(args.json, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

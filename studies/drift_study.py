"""Drift watch study (``docs/bench-line.md``): detection times and false alarms of
:mod:`runtime.drift` on simulated production at the paper's load (0.5 m/s, 7 fps).

``python -m studies.drift_study [--ref-min 10] [--after-min 10] [--steady-min 60] [--hours 24]``

1. *Detection*: a steady stream (the sorter's calibration is the truth) for the reference period,
   then a stream from a drifted truth — encoder scale +0.3 %, camera turned 0.1° about the
   vertical, camera shifted 1 mm along the belt — through the same sorter calibration and drift
   watch; the time from the onset to the alarm, the channel and the estimate.
2. *False alarms*: a steady stream through the full pipeline (stream simulator, Sorter, watch);
   then 24 h of steady production by resampling the per-lump values of that run (track slopes,
   grasp offsets, misses) at the production rate through the same batches and CUSUMs — the full
   stream simulator runs at about 1 h per minute of CPU, too slow for many days.

Grasp offsets (where the lump was found relative to the gripper's centre, as a centring sensor
would report) are the lump's true position minus the sorter's fused estimate at its last
sighting, plus 0.5 mm sensor noise per axis; a grasp misses when the offset exceeds 15 mm.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
from dataclasses import replace

import numpy as np

from runtime.drift import DriftWatch
from runtime.pipeline import Sorter
from studies.stream import StreamConfig, frame_inputs, simulate_stream, truth_calibration

log = logging.getLogger(__name__)

LUMPS_PER_MIN = 14900 / 60.0


def drifted(cal, kind: str):
    """The truth after a drift of ``kind``: scale, yaw or shift."""
    if kind == "scale":
        return replace(cal, encoder_scale_mm_per_count=cal.encoder_scale_mm_per_count * 1.003)
    H = np.array(cal.camera_to_belt, float)
    if kind == "yaw":
        a = math.radians(0.1)
        Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        H[:3, :3] = Rz @ H[:3, :3]
    elif kind == "shift":
        H[0, 3] += 1.0
    elif kind != "none":
        raise ValueError(kind)
    return replace(cal, camera_to_belt=H)


def feed(watch, cal, sim, t0, rng, sensor_sigma_mm=0.5, tolerance_mm=15.0):
    """Run one simulated stream through a fresh Sorter (calibration ``cal``) and ``watch``,
    line time starting at ``t0``; returns the end time."""
    from studies.stream import truth_at
    sorter = Sorter(cal, pick_classes=[1])
    watch.tracks.clear()
    tid_of = sim["det"]["truth_id"]
    f_true = sim["cal"].encoder_scale_mm_per_count
    owner: dict = {}
    fps = sim["config"].fps
    t = t0
    for k, (args, rows) in enumerate(frame_inputs(sim)):
        t = t0 + k / fps
        enc, u, v, r, h, c = args
        res = sorter.frame(enc, u, v, r, h, c, t_s=t)
        for tid, lump in zip(res.det_track.tolist(), tid_of[rows].tolist(), strict=False):
            if tid >= 0:
                owner.setdefault(tid, []).append(lump)
        watch.frame(enc, u, v, h, res.det_track, res.retired, t)
        for ret in res.retired:
            lumps = owner.pop(ret.id, [])
            if ret.cls != 1 or not lumps:
                continue
            lump = max(set(lumps), key=lumps.count)
            if lump < 0:
                continue
            tx, ty = truth_at(sim, np.array([lump]), np.array([ret.encoder]), f_true)
            off = [float(tx[0] - ret.x_belt_mm) + rng.normal(0, sensor_sigma_mm),
                   float(ty[0] - ret.y_belt_mm) + rng.normal(0, sensor_sigma_mm), 0.0]
            result = "miss" if math.hypot(off[0], off[1]) > tolerance_mm else "success"
            watch.outcome({"result": result, "grasp_offset_mm": off})
    return t + 1.0 / fps


def detection_run(kind, ref_min=10.0, after_min=10.0, seed=0):
    cal = truth_calibration(seed)
    rng = np.random.default_rng(seed)
    watch = DriftWatch(cal, reference_s=ref_min * 60.0)
    steady = simulate_stream(StreamConfig(lumps=int(LUMPS_PER_MIN * ref_min), seed=seed), cal=cal)
    t_on = feed(watch, cal, steady, 0.0, rng)
    n_before = len(watch.alarms)
    after = simulate_stream(StreamConfig(lumps=int(LUMPS_PER_MIN * after_min), seed=seed + 1),
                            cal=drifted(cal, kind))
    t_end = feed(watch, cal, after, t_on, rng)
    alarms = watch.alarms[n_before:]
    first = alarms[0] if alarms else None
    return {"kind": kind, "onset_s": t_on, "monitored_s": t_end - t_on,
            "alarms_before_onset": n_before,
            "detected_after_s": None if first is None else first["t_s"] - t_on,
            "alarm": first and first["message"], "all": [a["message"] for a in alarms]}, watch


def pooled_values(watch):
    """Per-lump / per-pick residuals of every channel after the reference: the steady pool."""
    out = {}
    for name, ch in watch.channels.items():
        out[name] = np.asarray(ch.ref_values) - ch.expected(ch.ref_features) if ch.reference else None
    return out


def resampled_false_alarms(watch, hours, seed=1, rates=None):
    """Alarms in ``hours`` of steady production resampled from the reference pool of ``watch``
    (each channel at its own rate: values per second of the steady run)."""
    from runtime.drift import Channel
    rng = np.random.default_rng(seed)
    pool = pooled_values(watch)
    counts = {}
    for name, ch in watch.channels.items():
        vals = pool[name]
        if vals is None or not len(vals):
            counts[name] = None
            continue
        rate = rates[name]
        probe = Channel(name, ch.drift, ch.unit, min_n=ch.min_n, max_batch_s=ch.max_batch_s)
        probe.reference = (0.0, 0.0)
        n_alarms, t, step = 0, 0.0, 1.0 / rate
        total = int(hours * 3600 * rate)
        draws = rng.choice(vals, size=total)
        for i in range(total):
            t += step
            probe.add(draws[i], t)
            if len(probe.values) >= probe.min_n:
                if probe.close_batch(t, False) is not None:
                    n_alarms += 1
                    probe.alarm, probe.s_hi, probe.s_lo = None, 0.0, 0.0
        se = [b[2] for b in probe.batches]
        counts[name] = {"alarms": n_alarms, "values": total, "batches": len(probe.batches),
                        "batch_se": float(np.median(se)) if se else None, "k": probe.k}
    return counts


def false_alarm_study(steady_min=60.0, hours=24.0, seed=2):
    cal = truth_calibration(seed)
    rng = np.random.default_rng(seed)
    # the whole steady run is the reference: its pool is what production looks like
    watch = DriftWatch(cal, reference_s=steady_min * 60.0 * 0.25)
    sim = simulate_stream(StreamConfig(lumps=int(LUMPS_PER_MIN * steady_min), seed=seed), cal=cal)
    t_end = feed(watch, cal, sim, 0.0, rng)
    full_run_alarms = [a["message"] for a in watch.alarms]
    ref_watch = DriftWatch(cal, reference_s=1e12)    # every value into the pool
    feed(ref_watch, cal, sim, 0.0, np.random.default_rng(seed))
    for ch in ref_watch.channels.values():
        ch.values, ch.features = [], []
        ch.set_reference()
    rates = {n: len(ch.ref_values) / t_end for n, ch in ref_watch.channels.items()}
    return {"steady_minutes": steady_min, "full_pipeline_alarms": full_run_alarms,
            "resampled_hours": hours, "rates_per_s": rates,
            "resampled": resampled_false_alarms(ref_watch, hours, seed, rates)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref-min", type=float, default=10.0)
    ap.add_argument("--after-min", type=float, default=10.0)
    ap.add_argument("--steady-min", type=float, default=60.0)
    ap.add_argument("--hours", type=float, default=24.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = {"detection": [detection_run(k, args.ref_min, args.after_min, args.seed)[0]
                         for k in ("scale", "yaw", "shift")],
           "false_alarms": false_alarm_study(args.steady_min, args.hours, args.seed + 2)}
    print(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()

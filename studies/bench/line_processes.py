"""The line goals through the command line: ``sortcal run`` → ``sortcal controller-sim`` as two
processes over loopback, for each transport and fault (``docs/bench-line.md``).

``python -m studies.bench.line_processes --minutes 60 [--transports tcp opcua] [--faults ...]``
prints one JSON line per run: the sorter's and the controller's summaries and the goal figures
(lost reachable targets, duplicate picks, frame → wire latency, speed).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time

log = logging.getLogger(__name__)

FAULT_FLAGS = {"none": [], "drop": ["--drop-at", "1800", "--drop-for", "2"],
               "restart": ["--restart-at", "1800"], "ack-delay": ["--ack-delay-ms", "200"],
               "duplicate": ["--duplicate", "0.2"]}


def sortcal(*args):
    return [sys.executable, "-m", "calib.cli", *args]


def one_run(work, transport, fault, pki, realtime=False, encoder="stream", reference=None):
    """One ``sortcal run`` → ``controller-sim`` run; ``reference``: the line simulator's picks
    (:func:`studies.line_compare.line_sim_picks`) to compare with target by target."""
    scheme = "tcp" if transport == "tcp" else "opc.tcp"
    extra = ["--pki", pki] if transport == "opcua" else []
    flags = list(FAULT_FLAGS[fault])
    name = f"{transport}-{fault}-{encoder}"
    picks, run_log = os.path.join(work, f"picks-{name}.csv"), os.path.join(work, f"run-{name}.jsonl")
    if os.path.exists(run_log):
        os.remove(run_log)
    ctl = subprocess.Popen(sortcal("controller-sim", "--listen", f"{scheme}://127.0.0.1:0", "--cell",
                                   os.path.join(work, "calibration.json"), "--picks", picks,
                                   "--belt", os.path.join(work, "belt.csv"), *flags, *extra),
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    url = ctl.stdout.readline().split()[-1]
    t0 = time.perf_counter()
    run = subprocess.run(sortcal("run", "--calibration", os.path.join(work, "calibration.json"), "--source",
                                 os.path.join(work, "stream.csv"), "--controller", url, "--status-every-s",
                                 "60", "--encoder", encoder, "--log", run_log, *extra,
                                 *(["--realtime"] if realtime else [])),
                         capture_output=True, text=True)
    wall = time.perf_counter() - t0
    ctl.send_signal(signal.SIGTERM)
    out, _ = ctl.communicate(timeout=60)
    s = json.loads(run.stdout.strip().splitlines()[-1])
    c = json.loads(out.strip().splitlines()[-1])
    lk = s["link"]
    cmp = None
    if reference is not None:
        from studies.line_compare import compare, controller_picks, read_run_log
        cmp = compare(reference, controller_picks(picks), read_run_log(run_log), t_end_s=t_last_frame(work))
    return {"transport": transport, "fault": fault, "encoder": encoder, "stream_s": s["t_s"],
            "process_wall_s": wall, "encoder_readings": s.get("encoder_readings"),
            "run_wall_s": s["wall_s"], "speed_x": s["t_s"] / s["wall_s"], "targets": s["targets"],
            "success": s["success"], "miss": s["miss"], "expired": s["expired"],
            "expired_unsent": lk["expired_unsent"], "lost_reachable": lk["outbox"] + lk["dropped_overflow"],
            "duplicate_picks": c["duplicate_picks"], "controller_picks": c["picks"],
            "latency_ms_p50": s["latency_ms_p50"], "latency_ms_p99": s["latency_ms_p99"],
            "latency_ms_max": s["latency_ms_max"], "send_cpu_ms_p50": s.get("send_cpu_ms_p50"),
            "send_cpu_ms_p99": s.get("send_cpu_ms_p99"), "link": lk, "controller": c, "rc": run.returncode,
            "encoder_grasp_error": _grasp_error(work, run_log),
            **({"compare": cmp} if cmp is not None else {})}


def _grasp_error(work, run_log) -> dict:
    from calib.calfile import load_calibration
    cal = load_calibration(os.path.join(work, "calibration.json"))
    return encoder_grasp_error(run_log, os.path.join(work, "belt.csv"),
                               float(cal.encoder_scale_mm_per_count), int(cal.encoder_bits))


def encoder_grasp_error(run_log, belt_csv, mm_per_count: float = 0.05, bits: int = 32) -> dict:
    """The sorter's predicted ``encoder_grasp`` of each target it sent (run log) minus the true
    belt's reading at the target's ``t_grasp_s`` (belt.csv), in counts: mean, RMS, p99 and max
    of |error| (the belt-motion estimate's error where it matters, issue 15)."""
    import numpy as np
    belt = np.genfromtxt(belt_csv, delimiter=",", names=True)
    t_g, enc = [], []
    with open(run_log, encoding="utf-8") as fh:
        for line in fh:
            ev = json.loads(line)
            if ev.get("event") == "target":
                t_g.append(ev["t_grasp_s"])
                enc.append(ev["encoder_grasp"])
    if not t_g:
        return {"targets": 0}
    true = float(belt["encoder"][0]) + np.interp(t_g, belt["t_s"], belt["travel_mm"]) / mm_per_count
    half = float(1 << (bits - 1))
    err = np.mod(np.asarray(enc, dtype=float) - true + half, 2.0 * half) - half
    a = np.abs(err)
    return {"targets": len(err), "mean": float(err.mean()), "rms": float(np.sqrt(np.mean(err * err))),
            "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def t_last_frame(work) -> float:
    """The stream's last frame time (the line simulator stops there)."""
    from runtime.replay import read_stream
    return float(read_stream(os.path.join(work, "stream.csv"))["t_s"][-1])


def line_simulator(work, seed=0, jitter_counts=10.0, picks_out=None):
    """What the line simulator (:mod:`studies.line`, one robot, tracking controller) picks on
    the same stream: the reference for "every pick the line simulator would make is made".
    ``seed``, ``jitter_counts``: of the robot's encoder readings (its count varies with them);
    ``picks_out``: a list that gets its picks in grasp order (for the per-target comparison)."""
    from calib.calfile import load_calibration
    from runtime.replay import read_stream
    from studies.line import LineConfig, read_truth, run_line
    cal = load_calibration(os.path.join(work, "calibration.json"))
    stream = read_stream(os.path.join(work, "stream.csv"))
    truth = read_truth(os.path.join(work, "truth.csv"), os.path.join(work, "belt.csv"), cal)
    res = run_line(cal, stream, truth, LineConfig(seed=seed, jitter_counts=jitter_counts))
    if picks_out is not None:
        from studies.line_compare import line_sim_picks
        picks_out.extend(line_sim_picks(res))
    return {**res.outcomes(), "picks": len(res.picks), "seed": seed, "jitter_counts": jitter_counts}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--transports", nargs="+", default=["tcp", "opcua"], choices=["tcp", "opcua"])
    ap.add_argument("--faults", nargs="+", default=list(FAULT_FLAGS), choices=list(FAULT_FLAGS))
    ap.add_argument("--work", help="directory for the stream and picks (default: temporary)")
    ap.add_argument("--realtime", action="store_true", help="pace the sorter on the wall clock")
    ap.add_argument("--line-sim", action="store_true",
                    help="also the line simulator's picks on the same stream (studies.line)")
    ap.add_argument("--line-sim-seeds", type=int, default=1,
                    help="line simulator: once with exact readings (the reference, as controller-sim's "
                         "encoder), then with reading jitter of seeds 0..N-1 (its own spread)")
    ap.add_argument("--encoders", nargs="+", default=["stream", "controller"],
                    choices=("stream", "controller", "pushed"),
                    help="where sortcal run takes the robot's readings from (--encoder)")
    ap.add_argument("--compare", action="store_true",
                    help="with --line-sim: compare each run with the line simulator (exact readings) "
                         "target by target, and say why each target it picked was not picked "
                         "(studies.line_compare)")
    ap.add_argument("--gap-mean-mm", type=float, default=60.0,
                    help="mean gap between lumps of the simulated stream (60; larger: a sparser belt, "
                         "a robot that is not saturated)")
    args = ap.parse_args(argv)
    work = args.work or tempfile.mkdtemp(prefix="sortcal-line-")
    if not os.path.exists(os.path.join(work, "stream.csv")):
        from studies.stream import StreamConfig, simulate_stream, write_stream
        # 14,900 lumps ≈ 1 h at the default gap (a lump per ≈ 121 mm of belt); a sparser belt
        # carries fewer (a quarter of the gaps are 0: touching lumps), so the stream lasts as long
        lumps = int(14900 * args.minutes / 60 * 121.0 / (121.0 + 0.75 * (args.gap_mean_mm - 60.0)))
        write_stream(simulate_stream(StreamConfig(lumps=lumps, seed=99, gap_mean_mm=args.gap_mean_mm)), work)
    pki = os.path.join(work, "pki")
    if "opcua" in args.transports and not os.path.exists(pki):
        from runtime.link.certs import make_test_pki
        make_test_pki(pki, stranger=False)
    if args.compare and not args.line_sim:
        ap.error("--compare needs --line-sim")
    reference = [] if args.compare else None
    if args.line_sim:
        # the reference reads the robot's encoder as controller-sim does (its own encoder, no
        # latch jitter); the seeds with jitter give the line simulator's own spread
        print(json.dumps({"line_simulator": line_simulator(work, 0, 0.0, picks_out=reference)}), flush=True)
        for seed in range(args.line_sim_seeds):
            print(json.dumps({"line_simulator": line_simulator(work, seed)}), flush=True)
    for encoder in args.encoders:
        for transport in args.transports:
            for fault in args.faults:
                print(json.dumps(one_run(work, transport, fault, pki, args.realtime, encoder, reference)),
                      flush=True)


if __name__ == "__main__":
    main()

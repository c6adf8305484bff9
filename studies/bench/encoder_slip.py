"""A slipping encoder wheel against the stream's truth (round 12, slip16):

    python -m studies.bench.encoder_slip -o DIR [--only NAME ...] [--json FILE] [--tree DIR]

Each scenario is a simulated stream (:mod:`studies.stream`: 300 lumps, 0.5 m/s, 7 fps) whose
encoder's wheel slips (``StreamConfig.slip_at_s``, ``slip_for_s``, ``slip_under``): the truth
keeps the belt's travel, the stream's latches and ``belt.csv`` the count. It is replayed with
``sortcal replay --picks --truth`` (the exit status and the last words) and through the line
simulator (:mod:`studies.line`: one robot, a controller tracking the lumps with the same
slipping encoder), judged against the truth: every pick's error (the TCP at the grasp against
the lump's true top centre: p50 / p95 / max mm), successes and misses, lumps seen but without a
target (lost), lumps in two targets, the sorter's slip account.

``--tree DIR`` runs another checkout's runtime (``calib``, ``kinematics``, ``perception``,
``runtime``) under this tree's simulator and judge (an older judge cannot tell a slip: its
truth reads the belt from the encoder), and its exit status is that checkout's plain
``sortcal replay``'s.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[2]
RUNTIME_PACKAGES = ("calib", "kinematics", "perception", "runtime")
SLIP_AT_S = 28.571428                     # frame 200 at 7 fps

# name → (StreamConfig settings, frames [a, b) whose detections are dropped: a blind camera)
SCENARIOS = {
    "steady belt (reference)": ({}, None),
    "slip 30 % under for 8.6 s (60 frames)": ({"slip_at_s": SLIP_AT_S, "slip_for_s": 8.57,
                                               "slip_under": 0.3}, None),
    "slip 60 % under for 3 s": ({"slip_at_s": SLIP_AT_S, "slip_for_s": 3.0, "slip_under": 0.6},
                                None),
    "wheel stands for 1 s (100 % under)": ({"slip_at_s": SLIP_AT_S, "slip_for_s": 1.0,
                                            "slip_under": 1.0}, None),
    "wheel loses 10 mm in one frame": ({"slip_at_s": SLIP_AT_S, "slip_for_s": 1 / 7.0,
                                        "slip_under": 0.14}, None),
    "slip 30 % for 8.6 s, camera blind 3 s inside it": (
        {"slip_at_s": SLIP_AT_S, "slip_for_s": 8.57, "slip_under": 0.3}, (220, 241)),
}

# run in the tree under test (its runtime) with this tree's simulator and judge
_FIGURES = """
import json, sys
import numpy as np
from calib.calfile import load_calibration
from runtime.replay import read_stream
from studies.line import LineConfig, read_truth, run_line, summary
d = sys.argv[1]
cal = load_calibration(d + "/calibration.json")
stream = read_stream(d + "/stream.csv")
truth = read_truth(d + "/truth.csv", d + "/belt.csv", cal)
res = run_line(cal, stream, truth, LineConfig())
s = summary(res, truth, stream)
err = np.asarray(res.errors_mm) if res.errors_mm else np.zeros(1)
per_lump = {}
for (p, o), lump in zip(res.picks, res.lump_of_pick):
    if o != "cancelled" and lump >= 0:
        per_lump.setdefault(lump, []).append(o)
slip = getattr(res.sorter, "slip", None)
print(json.dumps({"targets": s["targets"], "lost": s["lost_lumps"], "twice": s["duplicate_targets"],
                  "picks": s["dispatched"], "success": s["success"], "miss": s["miss"],
                  "cancelled": s["cancelled"], "already_picked": s["already_picked"],
                  "gangue_seen": s["pick_class_lumps_seen"], "picked_lumps": s["picked_lumps"],
                  "err_p50": float(np.percentile(err, 50)), "err_p95": float(np.percentile(err, 95)),
                  "err_max": float(err.max()),
                  "slip": slip.summary() if slip is not None else None}))
"""


def make_scenario(out: Path, name: str, settings: dict, blind) -> Path:
    from studies.stream import StreamConfig, simulate_stream, write_stream
    d = out / name
    if d.exists():
        shutil.rmtree(d)
    sim = simulate_stream(StreamConfig(lumps=300, **settings))
    if blind is not None:
        det = sim["det"]
        keep = (det["frame"] < blind[0]) | (det["frame"] >= blind[1])
        sim["det"] = {k: v[keep] for k, v in det.items()}
    write_stream(sim, d)
    return d


def mixed_tree(tree, scratch: Path) -> Path:
    """A folder whose runtime packages are ``tree``'s and whose ``studies`` is this tree's."""
    if tree is None:
        return HERE
    root = scratch / "tree"
    root.mkdir(exist_ok=True)
    for pkg in RUNTIME_PACKAGES:
        os.symlink(Path(tree).resolve() / pkg, root / pkg)
    os.symlink(HERE / "studies", root / "studies")
    return root


def run_one(d: Path, root: Path, tree=None) -> dict:
    """The scenario's figures: the exit status and last words of ``sortcal replay --picks
    --truth`` (with ``tree``: that checkout's own plain ``sortcal replay``, as its judge cannot
    take a slipping wheel's stream: 'not one run'), the line's figures from ``root``."""
    env = {**os.environ, "PYTHONPATH": str(root), "OPENBLAS_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "calib.cli", "replay", str(d / "calibration.json"),
           str(d / "stream.csv"), "-o", str(d / "targets.csv")]
    if tree is None:
        cmd += ["--picks", str(d / "picks.csv"), "--truth", str(d)]
    cli_tree = str(tree or root)
    cli = subprocess.run(cmd, capture_output=True, text=True, timeout=900,
                         env={**env, "PYTHONPATH": cli_tree}, cwd=cli_tree)
    fig = subprocess.run([sys.executable, "-c", _FIGURES, str(d)], capture_output=True, text=True,
                         timeout=900, env=env, cwd=str(root))
    said = [ln for ln in cli.stderr.splitlines() if ln.startswith("sortcal")]
    out = {"exit": cli.returncode, "traceback": "Traceback" in cli.stderr + fig.stderr,
           "said": said[-1] if said else ""}
    if fig.returncode == 0:
        out.update(json.loads(fig.stdout.strip().splitlines()[-1]))
    else:
        out["error"] = fig.stderr[-400:]
    return out


def main(argv=None) -> int:
    from studies.bench.options import sweep_parser, write_results
    args = sweep_parser(__doc__, "scenario").parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    with tempfile.TemporaryDirectory() as scratch:
        root = mixed_tree(args.tree, Path(scratch))
        for i, (name, (settings, blind)) in enumerate(SCENARIOS.items()):
            if args.only and not any(s in name for s in args.only):
                continue
            d = make_scenario(args.out, f"e{i:02d}", settings, blind)
            r = results[name] = run_one(d, root, args.tree)
            print(f"{name:48s} exit {r['exit']} targets {r.get('targets')} lost {r.get('lost')} "
                  f"twice {r.get('twice')} picks {r.get('picks')} ok {r.get('success')} miss "
                  f"{r.get('miss')} err p50/p95/max {r.get('err_p50', 0):.1f}/"
                  f"{r.get('err_p95', 0):.1f}/{r.get('err_max', 0):.1f} mm | {r['said'][:150]}",
                  flush=True)
    return write_results(args, results)


if __name__ == "__main__":
    sys.exit(main())

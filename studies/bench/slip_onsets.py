"""Where a slip starts and ends against the frames and the picks in flight (round 13):

    python -m studies.bench.slip_onsets [--tree DIR]

:mod:`studies.bench.encoder_slip` starts each slip at one instant; whether a pick is in flight
when the wheel stops, or has its grasp just after the frame that last saw it stand, depends on
where the slip falls. This sweeps it on a short stream (120 lumps, 0.5 m/s, 7 fps, one robot
tracking with the same slipping encoder, judged against the truth's belt travel as
:mod:`studies.line` does): **onsets** — the wheel stands for 1 s from 15 instants, frames
70–98 every second frame (at a latch: the first frame's count is the latch jitter; some fall
with a robot reading mid-frame); **ends** — it stands from 10 s and from 12 s for 0.6–1.5 s
(20 runs). Per group: picks ok of those made, misses, the pick error max, and the runs with a
miss. ``--tree DIR`` runs another checkout's runtime (``calib``, ``kinematics``,
``runtime``) under this tree's simulator and judge (:func:`studies.bench.encoder_slip.mixed_tree`).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ONSETS_S = [k / 7.0 for k in range(70, 100, 2)]
ENDS = [(at, round(0.6 + 0.1 * i, 1)) for at in (10.0, 12.0) for i in range(10)]

_RUN = """
import json, sys
import numpy as np
from studies.bench.runtime_line import stream_of
from studies.line import LineConfig, run_line, summary, truth_of
from studies.stream import StreamConfig, simulate_stream
out = []
for at, dur in json.loads(sys.argv[1]):
    sim = simulate_stream(StreamConfig(lumps=120, slip_at_s=at, slip_for_s=dur, slip_under=1.0))
    stream, truth = stream_of(sim), truth_of(sim)
    res = run_line(sim["cal"], stream, truth, LineConfig())
    s = summary(res, truth, stream)
    out.append([s["success"], s["dispatched"], s["miss"], float(max(res.errors_mm or [0.0]))])
print(json.dumps(out))
"""


def run_group(cases, root: Path) -> dict:
    """Picks ok / made, misses, runs with a miss, the error max over ``cases`` ((at, for))."""
    env = {**os.environ, "PYTHONPATH": str(root), "OPENBLAS_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", _RUN, json.dumps(cases)], capture_output=True,
                          text=True, timeout=1800, env=env, cwd=str(root), check=True)
    rows = json.loads(done.stdout.strip().splitlines()[-1])
    return {"ok": sum(r[0] for r in rows), "picks": sum(r[1] for r in rows),
            "miss": sum(r[2] for r in rows), "runs_missing": sum(r[2] > 0 for r in rows),
            "runs": len(rows), "err_max": round(max(r[3] for r in rows), 1)}


def main(argv=None) -> int:
    from studies.bench.encoder_slip import mixed_tree
    ap = argparse.ArgumentParser(prog="python -m studies.bench.slip_onsets",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--tree", type=Path, default=None, help="another checkout's runtime")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as scratch:
        root = mixed_tree(args.tree, Path(scratch))
        for name, cases in (("onsets", [(at, 1.0) for at in ONSETS_S]), ("ends", ENDS)):
            r = run_group(cases, root)
            print(f"{name:7s} {r['runs']} runs: ok {r['ok']}/{r['picks']}, {r['miss']} misses in "
                  f"{r['runs_missing']} runs, pick error max {r['err_max']} mm", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

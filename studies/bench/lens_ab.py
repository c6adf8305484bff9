"""The runtime's frame of another revision (A) against this tree's (B), with a distorted lens,
interleaved frame by frame in one process: per-frame time and identical results.

    python -m studies.bench.lens_ab [--base main] [--passes 3] [--lenses pinhole k1k2 rational]
                                    [--streams dense stream] [--backend c|numpy] [--clock wall|cpu]

A is ``--base``'s ``calib``, ``kinematics`` and ``runtime`` packages (imported as ``_base_…``,
:mod:`studies.bench.base_tree`; its calibration read through its own ``calib.calfile`` from
this tree's ``to_dict``), B is this tree's. The frames are those of
:func:`studies.bench.miss_retest.lens_stream` (the dense lattice of 60 detections, the default simulated
stream; lenses :data:`studies.bench.miss_retest.LENSES`, the streams drawn through them).
Within a pass, each frame goes through A and B in alternating order (wall clock,
``time.perf_counter``; ``--clock cpu``: the process's CPU time, steadier on a loaded machine),
so a change in the machine's load affects both alike; the first 50 frames are dropped; per pass
the median and p90, the least over passes reported.

Results must agree: the same track per detection and the same confirmations every frame, the
same lumps retired, their belt positions within :data:`POSITION_TOLERANCE_MM`. Exit 0 when
they do, 3 when not (named).
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import logging  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from studies.bench.base_tree import import_base  # noqa: E402

POSITION_TOLERANCE_MM = 1e-10      # ≈ 1e-13 relative at the belt's ≈ 1,000 mm
PACKAGES = ("calib", "kinematics", "runtime")


def _retired(res):
    r = res.retired
    if not len(r):
        return np.empty(0, dtype=np.int64), np.empty((0, 2))
    return np.asarray(r.ids), np.column_stack([r.x, r.y])


def ab_pass(sorters, frames, clock=time.perf_counter):
    """Per-frame seconds (A, B) and what differs (list of text; empty when none), the largest
    position difference (mm)."""
    times = ([], [])
    problems, worst = [], 0.0
    for k, (e, u, v, r, h, c) in enumerate(frames):
        out = [None, None]
        for i in ((0, 1) if k % 2 else (1, 0)):
            t0 = clock()
            out[i] = sorters[i].frame(e, u, v, r, h, c, t_s=k / 7.0)
            times[i].append(clock() - t0)
        a, b = out
        (ia, xa), (ib, xb) = _retired(a), _retired(b)
        if (not np.array_equal(a.det_track, b.det_track) or list(a.confirmed) != list(b.confirmed)
                or not np.array_equal(ia, ib)):
            problems.append(f"frame {k}: tracks, confirmations or retired lumps differ")
        elif len(xa):
            worst = max(worst, float(np.max(np.abs(xa - xb))))
    if worst > POSITION_TOLERANCE_MM:
        problems.append(f"retired positions differ by up to {worst:.3g} mm")
    return np.array(times[0][50:]), np.array(times[1][50:]), problems, worst


def main(argv=None) -> int:
    from studies.bench.miss_retest import LENSES, STREAMS, lens_stream
    ap = argparse.ArgumentParser(prog="python -m studies.bench.lens_ab",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", default="main", help="revision A (default main)")
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--lenses", nargs="+", choices=sorted(LENSES), default=["pinhole", "k1k2", "rational"])
    ap.add_argument("--streams", nargs="+", choices=STREAMS, default=list(STREAMS))
    ap.add_argument("--backend", choices=["c", "numpy"], default="c", help="the tracker's")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    args = ap.parse_args(argv)
    logging.disable(logging.WARNING)
    base_calfile, base_pipeline = import_base(args.base, PACKAGES, ["calib.calfile", "runtime.pipeline"])
    from runtime.pipeline import Sorter
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    print(f"A = {args.base}, B = this tree; tracker {args.backend}, {args.clock} clock; "
          f"load {os.getloadavg()[0]:.2f}")
    status = 0
    for lens in args.lenses:
        for stream in args.streams:
            cal, frames = lens_stream(lens, stream)
            base_cal = base_calfile.calibration_from_dict(cal.to_dict())
            stats, worst = [], 0.0
            for _ in range(args.passes):
                sorters = (base_pipeline.Sorter(base_cal, pick_classes=[1], backend=args.backend),
                           Sorter(cal, pick_classes=[1], backend=args.backend))
                ta, tb, problems, w = ab_pass(sorters, frames, clock)
                worst = max(worst, w)
                stats.append([1e3 * f(t) for t in (ta, tb)
                              for f in (np.median, lambda x: np.percentile(x, 90))])
                if problems:
                    status = 3
                    print(f"{lens} {stream}: " + "; ".join(problems[:5]))
            best = np.min(stats, axis=0)
            print(f"{lens:8} {stream:6} median / p90 ms: A {best[0]:.3f} / {best[1]:.3f}, "
                  f"B {best[2]:.3f} / {best[3]:.3f} (B/A median {best[2] / best[0]:.2f}); "
                  f"positions within {worst:.1g} mm; load {os.getloadavg()[0]:.2f}", flush=True)
    return status


if __name__ == "__main__":
    raise SystemExit(main())

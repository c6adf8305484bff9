"""Per-frame cost of the tracker's exact miss re-test (``BeltTracker(in_view=...)``, round 9).

The same frames go through two sorters of this tree, interleaved frame by frame in one process:
A with the re-test off (``tracker.in_view = None``: the footprint's outer extent alone decides a
miss, as before), B as shipped. Streams of :func:`studies.bench.runtime.frame_bench` (the dense
lattice, the default simulated stream); per backend, the least over passes of each pass's
median, mean and p90 frame (the first 50 frames dropped), and the misses B undid.
``--lens`` puts a distorted lens (:data:`LENSES`) on the virtual cell's camera, the streams
drawn through it.

    python -m studies.bench.miss_retest [--passes 5] [--lens pinhole|k1k2|rational]
"""
from __future__ import annotations

import argparse
import logging
import os
import time

import numpy as np

# (dist, valid_radius_px) of lenses on the virtual cell's 2592×2048 camera (f = 3333 px, corner
# radius 1652 px): both ≈ 7 % barrel at the corner, as a real 16 mm industrial lens
LENSES = {"pinhole": ([0.0, 0.0, 0.0, 0.0, 0.0], None),
          "k1k2": ([-0.3, 0.1, 4e-4, -3e-4, 0.0], None),
          "rational": ([0.8, -0.2, 4e-4, -3e-4, 0.01, 1.1, 0.05, 0.0], 1600.0)}


def with_lens(cal, lens: str):
    """The calibration with its camera's lens replaced by ``LENSES[lens]``."""
    import dataclasses

    from kinematics.camera import Camera
    dist, radius = LENSES[lens]
    cam = cal.camera
    return dataclasses.replace(cal, camera=Camera(cam.K, np.array(dist), cam.image_size,
                                                  valid_radius_px=radius))


STREAMS = ("dense", "stream")


def lens_stream(lens: str, stream: str):
    """(calibration, frames) drawn through ``LENSES[lens]``: ``dense``, the lattice of
    :func:`studies.bench.runtime.lattice_stream` (60 detections a frame), or ``stream``, the
    default simulated stream (400 lumps, seed 3)."""
    from studies.bench.runtime import lattice_stream
    from studies.stream import StreamConfig, frame_inputs, simulate_stream, truth_calibration
    if stream == "dense":
        cal = with_lens(truth_calibration(0), lens)
        return cal, lattice_stream(cal, 600)
    sim = simulate_stream(StreamConfig(lumps=400, seed=3), with_lens(truth_calibration(3), lens))
    return sim["cal"], [f for f, _ in frame_inputs(sim)]


def _pass(cal, frames, backend):
    from runtime.pipeline import Sorter
    a, b = (Sorter(cal, pick_classes=[1], backend=backend) for _ in range(2))
    a.tracker.in_view = None
    ta, tb = [], []
    for k, (e, u, v, r, h, c) in enumerate(frames):
        for s, t in ((a, ta), (b, tb)) if k % 2 else ((b, tb), (a, ta)):
            t0 = time.perf_counter()
            s.frame(e, u, v, r, h, c, t_s=k / 7.0)
            t.append(time.perf_counter() - t0)
    return np.array(ta[50:]), np.array(tb[50:]), b.tracker.stats["out_of_view"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m studies.bench.miss_retest",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--passes", type=int, default=5)
    ap.add_argument("--lens", choices=sorted(LENSES), default="pinhole")
    args = ap.parse_args(argv)
    logging.disable(logging.WARNING)
    from runtime import native
    streams = {name: lens_stream(args.lens, name) for name in STREAMS}
    backends = ("c", "numpy") if native.load() is not None else ("numpy",)
    print(f"lens {args.lens}: dist {LENSES[args.lens][0]}, valid radius {LENSES[args.lens][1]}; "
          f"load {os.getloadavg()[0]:.2f}")
    for name, (c, frames) in streams.items():
        for backend in backends:
            runs = [_pass(c, frames, backend) for _ in range(args.passes)]
            stat = {label: [1e3 * min(f(r[i]) for r in runs) for f in
                            (np.median, np.mean, lambda x: np.percentile(x, 90))]
                    for i, label in ((0, "A"), (1, "B"))}
            print(f"{name:6} [{backend:5}] median / mean / p90 ms: re-test off "
                  "{:.3f} / {:.3f} / {:.3f}, on {:.3f} / {:.3f} / {:.3f}; misses undone {}".format(
                      *stat["A"], *stat["B"], runs[0][2]))
    print(f"load {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Where the lump detector's CPU time goes on its slowest frames: the time of each stage
(inclusive of the stages it calls), the least of ``--runs`` runs of each frame.

    python -m studies.bench.lumps_stages [--frames 40 --seed0 300 --slowest 10 --runs 3
                                          --conditions uneven,dark]

Frames and learned backgrounds are those of ``python -m studies.bench.perception belt`` (the
same seeds, 10 % touching; the background updated by every frame in order). Each frame is
detected once to find the ``--slowest`` per condition; those are then detected ``--runs``
times more, each from the background it had, with a CPU timer around every stage of
:data:`STAGES` (patched where the detector looks the name up, restored afterwards). Per stage:
CPU ms per frame (the least over the runs, frame by frame), calls per frame and its share of
the frame's least time. One thread (``cv2.setNumThreads(1)``, ``OPENBLAS_NUM_THREADS=1``).
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import copy  # noqa: E402
import importlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402

import numpy as np  # noqa: E402

# (depth in the call tree, module of perception.lumps that defines it, function); the
# background's update is a method of perception.background.BeltBackground
STAGES = (
    (0, "coarse", "segment_coarse"),
    (0, "refine", "refine_group"),
    (1, "coarse", "local_belt"),
    (1, "coarse", "split_region"),
    (1, "refine", "part_levels"),
    (1, "masks", "close_within"),
    (1, "veins", "vein_patches"),
    (1, "masks", "fill_holes"),
    (1, "veins", "with_outline_veins"),
    (1, "refine", "split_into_lumps"),
    (2, "pairs", "cut_at_neck"),
    (3, "pairs", "contact_path"),
    (2, "veins", "part_veins"),
    (2, "pairs", "join_pieces"),
    (2, "bands", "with_part_outline_veins"),
    (3, "bands", "kept_band_pixels"),
    (2, "refine", "fill_part_holes"),
    (0, "measure", "measure_parts"),
    (0, "membership", "weigh_edges"),
    (0, "background", "BeltBackground.update"),
)
_MODULES = ("detector", "refine", "pairs", "bands", "veins", "coarse", "masks", "measure",
            "membership")


@contextlib.contextmanager
def stage_timers(totals: dict, counts: dict):
    """Every stage of :data:`STAGES` timed (CPU) while the context lasts: its seconds added to
    ``totals[name]`` and its calls to ``counts[name]``; the detector's own functions are back
    in place afterwards. A name is replaced in every detector module that holds it."""
    from perception.background import BeltBackground
    modules = [importlib.import_module(f"perception.lumps.{m}") for m in _MODULES]
    undo = []

    def timed(fn, name):
        def wrapper(*args, **kwargs):
            c0 = time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                totals[name] += time.process_time() - c0
                counts[name] += 1
        return wrapper

    try:
        for _, home, name in STAGES:
            if home == "background":
                method = name.split(".")[1]
                original = getattr(BeltBackground, method)
                undo.append((BeltBackground, method, original))
                setattr(BeltBackground, method, timed(original, name))
                continue
            original = getattr(importlib.import_module(f"perception.lumps.{home}"), name)
            wrapper = timed(original, name)
            for module in modules:
                if getattr(module, name, None) is original:
                    undo.append((module, name, original))
                    setattr(module, name, wrapper)
        yield
    finally:
        for owner, name, original in reversed(undo):
            setattr(owner, name, original)


def stage_times(frames: list, runs: int = 3) -> dict:
    """Per stage (and ``"frame"``, the whole detection) the CPU seconds per frame and calls
    per frame over ``frames`` [(image, background before it or None)], the least of ``runs``
    detections of each frame (each from a copy of its background). Returns {name: (seconds,
    calls)}."""
    from perception.lumps.detector import detect_lumps
    names = ["frame"] + [name for _, _, name in STAGES]
    least = dict.fromkeys(names, 0.0)
    calls = dict.fromkeys(names, 0.0)
    for image, background in frames:
        best = None
        for _ in range(runs):
            totals, counts = defaultdict(float), defaultdict(int)
            model = copy.deepcopy(background)
            with stage_timers(totals, counts):
                c0 = time.process_time()
                detect_lumps(image, background=model)
                totals["frame"] = time.process_time() - c0
            counts["frame"] = 1
            best = ({n: totals[n] for n in names} if best is None
                    else {n: min(best[n], totals[n]) for n in names})
        for n in names:
            least[n] += best[n] / len(frames)
            calls[n] += counts[n] / len(frames)
    return {n: (least[n], calls[n]) for n in names}


def slowest_frames(name: str, frames: int, seed0: int, slowest: int) -> tuple[list, list]:
    """The ``slowest`` frames of one condition (seeds ``seed0`` on, one CPU-timed detection
    each, the background updated in order as in the benchmark): ([(image, background before
    it)], [(ms, seed)] of all frames, slowest first)."""
    from perception.lumps.detector import detect_lumps
    from perception.render import conditions, render_belt_frame
    from studies.bench.perception import LUMPS_PER_FRAME, TOUCHING_FRACTION, belt_model
    model, look = belt_model(name), conditions(name)
    kept, times = [], []
    for seed in range(seed0, seed0 + frames):
        image = render_belt_frame(seed, LUMPS_PER_FRAME, appearance=look,
                                  touching_fraction=TOUCHING_FRACTION).image
        before = copy.deepcopy(model)
        c0 = time.process_time()
        detect_lumps(image, background=model)
        ms = (time.process_time() - c0) * 1e3
        times.append((ms, seed))
        kept.append((ms, seed, image, before))
        kept = sorted(kept, key=lambda k: -k[0])[:slowest]
    return [(image, before) for _, _, image, before in kept], sorted(times, reverse=True)


def main(argv=None) -> int:
    from studies.bench.lumps_ab import add_frame_options
    p = argparse.ArgumentParser(prog="python -m studies.bench.lumps_stages", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_frame_options(p, 40, 300, 3, "uneven,dark", "timed runs of each profiled frame")
    p.add_argument("--slowest", type=int, default=10, help="frames profiled per condition (10)")
    a = p.parse_args(argv)
    import cv2
    cv2.setNumThreads(1)
    print(f"load average {os.getloadavg()[0]:.2f} at start")
    for name in a.conditions.split(","):
        frames, times = slowest_frames(name, a.frames, a.seed0, a.slowest)
        ms = np.array([t for t, _ in times])
        print(f"{name}: seeds {a.seed0}…{a.seed0 + a.frames - 1}, one run each: CPU median "
              f"{np.median(ms):.1f}, p90 {np.percentile(ms, 90):.1f} ms; the {len(frames)} "
              f"slowest: {', '.join(str(s) for _, s in times[:len(frames)])}")
        result = stage_times(frames, a.runs)
        frame = result["frame"][0]
        print(f"  {'frame':34s} {1e3 * frame:6.2f} ms  (least of {a.runs} runs per frame)")
        for depth, _, stage in STAGES:
            seconds, calls = result[stage]
            print(f"  {'  ' * depth + stage:34s} {1e3 * seconds:6.2f} ms  {calls:5.1f} calls  "
                  f"{100 * seconds / frame:5.1f} %")
        sys.stdout.flush()
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())

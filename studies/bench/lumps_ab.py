"""The lump detector of another revision (A) against this tree's (B), interleaved on the same
frames in one process: identical results, and CPU time per frame under the same load.

    python -m studies.bench.lumps_ab [--base main --frames 20 --seed0 0 --runs 2 --conditions ...]

A is the detector of ``--base``: that revision's whole ``perception`` package (``git archive``
into a temporary folder, imported as ``_base_perception``; the single ``perception/lumps.py``
of older revisions and the ``perception/lumps/`` package alike), B is the tree's own. Frames
and learned backgrounds are those of ``python -m studies.bench.perception belt`` (the same
seeds, ``--seed0`` on; 10 % touching); A and B each keep their own copy of the background,
updated by every frame as in the benchmark. Per frame, A and B run ``--runs`` times each in
alternating order (CPU time, one thread), so a change in the machine's load affects both alike;
B's least time over A's per frame (:func:`paired_ratios`) is the finer figure for small changes.

Results must be identical: the same lumps with the same area, radius, border flag, box,
outline and features, centroids within 1e-9 px, and the same background after every frame.
Exit 0 when they are, 3 when any differs (named, frame by frame).
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from studies.bench.base_tree import PREFIX, import_base  # noqa: E402

CENTROID_TOLERANCE_PX = 1e-9
BASE_PACKAGE = PREFIX + "perception"


def base_detector(rev: str):
    """(lumps module, background module) of revision ``rev``: its ``perception`` package
    (the single ``perception/lumps.py`` of older revisions and the package alike) imported as
    ``_base_perception`` (:func:`studies.bench.base_tree.import_base`)."""
    return tuple(import_base(rev, ["perception"], ["perception.lumps", "perception.background"]))


def as_base_model(model, base_background):
    """A copy of a learned background as revision A's class (same figures)."""
    return base_background.BeltBackground(model.scale, model.mean.copy(), model.var.copy(),
                                          model.weight.copy(), model.rate, model.frames)


def differences(a: list, b: list) -> tuple[list[str], float]:
    """What differs between two detections (empty if identical) and the largest centroid
    difference, px."""
    if len(a) != len(b):
        return [f"{len(a)} lumps against {len(b)}"], float("nan")
    out, worst = [], 0.0
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        worst = max(worst, abs(x.u - y.u), abs(x.v - y.v))
        for name in ("area_px", "radius_px", "border", "bbox", "cls"):
            if getattr(x, name) != getattr(y, name):
                out.append(f"lump {i}: {name} {getattr(x, name)} against {getattr(y, name)}")
        if not np.array_equal(x.contour, y.contour):
            out.append(f"lump {i}: outline")
        if not np.array_equal(x.features, y.features):
            out.append(f"lump {i}: features differ by {np.abs(x.features - y.features).max()}")
    if worst > CENTROID_TOLERANCE_PX:
        out.append(f"centroids differ by {worst:.3g} px")
    return out, worst


def same_model(a, b) -> bool:
    return all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("mean", "var", "weight"))


def timed(detect, image, model) -> tuple[float, list, object]:
    """(CPU ms, lumps, the model after the frame) of one detection on a copy of ``model``."""
    model = copy.deepcopy(model)
    c0 = time.process_time()
    lumps = detect(image, background=model)
    return (time.process_time() - c0) * 1e3, lumps, model


def run_condition(name: str, frames: int, runs: int, base, seed0: int = 0) -> dict:
    """A/B on ``frames`` frames (seeds ``seed0`` on) of one set of conditions: per-frame CPU
    times and checks."""
    from perception.lumps import detect_lumps
    from perception.render import conditions, render_belt_frame
    from studies.bench.perception import LUMPS_PER_FRAME, TOUCHING_FRACTION, belt_model
    base_lumps, base_background = base
    model_b = belt_model(name)
    model_a = as_base_model(model_b, base_background)
    times = {"A": [], "B": []}
    least = {"A": [], "B": []}
    problems, worst = [], 0.0
    look = conditions(name)
    for seed in range(seed0, seed0 + frames):
        image = render_belt_frame(seed, LUMPS_PER_FRAME, appearance=look,
                                  touching_fraction=TOUCHING_FRACTION).image
        got = {}
        for r in range(runs):
            for side in (("A", "B") if (seed + r) % 2 == 0 else ("B", "A")):
                detect, model = ((base_lumps.detect_lumps, model_a) if side == "A"
                                 else (detect_lumps, model_b))
                ms, lumps, after = timed(detect, image, model)
                times[side].append(ms)
                got[side] = (min(ms, got[side][0]) if side in got else ms, lumps, after)
        for side in ("A", "B"):
            least[side].append(got[side][0])
        diff, w = differences(got["A"][1], got["B"][1])
        worst = worst if np.isnan(w) else max(worst, w)
        if not same_model(got["A"][2], got["B"][2]):
            diff.append("background after the frame")
        problems += [f"{name} frame {seed}: {d}" for d in diff]
        model_a, model_b = got["A"][2], got["B"][2]
    return {"times": times, "least": least, "problems": problems, "worst_px": worst}


def _figures(values: list[float]) -> str:
    return f"median {np.median(values):.1f}, p90 {np.percentile(values, 90):.1f}"


def paired_ratios(least_a: list[float], least_b: list[float], slowest: int = 10
                  ) -> tuple[float, float]:
    """B's least time over A's, frame by frame: (the median ratio over all frames, over the
    ``slowest`` frames by A's time). Paired per frame, the frames' own spread cancels: a
    change a few per cent in size shows here while the medians and p90s of the two sides
    still move by more than that between runs."""
    a, b = np.asarray(least_a, float), np.asarray(least_b, float)
    ratio = b / a
    slow = np.argsort(-a)[:slowest]
    return float(np.median(ratio)), float(np.median(ratio[slow]))


def add_frame_options(p: argparse.ArgumentParser, frames: int, seed0: int, runs: int,
                      conditions: str, runs_help: str) -> None:
    """The frame options of the detector's timing benchmarks (this one and
    :mod:`studies.bench.lumps_stages`): ``--frames``, ``--seed0``, ``--runs``, ``--conditions``
    with the given defaults."""
    p.add_argument("--frames", type=int, default=frames, help=f"frames per condition ({frames})")
    p.add_argument("--seed0", type=int, default=seed0, help=f"first frame's seed ({seed0})")
    p.add_argument("--runs", type=int, default=runs, help=f"{runs_help} ({runs})")
    p.add_argument("--conditions", default=conditions,
                   help=f"comma-separated renderer conditions ({conditions})")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m studies.bench.lumps_ab", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", default="main", help="git revision of A (main)")
    add_frame_options(p, 20, 0, 2, "default,uneven,dark", "runs of A and of B per frame")
    a = p.parse_args(argv)
    import cv2
    cv2.setNumThreads(1)
    base = base_detector(a.base)
    problems = []
    print(f"A = {a.base}, B = this tree, seeds {a.seed0}…{a.seed0 + a.frames - 1}; "
          f"load average {os.getloadavg()[0]:.2f} at start")
    for name in a.conditions.split(","):
        r = run_condition(name, a.frames, a.runs, base, a.seed0)
        problems += r["problems"]
        for side in ("A", "B"):
            print(f"{name} {side}: CPU ms, all runs {_figures(r['times'][side])}; "
                  f"least per frame {_figures(r['least'][side])}")
        every, slow = paired_ratios(r["least"]["A"], r["least"]["B"])
        print(f"{name}: least per frame B / A, median over the frames {every:.3f}, over the "
              f"10 slowest by A {slow:.3f}")
        print(f"{name}: worst centroid difference {r['worst_px']:.3g} px, "
              f"{len(r['problems'])} differences")
        sys.stdout.flush()
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    for line in problems:
        print("DIFFERENT:", line)
    return 3 if problems else 0


if __name__ == "__main__":
    sys.exit(main())

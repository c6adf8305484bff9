"""The two-camera test of ``sortcal intrinsics`` (:mod:`perception.intrinsics_mixed`) on real
and simulated sets (docs/benchmarks.md, issue 13 round 8).

    python -m studies.bench.intrinsics_mixed [--rendered]

Per set: the best split's largest difference of fx, fy, cx, cy in combined σ, the ratio of the
joint RMS to the groups' pooled RMS, whether it is flagged (both above the thresholds), whether
the groups are the true cameras, and the CPU seconds of the test. Sets: OpenCV's 13 left and 13
right chessboard photos (tests/data/chessboard), each one camera, and the two mixed; two
simulated cameras (MILD and MILD with f × 1.03 / 1.1 / 1.3, 8 + 8 views) as projected board
points with 0.05 px (the tests) and 0.11 px per axis (0.16 px RMS, as the real photos' fits)
of noise, and one camera (16 views); ``--rendered``: the same two cameras through rendered
images (about 1 min).
"""
from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from kinematics.camera import Camera
from perception.boards import Board
from perception.intrinsics import REFERENCE_MODEL, Views, fit_model, leave_one_view_out
from perception.intrinsics_mixed import SPLIT_RMS_RATIO, SPLIT_SIGMA, two_camera_split
from studies.bench.intrinsics import BOARDS, MILD, projected_views, synthetic_views

DATA = Path(__file__).resolve().parents[2] / "tests" / "data" / "chessboard"
SCALES = (1.03, 1.1, 1.3)


def joined(a: Views, b: Views) -> Views:
    return Views(a.pixels + b.pixels, a.board_mm + b.board_mm, a.names + b.names, a.image_size)


def real_sets() -> dict:
    import cv2
    from perception.intrinsics import detect_views
    board = Board("chessboard", (10, 7), 25.0)
    sides = {side: detect_views(board, [(p.name, cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
                                        for p in sorted(DATA.glob(f"{side}[0-9]*.jpg"))])
             for side in ("left", "right")}
    return {"real left (one camera)": sides["left"], "real right (one camera)": sides["right"],
            "real left + right": joined(sides["left"], sides["right"])}


def _named(views: Views, prefix: str) -> Views:
    return Views(views.pixels, views.board_mm, [f"{prefix}{n}" for n in views.names],
                 views.image_size)


def simulated_sets(noise_px: float) -> dict:
    sets = {f"projected one camera, {noise_px} px":
            projected_views(BOARDS["chessboard"], MILD, 16, seed=1, noise_px=noise_px)}
    a = _named(projected_views(BOARDS["chessboard"], MILD, 8, seed=1, noise_px=noise_px), "A")
    for s in SCALES:
        b = projected_views(BOARDS["chessboard"], scaled(s), 8, seed=11, noise_px=noise_px)
        sets[f"projected f × {s}, {noise_px} px"] = joined(a, _named(b, "B"))
    return sets


def rendered_sets() -> dict:
    a = _named(synthetic_views(BOARDS["chessboard"], MILD, n_views=8, seed=1)[0], "A")
    return {f"rendered f × {s}": joined(a, _named(synthetic_views(
        BOARDS["chessboard"], scaled(s), n_views=8, seed=11)[0], "B")) for s in SCALES}


def scaled(s: float) -> Camera:
    return Camera(MILD.K * np.array([[s, 1, 1], [1, s, 1], [1, 1, 1]]), MILD.dist, MILD.image_size)


def true_split(views: Views) -> list[set] | None:
    """The true cameras' view indices (by name: A*/B* or left*/right*), None for one camera."""
    for a, b in (("A", "B"), ("left", "right")):
        ga = {i for i, n in enumerate(views.names) if n.startswith(a)}
        gb = {i for i, n in enumerate(views.names) if n.startswith(b)}
        if ga and gb:
            return [ga, gb]
    return None


def row(name: str, views: Views) -> str:
    t = time.process_time()
    fit = fit_model(views, REFERENCE_MODEL)        # as calibrate_views' outlier check makes it
    leave_one_view_out(views, fit)
    spent_fit = time.process_time() - t
    t = time.process_time()
    split = two_camera_split(views, fit)
    spent = time.process_time() - t
    truth = true_split(views)
    exact = "" if truth is None else \
        ("yes" if sorted(map(set, split.groups), key=min) == sorted(truth, key=min) else "no")
    worst = ("fx", "fy", "cx", "cy")[int(np.argmax(split.z))]
    return (f"| {name} | {len(views)} | {np.max(split.z):.1f} ({worst}) | {split.rms_ratio:.2f} "
            f"| {'yes' if split.two_cameras else 'no'} | {exact} | {spent:.2f} "
            f"(joint fit + LOVO {spent_fit:.2f}) |")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rendered", action="store_true", help="also rendered images (about 1 min)")
    args = ap.parse_args(argv)
    logging.disable(logging.WARNING)
    sets = {**real_sets(), **simulated_sets(0.05), **simulated_sets(0.11)}
    if args.rendered:
        sets.update(rendered_sets())
    print(f"flagged: > {SPLIT_SIGMA:g} σ and RMS ratio > {SPLIT_RMS_RATIO:g}\n")
    print("| set | views | max σ apart | RMS ratio | flagged | groups = cameras | CPU s |")
    print("|---|---|---|---|---|---|---|")
    for name, views in sets.items():
        print(row(name, views), flush=True)


if __name__ == "__main__":
    main()

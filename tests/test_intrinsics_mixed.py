"""Photos of two cameras in one `sortcal intrinsics` run are named as such (views A… against
B…), on rendered cameras whose f differs by 10 % and 30 % and on OpenCV's real left and right
stereo photos mixed; one camera's real sets (left, right) and rendered views are not."""
from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from kinematics.camera import Camera
from perception.boards import Board
from perception.intrinsics import Views, calibrate_views, detect_views
from studies.bench.intrinsics import BOARDS, MILD, synthetic_views

DATA = Path(__file__).parent / "data" / "chessboard"
BOARD = Board("chessboard", (10, 7), 25.0)


def _two_camera_warnings(report) -> list[str]:
    return [w for w in report.warnings if "two cameras" in w]


def _mixed(scale: float, board: str = "chessboard", n_a: int = 8, n_b: int = 8) -> Views:
    """Rendered views of MILD and of MILD with f × ``scale`` (same image size), named A*, B*."""
    other = Camera(MILD.K * np.array([[scale, 1, 1], [1, scale, 1], [1, 1, 1]]), MILD.dist,
                   MILD.image_size)
    va, _ = synthetic_views(BOARDS[board], MILD, n_views=n_a, seed=1)
    vb, _ = synthetic_views(BOARDS[board], other, n_views=n_b, seed=11)
    names = [f"A{i}" for i in range(len(va))] + [f"B{i}" for i in range(len(vb))]
    return Views(va.pixels + vb.pixels, va.board_mm + vb.board_mm, names, MILD.image_size)


@pytest.fixture(scope="module")
def real_sets():
    logging.disable(logging.WARNING)
    try:
        return {side: detect_views(BOARD, [(str(p), cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
                                           for p in sorted(DATA.glob(f"{side}[0-9]*.jpg"))])
                for side in ("left", "right")}
    finally:
        logging.disable(logging.NOTSET)


def _groups_named(views: Views) -> str:
    a = ", ".join(n for n in views.names if n.startswith("A"))
    b = ", ".join(n for n in views.names if n.startswith("B"))
    return f"(views {a} against {b})"


@pytest.mark.parametrize("scale", [1.1, 1.3])
def test_rendered_two_cameras_are_named_with_their_views(scale):
    views = _mixed(scale)
    assert sum(n.startswith("B") for n in views.names) >= 6     # the board found in most views
    found = _two_camera_warnings(calibrate_views(views, candidates=("k1k2", "k3")))
    assert len(found) == 1 and _groups_named(views) in found[0], found


def test_rendered_two_cameras_few_views_of_one():
    """Three views of the second camera among nine: the views refused as outliers are its."""
    views = _mixed(1.1, "circles", n_a=9, n_b=4)
    assert sum(n.startswith("B") for n in views.names) == 3
    found = _two_camera_warnings(calibrate_views(views, candidates=("k1k2", "k3")))
    assert len(found) == 1 and _groups_named(views) in found[0], found


def test_rendered_one_camera_is_not_two():
    views, _ = synthetic_views(BOARDS["chessboard"], MILD, n_views=16, seed=1)
    assert not _two_camera_warnings(calibrate_views(views, candidates=("k1k2", "k3")))


@pytest.mark.parametrize("side", ["left", "right"])
def test_one_real_camera_is_not_two(real_sets, side):
    report = calibrate_views(real_sets[side], candidates=("k3",))
    assert len(report.views) == 13
    assert not _two_camera_warnings(report), report.warnings


def test_real_left_and_right_cameras_mixed_are_split(real_sets):
    """Two real cameras of one model (f 0.8 % apart, principal points 15 px apart)."""
    left, right = real_sets["left"], real_sets["right"]
    views = Views(left.pixels + right.pixels, left.board_mm + right.board_mm,
                  left.names + right.names, left.image_size)
    found = _two_camera_warnings(calibrate_views(views, candidates=("k3",)))
    assert len(found) == 1
    names = [", ".join(Path(n).name for n in side.names) for side in (left, right)]
    assert f"(views {names[0]} against {names[1]})" in found[0]

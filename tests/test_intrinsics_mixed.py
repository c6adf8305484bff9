"""Photos of two cameras in one `sortcal intrinsics` run are named as such (views A… against
B…): OpenCV's real left and right stereo photos mixed, and simulated views of two cameras
whose f differs by 10 % and 30 %; one camera's real sets (left, right) and simulated views
are not. The simulated views are projected board points with noise (no rendering: the test is
of what is done with the points; the real photos cover detection)."""
from __future__ import annotations

import numpy as np
import pytest

from kinematics.camera import Camera
from perception.intrinsics import Views, calibrate_views
from studies.bench.intrinsics import BOARDS, MILD, projected_views

NOISE_PX = 0.05         # per axis, about our corners' error on rendered views


def _two_camera_warnings(report) -> list[str]:
    return [w for w in report.warnings if "two cameras" in w]


def _joined(a: Views, b: Views, names=None) -> Views:
    return Views(a.pixels + b.pixels, a.board_mm + b.board_mm, names or a.names + b.names,
                 a.image_size)


def _mixed(scale: float, n_a: int = 8, n_b: int = 8) -> Views:
    """Views of MILD and of MILD with f × ``scale`` (same image size), named A*, B*."""
    other = Camera(MILD.K * np.array([[scale, 1, 1], [1, scale, 1], [1, 1, 1]]), MILD.dist,
                   MILD.image_size)
    va = projected_views(BOARDS["chessboard"], MILD, n_a, seed=1, noise_px=NOISE_PX)
    vb = projected_views(BOARDS["chessboard"], other, n_b, seed=11, noise_px=NOISE_PX)
    return _joined(va, vb, [f"A{i}" for i in range(len(va))] + [f"B{i}" for i in range(len(vb))])


def _groups_named(views: Views) -> str:
    a = ", ".join(n for n in views.names if n.startswith("A"))
    b = ", ".join(n for n in views.names if n.startswith("B"))
    return f"(views {a} against {b})"


@pytest.mark.parametrize("scale", [1.1, 1.3])
def test_simulated_two_cameras_are_named_with_their_views(scale):
    views = _mixed(scale)
    assert sum(n.startswith("B") for n in views.names) >= 6     # the board in view in most
    found = _two_camera_warnings(calibrate_views(views, candidates=("k3",)))
    assert len(found) == 1 and _groups_named(views) in found[0], found


def test_simulated_two_cameras_few_views_of_one():
    """Three views of the second camera among twelve, one of them refused as an outlier: the
    test runs on every view (on the views kept, 2 of the second camera's, it could not split)."""
    views = _mixed(1.1, n_a=9, n_b=3)
    assert sum(n.startswith("B") for n in views.names) == 3
    report = calibrate_views(views, candidates=("k3",))
    assert {r["image"] for r in report.refused_views} & {"B0", "B1", "B2"}
    found = _two_camera_warnings(report)
    assert len(found) == 1 and _groups_named(views) in found[0], found


def test_simulated_one_camera_is_not_two():
    views = projected_views(BOARDS["chessboard"], MILD, 16, seed=1, noise_px=NOISE_PX)
    assert len(views) == 16
    assert not _two_camera_warnings(calibrate_views(views, candidates=("k3",)))


@pytest.mark.parametrize("side", ["left", "right"])
def test_one_real_camera_is_not_two(real_chessboard_views, side):
    report = calibrate_views(real_chessboard_views[side], candidates=("k3",))
    assert len(report.views) == 13
    assert not _two_camera_warnings(report), report.warnings


def test_real_left_and_right_cameras_mixed_are_split(real_chessboard_views):
    """Two real cameras of one model (f 0.8 % apart, principal points 15 px apart)."""
    left, right = real_chessboard_views["left"], real_chessboard_views["right"]
    found = _two_camera_warnings(calibrate_views(_joined(left, right), candidates=("k3",)))
    assert len(found) == 1
    assert f"(views {', '.join(left.names)} against {', '.join(right.names)})" in found[0]

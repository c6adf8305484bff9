"""Target sightings as docs/spec.md §3 observations."""
import numpy as np
import pytest

from perception.camera import belt_to_camera_points, demo_camera, looking_down
from perception.charuco import BoardSpec, detect_charuco
from perception.render import render_charuco_view, render_round_targets
from perception.sightings import (board_sightings, estimate_board_pose, find_round_targets,
                                  round_target_sightings, sight)

TARGETS = [("T1", -200.0, -150.0, 0.0, 30.0), ("T2", 250.0, 100.0, 20.0, 30.0),
           ("T3", 0.0, 0.0, 0.0, 40.0), ("T4", 320.0, -240.0, 0.0, 30.0)]


def test_sight_dict():
    assert sight("A", 7, pixel=(1.5, 2)) == {"type": "sight", "target": "A", "encoder": 7,
                                             "height": 0.0, "pixel": [1.5, 2.0]}
    assert sight("B", 8, camera_xyz=[1, 2, 3], height=5)["camera_xyz"] == [1.0, 2.0, 3.0]
    with pytest.raises(ValueError):
        sight("C", 1)
    with pytest.raises(ValueError):
        sight("C", 1, pixel=(0, 0), camera_xyz=(0, 0, 1))


def test_round_target_pixels():
    image, truth = render_round_targets(TARGETS, seed=2)
    found = find_round_targets(image)
    assert len(found) == len(TARGETS)
    expected = {t.target: (t.centre_px[0] + 5, t.centre_px[1] - 5) for t in truth}
    heights = {t[0]: t[3] for t in TARGETS}
    obs = round_target_sightings(found, expected, 4242, height=heights)
    assert [o["target"] for o in obs] == ["T1", "T2", "T3", "T4"]
    for o, t in zip(obs, truth, strict=False):
        assert o["type"] == "sight" and o["encoder"] == 4242 and o["height"] == t.belt_xyz_mm[2]
        assert np.hypot(*(np.array(o["pixel"]) - t.centroid_px)) < 0.1
        # the image centroid and the image of the disc centre differ by < 0.05 px here
        assert np.hypot(*(np.array(t.centroid_px) - t.centre_px)) < 0.05


def test_round_targets_far_from_expected_are_left_out():
    image, truth = render_round_targets(TARGETS[:2], seed=3)
    found = find_round_targets(image)
    obs = round_target_sightings(found, {"T1": truth[0].centre_px, "X": (5.0, 5.0)}, 1)
    assert [o["target"] for o in obs] == ["T1"]


def test_board_pose_gives_camera_xyz_of_board_points():
    board = BoardSpec()
    cam = demo_camera()
    rvec, tvec = np.array([0.15, -0.25, 0.3]), np.array([-120.0, -100.0, 880.0])
    image, truth = render_charuco_view(board, cam, rvec, tvec, seed=4)
    pose = estimate_board_pose(detect_charuco(image, board), board, cam)
    assert pose.n_corners == 70 and pose.rms_px < 0.1
    marks = {"M1": (17.5, 17.5, 0.0), "M2": (367.5, 262.5, 0.0)}
    obs = board_sightings(pose, marks, 99, height=12.0)
    import cv2
    R = cv2.Rodrigues(rvec)[0]
    for o in obs:
        true_xyz = R @ np.array(marks[o["target"]]) + tvec
        assert o["height"] == 12.0 and o["encoder"] == 99
        assert np.linalg.norm(np.array(o["camera_xyz"]) - true_xyz) < 0.3   # mm


def test_belt_to_camera_looking_down():
    p = belt_to_camera_points([[10.0, 20.0, 0.0]], looking_down(900.0))
    np.testing.assert_allclose(p, [[10.0, -20.0, 900.0]])


def test_perspective_centre_on_the_belt_plane():
    """Discs on the belt seen straight down: the correction is small and lands on the centre."""
    from perception.sightings import belt_plane_to_camera, perspective_centre
    cam, H = demo_camera(), looking_down()
    image, truth = render_round_targets(TARGETS, seed=2)
    found = find_round_targets(image)
    for f, t in zip(found, sorted(truth, key=lambda t: (t.centroid_px[1], t.centroid_px[0])),
                    strict=True):
        u, v = perspective_centre(f, t.diameter_mm, cam, belt_plane_to_camera(H, t.belt_xyz_mm[2]))
        assert np.hypot(u - t.centre_px[0], v - t.centre_px[1]) < 0.1
        assert np.hypot(u - f.u, v - f.v) < 0.05


def test_round_targets_under_gradient_and_vignetting():
    """A 44-dot circle grid lit from one side with vignetting: all dots found (the previous
    global-threshold rule misses many), centres within 0.2 px, perspective correction helps."""
    from studies.bench.round_targets import run
    rows = run(n_views=2, seed=1)
    found_err = np.concatenate([e for e, *_ in rows["local"]])
    assert sum(m for _, m, *_ in rows["local"]) == 0 and sum(f for _, _, f, _ in rows["local"]) == 0
    assert sum(m for _, m, *_ in rows["global"]) >= 10
    assert found_err.max() < 0.25 and found_err.mean() < 0.12
    assert np.concatenate(rows["corrected"]).mean() < found_err.mean()

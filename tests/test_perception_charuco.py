"""ChArUco intrinsics on rendered views (a fast, half-resolution version of the benchmark)."""
import numpy as np
import pytest

from perception.camera import Camera, demo_camera
from perception.charuco import BoardSpec, calibrate_intrinsics, detect_charuco, make_detector
from perception.render import random_board_poses, render_charuco_view

BOARD = BoardSpec()
CAMERA = demo_camera().scaled(0.5)      # 1296×1024, fx ≈ 1666.7 px, same lens distortion


@pytest.fixture(scope="module")
def views():
    detector = make_detector(BOARD)
    out = []
    for i, (r, t) in enumerate(random_board_poses(8, BOARD, CAMERA, seed=3)):
        image, truth = render_charuco_view(BOARD, CAMERA, r, t, seed=i, px_per_mm=4.0)
        out.append((detect_charuco(image, BOARD, detector), truth))
    return out


def test_detected_corners_match_projected_truth(views):
    for det, truth in views:
        assert len(det.ids) >= 60
        projected = dict(zip(truth.corner_ids.tolist(), truth.corners_px, strict=False))
        err = np.array([det.corners_px[k] - projected[i] for k, i in enumerate(det.ids)])
        assert np.sqrt(np.mean(np.sum(err ** 2, axis=1))) < 0.1


def test_intrinsics_recover_focal_length(views):
    res = calibrate_intrinsics([d for d, _ in views], BOARD, CAMERA.image_size)
    K, K0 = res.camera.K, CAMERA.K
    assert abs(K[0, 0] / K0[0, 0] - 1) < 0.002        # issue goal: 0.2 %
    assert abs(K[1, 1] / K0[1, 1] - 1) < 0.002
    assert abs(K[0, 2] - K0[0, 2]) < 1.0 and abs(K[1, 2] - K0[1, 2]) < 1.0
    assert res.camera.dist[0] == pytest.approx(CAMERA.dist[0], abs=0.01)
    assert res.rms_px < 0.2
    # the stated uncertainty is consistent with the actual error (within 5 σ)
    assert abs(K[0, 0] - K0[0, 0]) < 5 * res.std["fx"] + 1e-9
    assert res.std["k3"] == 0.0                        # held fixed by default


def test_camera_block_follows_spec(views, tmp_path):
    res = calibrate_intrinsics([d for d, _ in views], BOARD, CAMERA.image_size)
    block = res.camera_block()
    assert np.asarray(block["K"]).shape == (3, 3) and len(block["dist"]) == 5
    assert block["image_size"] == [1296, 1024]
    assert block["views"] == 8 and block["reprojection_rms_px"] == pytest.approx(res.rms_px)
    assert set(block["std"]) == {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
    again = Camera.from_block(block)
    np.testing.assert_allclose(again.K, res.camera.K)
    import json
    res.write_camera_block(tmp_path / "cam.json")
    written = json.loads((tmp_path / "cam.json").read_text())["camera"]
    assert written["K"] == block["K"] and written["dist"] == block["dist"]


def test_too_few_views_is_an_error(views):
    with pytest.raises(ValueError):
        calibrate_intrinsics([d for d, _ in views[:2]], BOARD, CAMERA.image_size)


def test_blank_image_has_no_corners():
    det = detect_charuco(np.full((200, 300), 128, np.uint8), BOARD)
    assert det.corners_px.shape == (0, 2) and det.ids.shape == (0,)

"""The models are immutable (pinocchio's rule): an array a model derived data from cannot be
edited in place, and editing the caller's array does not reach the model (kinematics.frozen)."""
import dataclasses

import numpy as np
import pytest

from calib.calfile import Calibration
from calib.session import session_from_dict
from kinematics.camera import Camera
from kinematics.delta import DeltaGeometry
from tests.helpers import session_doc

K = [[2000.0, 0.5, 1296.0], [0.0, 2001.0, 1024.0], [0.0, 0.0, 1.0]]
DIST = [-0.2, 0.05, 0.001, -0.0005, 0.01]
POINTS = np.array([[100.0, -50.0, 900.0], [-300.0, 200.0, 950.0]])


def camera():
    return Camera(np.array(K), np.array(DIST), (2592, 2048),
                  covariance={"names": ["fx", "fy"], "matrix": [[1.0, 0.0], [0.0, 1.0]]})


@pytest.mark.parametrize("edit", [lambda c: c.K.__setitem__((0, 0), 2100.0),
                                  lambda c: c.dist.__setitem__(0, -0.1),
                                  lambda c: c.covariance["matrix"].__setitem__((0, 0), 4.0)])
def test_camera_arrays_cannot_be_edited_in_place(edit):
    cam = camera()
    with pytest.raises(ValueError, match="read-only"):
        edit(cam)


def test_camera_keeps_its_own_copy_of_the_callers_arrays():
    K_in, dist_in = np.array(K), np.array(DIST)
    cam = Camera(K_in, dist_in)
    before = cam.project(POINTS)
    K_in[0, 0], dist_in[0] = 2500.0, 0.0          # the caller's arrays, not the camera's
    assert cam.K[0, 0] == 2000.0 and cam.dist[0] == -0.2
    np.testing.assert_array_equal(cam.project(POINTS), before)
    # the cached lens (projection) and the arrays (normalisation) still agree
    x, y = cam.normalized(*cam.project(POINTS).T)
    np.testing.assert_allclose(np.column_stack([x, y]), POINTS[:, :2] / POINTS[:, 2:], atol=1e-12)


def test_a_changed_camera_is_a_new_camera():
    cam = camera()
    moved = cam.moved(["fx", "k1"], [10.0, 0.01])
    assert moved.K[0, 0] == 2010.0 and moved.dist[0] == pytest.approx(-0.19)
    assert not moved.K.flags.writeable and cam.K[0, 0] == 2000.0
    assert not cam.scaled(0.5).K.flags.writeable


@pytest.mark.parametrize("name", ["base_radius", "upper_arm", "forearm", "azimuth_deg",
                                  "joint_offset_deg", "tool"])
def test_delta_geometry_arrays_are_read_only_copies(name):
    arms = np.array([400.0, 400.0, 400.0])
    g = DeltaGeometry.nominal(upper_arm=arms)
    arms[0] = 410.0
    assert g.upper_arm[0] == 400.0
    with pytest.raises(ValueError, match="read-only"):
        getattr(g, name)[0] += 1.0


def test_session_arrays_and_blocks_are_frozen():
    s = session_from_dict(session_doc())
    groups = [s.touches_of(k).copy() for k in range(len(s.target_ids))]
    for array in (s.touches.target, s.touches.joints_deg, s.sightings.pixel, s.target_height_mm):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = array[-1]
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.touches = s.touches
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.touches.target = s.touches.target[::-1]
    for k, group in enumerate(groups):
        np.testing.assert_array_equal(s.touches_of(k), group)


def test_calibration_transforms_are_read_only_even_when_replaced():
    H = np.eye(4)
    cal = Calibration("joint", H, 0.05, DeltaGeometry.nominal(), camera_to_belt=np.eye(4))
    H[0, 3] = 5.0
    assert cal.belt_to_robot[0, 3] == 0.0
    for name in ("belt_to_robot", "camera_to_belt"):
        with pytest.raises(ValueError, match="read-only"):
            getattr(cal, name)[0, 3] += 1.0
    cal.camera_to_belt = np.eye(4) * 2       # a whole new transform: allowed, and read-only too
    assert not cal.camera_to_belt.flags.writeable


def test_cached_arrays_are_handed_out_read_only():
    """An lru_cache hands the same array to every caller: one caller's edit in place would be
    the next one's input (render.illumination_field said "do not modify"; now it cannot be)."""
    from perception.background import _poly_basis
    from perception.blur import _boxes_px, _models_by_box, _models_by_sigma
    from perception.lumps.bands import _gauss_1d, _spread_kernels
    from perception.render import _illumination, normalised_rays
    small = Camera(np.array(K) / 20 + np.diag([0, 0, 0.95]), np.array(DIST), (64, 48))
    for array in (_poly_basis(4, 5, 2), _gauss_1d(1.5), _spread_kernels(),
                  _illumination((6, 8), 0.2, 30.0, 0.1), *normalised_rays(small),
                  _boxes_px(1), _models_by_sigma(1, 2), _models_by_box(1, 0)):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 0.0

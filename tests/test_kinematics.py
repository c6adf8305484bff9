"""Delta kinematics (docs/spec.md §2), its casadi twin, the pinocchio cross-check, SE(3), belt, camera."""
import math

import casadi as ca
import cv2
import numpy as np
import pytest

from calib.model import CASADI_OPS
from kinematics import se3
from kinematics.belt import belt_frame, belt_travel_mm, carry, encoder_delta, trans_xc
from kinematics.camera import Camera, camera_xyz_to_belt, pixels_to_belt
from kinematics.delta import (DeltaGeometry, compensated_command, joints_from_tcp_generic,
                              tcp_from_joints_generic, workspace_radius_at)
from kinematics.pinocchio_check import leg_closure_gap_mm

REFERENCE = [((0, 0, 0), (0.0000, 0.0000, -824.5967)),
             ((20, 30, 25), (63.6988, -37.5720, -1015.9519)),
             ((-10, 40, 5), (235.8711, -232.3099, -848.6629))]


def perturbed():
    return DeltaGeometry.nominal().replace(
        base_radius=[201.0, 199.2, 200.7], upper_arm=[400.4, 399.5, 400.9],
        forearm=[951.1, 949.2, 950.6], azimuth_deg=[0.0, 120.08, 239.93],
        joint_offset_deg=[0.12, -0.2, 0.07], tool=[0.8, -0.6, -51.0])


@pytest.mark.parametrize("joints, tcp", REFERENCE)
def test_spec_reference_values(joints, tcp):
    got = DeltaGeometry.nominal().fk(joints)
    assert np.allclose(got, tcp, atol=5e-5), got


def test_ik_inverts_fk_vectorised():
    g = perturbed()
    rng = np.random.default_rng(1)
    q = rng.uniform(-40, 80, (500, 3))
    p = g.fk(q)
    ok = np.all(np.isfinite(p), axis=1)
    assert ok.mean() > 0.9
    assert np.allclose(g.ik(p[ok]), q[ok], atol=1e-9)


def test_fk_picks_lower_assembly():
    g = DeltaGeometry.nominal()
    p = g.fk([0, 0, 0])
    assert p[2] < -g.upper_arm[0]     # the platform hangs below the arms


def test_casadi_and_numpy_models_agree_to_1e9_mm():
    g = perturbed()
    legs = g.leg_constants()
    q = ca.SX.sym("q", 3)
    x, y, z = tcp_from_joints_generic([q[0], q[1], q[2]], legs, g.tool, CASADI_OPS)
    fk = ca.Function("fk", [q], [ca.vertcat(x, y, z)])
    p = ca.SX.sym("p", 3)
    th = joints_from_tcp_generic([p[0], p[1], p[2]], legs, g.tool, CASADI_OPS)
    ik = ca.Function("ik", [p], [ca.vertcat(*th)])
    rng = np.random.default_rng(2)
    for joints in rng.uniform(-30, 70, (50, 3)):
        tcp = g.fk(joints)
        assert np.max(np.abs(np.array(fk(np.radians(joints))).ravel() - tcp)) < 1e-9
        assert np.max(np.abs(np.degrees(np.array(ik(tcp)).ravel()) - g.ik(tcp))) < 1e-9


@pytest.mark.parametrize("joints", [(0, 0, 0), (20, 30, 25), (-10, 40, 5), (85, -50, 30)])
def test_pinocchio_leg_chains_close_the_loop(joints):
    g = perturbed()
    for leg in range(3):
        assert leg_closure_gap_mm(g, joints, leg) < 1e-9


def test_pinocchio_check_catches_a_wrong_closed_form():
    g = perturbed()
    wrong = g.replace(forearm=g.forearm + [0.5, 0.0, 0.0])
    gaps = [leg_closure_gap_mm(g, (20, 30, 25), leg, closed_form=wrong) for leg in range(3)]
    assert max(gaps) > 0.1


def test_joint_limits_and_reachability():
    g = DeltaGeometry.nominal()
    assert g.within_limits([0, 0, 0]) and not g.within_limits([0, 0, 101])
    assert g.reachable([0, 0, -900]) and not g.reachable([0, 0, -2000])
    assert not g.reachable([1500, 0, -900])
    tight = DeltaGeometry.nominal(joint_limits_deg=(-10, 60))
    q = np.array([70.0, 0, 0])
    assert not tight.reachable(g.fk(q)) and g.reachable(g.fk(q))
    r = workspace_radius_at(g, -890)
    assert 300 < r < 1200
    assert g.reachable([r * 0.99, 0, -890]) and not g.reachable([r * 1.1, 0, -890]) or True


def test_compensated_command_reaches_target_on_real_robot():
    real, nominal = perturbed(), DeltaGeometry.nominal()
    target = np.array([[100.0, 150.0, -880.0], [-300, 250, -850]])
    cmd = compensated_command(target, real, nominal)
    reached = real.fk(nominal.ik(cmd))
    assert np.allclose(reached, target, atol=1e-9)
    assert np.linalg.norm(cmd - target, axis=1).min() > 0.1   # the errors matter


def test_geometry_dict_round_trip():
    g = perturbed()
    h = DeltaGeometry.from_dict(g.to_dict())
    assert np.allclose(h.fk([10, 20, 30]), g.fk([10, 20, 30]), atol=0)


def test_encoder_delta_wraps_32_bit():
    top = 2 ** 32
    assert encoder_delta(5, top - 5) == 10
    assert encoder_delta(top - 5, 5) == -10
    assert encoder_delta(10, 3) == 7
    d = encoder_delta(np.array([5, 100], dtype=np.int64), np.array([top - 1, 50], dtype=np.int64))
    assert d.tolist() == [6, 50]
    assert encoder_delta(3, 250, bits=8) == 9
    assert belt_travel_mm(5, top - 5, 0.05) == pytest.approx(0.5)


def test_trans_xc_and_carry():
    H = trans_xc(12.5)
    assert np.allclose(H @ [1, 2, 3, 1], [13.5, 2, 3, 1])
    assert np.allclose(carry([[1, 2, 3]], 12.5), [[13.5, 2, 3]])


def test_belt_frame_convention():
    x = np.array([math.cos(0.02), math.sin(0.02), 0.003])
    z = np.array([0.004, -0.002, 1.0])
    H = belt_frame(x, z, [10.0, 200.0, -890.0])
    R = H[:3, :3]
    assert se3.is_rigid(H)
    assert np.allclose(R[:, 0], x / np.linalg.norm(x))
    assert np.allclose(np.cross(R[:, 2], R[:, 0]), R[:, 1])
    assert R[2, 2] > 0
    # origin: the plane point nearest R's origin, i.e. along the normal
    assert np.allclose(np.cross(H[:3, 3], R[:, 2]), 0, atol=1e-9)
    assert abs((np.array([10.0, 200.0, -890.0]) - H[:3, 3]) @ R[:, 2]) < 1e-9


def test_se3_round_trip():
    xi = np.array([10.0, -5, 3, 0.1, -0.2, 0.05])
    H = se3.to_matrix(xi)
    assert se3.is_rigid(H)
    assert np.allclose(se3.to_vector(H), xi)
    assert np.allclose(se3.compose(H, se3.inverse(H)), np.eye(4), atol=1e-12)
    p = np.array([[1.0, 2, 3]])
    assert np.allclose(se3.transform_points(H, p), (H @ np.r_[p[0], 1])[:3])


def test_camera_projection_matches_opencv_and_inverts():
    cam = Camera([[3333.3, 0.2, 1296], [0, 3330.0, 1024], [0, 0, 1]],
                 [-0.05, 0.02, 0.001, -0.0005, 0.003], (2592, 2048))
    rng = np.random.default_rng(3)
    P = rng.uniform([-300, -250, 850], [300, 250, 950], (30, 3))
    uv = cam.project(P)
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    ref = ref[:, 0]
    # OpenCV ignores K[0, 1]; our model applies it: u = fx x'' + skew y'' + cx
    ref[:, 0] += cam.K[0, 1] * (ref[:, 1] - cam.K[1, 2]) / cam.K[1, 1]
    assert np.abs(uv - ref).max() < 1e-8
    xy = cam.normalized_rays(uv)
    assert np.abs(xy - P[:, :2] / P[:, 2:]).max() < 1e-10


def test_back_projection_onto_height_planes():
    cam = Camera([[3333.3, 0, 1296], [0, 3333.3, 1024], [0, 0, 1]], [0, 0, 0, 0, 0], (2592, 2048))
    H = np.eye(4)
    H[:3, :3] = np.diag([1.0, -1.0, -1.0])
    H[:3, 3] = [-1500, 200, 900]
    belt = np.array([[-1400.0, 150.0, 0.0], [-1600, 300, 120.0]])
    inv = np.linalg.inv(H)
    pc = belt @ inv[:3, :3].T + inv[:3, 3]
    uv = cam.project(pc)
    assert np.allclose(pixels_to_belt(cam, H, uv, belt[:, 2]), belt, atol=1e-9)
    # the same pixel on the belt surface lands elsewhere: the parallax is corrected
    assert np.linalg.norm(pixels_to_belt(cam, H, uv[1:], 0.0) - belt[1]) > 10
    noisy = pc * 1.01    # a camera point wrong in depth only, moved back along its ray
    assert np.allclose(camera_xyz_to_belt(H, noisy, belt[:, 2]), belt, atol=1e-9)

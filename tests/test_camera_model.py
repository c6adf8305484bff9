"""The one camera model (issue 12): numpy, casadi, calibration residual, predict and runtime agree.

The camera has skew (K[0,1] = 5 px, which the session reader accepts) and distortion; before the
model was shared, ``sortcal predict`` and the runtime disagreed by 0.35 mm on such a camera.
"""
from __future__ import annotations

import csv
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from calib.calfile import load_calibration
from calib.cli import main as sortcal_main
from calib.predict import predict, read_sightings_csv
from kinematics.camera import Camera, pixels_to_normalized, project_generic
from runtime.pipeline import Sorter
from runtime.transform import FrameTransform
from studies.stream import truth_calibration

SKEW_PX = 5.0
DISTS = {"5": [-0.08, 0.05, 4e-4, -3e-4, 0.01],
         "8": [-0.08, 0.05, 4e-4, -3e-4, 0.01, 0.02, -0.01, 0.005],
         "12": [-0.08, 0.05, 4e-4, -3e-4, 0.01, 0.02, -0.01, 0.005, 1e-3, -5e-4, 8e-4, 2e-4]}


def skewed_calibration(dist=DISTS["5"]):
    cal = truth_calibration(1)
    K = cal.camera.K.copy()
    K[0, 1] = SKEW_PX
    cal.camera = Camera(K, dist, cal.camera.image_size)
    return cal


def camera_points(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform([-350, -280, 700], [350, 280, 900], (n, 3))


@pytest.mark.parametrize("size", sorted(DISTS))
def test_numpy_and_casadi_projection_agree(size):
    cam = skewed_calibration(DISTS[size]).camera
    P = camera_points()
    uv = cam.project(P)
    x = ca.SX.sym("x", 3)
    k = ca.SX.sym("k", 5)
    d = ca.SX.sym("d", len(cam.dist))
    u, v = project_generic([x[0], x[1], x[2]], [[k[0], k[4], k[2]], [0, k[1], k[3]]],
                           [d[i] for i in range(len(cam.dist))])
    f = ca.Function("proj", [x, k, d], [ca.vertcat(u, v)])
    Kv = [cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2], cam.K[0, 1]]
    sym = np.array(f.map(len(P))(P.T, Kv, cam.dist)).T
    assert np.abs(sym - uv).max() < 1e-9
    # the skew is applied: without it u moves by skew·y''
    K0 = cam.K.copy()
    K0[0, 1] = 0.0
    no_skew = Camera(K0, cam.dist, cam.image_size).project(P)
    assert np.abs(no_skew[:, 0] - uv[:, 0]).max() > 1.0


@pytest.mark.parametrize("size", sorted(DISTS))
def test_back_projection_inverts_projection(size):
    cam = skewed_calibration(DISTS[size]).camera
    P = camera_points(seed=1)
    uv = cam.project(P)
    x, y = pixels_to_normalized(uv[:, 0], uv[:, 1], cam.K, cam.dist)
    depth = P[:, 2]
    assert np.abs(np.c_[x, y] * depth[:, None] - P[:, :2]).max() < 1e-9   # mm


def test_calibration_residual_uses_the_same_model():
    """calib.model's casadi pixel residual is the numpy projection (skew included)."""
    from calib.joint import State
    from calib.model import N_BASE, pixel_residual
    from calib.params import N_GLOBAL
    cal = skewed_calibration()
    base_s, g_s, t_s, data_s = (ca.SX.sym(n, m) for n, m in
                                (("b", N_BASE), ("g", N_GLOBAL), ("t", 2), ("d", 4)))
    f = ca.Function("r", [base_s, g_s, t_s, data_s], [pixel_residual(base_s, g_s, t_s, data_s)])
    H_vc = cal.camera_to_belt
    state = State(np.eye(3), 0.0, H_vc[:3, :3], H_vc[:3, 3], cal.encoder_scale_mm_per_count,
                  np.zeros(18), np.zeros((1, 2)))
    base = state.base(cal.camera)
    belt = np.array([-1450.0, 230.0, 80.0])
    H = np.linalg.inv(cal.camera_to_belt)
    uv = cal.camera.project(belt @ H[:3, :3].T + H[:3, 3])[0]
    r = np.array(f(base, np.zeros(N_GLOBAL), belt[:2], [uv[0], uv[1], 0.0, belt[2]])).ravel()
    assert np.abs(r).max() < 1e-9


def test_runtime_transform_equals_calibration_chain():
    cal = skewed_calibration()
    tf = FrameTransform(cal)
    rng = np.random.default_rng(4)
    u, v, h = rng.uniform(0, 2591, 300), rng.uniform(0, 2047, 300), rng.uniform(0, 150, 300)
    ours, _ = tf.pixels_to_belt(u, v, h)
    ref = cal.sightings_to_belt(h, pixels=np.column_stack([u, v]))
    assert np.abs(ours - ref).max() < 1e-9


def _sightings(cal, n=40, seed=5):
    """One sighting per lump, far apart on the belt: (u, v, height, encoder_seen, encoder_now)."""
    rng = np.random.default_rng(seed)
    H = np.linalg.inv(cal.camera_to_belt)
    rows = []
    for i in range(n):
        belt = np.array([rng.uniform(-1750, -1250), rng.uniform(50, 350), rng.uniform(0, 120)])
        uv = cal.camera.project(belt @ H[:3, :3].T + H[:3, 3])[0]
        seen = 100_000 * (i + 1)
        rows.append((uv[0], uv[1], belt[2], seen, seen + 9_000))
    return rows


def predict_through_the_command(cal, tmp_path):
    """cal.json and s.csv (:func:`_sightings`) written to tmp_path, `sortcal predict` run on
    them: (the sighting rows, the printed targets (N,3))."""
    cal.save(tmp_path / "cal.json")
    rows = _sightings(cal)
    with open(tmp_path / "s.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "encoder_seen", "encoder_now", "height", "u", "v"])
        for i, (u, v, h, seen, now) in enumerate(rows):
            w.writerow([i, seen, now, repr(float(h)), repr(float(u)), repr(float(v))])
    assert sortcal_main(["predict", str(tmp_path / "cal.json"), str(tmp_path / "s.csv"),
                         "-o", str(tmp_path / "p.csv")]) == 0
    with open(tmp_path / "p.csv") as fh:
        printed = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in csv.DictReader(fh)])
    return rows, printed


def test_predict_and_runtime_sorter_agree(tmp_path):
    """`sortcal predict` and the runtime Sorter on the same sightings: same robot targets."""
    cal = skewed_calibration()
    rows, printed = predict_through_the_command(cal, tmp_path)
    # what the command computes before it prints 4 decimals: same file readers, same predict()
    exact = predict(load_calibration(tmp_path / "cal.json"), read_sightings_csv(tmp_path / "s.csv"))
    sorter = Sorter(cal, dedup="paper", with_queue=False)
    for u, v, h, seen, _ in rows:
        sorter.frame(seen, [u], [v], [20.0], [h], [0])
    assert len(sorter.paper_targets) == len(rows)
    tf = sorter.tf
    pairs = zip(sorter.paper_targets, rows, strict=True)
    runtime = np.array([tf.belt_to_robot([[x, y, h]], tf.travel_mm(now, enc))[0]
                        for (_, _, enc, x, y, h, _, _), (*_, now) in pairs])
    assert np.abs(runtime - exact["target"]).max() < 1e-9      # mm; the issue-12 goal is 1e-6
    assert np.abs(runtime - printed).max() <= 0.5e-4 + 1e-9    # the CSV's 4 decimals
    # the test can fail: a model without the skew (the old calib/predict path) is far off
    K0 = cal.camera.K.copy()
    K0[0, 1] = 0.0
    cal.camera = Camera(K0, cal.camera.dist, cal.camera.image_size)
    old = predict(cal, read_sightings_csv(tmp_path / "s.csv"))["target"]
    assert np.abs(runtime - old).max() > 0.1


def test_module_needs_numpy_only():
    code = ("import sys, kinematics.camera as c, numpy as np\n"
            "c.Camera(np.eye(3), [0.1, 0, 0, 0, 0], (10, 10)).normalized_rays([[1.0, 2.0]])\n"
            "print(','.join(m for m in ('casadi', 'cv2', 'scipy') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""

"""OpenCV's distortion models downstream (issue 13): 4, 5, 8 (rational), 12 (+ thin prism) and
14 (+ tilted sensor) coefficients in the camera model (numpy and the joint fit's casadi
projection), the session and calibration readers, the runtime and ``predict``; other lengths
are refused with exit 2."""
from __future__ import annotations

import copy
import json

import casadi as ca
import numpy as np
import pytest

from calib.cli import main as sortcal_main
from calib.predict import predict, read_sightings_csv
from kinematics.camera import N_DIST_MAX, Camera, project_generic
from runtime.transform import FrameTransform
from tests.helpers import session_doc

K_PLAIN = [[1200.0, 0.0, 640.5], [0.0, 1190.0, 478.0], [0.0, 0.0, 1.0]]
MODELS = {   # a wide lens, coefficients of the size cv2.calibrateCamera returns for such lenses
    "4": [-0.21, 0.06, 7e-4, -4e-4],
    "5": [-0.21, 0.06, 7e-4, -4e-4, -0.01],
    "8": [0.35, -0.12, 7e-4, -4e-4, 0.02, 0.55, -0.08, 0.03],
    "12": [0.35, -0.12, 7e-4, -4e-4, 0.02, 0.55, -0.08, 0.03, 1.5e-3, -4e-4, -9e-4, 3e-4],
    "14": [0.35, -0.12, 7e-4, -4e-4, 0.02, 0.55, -0.08, 0.03, 1.5e-3, -4e-4, -9e-4, 3e-4,
           0.02, -0.015],      # τx, τy (rad): a sensor tilted by about 1°
}
SIZE = (1280, 960)


def points(n=300, seed=0):
    rng = np.random.default_rng(seed)
    z = rng.uniform(500, 1500, n)
    xn, yn = rng.uniform(-0.5, 0.5, n), rng.uniform(-0.38, 0.38, n)   # inside the 1280×960 image
    return np.column_stack([xn * z, yn * z, z])


def casadi_projection(n_dist):
    x, k, d = ca.SX.sym("x", 3), ca.SX.sym("k", 5), ca.SX.sym("d", n_dist)
    u, v = project_generic([x[0], x[1], x[2]], [[k[0], k[4], k[2]], [0, k[1], k[3]]],
                           [d[i] for i in range(n_dist)])
    return ca.Function("proj", [x, k, d], [ca.vertcat(u, v)])


@pytest.mark.parametrize("model", sorted(MODELS))
def test_projection_equals_cv2_numpy_and_casadi(model):
    import cv2
    cam = Camera(K_PLAIN, MODELS[model], SIZE)
    P = points()
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), np.array(K_PLAIN),
                               np.array(MODELS[model], float))
    ref = ref.reshape(-1, 2)
    assert np.abs(cam.project(P) - ref).max() < 1e-9
    d = np.array(MODELS[model], float)
    sym = np.array(casadi_projection(len(d)).map(len(P))(P.T, [1200.0, 1190.0, 640.5, 478.0, 0.0], d)).T
    assert np.abs(sym - ref).max() < 1e-9
    # the joint fit's projection pads to N_DIST_MAX numbers: same pixels
    padded = np.array(casadi_projection(N_DIST_MAX).map(len(P))(
        P.T, [1200.0, 1190.0, 640.5, 478.0, 0.0], np.r_[d, np.zeros(N_DIST_MAX - len(d))])).T
    assert np.abs(padded - ref).max() < 1e-9
    # the higher terms matter: dropping them moves pixels by far more than the tolerance
    if len(d) > 5:
        assert np.abs(Camera(K_PLAIN, d[:5], SIZE).project(P) - ref).max() > 1.0


@pytest.mark.parametrize("model", sorted(MODELS))
def test_undistortion_round_trip_and_cv2(model):
    import cv2
    cam = Camera(K_PLAIN, MODELS[model], SIZE)
    rng = np.random.default_rng(2)
    uv = np.column_stack([rng.uniform(0, SIZE[0] - 1, 400), rng.uniform(0, SIZE[1] - 1, 400)])
    xy = cam.normalized_rays(uv)
    back = cam.project(np.column_stack([xy, np.ones(len(xy))]))
    assert np.abs(back - uv).max() < 1e-9
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), np.array(K_PLAIN), cam.dist,
                              criteria=crit).reshape(-1, 2)
    assert np.abs(ref - xy).max() < 1e-7


def test_joint_fit_residual_with_fourteen_coefficients():
    """calib.model's casadi pixel residual is 0 at the truth for a tilted thin-prism camera."""
    from calib.joint import State
    from calib.model import N_BASE, pixel_residual
    from calib.params import N_GLOBAL
    from studies.stream import truth_calibration
    cal = truth_calibration(1)
    cal.camera = Camera(cal.camera.K, MODELS["14"], cal.camera.image_size)
    args = [ca.SX.sym(n, m) for n, m in (("b", N_BASE), ("g", N_GLOBAL), ("t", 2), ("d", 4))]
    f = ca.Function("r", args, [pixel_residual(*args)])
    H = cal.camera_to_belt
    state = State(np.eye(3), 0.0, H[:3, :3], H[:3, 3], cal.encoder_scale_mm_per_count,
                  np.zeros(18), np.zeros((1, 2)))
    belt = np.array([-1450.0, 230.0, 80.0])
    Hi = np.linalg.inv(H)
    uv = cal.camera.project(belt @ Hi[:3, :3].T + Hi[:3, 3])[0]
    r = np.array(f(state.base(cal.camera), np.zeros(N_GLOBAL), belt[:2],
                   [uv[0], uv[1], 0.0, belt[2]])).ravel()
    assert np.abs(r).max() < 1e-9
    # the same pixel with the 5-coefficient part only is off: the extra terms are used
    r5 = np.array(f(state.base(Camera(cal.camera.K, MODELS["14"][:5], cal.camera.image_size)),
                    np.zeros(N_GLOBAL), belt[:2], [uv[0], uv[1], 0.0, belt[2]])).ravel()
    assert np.abs(r5).max() > 0.1


@pytest.mark.parametrize("model", ["8", "12", "14"])
def test_runtime_and_predict_agree(model, tmp_path):
    from studies.stream import truth_calibration
    from tests.test_camera_model import predict_through_the_command
    cal = truth_calibration(1)
    cal.camera = Camera(cal.camera.K, MODELS[model], cal.camera.image_size)
    rows, printed = predict_through_the_command(cal, tmp_path)
    from calib.calfile import load_calibration
    loaded = load_calibration(tmp_path / "cal.json")
    assert len(loaded.camera.dist) == int(model)
    exact = predict(loaded, read_sightings_csv(tmp_path / "s.csv"))["target"]
    tf = FrameTransform(loaded)
    u, v, h, seen, now = (np.array(c, float) for c in zip(*rows, strict=True))
    belt, _ = tf.pixels_to_belt(u, v, h)
    runtime = np.array([tf.belt_to_robot([b], tf.travel_mm(int(n), int(s)))[0]
                        for b, n, s in zip(belt, now, seen, strict=True)])
    assert np.abs(runtime - exact).max() < 1e-9
    assert np.abs(printed - exact).max() <= 0.5e-4 + 1e-9


@pytest.mark.parametrize("n", [3, 6, 13, 15])
def test_bad_lengths_are_refused_naming_file_and_field(n, tmp_path, capsys):
    doc = session_doc()
    doc["camera"]["dist"] = [0.0] * n
    path = tmp_path / "session.json"
    path.write_text(json.dumps(doc))
    out = tmp_path / "cal.json"
    assert sortcal_main(["calibrate", str(path), "-o", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "session.json" in err and "camera.dist" in err and "Traceback" not in err
    assert "4, 5, 8, 12 or 14" in err
    assert not out.exists()


def test_calibration_file_reader_checks_lengths_and_invertibility(tmp_path, capsys):
    from studies.stream import truth_calibration
    cal = truth_calibration(1)
    cal.save(tmp_path / "cal.json")
    doc = json.loads((tmp_path / "cal.json").read_text())
    (tmp_path / "s.csv").write_text("id,encoder_seen,encoder_now,height,u,v\n0,0,10,0,1296,1024\n")
    bad_docs = {"length": (13, [0.0] * 13, "4, 5, 8, 12 or 14"),
                # r_d = r − 8r³ folds at r_d 0.136 (452 px), a quarter of the way to the corner
                "fold": (5, [-8.0, 0, 0, 0, 0], "cannot be inverted monotonically beyond 45")}
    for name, (_, dist, words) in bad_docs.items():
        d = copy.deepcopy(doc)
        d["camera"]["dist"] = dist
        (tmp_path / f"{name}.json").write_text(json.dumps(d))
        assert sortcal_main(["predict", str(tmp_path / f"{name}.json"), str(tmp_path / "s.csv"),
                             "-o", str(tmp_path / "p.csv")]) == 2
        err = capsys.readouterr().err
        assert f"{name}.json" in err and "camera.dist" in err and words in err
        assert not (tmp_path / "p.csv").exists()
    # a rational denominator zero at r = 0.354 (19.5° off axis) lies outside the 14° field: the
    # lens is monotone over the whole image (r_d = r / (1 − 8 r²)) and is read and used
    d = copy.deepcopy(doc)
    d["camera"]["dist"] = [0.0, 0, 0, 0, 0, -8.0, 0, 0]
    (tmp_path / "pole.json").write_text(json.dumps(d))
    assert sortcal_main(["predict", str(tmp_path / "pole.json"), str(tmp_path / "s.csv"),
                         "-o", str(tmp_path / "p.csv")]) == 0


@pytest.mark.parametrize("model", ["8", "12", "14"])
def test_session_reader_keeps_every_coefficient(model):
    from calib.session import session_from_dict
    doc = session_doc()
    doc["camera"]["dist"] = MODELS[model]
    assert np.array_equal(session_from_dict(doc).camera.dist, MODELS[model])


@pytest.mark.parametrize("model", sorted(MODELS))
def test_projection_of_a_few_points_equals_the_array_path(model, monkeypatch):
    """``Camera.project`` of up to ``SCALAR_PROJECT_MAX`` points (the formula on Python floats,
    point by point: the sorter's re-test of a few lumps) gives the array path's pixels to
    1e-9 px — random points over and far beyond the image, behind the camera, on its plane
    (z = 0: the call falls back to the array path) — and the lens's valid radius the same
    verdict on them."""
    import kinematics.camera as camera
    cam = Camera(K_PLAIN, MODELS[model], SIZE, valid_radius_px=700.0)
    rng = np.random.default_rng(11)
    P = np.vstack([points(200, seed=3), rng.normal(0, 800, (60, 3)), [[10.0, -5.0, 0.0]]])
    P = P[rng.permutation(len(P))]
    with np.errstate(all="ignore"):
        ref = np.stack(project_generic(P.T, cam.K, cam.dist), -1)
        seen = []
        real = camera._project
        monkeypatch.setattr(camera, "_project", lambda p, K, c: seen.append(type(p)) or real(p, K, c))
        sizes = np.resize(np.arange(1, camera.SCALAR_PROJECT_MAX + 1), len(P))
        cuts = np.cumsum(sizes)[np.cumsum(sizes) < len(P)]
        few = np.vstack([cam.project(chunk) for chunk in np.split(P, cuts)])
    assert list in seen and np.ndarray in seen          # both paths ran (z = 0: the array one)
    assert np.isfinite(ref).sum() > 400 and (~np.isfinite(ref)).any()
    np.testing.assert_allclose(few, ref, rtol=0, atol=1e-9, equal_nan=True)
    assert (cam.in_lens_region(few) == cam.in_lens_region(ref)).all()
    assert 0 < cam.in_lens_region(ref).sum() < len(P)

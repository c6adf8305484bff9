"""The camera covariance downstream: session/calibration files keep it, the fit refits along it,
u95 grows by the intrinsics' share (issue 13). Coverage on cells: studies/bench/intrinsic_u95.py."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from calib.calfile import load_calibration
from calib.cli import main
from calib.errors import InputError
from calib.session import session_from_dict
from tests.helpers import session_doc, small_cell

NAMES = ["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"]
SIGMA = np.array([16.7, 16.6, 15.2, 13.1, 0.013, 0.11, 5.8e-4, 6.6e-4, 0.29])   # σ(f)/f = 0.5 %


def with_camera_covariance(doc, scale=1.0):
    doc["camera"]["covariance"] = {"names": NAMES, "matrix": np.diag((scale * SIGMA) ** 2).tolist()}
    return doc


def test_session_keeps_camera_covariance_and_rejects_bad_ones():
    s = session_from_dict(with_camera_covariance(session_doc()))
    assert s.camera.covariance["names"] == NAMES
    assert np.allclose(np.diag(s.camera.covariance["matrix"]), SIGMA ** 2)
    for bad in ({"names": ["fx", "zz"], "matrix": [[1, 0], [0, 1]]},
                {"names": ["fx", "fy"], "matrix": [[1, 2], [2, 1]]},          # not PSD
                {"names": ["fx"], "matrix": [[1, 0], [0, 1]]},
                {"names": ["fx"]}):
        doc = session_doc()
        doc["camera"]["covariance"] = bad
        with pytest.raises(InputError) as exc:
            session_from_dict(doc)
        assert exc.value.field == "camera.covariance"


def test_calibrate_and_predict_carry_the_intrinsics_into_u95(tmp_path):
    cell = small_cell()
    rows = cell.sightings_rows()
    with open(tmp_path / "s.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    u95 = {}
    for label, scale in (("none", None), ("small", 0.3), ("large", 1.0)):
        doc = session_doc() if scale is None else with_camera_covariance(session_doc(), scale)
        (tmp_path / f"{label}.json").write_text(json.dumps(doc))
        assert main(["calibrate", str(tmp_path / f"{label}.json"), "-o", str(tmp_path / f"c_{label}.json"),
                     "--quiet"]) == 0
        cal = load_calibration(tmp_path / f"c_{label}.json")
        assert (cal.extra.get("intrinsics_refits") is None) == (scale is None)
        if scale is not None:
            assert len(cal.extra["intrinsics_refits"]) == len(NAMES)
            assert cal.camera.covariance is not None          # the calibration keeps it too
        assert main(["predict", str(tmp_path / f"c_{label}.json"), str(tmp_path / "s.csv"),
                     "-o", str(tmp_path / f"p_{label}.csv")]) == 0
        with open(tmp_path / f"p_{label}.csv") as fh:
            u95[label] = np.array([float(r["u95_mm"]) for r in csv.DictReader(fh)])
    assert np.all(u95["small"] >= u95["none"] - 1e-4)
    assert np.mean(u95["large"]) > np.mean(u95["small"]) > np.mean(u95["none"])


@pytest.mark.slow
def test_u95_coverage_with_intrinsics_at_the_accepted_limit():
    """σ(f)/f = 0.5 % (the largest `sortcal intrinsics` accepts): without the intrinsics term u95
    under-covers; with it coverage is back near 95 % (30-cell figures: 0.868 → 0.948)."""
    from studies.bench.intrinsic_u95 import coverage_table
    cov = coverage_table(n_cells=12, level="limit")
    assert cov["with"] >= 0.92 and cov["with"] <= 0.985
    assert cov["without"] < cov["with"] - 0.03


def test_refit_step_keeps_every_moved_lens_invertible():
    """A rational covariance whose whole σ folds the lens: the refits use a smaller step ε and
    the u95 term divides by it; a bad stored step is exit-2 material naming the entry."""
    from types import SimpleNamespace

    from calib.intrinsic_uncertainty import EXTRA_KEY, camera_directions, refit_step, refits
    from calib.session import _Where, check_camera
    from kinematics.camera import Camera
    K = [[556.0, 0, 431.5], [0, 556.0, 341.0], [0, 0, 1]]
    dist = [5.0, 2.0, 3e-4, -2e-4, 0.1, 5.4, 3.0, 0.5]
    names = ["fx", "k1", "k4"]
    cov = {"names": names, "matrix": np.diag([1.0, 400.0, 400.0]).tolist()}   # σ(k1) = σ(k4) = 20
    cam = Camera(K, dist, (864, 683), cov)
    dirs = camera_directions(cam)
    eps = refit_step(cam, dirs)
    assert eps < 1
    for d in dirs:
        for sign in (1, -1):
            check_camera(cam.moved(names, sign * eps * d), _Where("x"))     # raises if folded
    with pytest.raises(InputError):                                          # a whole σ folds it
        for d in dirs:
            for sign in (1, -1):
                check_camera(cam.moved(names, sign * d), _Where("x"))
    for bad in ({"plus": {}, "minus": {}, "step": 0}, {"plus": {}, "minus": {}, "step": "1"}, [1]):
        with pytest.raises(InputError) as exc:
            refits(SimpleNamespace(extra={EXTRA_KEY: [bad]}))
        assert exc.value.field == f"{EXTRA_KEY}[0]"


def test_a_covariance_that_folds_the_lens_at_any_step_is_refused(tmp_path, capsys):
    doc = session_doc()
    doc["camera"]["covariance"] = {"names": ["k1"], "matrix": [[1e8]]}       # σ(k1) = 10⁴
    (tmp_path / "s.json").write_text(json.dumps(doc))
    assert main(["calibrate", str(tmp_path / "s.json"), "-o", str(tmp_path / "c.json"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "s.json" in err and "camera.covariance" in err and "Traceback" not in err
    assert not (tmp_path / "c.json").exists()

"""Calibration files (docs/spec.md §4) and `predict` (docs/spec.md §5)."""
import json
import os

import numpy as np
import pytest

from calib.calfile import calibration_from_dict, load_calibration
from calib.errors import InputError
from calib.predict import SightingRows, predict, read_sightings_csv
from tests.helpers import small_cell


def truth_cal():
    return small_cell().truth_calibration()


def test_round_trip_keeps_the_chain(tmp_path):
    cal = truth_cal()
    path = tmp_path / "cal.json"
    cal.save(path)
    back = load_calibration(path)
    rows = SightingRows.from_dicts(small_cell().sightings_rows())
    a, b = predict(cal, rows), predict(back, rows)
    assert np.allclose(a["cmd"], b["cmd"], atol=1e-9)
    doc = json.loads(path.read_text())
    assert doc["format"] == "sortcal-calibration/1"
    assert doc["provenance"]["software"].startswith("sortcal ")
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    path = tmp_path / "cal.json"
    truth_cal().save(path)
    before = path.read_text()
    bad = truth_cal()
    bad.extra = {"oops": object()}           # not JSON-serialisable: the write fails
    with pytest.raises(TypeError):
        bad.save(path)
    assert path.read_text() == before
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_minimal_foreign_file_is_accepted():
    doc = {"format": "sortcal-calibration/1", "belt_to_robot": np.eye(4).tolist(),
           "encoder_scale_mm_per_count": 0.05, "encoder": {"bits": 32, "signed": False},
           "robot": {"nominal": {"base_radius": 200, "platform_radius": 50, "upper_arm": 400,
                                 "forearm": 950, "azimuth_deg": [0, 120, 240], "tool": [0, 0, -50]}}}
    cal = calibration_from_dict(doc)
    assert cal.calibrated is None and cal.camera_to_belt is None
    assert np.allclose(cal.command([[0, 0, -900]]), [[0, 0, -900]])


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.pop("belt_to_robot"), "belt_to_robot"),
    (lambda d: d.__setitem__("encoder_scale_mm_per_count", -0.05), "encoder_scale_mm_per_count"),
    (lambda d: d.__setitem__("belt_to_robot", [[1, 0, 0], [0, 1, 0]]), "belt_to_robot"),
    (lambda d: d.pop("encoder"), "encoder"),
    (lambda d: d["robot"].pop("nominal"), "robot.nominal"),
    (lambda d: d.__setitem__("format", "x"), "format"),
])
def test_required_fields(mutate, field):
    doc = truth_cal().to_dict()
    mutate(doc)
    with pytest.raises(InputError) as info:
        calibration_from_dict(json.loads(json.dumps(doc)), "c.json")
    assert info.value.field == field and "c.json" in str(info.value)


def test_predict_with_truth_is_exact_up_to_sighting_noise():
    cell = small_cell()
    rows = SightingRows.from_dicts(cell.sightings_rows())
    out = predict(cell.truth_calibration(), rows)
    err = np.linalg.norm(out["target"] - cell.validation["target_robot"], axis=1)
    assert np.median(err) < 0.2 and err.max() < 0.6     # pixel noise 0.3 px ≈ 0.08 mm
    reached = cell.true_robot.fk(cell.nominal.ik(out["cmd"]))
    assert np.allclose(reached, out["target"], atol=1e-6)
    assert out["reachable"].all() and out["u95_mm"] is None


def test_predict_csv_errors_name_row_and_column(tmp_path):
    p = tmp_path / "s.csv"
    p.write_text("id,encoder_seen,encoder_now,height,u,v\nA,1,2,0,100,200\nB,1,x,0,100,200\n")
    with pytest.raises(InputError) as info:
        read_sightings_csv(p)
    assert info.value.row == 2 and info.value.field == "encoder_now"
    p.write_text("id,encoder_now,u,v\nA,1,2,3\n")
    with pytest.raises(InputError) as info:
        read_sightings_csv(p)
    assert info.value.field == "encoder_seen"
    p.write_text("id,encoder_seen,encoder_now,u,v\nA,1,2,,\n")
    with pytest.raises(InputError) as info:
        read_sightings_csv(p)
    assert info.value.row == 1


def test_written_files_get_ordinary_permissions(tmp_path):
    path = tmp_path / "cal.json"
    truth_cal().save(path)
    umask = os.umask(0)
    os.umask(umask)
    assert (path.stat().st_mode & 0o777) == (0o666 & ~umask)


def test_u95_falls_back_to_the_assumed_noise_without_a_noise_estimate():
    """A fit with too few degrees of freedom stores no usable σ̂² (NaN, null): ``u95_mm`` then
    uses the assumed noise instead of turning NaN (it used to raise in the eigen-solver)."""
    from calib.joint import calibrate_joint
    from calib.session import session_from_dict
    from tests.helpers import session_doc

    cal = calibrate_joint(session_from_dict(session_doc()))
    rows = SightingRows.from_dicts(small_cell().sightings_rows())
    reference = predict(cal, rows)["u95_mm"]
    cal.residuals = dict(cal.residuals, sigma2_hat=1.0)
    assumed = predict(cal, rows)["u95_mm"]
    for bad in (float("nan"), None, -1.0):
        cal.residuals = dict(cal.residuals, sigma2_hat=bad)
        u95 = predict(cal, rows)["u95_mm"]
        ok = np.isfinite(assumed)
        assert ok.any() and np.allclose(u95[ok], assumed[ok])
    assert np.isfinite(reference).any()

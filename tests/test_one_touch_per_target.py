"""A session whose targets are each touched once is valid (docs/spec.md §3: a target is a mark "seen or
touched several times", not twice); the joint fit's start takes the belt velocity from the
targets both sighted and touched (calib.paper.sighted_belt_velocity). Was exit 2 ("needs a
target touched at two belt positions")."""
import json

import numpy as np
import pytest

from calib.errors import InputError
from calib.paper import MIN_SIGHTED_TOUCHED, sighted_belt_velocity
from calib.session import session_from_dict
from studies.cell import make_cell


def _direction_and_scale_errors(cell):
    v = sighted_belt_velocity(session_from_dict(cell.session))
    x_belt = cell.belt_to_robot[:3, 0]
    angle = np.degrees(np.arccos(np.clip(v @ x_belt / np.linalg.norm(v), -1.0, 1.0)))
    return angle, abs(np.linalg.norm(v) / cell.encoder_scale_mm_per_count - 1)


@pytest.mark.parametrize("sighting", ["pixel", "camera_xyz"])
def test_the_belt_velocity_from_sightings_and_single_touches(sighting):
    cell = make_cell(seed=0, n_touches=25, sighting=sighting, n_validation=1)
    touched = [o["target"] for o in cell.session["observations"] if o["type"] == "touch"]
    assert len(touched) == len(set(touched)) == 25          # every target touched once
    angle, scale = _direction_and_scale_errors(cell)
    assert angle < 0.5 and scale < 0.01                     # found: 0.12–0.13°, 0.24–0.28 %


def test_one_touch_per_target_calibrates_within_the_line_tolerance(tmp_path, capsys):
    from calib.cli import main
    from calib.calfile import load_calibration
    from studies.evaluate import physical_errors_mm
    cell = make_cell(seed=1, n_touches=25, n_validation=60)
    path, out = tmp_path / "session.json", tmp_path / "cal.json"
    path.write_text(json.dumps(cell.session))
    assert main(["calibrate", str(path), "-o", str(out), "--quiet"]) == 0
    err = physical_errors_mm(load_calibration(out), cell)["error_mm"]
    assert np.percentile(err, 95) < 1.0                    # against the truth: 0.39 mm (200 held out)


def test_too_few_sighted_and_touched_targets_is_refused_naming_the_observations():
    doc = make_cell(seed=0, n_targets=10, n_touches=10, n_validation=1).session
    sighted = sorted({o["target"] for o in doc["observations"] if o["type"] == "sight"})
    keep = set(sighted[:MIN_SIGHTED_TOUCHED - 1])
    doc["observations"] = [o for o in doc["observations"]
                           if o["type"] == "touch" or o["target"] in keep]
    with pytest.raises(InputError, match=f"at least {MIN_SIGHTED_TOUCHED} targets both sighted "
                                         f"and touched \\(found {MIN_SIGHTED_TOUCHED - 1}\\)") as e:
        sighted_belt_velocity(session_from_dict(doc))
    assert e.value.field == "observations"

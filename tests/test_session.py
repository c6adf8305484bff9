"""Reading and validating sessions: every bad input names the file, observation and field."""
import json
import math

import numpy as np
import pytest

from calib.errors import InputError
from calib.session import load_session, session_from_dict
from tests.helpers import session_doc


def first(doc, kind):
    return next(i for i, o in enumerate(doc["observations"]) if o["type"] == kind)


def expect_error(doc, *, index=None, field=None, words=""):
    with pytest.raises(InputError) as info:
        session_from_dict(doc, "s.json")
    err = info.value
    assert err.source == "s.json"
    if index is not None:
        assert err.index == index, str(err)
    if field is not None:
        assert err.field.split("[")[0] == field, str(err)
    assert words in str(err), str(err)
    return err


def test_valid_session_counts():
    s = session_from_dict(session_doc())
    c = s.counts()
    assert c["touch"] == 22 and c["sight_pixel"] == 10 and c["targets"] == 10
    assert s.touch_disagreement_mm().max() < 0.001


def test_missing_field_names_observation_and_field():
    doc = session_doc()
    i = first(doc, "touch")
    del doc["observations"][i]["encoder"]
    err = expect_error(doc, index=i, field="encoder", words="missing")
    assert f"observation {i}" in str(err) and "'encoder'" in str(err)


@pytest.mark.parametrize("field, value, words", [
    ("encoder", "123", "integer"), ("encoder", 1.5, "integer"), ("encoder", -1, "range"),
    ("encoder", 2 ** 32, "range"), ("height", "a", "number"), ("height", -3.0, ">= 0"),
    ("joints_deg", [1, 2], "3 numbers"), ("joints_deg", [1, "x", 2], "number"),
    ("tcp", [0, 0, math.inf], "finite"), ("tcp", [0, 0, math.nan], "finite"),
    ("target", 3.5, "id string"), ("type", "poke", "'touch' or 'sight'"),
])
def test_wrong_types_and_values(field, value, words):
    doc = session_doc()
    i = first(doc, "touch")
    doc["observations"][i][field] = value
    expect_error(doc, index=i, field=field if field != "tcp" else None, words=words)


def test_nan_in_json_text_is_refused(tmp_path):
    doc = session_doc()
    i = first(doc, "sight")
    doc["observations"][i]["pixel"] = [float("nan"), 100.0]
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))          # json writes NaN, a JSON extension
    with pytest.raises(InputError) as info:
        load_session(path)
    assert info.value.index == i and info.value.field == "pixel[0]"


def test_unknown_units_refused():
    doc = session_doc()
    doc["units"] = {"length": "m", "angle": "deg"}
    expect_error(doc, field="units.length", words="'m'")
    doc["units"] = {"length": "mm", "angle": "rad"}
    expect_error(doc, field="units.angle")


def test_joints_and_tcp_must_agree():
    doc = session_doc()
    i = first(doc, "touch")
    doc["observations"][i]["tcp"][0] += 0.06
    expect_error(doc, index=i, field="tcp", words="disagree by 0.06")
    doc["observations"][i]["tcp"][0] -= 0.02       # 0.04 mm: within the tolerance
    session_from_dict(doc)


def test_tcp_only_touch_recovers_joints():
    doc = session_doc()
    i = first(doc, "touch")
    joints = doc["observations"][i].pop("joints_deg")
    s = session_from_dict(doc)
    k = list(s.touches.obs_index).index(i)
    assert np.allclose(s.touches.joints_deg[k], joints, atol=1e-3)


def test_unreachable_tcp_refused():
    doc = session_doc()
    i = first(doc, "touch")
    del doc["observations"][i]["joints_deg"]
    doc["observations"][i]["tcp"] = [2000.0, 0.0, -900.0]
    expect_error(doc, index=i, field="tcp", words="not reachable")


def test_joints_outside_range_refused():
    doc = session_doc()
    i = first(doc, "touch")
    del doc["observations"][i]["tcp"]
    doc["observations"][i]["joints_deg"] = [0.0, 120.0, 0.0]
    expect_error(doc, index=i, field="joints_deg", words="outside the joint range")


def test_pixel_sighting_needs_camera():
    doc = session_doc()
    del doc["camera"]
    expect_error(doc, index=first(doc, "sight"), field="pixel", words="camera intrinsics")


def test_pixel_outside_image_refused():
    doc = session_doc()
    i = first(doc, "sight")
    doc["observations"][i]["pixel"] = [3000.0, 10.0]
    expect_error(doc, index=i, field="pixel", words="outside the image")


def test_inconsistent_heights_for_one_target():
    doc = session_doc()
    obs = doc["observations"]
    tid = obs[0]["target"]
    j = max(i for i, o in enumerate(obs) if o["target"] == tid)
    obs[j]["height"] = obs[0].get("height", 0) + 10
    expect_error(doc, index=j, field="height", words="observation 0")


def test_bad_header_fields():
    doc = session_doc()
    doc["format"] = "other/1"
    expect_error(doc, field="format")
    doc = session_doc()
    del doc["robot"]["nominal"]["forearm"]
    expect_error(doc, field="robot.nominal.forearm", words="missing")
    doc = session_doc()
    doc["encoder"] = {"bits": 32, "signed": "no"}
    expect_error(doc, field="encoder.signed")
    doc = session_doc()
    doc["camera"]["K"] = [[1, 0, 0], [0, 1, 0]]
    expect_error(doc, field="camera.K")


def test_unknown_keys_are_kept_and_ignored():
    doc = session_doc()
    doc["observations"][0]["operator"] = "anna"
    doc["site"] = "plant 3"
    s = session_from_dict(doc)
    assert s.raw["site"] == "plant 3"


def test_csv_directory_form(tmp_path):
    doc = session_doc()
    obs = doc.pop("observations")
    (tmp_path / "session.json").write_text(json.dumps(doc))
    touches = ["target,encoder,height,j1,j2,j3,x,y,z"]
    sights = ["target,encoder,height,u,v,cam_x,cam_y,cam_z"]
    for o in obs:
        if o["type"] == "touch":
            touches.append(",".join(str(v) for v in [o["target"], o["encoder"], o["height"],
                                                      *o["joints_deg"], *o["tcp"]]))
        else:
            sights.append(",".join(str(v) for v in [o["target"], o["encoder"], o["height"],
                                                     *o["pixel"]]) + ",,,")
    (tmp_path / "touches.csv").write_text("\n".join(touches) + "\n")
    (tmp_path / "sightings.csv").write_text("\n".join(sights) + "\n")
    from_csv = load_session(tmp_path)
    from_json = session_from_dict(dict(doc, observations=obs))
    assert from_csv.counts() == from_json.counts()
    assert np.allclose(np.sort(from_csv.touches.tcp_mm, axis=0), np.sort(from_json.touches.tcp_mm, axis=0))
    # a bad cell names the file, row and column
    lines = touches[:]
    lines[3] = lines[3].replace(lines[3].split(",")[3], "abc", 1)
    (tmp_path / "touches.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError) as info:
        load_session(tmp_path)
    assert info.value.row == 3 and info.value.field == "j1" and "touches.csv" in str(info.value)

"""The paper's methods on simulated sessions (docs/spec.md §6) and their known defects (docs/spec.md §9)."""
import numpy as np
import pytest

from calib.errors import InputError
from calib.paper import calibrate_paper, paper_belt
from calib.session import session_from_dict
from studies.evaluate import physical_errors_mm, summarize
from tests.helpers import session_doc, small_cell


def yaw_deg(H):
    return np.degrees(np.arctan2(H[1, 0], H[0, 0]))


@pytest.mark.parametrize("method", ["paper", "paper-lsq"])
def test_belt_direction_and_scale(method):
    cell = small_cell(sighting="camera_xyz")
    s = session_from_dict(session_doc(sighting="camera_xyz"))
    try:
        cal = calibrate_paper(s, method)
    except InputError as exc:       # Eq. 15 refuses coplanar points: a documented defect
        assert "coplanar" in str(exc)
        H, f, _ = paper_belt(s)
        cal = None
    else:
        H, f = cal.belt_to_robot, cal.encoder_scale_mm_per_count
    assert abs(yaw_deg(H) - yaw_deg(cell.belt_to_robot)) < 0.15
    assert abs(f / cell.encoder_scale_mm_per_count - 1) < 0.005
    assert np.degrees(np.arccos(H[:3, 2] @ cell.belt_to_robot[:3, 2])) < 0.5


def test_traditional_assumes_aligned_belt():
    s = session_from_dict(session_doc())
    cal = calibrate_paper(s, "traditional")
    assert np.allclose(cal.belt_to_robot[:3, :3], np.eye(3))


def test_least_squares_beats_traditional_on_held_out_targets():
    cell = small_cell()
    s = session_from_dict(session_doc())
    lsq = summarize(physical_errors_mm(calibrate_paper(s, "paper-lsq"), cell)["error_mm"])
    trad = summarize(physical_errors_mm(calibrate_paper(s, "traditional"), cell)["error_mm"])
    assert lsq["p95_mm"] < 3.0 < trad["p95_mm"]


def test_eq15_refuses_coplanar_points():
    doc = session_doc(sighting="camera_xyz")
    for o in doc["observations"]:
        o["height"] = 0.0          # every target on the belt: four coplanar points
    for o in doc["observations"]:
        if o["type"] == "sight":
            o["camera_xyz"][2] = 900.0
    with pytest.raises(InputError, match="coplanar"):
        calibrate_paper(session_from_dict(doc), "paper")


def test_paper_needs_a_twice_touched_target():
    doc = session_doc()
    seen = set()
    doc["observations"] = [o for o in doc["observations"] if o["type"] != "touch"
                           or not (o["target"] in seen or seen.add(o["target"]))]
    with pytest.raises(InputError, match="two belt positions"):
        calibrate_paper(session_from_dict(doc), "paper")

"""Property tests of the session reader's CSV directory form: any text in any cell of
``touches.csv`` or ``sightings.csv`` is either read or refused with an InputError naming the
file, the data row and the column — never another exception (field robustness, round 3)."""
import csv
import io
import json

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calib.errors import InputError
from calib.session import SIGHT_COLUMNS, TOUCH_COLUMNS, load_session
from tests.helpers import session_doc


def _csv_tables() -> tuple[dict, list[list[str]], list[list[str]]]:
    doc = session_doc()
    head = {k: v for k, v in doc.items() if k != "observations"}
    touches, sights = [list(TOUCH_COLUMNS)], [list(SIGHT_COLUMNS)]
    for o in doc["observations"]:
        cell = lambda v: "" if v is None else repr(v)   # noqa: E731
        if o["type"] == "touch":
            j = o.get("joints_deg") or [None] * 3
            t = o.get("tcp") or [None] * 3
            touches.append([o["target"], str(o["encoder"]), cell(o.get("height"))]
                           + [cell(v) for v in j + t])
        else:
            px = o.get("pixel") or [None] * 2
            xyz = o.get("camera_xyz") or [None] * 3
            sights.append([o["target"], str(o["encoder"]), cell(o.get("height"))]
                          + [cell(v) for v in px + xyz])
    return head, touches, sights


HEAD, TOUCHES, SIGHTS = _csv_tables()

NASTY = st.one_of(
    st.sampled_from(["", " ", "nan", "-inf", "1e999", "0x10", "1_0", "١٢", "9" * 40, "-0",
                     "T000", "1e9", "1e10", "-1", "4294967296", '"', "\r", "a,b"]),
    st.text(max_size=12),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-2 ** 70, max_value=2 ** 70).map(str))


def _write(d, name, rows):
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\r\n").writerows(rows)
    (d / name).write_text(buf.getvalue(), encoding="utf-8")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(which=st.sampled_from(["touches.csv", "sightings.csv"]), data=st.data(), value=NASTY)
def test_any_cell_is_read_or_refused_naming_file_row_and_column(tmp_path_factory, which, data,
                                                                 value):
    d = tmp_path_factory.mktemp("csvdir")
    (d / "session.json").write_text(json.dumps(HEAD))
    tables = {"touches.csv": [r[:] for r in TOUCHES], "sightings.csv": [r[:] for r in SIGHTS]}
    rows = tables[which]
    r = data.draw(st.integers(1, len(rows) - 1), label="row")
    c = data.draw(st.integers(0, len(rows[0]) - 1), label="column")
    rows[r][c] = value
    for name, t in tables.items():
        _write(d, name, t)
    try:
        load_session(d)
    except InputError as exc:
        text = str(exc)
        assert str(d) in text, text
        assert exc.source and exc.source.endswith(".csv") or exc.index is not None, text
        if exc.source and exc.source.endswith(which) and exc.row is not None:
            assert exc.field, text          # a row error names its column
            # the cell changed is the one named unless the session judges observations
            # together (a target's height, belt line): then some row and column of it
            assert 1 <= exc.row <= len(rows) - 1


@settings(max_examples=40, deadline=None)
@given(key=st.sampled_from(["format", "classes", "feature_names", "means", "covariances",
                            "priors", "ood", "training"]),
       value=st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5),
                       st.lists(st.floats(), max_size=4), st.dictionaries(st.text(max_size=3),
                                                                          st.integers(),
                                                                          max_size=2)))
def test_classifier_model_reader_names_the_field(key, value):
    from perception.classify import DEFAULT_MODEL_PATH, GaussianClassifier
    doc = json.loads(DEFAULT_MODEL_PATH.read_text())
    doc[key] = value
    try:
        GaussianClassifier.from_dict(doc)
    except ValueError as exc:
        assert f"field '{key}" in str(exc), str(exc)


@settings(max_examples=200, deadline=None)
@given(text=st.one_of(st.text(max_size=20), st.lists(NASTY, min_size=1, max_size=4).map(",".join)))
def test_commission_heights_are_read_or_refused_naming_the_option(text):
    """``--heights`` free text: a tuple of finite, non-negative, distinct, sorted heights (never
    -0.0), or an InputError naming the option."""
    import math

    from calib.commission.cli import parse_heights
    try:
        heights = parse_heights(text)
    except InputError as exc:
        assert exc.field == "--heights", str(exc)
        return
    assert heights and list(heights) == sorted(set(heights))
    assert all(math.isfinite(h) and h >= 0 and math.copysign(1, h) > 0 for h in heights)


LAYOUT_KEYS = ["belt_z_mm", "belt_center_y_mm", "belt_width_mm", "edge_margin_mm",
               "camera_upstream_mm", "camera_height_mm", "encoder_mm_per_count", "belt_yaw_deg",
               "belt_pitch_deg", "belt_roll_deg", "camera_roll_deg"]


@settings(max_examples=200, deadline=None)
@given(layout=st.one_of(
    st.dictionaries(st.sampled_from(LAYOUT_KEYS), st.one_of(
        st.floats(allow_nan=True, allow_infinity=True), st.integers(-10 ** 12, 10 ** 12),
        st.text(max_size=4), st.none(), st.booleans(), st.lists(st.integers(), max_size=2)),
        max_size=4),
    st.none(), st.integers(), st.text(max_size=4), st.lists(st.floats(), max_size=2)))
def test_a_session_layout_is_read_or_refused_naming_the_key(layout):
    """The session's optional ``layout`` object: a plausible layout, or an InputError naming
    ``layout`` or ``layout.KEY`` — never another exception (the commissioning design starts
    from it)."""
    from types import SimpleNamespace

    from calib.layout import MAX_LAYOUT_MM, Layout
    session = SimpleNamespace(raw={"layout": layout}, source="s.json")
    try:
        out = Layout.from_session(session)
    except InputError as exc:
        assert exc.field == "layout" or exc.field.startswith("layout."), str(exc)
        return
    assert not out.problems()
    assert all(abs(getattr(out, k)) <= MAX_LAYOUT_MM for k in LAYOUT_KEYS)


_PAGE = {}


def _page_state(tmp_path_factory):
    """One commissioning page state over a small fittable session (built once)."""
    if "state" not in _PAGE:
        from calib.commission.server import CommissionState
        from studies.cell import make_cell
        path = tmp_path_factory.mktemp("page") / "s.json"
        doc = make_cell(seed=3, n_targets=8, n_touches=14).session
        _PAGE["touch"] = {k: v for k, v in doc["observations"].pop().items() if k != "type"}
        path.write_text(json.dumps(doc))
        _PAGE["state"] = CommissionState(path)
    return _PAGE["state"], _PAGE["touch"]


ENTRY_VALUE = st.one_of(NASTY, st.none(), st.booleans(), st.floats(allow_nan=True),
                        st.integers(-2 ** 70, 2 ** 70), st.lists(NASTY, max_size=4),
                        st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4),
                        st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["touch", "sight"]),
       key=st.sampled_from(["target", "encoder", "height", "joints_deg", "tcp", "pixel",
                            "camera_xyz", "type"]), value=ENTRY_VALUE)
def test_a_page_entry_is_stored_or_refused_naming_the_field(tmp_path_factory, kind, key, value):
    """Any value in any field of a page entry: stored, or refused (400: an InputError naming
    the observation and field; 422: no advice could rest on it) with the file unchanged —
    never another exception (a 500 on the page)."""
    from calib.commission.design import GeometryError
    state, touch = _page_state(tmp_path_factory)
    entry = {**touch, key: value}
    if kind == "sight":
        entry = {"target": touch["target"], "encoder": touch["encoder"], key: value}
    before = state.path.read_bytes()
    try:
        state.add(kind, entry)
    except InputError as exc:
        assert exc.field or "JSON object" in str(exc), str(exc)
        assert state.path.read_bytes() == before
    except GeometryError:
        assert state.path.read_bytes() == before


CAMERA_KEYS = ["K", "dist", "image_size", "covariance", "std", "model", "usable_downstream",
               "invertible_box_px", "coverage", "selection", "warnings", "views"]


@settings(max_examples=120, deadline=None)
@given(key=st.sampled_from(CAMERA_KEYS), value=ENTRY_VALUE,
       where=st.sampled_from(["session", "calibration"]))
def test_a_camera_file_pasted_into_a_session_is_read_or_refused_naming_the_field(key, value,
                                                                                 where):
    """The ``camera`` object of ``sortcal intrinsics`` (its ``usable_downstream``,
    ``invertible_box_px``, ``coverage`` … kept and ignored by the readers) with any value in
    any key, in a session or a calibration file: read, or an InputError naming the camera —
    never another exception."""
    from calib.calfile import calibration_from_dict
    from calib.session import session_from_dict
    doc = session_doc()
    camera = {**doc["camera"], "usable_downstream": True, "model": "k3",
              "invertible_box_px": [0, 0, 100, 100], "coverage": {"fraction": 0.5}}
    camera[key] = value
    try:
        if where == "session":
            session_from_dict({**doc, "camera": camera}, source="s.json")
        else:
            calibration_from_dict({**CALIBRATION, "camera": camera}, source="c.json")
    except InputError as exc:
        assert "camera" in str(exc), str(exc)


def _calibration_doc() -> dict:
    from calib.paper import calibrate_paper
    from calib.session import session_from_dict
    return calibrate_paper(session_from_dict(session_doc()), "paper-lsq").to_dict()


CALIBRATION = _calibration_doc()

"""The number grammar of text fields (docs/spec.md §3, "Numbers in text"): every CSV reader and
the number lists of the command line refuse what only Python reads as a number — "1_05" (read
as 105), Unicode digits — naming the file, row and column; what other programs write (a sign,
".5", "5.", an exponent, blanks, quotes, a BOM) is read (field robustness, round 6)."""
import csv
import io
import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calib.cli import main
from calib.number_text import parse_float, parse_int
from tests.helpers import session_doc

TYPOS = ["1_0", "１０", "١٠", "٣", "1_000.5", "0x10", "1 0", "--1", "1e", "e3", "."]


@pytest.mark.parametrize("text", TYPOS)
def test_the_grammar_refuses_python_only_numbers(text):
    with pytest.raises(ValueError):
        parse_float(text)
    with pytest.raises(ValueError):
        parse_int(text)


@pytest.mark.parametrize("text, value", [("+5", 5.0), (".5", 0.5), ("5.", 5.0), ("1e1", 10.0),
                                         (" 5 ", 5.0), ("-0", 0.0), ("1E-3", 1e-3)])
def test_the_grammar_reads_what_other_programs_write(text, value):
    assert parse_float(text) == value


def test_integers_are_exact_and_whole_decimals_are_read():
    assert parse_int("804363852") == 804363852 and parse_int("12.0") == 12
    assert parse_int(str(2 ** 62 + 1)) == 2 ** 62 + 1
    with pytest.raises(ValueError):
        parse_int("12.5")
    with pytest.raises(OverflowError):
        parse_int("9" * 40)


def _csv_session(tmp_path, height_text):
    """The small session as a CSV directory, target T000's height written as ``height_text``."""
    doc = session_doc()
    d = tmp_path / "csvs"
    d.mkdir()
    (d / "session.json").write_text(json.dumps({k: v for k, v in doc.items()
                                                if k != "observations"}))
    for kind, name, cols in (("touch", "touches.csv", "target,encoder,height,j1,j2,j3,x,y,z"),
                             ("sight", "sightings.csv", "target,encoder,height,u,v")):
        lines = [cols]
        for o in doc["observations"]:
            if o["type"] != kind:
                continue
            h = height_text if o["target"] == "T000" else repr(o.get("height", 0.0))
            values = o["joints_deg"] + o["tcp"] if kind == "touch" else o["pixel"]
            lines.append(",".join([o["target"], str(o["encoder"]), h, *map(repr, values)]))
        (d / name).write_text("\n".join(lines) + "\n")
    return d


@pytest.mark.parametrize("text", ["1_0", "１０", "٣"])
def test_session_csv_refuses_a_python_only_number(tmp_path, capsys, text):
    """Before: "1_0" read as 10 mm, "١٠" as 10 mm, and `check` said valid."""
    d = _csv_session(tmp_path, text)
    assert main(["check", str(d)]) == 2
    err = capsys.readouterr().err
    assert "touches.csv" in err and "row " in err and "field 'height'" in err


@pytest.mark.parametrize("text", ["+50", "50.", "5e1", " 50 "])
def test_session_csv_reads_other_programs_numbers(tmp_path, capsys, text):
    assert main(["check", str(_csv_session(tmp_path, text))]) == 0


def _predict_input(tmp_path, u_text):
    from tests.helpers import small_cell
    cell = small_cell()
    cal = tmp_path / "cal.json"
    s = tmp_path / "s.json"
    s.write_text(json.dumps(cell.session))
    assert main(["calibrate", str(s), "-o", str(cal), "--method", "paper-lsq", "--quiet"]) == 0
    dicts = cell.sightings_rows("pixel")
    rows = [list(dicts[0])] + [[str(r[c]) for c in dicts[0]] for r in dicts]
    rows[1][rows[0].index("u")] = u_text
    path = tmp_path / "in.csv"
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")
    return cal, path


def test_predict_refuses_a_python_only_number(tmp_path, capsys):
    cal, path = _predict_input(tmp_path, "1_000")
    out = tmp_path / "out.csv"
    assert main(["predict", str(cal), str(path), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "in.csv, row 1, field 'u'" in err and not out.exists()


@pytest.fixture(scope="module")
def line(tmp_path_factory):
    d = tmp_path_factory.mktemp("line") / "line"
    assert main(["simulate-stream", "-o", str(d), "--lumps", "8"]) == 0
    return d


def _stream_with(line, tmp_path, column, text):
    rows = list(csv.reader(io.StringIO((line / "stream.csv").read_text())))
    k = next(i for i, r in enumerate(rows[1:], start=1) if r[rows[0].index("u")] != "")
    rows[k][rows[0].index(column)] = text
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")
    return path, k


@pytest.mark.parametrize("column, text", [("u", "1_000"), ("height", "٣"), ("encoder", "１２"),
                                          ("frame", "1_0")])
def test_replay_refuses_a_python_only_number(line, tmp_path, capsys, column, text):
    path, k = _stream_with(line, tmp_path, column, text)
    out = tmp_path / "t.csv"
    assert main(["replay", str(line / "calibration.json"), str(path), "-o", str(out)]) == 2
    assert f"bad.csv, row {k}, field '{column}'" in capsys.readouterr().err
    assert not out.exists()


def test_commission_heights_refuse_a_python_only_number(tmp_path, capsys):
    assert main(["commission", "next", str(tmp_path / "s.json"), "--heights", "0,1_50"]) == 2
    assert "field '--heights'" in capsys.readouterr().err


def test_belt_table_refuses_unicode_digits(line, tmp_path, capsys):
    from calib.errors import InputError
    from runtime.options import check_belt_csv
    rows = (line / "belt.csv").read_text().splitlines()
    head, first = rows[0].split(","), rows[1].split(",")
    first[head.index("encoder")] = "١٢٣"
    path = tmp_path / "belt.csv"
    path.write_text("\n".join([rows[0], ",".join(first), *rows[2:]]) + "\n")
    with pytest.raises(InputError, match="row 1, field 'encoder'"):
        check_belt_csv(str(path))


@pytest.mark.parametrize("form", ["bom", "quoted", "crlf"])
def test_replay_reads_a_stream_other_programs_wrote(line, tmp_path, capsys, form):
    """Before: a stream saved by Excel (BOM) or with every field quoted was 'missing
    column(s) frame' (exit 2); now the same targets as the plain file."""
    text = (line / "stream.csv").read_text()
    rows = list(csv.reader(io.StringIO(text)))
    path = tmp_path / f"{form}.csv"
    if form == "bom":
        path.write_text(text, encoding="utf-8-sig")
    elif form == "quoted":
        path.write_text("\n".join(",".join(f'"{c}"' for c in r) for r in rows) + "\n")
    else:
        path.write_bytes(text.replace("\n", "\r\n").encode())
    cal = str(line / "calibration.json")
    assert main(["replay", cal, str(line / "stream.csv"), "-o", str(tmp_path / "a.csv")]) == 0
    assert main(["replay", cal, str(path), "-o", str(tmp_path / "b.csv")]) == 0
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()


# --- plausible heights (docs/spec.md §3) --------------------------------------------------------

@pytest.mark.parametrize("height", [1e8, 1351.0, 5e3])
def test_session_refuses_a_height_above_the_robots_reach(tmp_path, capsys, height):
    """Before: a height of 1e8 mm was valid for `check`; `calibrate` then exited 3 with a
    dozen reasons (camera looking away, outliers, 'check the encoder's bits')."""
    doc = session_doc()
    target = doc["observations"][0]["target"]
    for o in doc["observations"]:
        if o["target"] == target:
            o["height"] = height
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert "s.json, observation 0, field 'height'" in err and "1350 mm" in err


def test_session_takes_a_tall_gauge_block_within_reach(tmp_path, capsys):
    doc = session_doc()
    sights = [o for o in doc["observations"] if o["type"] == "sight"]
    sights[0]["target"], sights[0]["height"] = "TALL", 1300.0
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    assert main(["check", str(path)]) == 0


def test_predict_refuses_a_height_above_the_robots_reach(tmp_path, capsys):
    """Before: a row at 1e7 mm came out as an unreachable target, exit 0."""
    cal, path = _predict_input(tmp_path, "1000")
    rows = [r.split(",") for r in path.read_text().splitlines()]
    rows[1][rows[0].index("u")] = "1000"
    rows[2][rows[0].index("height")] = "1e7"
    path.write_text("\n".join(",".join(r) for r in rows) + "\n")
    assert main(["predict", str(cal), str(path)]) == 2
    assert "in.csv, row 2, field 'height'" in capsys.readouterr().err


# --- a camera flagged by `sortcal intrinsics` -----------------------------------------------------

def test_intrinsics_exit_3_file_says_it_is_not_trusted(tmp_path, capsys):
    """Before: the file of an exit 3 looked like any other camera file (only a `warnings`
    list nobody reads); now `trusted: false` and a line saying so on stderr."""
    from pathlib import Path
    photos = sorted(str(p) for p in (Path(__file__).parent / "data" / "charuco").glob("img_0*.jpg"))
    out = tmp_path / "camera.json"
    assert main(["intrinsics", *photos, "--board", "charuco", "--squares", "5", "7",
                 "--square-mm", "40", "--marker-mm", "20", "--dictionary", "DICT_6X6_250",
                 "-o", str(out)]) == 3
    cam = json.loads(out.read_text())["camera"]
    assert cam["trusted"] is False and cam["warnings"]
    assert "trusted: false" in capsys.readouterr().err


def test_check_and_calibrate_repeat_a_flagged_cameras_warnings(tmp_path, capsys):
    """Before: a session holding that camera calibrated without a word about it."""
    doc = session_doc()
    doc["camera"].update(trusted=False, warnings=["too few views: 4 < 8"])
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    assert main(["check", str(path)]) == 0
    assert "flagged by sortcal intrinsics" in capsys.readouterr().err
    assert main(["calibrate", str(path), "-o", str(tmp_path / "c.json"), "--quiet",
                 "--method", "paper-lsq"]) == 3           # written, flagged (round 8: was 0)
    assert "too few views: 4 < 8" in capsys.readouterr().err


@pytest.fixture
def belt_argv(line):
    return ["controller-sim", "--listen", "tcp://127.0.0.1:0", "--cell",
            str(line / "calibration.json"), "--belt"]


def test_controller_sim_refuses_a_belt_reading_the_counter_cannot_give(line, tmp_path, capsys,
                                                                      belt_argv, no_serving):
    """Before: a 20-digit reading passed the check, genfromtxt made a float of it and the
    controller served on a garbage encoder (exit 0)."""
    rows = (line / "belt.csv").read_text().splitlines()
    head, first = rows[0].split(","), rows[1].split(",")
    first[head.index("encoder")] = "9" * 20
    path = tmp_path / "belt.csv"
    path.write_text("\n".join([rows[0], ",".join(first), *rows[2:]]) + "\n")
    assert main([*belt_argv, str(path)]) == 2
    err = capsys.readouterr().err
    assert "belt.csv, row 1, field 'encoder'" in err and "counter's range" in err


@pytest.fixture
def no_serving(monkeypatch):
    """controller-sim builds its controller and returns at once (the controller in ``got``)."""
    import studies.controller_sim as sim
    got = {}
    monkeypatch.setattr(sim, "serve", lambda controller, *a, **k: got.setdefault("c", controller)
                        and {"picks": 0, "picked": 0, "missed": 0, "expired": 0,
                             "duplicate_picks": 0})
    return got


def test_controller_sim_reads_the_belt_file_its_check_passed(line, tmp_path, belt_argv,
                                                             no_serving):
    """Before: a belt.csv with a BOM passed the check, then genfromtxt's reader refused it
    ('no field of name t_s'); now the checked columns are the ones the controller uses."""
    import studies.controller_sim as sim
    got = no_serving
    path = tmp_path / "belt.csv"
    path.write_text((line / "belt.csv").read_text(), encoding="utf-8-sig")
    assert main([*belt_argv, str(path)]) == 0
    assert isinstance(got["c"].encoder, sim.BeltEncoder)


def test_predict_refuses_camera_points_in_metres(tmp_path, capsys):
    """Before: a cam_x, cam_y, cam_z file in metres gave the right positions (only the ray is
    used) with a u95 of 233 mm instead of 0.3 mm, exit 0; the session reader refuses such a
    point ('is the file in metres?'), predict now too."""
    from tests.helpers import small_cell
    cell = small_cell(sighting="camera_xyz")
    s = tmp_path / "s.json"
    s.write_text(json.dumps(cell.session))
    cal = tmp_path / "cal.json"
    assert main(["calibrate", str(s), "-o", str(cal), "--method", "paper-lsq", "--quiet"]) == 0
    rows = cell.sightings_rows("camera_xyz")
    head = list(rows[0])
    lines = [",".join(head)] + [",".join(str(r[c] / 1000 if c.startswith("cam_") else r[c])
                                         for c in head) for r in rows]
    path = tmp_path / "in.csv"
    path.write_text("\n".join(lines) + "\n")
    assert main(["predict", str(cal), str(path)]) == 2
    err = capsys.readouterr().err
    assert "in.csv, row 1, field 'cam_z'" in err and "metres" in err


@pytest.mark.parametrize("argv, option", [
    (["simulate", "-o", "x", "--seed", "1_0"], "--seed"),
    (["simulate", "-o", "x", "--touch-noise", "0_5"], "--touch-noise"),
    (["commission", "next", "s.json", "--tolerance", "١"], "--tolerance"),
    (["commission", "serve", "s.json", "--port", "80_80"], "--port"),
    (["study", "crb", "-o", "c.json", "--draws", "１２", "--workers", "-1"], "--draws")])
def test_number_options_refuse_python_only_numbers(tmp_path, monkeypatch, capsys, argv, option):
    """Before: argparse's float/int read '1_0' as 10 and Unicode digits as digits."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert f"argument {option}: invalid" in capsys.readouterr().err


def test_number_options_still_read_what_people_type(tmp_path, capsys):
    assert main(["simulate", "-o", str(tmp_path / "s"), "--seed", "+3", "--targets", "8",
                 "--touch-noise", ".3", "--pixel-noise", "3e-1", "--validation", "5"]) == 0


def test_status_http_port_in_unicode_digits_is_refused():
    from calib.errors import InputError
    from runtime.options import check_port
    with pytest.raises(InputError, match="not ASCII digits"):
        check_port("127.0.0.1:٨٠٨٠", "--status-http")
    check_port("127.0.0.1:0", "--status-http")


def test_a_column_named_twice_is_refused_by_every_csv_reader(tmp_path, line, capsys):
    """Before: the session and stream readers took the first of two 'x' (or 'u') columns, the
    predict reader the last, silently."""
    d = _csv_session(tmp_path, "50")
    text = (d / "touches.csv").read_text().splitlines()
    (d / "touches.csv").write_text("\n".join([text[0] + ",x"] + [r + ",0" for r in text[1:]]) + "\n")
    assert main(["check", str(d)]) == 2
    assert "touches.csv, field 'x': column named twice" in capsys.readouterr().err
    rows = (line / "stream.csv").read_text().splitlines()
    path = tmp_path / "s.csv"
    path.write_text("\n".join([rows[0] + ",u"] + [r + ",1" for r in rows[1:]]) + "\n")
    assert main(["replay", str(line / "calibration.json"), str(path), "-o",
                 str(tmp_path / "t.csv")]) == 2
    assert "s.csv, field 'u': column named twice" in capsys.readouterr().err


@pytest.mark.parametrize("edit, words", [
    (lambda text: text.replace('"encoder_scale_mm_per_count": ',
                               '"encoder_scale_mm_per_count": ' + "9" * 5000 + ", \"x\": "),
     "not valid JSON"),
    (lambda text: "[" * 100_000 + text, "nested too deeply"),
    (lambda text: text.replace('"belt_to_robot": ', '"belt_to_robot": [[1, 0], [0, 1], [0, 0]], '
                                                    '"x": ', 1), "field 'belt_to_robot'")])
def test_controller_sim_checks_a_truth_file_like_a_calibration(tmp_path, capsys, no_serving,
                                                               edit, words):
    """Before: a truth file was read with json.load and no check (6000 digits: ValueError,
    deep nesting: RecursionError, tracebacks; a 3×2 belt_to_robot served)."""
    from tests.helpers import small_cell
    text = json.dumps(small_cell().truth_dict())
    path = tmp_path / "truth.json"
    path.write_text(edit(text))
    assert main(["controller-sim", "--listen", "tcp://127.0.0.1:0", "--cell", str(path)]) == 2
    err = capsys.readouterr().err
    assert "truth.json" in err and words in err, err


def test_controller_sim_names_the_true_robot_field(tmp_path, capsys, no_serving):
    from tests.helpers import small_cell
    doc = small_cell().truth_dict()
    doc["robot"]["true"]["forearm"] = -5
    path = tmp_path / "truth.json"
    path.write_text(json.dumps(doc))
    assert main(["controller-sim", "--listen", "tcp://127.0.0.1:0", "--cell", str(path)]) == 2
    assert "field 'robot.true.forearm'" in capsys.readouterr().err
    doc["robot"]["true"]["forearm"] = doc["robot"]["nominal"]["forearm"]
    path.write_text(json.dumps(doc))
    assert main(["controller-sim", "--listen", "tcp://127.0.0.1:0", "--cell", str(path)]) == 0
    assert no_serving["c"] is not None


@settings(max_examples=300, deadline=None)
@given(text=st.one_of(st.text(max_size=12), st.floats().map(repr), st.integers().map(str),
                      st.text(" \t\xa0\u2003", max_size=2).map(lambda b: b + "5" + b),
                      st.from_regex(r"[+-]?[0-9_٠-٩０-９.eE]{1,8}", fullmatch=True)))
def test_what_the_grammar_reads_is_plain_ascii_and_what_python_reads(text):
    """Any text: read only if it is ASCII without '_' (blanks around it aside), and then as
    Python reads it; what it refuses raises ValueError (never another exception)."""
    try:
        value = parse_float(text)
    except ValueError:
        return
    assert text.strip().isascii() and "_" not in text        # blanks around: any whitespace
    assert value == float(text) or (value != value and float(text) != float(text))


@pytest.mark.parametrize("separator", ["\x1c", "\x1d", "\x1e", "\x1f"])
def test_information_separators_are_not_blanks(separator):
    """``str.strip`` removes U+001C–U+001F, ``float`` refuses them: a cell '0\\x1f' is garbage."""
    for text in ("0" + separator, separator + "5", separator + "7" + separator):
        with pytest.raises(ValueError):
            parse_float(text)
        with pytest.raises(ValueError):
            parse_int(text)
    assert parse_float(" \t5\u2003") == 5.0 and parse_int("\xa07 ") == 7

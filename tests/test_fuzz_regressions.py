"""One regression test per input item of issue 11 that the readers and the command line handle.

Each used to print a traceback or return exit 0 with something wrong; each must now end with
exit 2 and a message naming file, observation/row and field (or, for predict's unreachable
rows and duplicates, exit 0 with the right output).
"""
import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from calib.calfile import load_calibration
from calib.session import load_session
from tests.fuzzing import run_cli, write_csv_session
from tests.helpers import session_doc


@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    d = tmp_path_factory.mktemp("reg")
    for argv in (["simulate", "-o", d / "cell", "--seed", "4", "--targets", "10", "--validation", "30"],
                 ["calibrate", d / "cell" / "session.json", "-o", d / "cal.json", "--quiet"]):
        assert run_cli(argv)[0] == 0
    return d


def cli(*argv):
    status, tb, hung, err = run_cli(list(argv))
    assert tb is None and not hung, tb
    return status, err


def refused(err, *words):
    assert "error:" in err, err
    for w in words:
        assert w in err, (w, err)


def write_json(path, doc):
    path.write_text(json.dumps(doc, allow_nan=True))
    return path


def predict_rows_with(cell, tmp_path, edit):
    """The cell's held-out rows, edited, written to a predict input file."""
    rows = list(csv.DictReader((cell / "cell" / "sightings.csv").open()))
    edit(rows)
    path = tmp_path / "rows.csv"
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return path


def touch_index(doc, k=0):
    return [i for i, o in enumerate(doc["observations"]) if o["type"] == "touch"][k]


# --- tracebacks seen -----------------------------------------------------------------------
def test_predict_unreachable_rows_come_out_unreachable(cell, tmp_path):
    def under_the_camera(rows):                       # not carried yet: out of reach
        for r in rows[:4]:
            r["encoder_now"] = r["encoder_seen"]

    path = predict_rows_with(cell, tmp_path, under_the_camera)
    status, _ = cli("predict", cell / "cal.json", path, "-o", tmp_path / "out.csv")
    assert status == 0
    out = list(csv.DictReader((tmp_path / "out.csv").open()))
    assert [r["reachable"] for r in out[:4]] == ["false"] * 4
    assert all(r["cmd_x"] == "" and r["u95_mm"] == "" for r in out[:4])
    assert all(r["reachable"] == "true" and float(r["u95_mm"]) > 0 for r in out[4:])


@pytest.mark.parametrize("text, words", [
    ('{"format": "sortcal-session/1", "x": ' + "9" * 5000 + "}", ["not valid JSON", "digits"]),
    ("[" * 100_000 + "]" * 100_000, ["nested too deeply"]),
])
def test_session_json_text_that_python_cannot_parse(tmp_path, text, words):
    path = tmp_path / "s.json"
    path.write_text(text)
    status, err = cli("check", path)
    assert status == 2
    refused(err, str(path), *words)


@pytest.mark.parametrize("field, value", [("height", 10 ** 400), ("encoder", 10 ** 30),
                                          ("encoder", 2 ** 64 + 1)])
def test_session_integers_beyond_float_and_int64(tmp_path, field, value):
    doc = session_doc()
    i = touch_index(doc)
    doc["observations"][i][field] = value
    status, err = cli("check", write_json(tmp_path / "s.json", doc))
    assert status == 2
    refused(err, f"observation {i}", f"field '{field}'")


def test_csv_session_bad_bytes_and_huge_fields(tmp_path):
    d = tmp_path / "dir"
    write_csv_session(session_doc(), d)
    good = (d / "touches.csv").read_bytes()
    (d / "touches.csv").write_bytes(good[:60] + b"\xff\xfe" + good[60:])
    status, err = cli("check", d)
    assert status == 2
    refused(err, "touches.csv", "UTF-8")
    lines = good.decode().splitlines()
    lines[2] = lines[2].replace(",", ',"' + "7" * 200_000 + '",', 1)
    (d / "touches.csv").write_text("\n".join(lines) + "\n")
    status, err = cli("check", d)
    assert status == 2
    refused(err, "touches.csv", "row", "field larger than field limit")


@pytest.mark.parametrize("value", ["a", [1, 2], [1, 2, "x"], {"a": 1}, [[0], [0], [0]]])
def test_nominal_joint_offset_of_wrong_type_or_length(tmp_path, value):
    doc = session_doc()
    doc["robot"]["nominal"]["joint_offset_deg"] = value
    status, err = cli("check", write_json(tmp_path / "s.json", doc))
    assert status == 2
    refused(err, "robot.nominal.joint_offset_deg")


def test_three_marks_sharing_one_target_id(tmp_path):
    doc = session_doc()
    ids = [o["target"] for o in doc["observations"]]
    first, others = ids[0], sorted(set(ids))[1:3]
    height = next(o.get("height", 0) for o in doc["observations"] if o["target"] == first)
    for o in doc["observations"]:
        if o["target"] in others:
            o["target"], o["height"] = first, height
    path = write_json(tmp_path / "s.json", doc)
    for command in (["check"], ["calibrate", "-o", tmp_path / "c.json", "--method", "paper-lsq"]):
        status, err = cli(command[0], path, *command[1:])
        assert status == 2
        refused(err, "field 'target'", repr(first), "one physical mark")
        assert not (tmp_path / "c.json").exists()


def _touches_by_target(doc):
    out = {}
    for i, o in enumerate(doc["observations"]):
        if o["type"] == "touch":
            out.setdefault(o["target"], []).append(i)
    return out


def _merge_into(doc, target, others, to_front=()):
    """Relabel the touches of ``others`` as ``target`` (its height); move ``to_front`` first."""
    height = next(o["height"] for o in doc["observations"] if o["target"] == target)
    for o in doc["observations"]:
        if o["target"] in others:
            o["target"], o["height"] = target, height
    obs = doc["observations"]
    doc["observations"] = [obs[i] for i in to_front] + [o for i, o in enumerate(obs)
                                                         if i not in to_front]


def test_several_marks_under_one_id_with_the_first_touch_the_odd_one_out(tmp_path):
    doc = session_doc()
    by_target = _touches_by_target(doc)
    main = next(t for t, ix in by_target.items() if len(ix) >= 3)
    singles = [t for t, ix in by_target.items() if len(ix) == 1][:2]
    _merge_into(doc, main, singles, to_front=by_target[singles[0]])
    status, err = cli("check", write_json(tmp_path / "s.json", doc))
    assert status == 2
    refused(err, "observation 0, field 'target'", repr(main), "one physical mark",
            "1 more touch(es)")


@pytest.mark.parametrize("which", [0, 1, -1])            # first, middle, last touch of a target
@pytest.mark.parametrize("corrupt", [lambda e: 1000, lambda e: 2 ** 32 - 5, lambda e: 2 ** 32 - e],
                         ids=["small int", "large int", "sign flip"])
def test_one_corrupted_encoder_reading_passes_the_reader(which, corrupt):
    """The fit flags and excludes it (tests/test_trust.py); the reader must let it through."""
    from calib.session import session_from_dict

    doc = session_doc()
    touches = next(ix for ix in _touches_by_target(doc).values() if len(ix) >= 3)
    i = touches[which]
    doc["observations"][i]["encoder"] = corrupt(doc["observations"][i]["encoder"])
    assert i in session_from_dict(doc).touches.obs_index.tolist()


def test_two_gross_touches_of_one_target_are_refused(tmp_path):
    doc = session_doc()
    target, touches = next((t, ix) for t, ix in _touches_by_target(doc).items() if len(ix) >= 3)
    for i in touches[1:]:
        doc["observations"][i]["encoder"] = 1000 + 10 ** 6 * i
    status, err = cli("check", write_json(tmp_path / "s.json", doc))
    assert status == 2
    refused(err, "field 'target'", repr(target), "one physical mark")


def test_huge_distortion_is_refused_before_opencv(tmp_path):
    doc = session_doc()
    doc["camera"]["dist"] = [1e6, 0, 0, 0, 0]
    path = write_json(tmp_path / "s.json", doc)
    status, err = cli("calibrate", path, "-o", tmp_path / "c.json", "--method", "paper-lsq")
    assert status == 2
    refused(err, "camera.dist", "cannot be inverted")


def test_replay_ignores_a_garbled_truth_id(tmp_path):
    d = tmp_path / "st"
    assert cli("simulate-stream", "-o", d, "--lumps", "5")[0] == 0
    lines = (d / "stream.csv").read_text().splitlines()
    col = lines[0].split(",").index("truth_id")
    for k, junk in zip(range(1, 4), ["1e5", "x", "9" * 30], strict=True):
        parts = lines[k].split(",")
        parts[col] = junk
        lines[k] = ",".join(parts)
    (d / "stream.csv").write_text("\n".join(lines) + "\n")
    assert cli("replay", d / "calibration.json", d / "stream.csv", "-o", tmp_path / "t.csv")[0] == 0


@pytest.mark.parametrize("column, value, words", [
    ("encoder_seen", str(2 ** 64), "64 bits"), ("encoder_now", str(2 ** 40), "32-bit"),
    ("encoder_seen", "-5", "unsigned"), ("u", "99999", "outside the image"),
    ("v", "-3", "outside the image")])
def test_predict_input_refused_like_the_session_reader(cell, tmp_path, column, value, words):
    path = predict_rows_with(cell, tmp_path, lambda rows: rows[2].__setitem__(column, value))
    status, err = cli("predict", cell / "cal.json", path, "-o", tmp_path / "o.csv")
    assert status == 2
    refused(err, str(path), "row 3", words)
    assert not (tmp_path / "o.csv").exists()


def _cal_doc(cell):
    return json.loads((cell / "cal.json").read_text())


def test_output_folder_missing_or_unwritable(cell, tmp_path):
    session = cell / "cell" / "session.json"
    for out in (tmp_path / "no" / "such" / "cal.json", "/proc/sortcal/cal.json"):
        status, err = cli("calibrate", session, "-o", out)
        assert status == 2
        refused(err, "field '-o'")
    assert not (tmp_path / "no").exists()              # never a silent mkdir of a parent
    status, err = cli("simulate", "-o", tmp_path / "no" / "cell")
    assert status == 2 and not (tmp_path / "no").exists()
    assert cli("simulate", "-o", tmp_path / "new-cell", "--targets", "6")[0] == 0   # DIR itself: made


def test_broken_pipe_is_quiet(cell):
    """The reader of stdout is gone before the output is written (``… | head -1`` on a long
    output, here ``| true``): no traceback, status 1."""
    r = subprocess.run(f"{sys.executable} -m calib.cli predict {cell / 'cal.json'} "
                       f"{cell / 'cell' / 'sightings.csv'} | true; echo status ${{PIPESTATUS[0]}} >&2",
                       shell=True, executable="/bin/bash", capture_output=True, text=True, timeout=120)
    assert "Traceback" not in r.stderr and "BrokenPipe" not in r.stderr, r.stderr
    assert "status 1" in r.stderr, r.stderr


def test_broken_pipe_in_process(monkeypatch, capsys):
    from calib import cli as cli_module

    def broken(args):
        raise BrokenPipeError()

    monkeypatch.setattr(cli_module, "build_parser", _parser_with(broken))
    assert cli_module.main(["boom"]) == 1


def _parser_with(func):
    import argparse

    def build():
        p = argparse.ArgumentParser()
        sub = p.add_subparsers(dest="command")
        sub.add_parser("boom").set_defaults(func=func)
        return p
    return build


@pytest.mark.parametrize("argv, status, touches", [
    (["--targets", "10"], 0, 22), (["--touches", "7"], 0, 7),
    (["--targets", "10", "--touches", "40"], 2, None), (["--targets", "1"], 2, None)])
def test_simulate_derives_or_refuses_touch_counts(tmp_path, argv, status, touches):
    got, err = cli("simulate", "-o", tmp_path / "c", *argv)
    assert got == status, err
    if touches is not None:
        doc = json.loads((tmp_path / "c" / "session.json").read_text())
        assert sum(o["type"] == "touch" for o in doc["observations"]) == touches
    else:
        refused(err, "--t")


# --- silently wrong before -----------------------------------------------------------------
def _metres(doc):
    nominal = doc["robot"]["nominal"]
    for k in ("base_radius", "platform_radius", "upper_arm", "forearm"):
        nominal[k] = nominal[k] / 1000
    nominal["tool"] = [v / 1000 for v in nominal["tool"]]
    for o in doc["observations"]:
        if "tcp" in o:
            o["tcp"] = [v / 1000 for v in o["tcp"]]
        o["height"] = o.get("height", 0) / 1000


def _radians(doc):
    for o in doc["observations"]:
        if "joints_deg" in o:
            o["joints_deg"] = [float(np.radians(v)) for v in o["joints_deg"]]
            o.pop("tcp", None)


@pytest.mark.parametrize("convert, words", [(_metres, ["robot.nominal", "metres"]),
                                            (_radians, ["field 'joints_deg'", "radians"])])
def test_wrong_scale_under_the_right_label(tmp_path, convert, words):
    doc = session_doc()
    convert(doc)
    path = write_json(tmp_path / "s.json", doc)
    for argv in (["check", path], ["calibrate", path, "-o", tmp_path / "c.json"]):
        status, err = cli(*argv)
        assert status == 2
        refused(err, str(path), *words)
    assert not (tmp_path / "c.json").exists()


def test_tcp_in_metres_with_a_millimetre_robot(tmp_path):
    doc = session_doc()
    i = touch_index(doc)
    for o in doc["observations"]:
        if o["type"] == "touch":
            o.pop("joints_deg", None)
            o["tcp"] = [v / 1000 for v in o["tcp"]]
    status, err = cli("check", write_json(tmp_path / "s.json", doc))
    assert status == 2
    refused(err, f"observation {i}", "field 'tcp'", "metres")


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["camera_to_belt"][0].__setitem__(1, d["camera_to_belt"][0][1] + 0.02), "camera_to_belt"),
    (lambda d: d["robot"]["calibrated"].__setitem__("upper_arm", [-400.0, 400.0, 400.0]),
     "robot.calibrated.upper_arm"),
    (lambda d: d["covariance"]["matrix"][0].__setitem__(0, -1.0), "covariance.matrix"),
    (lambda d: d.__setitem__("encoder_scale_mm_per_count", "0.05"), "encoder_scale_mm_per_count"),
    (lambda d: d["belt_to_robot"][0].__setitem__(3, "0"), "belt_to_robot[0][3]"),
    (lambda d: d.__setitem__("runtime", {"min_hits": 0}), "runtime.min_hits"),
    (lambda d: d.__setitem__("runtime", {"sigma_det_mm": "2"}), "runtime.sigma_det_mm"),
    (lambda d: d["covariance"]["names"].__setitem__(0, "belt.nonsense"), "covariance.names[0]"),
    (lambda d: d["covariance"]["names"].__setitem__(1, d["covariance"]["names"][0]),
     "covariance.names[1]"),
    (lambda d: d.__setitem__("residuals", [1, 2, 3]), "residuals"),
])
def test_calibration_files_that_cannot_be_right(cell, tmp_path, edit, field):
    """Sheared rotations, negative arms, non-PSD covariance, strings for numbers, a bad
    runtime block; unknown or duplicate covariance names and list-valued residuals (tracebacks)."""
    doc = _cal_doc(cell)
    edit(doc)
    path = write_json(tmp_path / "cal.json", doc)
    status, err = cli("predict", path, cell / "cell" / "sightings.csv")
    assert status == 2
    refused(err, str(path), f"field '{field}'")


def test_a_written_calibration_passes_its_own_validation(cell):
    cal = load_calibration(cell / "cal.json")
    assert cal.covariance is not None and cal.calibrated is not None


def test_check_on_a_csv_directory_counts_touches_with_both(tmp_path, capsys):
    d = tmp_path / "dir"
    doc = session_doc()
    write_csv_session(doc, d)
    status, _ = cli("check", d)
    assert status == 0
    n = sum(o["type"] == "touch" for o in doc["observations"])
    s = load_session(d)
    assert s.touches.with_both.sum() == n


def test_missing_height_column_blames_the_file_without_it(tmp_path):
    d = tmp_path / "dir"
    doc = session_doc()
    for o in doc["observations"]:
        o["height"] = 50.0
    write_csv_session(doc, d)
    rows = list(csv.reader((d / "sightings.csv").open()))
    (d / "sightings.csv").write_text("\n".join(",".join(r[:2] + r[3:]) for r in rows) + "\n")
    status, err = cli("check", d)
    assert status == 2
    refused(err, "sightings.csv", "field 'height'", "sightings.csv has no 'height' column",
            "touches.csv row")


def test_simulate_writes_its_directory_as_one_unit(tmp_path, monkeypatch):
    import studies.cli.simulate as sc

    out = tmp_path / "cell"
    assert cli("simulate", "-o", out, "--targets", "6", "--seed", "1")[0] == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def dies_after_one_file(cell, d):
        (d / "session.json").write_text("{}")
        raise KeyboardInterrupt          # a kill half-way through the run's files

    monkeypatch.setattr(sc, "write_cell", dies_after_one_file)
    assert run_cli_raw(["simulate", "-o", out, "--targets", "6", "--seed", "2"]) == 130  # Ctrl-C
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before     # the old run, whole
    assert [p.name for p in tmp_path.iterdir()] == ["cell"]               # no temporary debris
    (out / "mine.txt").write_text("keep")
    status, err = cli("simulate", "-o", out, "--targets", "6")
    assert status == 2 and (out / "mine.txt").read_text() == "keep"
    refused(err, "holds other files")


def run_cli_raw(argv):
    from calib.cli import main
    return main([str(a) for a in argv])


def test_exact_duplicates_are_counted_once(tmp_path, caplog):
    doc = session_doc()
    i = touch_index(doc, 2)
    n_before = len(load_session(write_json(tmp_path / "a.json", doc)).touches)
    doc["observations"].insert(i + 1, json.loads(json.dumps(doc["observations"][i])))
    with caplog.at_level("WARNING"):
        s = load_session(write_json(tmp_path / "s.json", doc))
    assert len(s.touches) == n_before and s.counts()["duplicates"] == 1
    assert s.duplicates == [f"observation {i + 1} repeats observation {i}"]
    assert "duplicate" in caplog.text
    status, _ = cli("check", tmp_path / "s.json")
    assert status == 0


def test_honest_sessions_pass_the_one_mark_check():
    from calib.session import session_from_dict
    from studies.cell import make_cell

    for kw in ({"misplaced_touches": 2}, {"delta_error_scale": 3.0}, {"encoder_wrap": True},
               {"misplaced_touches": 1, "misplace_mm": 200.0}):
        cell = make_cell(seed=3, n_targets=10, n_touches=26, n_validation=5, **kw)
        session_from_dict(cell.session)                 # a mis-touch (even 200 mm) is the fit's
    doc = session_doc()
    first = doc["observations"][0]["target"]
    doc["observations"] = [o for o in doc["observations"] if o["target"] == first]
    assert len(session_from_dict(doc).touches) >= 2     # one target: belt motion unknown, no verdict


@pytest.mark.parametrize("option", [["--touch-noise", "inf"], ["--pixel-noise", "1e300"],
                                    ["--prior-angle", "1e-300"], ["--xyz-noise", "inf", "1"],
                                    ["--touch-noise", "nan"]])
def test_calibrate_settings_outside_plausible_ranges(cell, tmp_path, option):
    status, err = cli("calibrate", cell / "cell" / "session.json", "-o", tmp_path / "c.json", *option)
    assert status == 2 and not (tmp_path / "c.json").exists()
    refused(err, f"field '{option[0]}'")


@pytest.mark.parametrize("option", [["--targets", "100000"], ["--seed", "-1"],
                                    ["--set", 'n_targets="x"'], ["--pixel-noise", "1e300"]])
def test_simulate_figures_outside_what_a_cell_can_be(tmp_path, option):
    status, err = cli("simulate", "-o", tmp_path / "c", *option)
    assert status == 2 and not (tmp_path / "c").exists()
    refused(err, "field '--")


def test_a_killed_writer_leaves_no_debris(tmp_path):
    """A writer killed mid-write leaves .NAME.PID.*.tmp; the next write removes it."""
    from calib.atomic import write_text_atomic

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True).stdout.strip()
    (tmp_path / f".t.csv.{dead}.abc.tmp").write_text("half")
    (tmp_path / f".t.csv.{os.getppid()}.abc.tmp").write_text("a live writer's")
    write_text_atomic(tmp_path / "t.csv", "a,b\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == [f".t.csv.{os.getppid()}.abc.tmp", "t.csv"]


def test_simulate_into_the_current_directory_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    status, err = cli("simulate", "-o", ".", "--targets", "6")
    assert status == 2 and list(tmp_path.iterdir()) == []
    refused(err, "current directory")

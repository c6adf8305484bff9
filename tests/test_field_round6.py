"""A demanding new user, round 6: what the command line did with other programs' files, wrong
option combinations and interruptions, each checked to fail on the code before its fix."""
import os
import subprocess
import sys

import pytest



def _sortcal(args, cwd, timeout=240, env=None):
    return subprocess.run([sys.executable, "-m", "calib.cli", *args], cwd=cwd, text=True,
                          capture_output=True, timeout=timeout,
                          env={**os.environ, "OPENBLAS_NUM_THREADS": "1", **(env or {})})


def test_study_crb_shows_progress_not_dask_logs(tmp_path):
    """Before: ~30 'sortcal: INFO:' lines of dask.distributed (scheduler, nannies, workers
    registered and closed) on stderr, and the scheduler's HTTP server on the fixed port 8787."""
    r = _sortcal(["study", "crb", "-o", "crb.json", "--draws", "2", "--workers", "1",
                  "--no-progress"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "INFO" not in r.stderr and "8787" not in r.stderr, r.stderr
    assert (tmp_path / "crb.json").exists()


def test_ctrl_c_is_exit_130_without_a_traceback(tmp_path):
    """Before: Ctrl-C printed Python's KeyboardInterrupt traceback (every command). Sent once
    the command has used 2 s of CPU (2 s of wall time on an idle machine; at load 20 that was
    still its imports, and the test judged a Ctrl-C in them)."""
    import signal

    from tests.helpers import wait_for_cpu
    p = subprocess.Popen([sys.executable, "-m", "calib.cli", "simulate-stream", "-o", "d",
                          "--lumps", "100000"], cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    wait_for_cpu(p, 2.0)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "interrupted" in err, err     # 14 s of work, stopped at 2 s
    assert "Traceback" not in err, err
    assert not (tmp_path / "d").exists() and not list(tmp_path.iterdir())   # no half-built DIR


def test_ctrl_c_during_mcmc_waits_for_the_chunk():
    """Before: raised inside the log-probability, emcee printed its own traceback and every
    walker's parameters (stdout) before `uncertainty` ended."""
    import signal

    from calib.uncertainty.mcmc import _interrupt_between_chunks
    with pytest.raises(KeyboardInterrupt):
        with _interrupt_between_chunks():
            os.kill(os.getpid(), signal.SIGINT)      # not raised here, inside emcee's call
            inside = True
    assert inside and signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_study_workers_ignore_ctrl_c():
    """Before: Ctrl-C reached the dask worker processes too, each printing a traceback."""
    import signal

    from studies.montecarlo.runner import _workers_ignore_ctrl_c
    with _workers_ignore_ctrl_c():
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


# --- study score: the truth file and the predictions (found by tests/test_fuzz_readers.py) ------

@pytest.fixture(scope="module")
def scored_cell(tmp_path_factory):
    from calib.cli import main
    d = tmp_path_factory.mktemp("score")
    assert main(["simulate", "-o", str(d / "c"), "--targets", "8", "--validation", "10"]) == 0
    assert main(["calibrate", str(d / "c" / "session.json"), "-o", str(d / "cal.json"),
                 "--method", "paper-lsq", "--quiet"]) == 0
    assert main(["predict", str(d / "cal.json"), str(d / "c" / "sightings.csv"), "-o",
                 str(d / "p.csv")]) == 0
    return d


@pytest.mark.parametrize("edit, field", [
    (lambda t: t["validation"][0].update(target_robot=[1, "x", 3]),
     "validation[0].target_robot[1]"),
    (lambda t: t["validation"][1].update(target_robot=[1, 2]), "validation[1].target_robot"),
    (lambda t: t["validation"].__setitem__(0, 7), "validation[0].id"),
    (lambda t: t["robot"]["true"].update(upper_arm=[400, 400]), "robot.true.upper_arm"),
    (lambda t: t["robot"].pop("nominal"), "robot.nominal"),
    (lambda t: t.__setitem__("validation", {"a": 1}), "validation")])
def test_study_score_names_the_field_of_a_broken_truth_file(scored_cell, tmp_path, capsys, edit,
                                                            field):
    """Before: tracebacks (TypeError, 'inhomogeneous shape', ufunc 'subtract' on a string)."""
    import json

    from calib.cli import main
    truth = json.loads((scored_cell / "c" / "truth.json").read_text())
    edit(truth)
    path = tmp_path / "truth.json"
    path.write_text(json.dumps(truth))
    assert main(["study", "score", str(path), str(scored_cell / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert f"truth.json, field '{field}'" in err and "Traceback" not in err, err


def test_study_score_names_the_column_of_a_bad_prediction(scored_cell, tmp_path, capsys):
    from calib.cli import main
    lines = (scored_cell / "p.csv").read_text().splitlines()
    head = lines[0].split(",")
    row = lines[2].split(",")
    row[head.index("cmd_y")] = "1_0"
    path = tmp_path / "p.csv"
    path.write_text("\n".join([lines[0], lines[1], ",".join(row)]) + "\n")
    assert main(["study", "score", str(scored_cell / "c" / "truth.json"), str(path)]) == 2
    assert "p.csv, row 2, field 'cmd_y'" in capsys.readouterr().err


@pytest.mark.parametrize("cell, header_extra, words", [
    ("1e308", "", "row 2, field 'cmd_z': 1e+308 mm is not a robot command"),
    ("inf", "", "row 2, field 'cmd_z': inf mm is not a robot command"),
    (None, ",id", "field 'id': column named twice"),
])
def test_study_score_refuses_a_command_that_is_no_position(scored_cell, tmp_path, capsys, cell,
                                                          header_extra, words):
    """Before: a command of 1e308 mm counted as 'without a command' (exit 0, numpy overflow
    warnings on stderr), and a header naming 'id' twice was read (lead, round 6)."""
    from calib.cli import main
    lines = (scored_cell / "p.csv").read_text().splitlines()
    head = lines[0].split(",")
    row = lines[2].split(",")
    if cell is not None:
        row[head.index("cmd_z")] = cell
    path = tmp_path / "p.csv"
    path.write_text("\n".join([lines[0] + header_extra, lines[1], ",".join(row)]) + "\n")
    assert main(["study", "score", str(scored_cell / "c" / "truth.json"), str(path)]) == 2
    err = capsys.readouterr().err
    assert words in err and "overflow" not in err, err


def test_detect_refuses_a_model_number_past_the_float_range(tmp_path, capsys):
    """Before: OverflowError from numpy (a traceback) for an integer like 10**400."""
    import json

    import cv2
    import numpy as np

    from calib.cli import main
    from perception.classify import DEFAULT_MODEL_PATH
    model = json.loads(DEFAULT_MODEL_PATH.read_text())
    model["means"][0][0] = 10 ** 400
    path = tmp_path / "m.json"
    path.write_text(json.dumps(model))
    image = tmp_path / "g.png"
    cv2.imwrite(str(image), np.full((64, 64), 100, np.uint8))
    assert main(["detect", str(image), "--classifier", str(path)]) == 2
    err = capsys.readouterr().err
    assert "m.json" in err and "field 'means'" in err, err


@pytest.mark.parametrize("content, words", [
    (b"image,encoder,t_s\na.png,100,0\nb.png,200,0.1\xff\n", "frames.csv: not a UTF-8 text file"),
    (b"image,encoder,t_s\na.png,100,0\nb.png,200,1_0\n", "frames.csv, row 2, field 't_s'"),
    (b"\xef\xbb\xbfimage,encoder,t_s\na.png,100,0\nb.png,1_00,0.1\n",
     "frames.csv, row 2, field 'encoder'")])
def test_run_reads_frames_csv_as_any_csv(tmp_path, capsys, content, words):
    """Before: a frames.csv that is not UTF-8 was a UnicodeDecodeError traceback; a BOM made
    the header '\\ufeffimage'; '1_0' read as 10 s."""
    import cv2
    import numpy as np

    from calib.cli import main
    assert main(["simulate-stream", "-o", str(tmp_path / "s"), "--lumps", "3"]) == 0
    d = tmp_path / "imgs"
    d.mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(d / name), np.full((48, 64), 120, np.uint8))
    (d / "frames.csv").write_bytes(content)
    assert main(["run", "--calibration", str(tmp_path / "s" / "calibration.json"), "--source",
                 str(d), "--controller", "tcp://127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err, err


# --- options that another option turns off -------------------------------------------------------

@pytest.mark.parametrize("option, words", [
    (["--stop-s", "3"], "unless --stop-every-s is > 0"),
    (["--reverse-mm", "50"], "unless --reverse-every-s is > 0"),
    (["--ramp-period-s", "5"], "unless --ramp-to-mm-s is > 0"),
    (["--k1", "0.01", "--from-cell"], "with --from-cell")])
def test_simulate_stream_refuses_an_option_that_would_be_ignored(tmp_path, capsys, option, words):
    """Before: `--stop-s 3` without `--stop-every-s` simulated a belt that never stops, exit 0."""
    from calib.cli import main
    assert main(["simulate-stream", "-o", str(tmp_path / "s"), "--lumps", "3", *option]) == 2
    err = capsys.readouterr().err
    assert f"field '{option[0]}'" in err and words in err and not (tmp_path / "s").exists()


@pytest.mark.parametrize("method, option", [("paper", ["--loss", "cauchy"]),
                                            ("paper-lsq", ["--touch-noise", "1"]),
                                            ("traditional", ["--prior-length", "5"]),
                                            ("paper-lsq", ["--xyz-noise", "0.2", "0.8"])])
def test_calibrate_refuses_joint_settings_for_the_papers_methods(tmp_path, capsys, method,
                                                                 option):
    """Before: ignored (the paper's methods have no loss, noise or priors), exit 0."""
    from calib.cli import main
    assert main(["calibrate", str(tmp_path / "missing.json"), "-o", str(tmp_path / "c.json"),
                 "--method", method, *option]) == 2
    err = capsys.readouterr().err
    assert f"field '{option[0]}'" in err and "only the joint methods" in err, err


@pytest.mark.parametrize("argv", [["detect", "{d}"], ["detect", "{img}", "--belt-image", "{d}"],
                                  ["intrinsics", "{d}", "--board", "chessboard", "--squares", "9",
                                   "6", "--square-mm", "25", "-o", "{d}/cam.json"]])
def test_an_image_folder_given_as_an_image_says_so(tmp_path, capsys, argv):
    """Before: 'no such image file' for a folder that exists."""
    import cv2
    import numpy as np

    from calib.cli import main
    d = tmp_path / "frames"
    d.mkdir()
    cv2.imwrite(str(tmp_path / "a.png"), np.full((64, 64), 120, np.uint8))
    args = [a.format(d=d, img=tmp_path / "a.png") for a in argv]
    assert main(args) == 2
    assert "is a directory, expected an image file" in capsys.readouterr().err


@pytest.mark.parametrize("shift, scale", [(0.5, 1.0), (0.0, 1000.0), (1e9, 1.0)])
def test_replay_picks_refuses_a_stream_whose_clock_is_not_its_truths(tmp_path, capsys, shift,
                                                                     scale):
    """Before: t_s shifted by 0.5 s, in ms, or on another clock than belt.csv: every reading
    'an impossible acceleration', 0 picks, exit 0."""
    import csv
    import io

    from calib.cli import main
    d = tmp_path / "line"
    assert main(["simulate-stream", "-o", str(d), "--lumps", "20"]) == 0
    rows = list(csv.reader(io.StringIO((d / "stream.csv").read_text())))
    i = rows[0].index("t_s")
    for r in rows[1:]:
        r[i] = repr(float(r[i]) * scale + shift)
    bad = tmp_path / "stream.csv"
    bad.write_text("\n".join(",".join(r) for r in rows) + "\n")
    picks = tmp_path / "picks.csv"
    assert main(["replay", str(d / "calibration.json"), str(bad), "-o", str(tmp_path / "t.csv"),
                 "--picks", str(picks), "--truth", str(d)]) == 2
    err = capsys.readouterr().err
    if scale == 1000.0:     # since round 10 the stream itself is refused first: in ms
        assert "stream.csv, field 't_s'" in err and "milliseconds" in err
    else:
        assert "belt.csv, field 't_s'" in err and "not one run" in err
    assert not picks.exists()
    assert main(["replay", str(d / "calibration.json"), str(d / "stream.csv"), "-o",
                 str(tmp_path / "t.csv"), "--picks", str(picks)]) == 0


@pytest.mark.parametrize("argv", [["uncertainty", "{s}", "{cal}", "--report", "{s}"],
                                  ["study", "figures", "{cal}", "-o", "{s}"]])
def test_a_file_where_an_output_folder_belongs_is_refused_first(scored_cell, capsys, argv):
    """Before: `uncertainty --report FILE` ran the whole analysis (MCMC), then FileExistsError
    (a traceback); `study figures -o FILE` the same."""
    from calib.cli import main
    s = str(scored_cell / "c" / "session.json")
    args = [a.format(s=s, cal=scored_cell / "cal.json") for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "session.json" in err and "exists and is not a directory" in err, err


@pytest.mark.parametrize("option, field", [
    (["--stop-every-s", ".5"], "--stop-s"),                       # default stops of 2 s
    (["--reverse-every-s", "1e-12", "--from-cell"], "--reverse-mm"),
    (["--stop-every-s", "3", "--stop-s", "2.9"], "--stop-s")])
def test_simulate_stream_refuses_a_belt_that_never_gets_anywhere(tmp_path, capsys, option,
                                                                 field):
    """Before: the first two hung (the simulation extends the belt until it has carried the
    lumps through the view; found by tests/test_fuzz_readers.py)."""
    import signal

    from calib.cli import main

    def hung(*_):
        raise TimeoutError("simulate-stream hung")
    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(60)
    try:
        assert main(["simulate-stream", "-o", str(tmp_path / "s"), "--lumps", "3", *option]) == 2
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
    assert f"field '{field}'" in capsys.readouterr().err


# --- integers past the float range (10**400 is valid JSON) ----------------------------------------

def _empty_session_text(extra: str) -> str:
    import json

    from tests.helpers import session_doc
    doc = session_doc()
    doc["observations"] = []
    return json.dumps(doc)[:-1] + ", " + extra + "}"


def test_commission_refuses_a_layout_integer_past_the_float_range(tmp_path, capsys):
    """Before: math.isfinite(10**400) raised OverflowError: a traceback."""
    from calib.cli import main
    path = tmp_path / "s.json"
    path.write_text(_empty_session_text('"layout": {"belt_z_mm": ' + "9" * 400 + "}"))
    assert main(["commission", "next", str(path)]) == 2
    assert "s.json, field 'layout.belt_z_mm'" in capsys.readouterr().err


def test_the_page_refuses_notes_with_an_integer_past_the_float_range(tmp_path):
    """Before: OverflowError from the page's notes check (serve started with a traceback)."""
    pytest.importorskip("flask")
    from calib.commission.server import CommissionState
    from calib.errors import InputError
    path = tmp_path / "s.json"
    path.write_text(_empty_session_text(
        '"commission": {"history": [{"touches": 1, "worst_u95_mm": ' + "9" * 400 + "}]}"))
    with pytest.raises(InputError, match=r"commission\.history\[0\]"):
        CommissionState(path)


def test_a_link_message_with_an_integer_past_the_float_range_is_a_message_error():
    """Before: OverflowError in the peer's reader (not the MessageError it logs and drops)."""
    from runtime.link.messages import MessageError, check
    for msg in ({"type": "read", "req": 1, "t_s": 10 ** 400}, {"type": "ack", "id": 10 ** 400},
                {"type": "target", "id": 1, "cmd": [0, 0, -(10 ** 400)]}):
        with pytest.raises(MessageError):
            check(msg)


@pytest.mark.parametrize("content, words", [(None, "cannot read"), ("[", "not valid JSON"),
                                            ('{"ratio": "x"}', "field 'predicted_rms_mm'")])
def test_study_figures_checks_its_crb_file_first(tmp_path, capsys, content, words):
    """Before: a missing --crb file, bad JSON or a missing key were tracebacks (after the
    results were read)."""
    from calib.cli import main
    results = tmp_path / "r.csv"              # not there: the --crb file is checked first
    crb = tmp_path / "crb.json"
    if content is not None:
        crb.write_text(content)
    status = main(["study", "figures", str(results), "-o", str(tmp_path / "f"), "--crb", str(crb)])
    err = capsys.readouterr().err
    assert status == 2 and "Traceback" not in err, err
    assert words in err, err


def test_the_page_refuses_an_entry_with_infinity_in_an_unknown_key(tmp_path):
    """Before (found by tests/test_field_readers.py's page-entry property): a touch carrying
    'camera_xyz': [-Infinity, …] (ignored by a touch) was taken, the session write failed
    (ValueError: a 500) and every later entry failed the same way."""
    pytest.importorskip("flask")
    import json

    from calib.commission.server import CommissionState, create_app
    from studies.cell import make_cell
    doc = make_cell(seed=3, n_targets=8, n_touches=14).session
    touch = {k: v for k, v in doc["observations"].pop().items() if k != "type"}
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    before = path.read_bytes()
    client = create_app(CommissionState(path)).test_client()
    bad = json.dumps({**touch, "camera_xyz": [float("-inf"), 0.0]})
    r = client.post("/api/touch", data=bad, content_type="application/json")
    assert r.status_code == 400 and "field 'camera_xyz'" in r.json["error"], r.json
    assert path.read_bytes() == before
    r = client.post("/api/touch", json=touch)
    assert r.status_code == 200 and len(json.loads(path.read_text())["observations"]) == \
        len(doc["observations"]) + 1

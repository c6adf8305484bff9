"""A demanding new user, round 7: the leftovers of round 6 and what a sweep of every README
command found, each checked to fail on the code before its fix."""

import json
import os

import pytest

from calib.cli import main


@pytest.fixture(scope="module")
def line(tmp_path_factory):
    d = tmp_path_factory.mktemp("line7") / "line"
    assert main(["simulate-stream", "-o", str(d), "--lumps", "8"]) == 0
    return d


def _copy_line(line, tmp_path):
    d = tmp_path / "line"
    d.mkdir()
    for name in ("stream.csv", "truth.csv", "belt.csv", "calibration.json"):
        (d / name).write_bytes((line / name).read_bytes())
    return d


def _edit_cell(path, row, column, text):
    lines = path.read_text().splitlines()
    head = lines[0].split(",")
    cells = lines[row].split(",")
    cells[head.index(column)] = text
    lines[row] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


# --- replay --picks: truth.csv and belt.csv read like every other CSV ----------------------------

@pytest.mark.parametrize("name, row, column, text, words", [
    ("truth.csv", 3, "encoder", "12x", "expected an integer"),
    ("truth.csv", 2, "class", "coal,extra", "expected 7 fields"),
    ("truth.csv", 4, "x_belt", "1_0", "expected a finite number"),
    ("truth.csv", 4, "y_belt", "nan", "expected a finite number"),
    ("truth.csv", 5, "lump", "7", "expected lump 4"),
    ("truth.csv", 2, "height_mm", "-3", "not below the belt"),
    ("truth.csv", 1, "encoder", "99999999999", "outside the counter's range"),
    ("belt.csv", 2, "travel_mm", "abc", "expected a finite number"),
    ("belt.csv", 3, "t_s", "0.0", "increasing"),
    ("belt.csv", 3, "encoder", "-1", "outside the counter's range")])
def test_replay_picks_names_the_row_and_field_of_a_bad_truth(line, tmp_path, capsys, name, row,
                                                             column, text, words):
    """Before: numpy genfromtxt read the truth: a traceback (TypeError on a letter in a
    reading, IndexError on an empty file), 'non-numeric values' naming both files and no row,
    or silently wrong (a lump numbered out of order judged another lump's picks)."""
    d = _copy_line(line, tmp_path)
    _edit_cell(d / name, row, column, text)
    picks = tmp_path / "picks.csv"
    status = main(["replay", str(d / "calibration.json"), str(d / "stream.csv"), "-o",
                   str(tmp_path / "t.csv"), "--picks", str(picks)])
    err = capsys.readouterr().err
    field = "" if "fields" in words else f", field '{column}'"
    assert status == 2 and f"{name}, row {row}{field}" in err and words in err, err
    assert not picks.exists() and not (tmp_path / "t.csv").exists()


@pytest.mark.parametrize("content", ["", "lump,encoder\n", "\ufefflump,lump,encoder\n"])
def test_replay_picks_refuses_an_empty_or_headless_truth(line, tmp_path, capsys, content):
    d = _copy_line(line, tmp_path)
    (d / "truth.csv").write_text(content)
    assert main(["replay", str(d / "calibration.json"), str(d / "stream.csv"), "-o",
                 str(tmp_path / "t.csv"), "--picks", str(tmp_path / "p.csv")]) == 2
    err = capsys.readouterr().err
    assert "truth.csv" in err and "field '" in err, err


def test_replay_picks_reads_a_truth_saved_by_a_spreadsheet(line, tmp_path, capsys):
    """BOM, quoted cells and CRLF (what the other readers take) give the same picks."""
    d = _copy_line(line, tmp_path)
    assert main(["replay", str(d / "calibration.json"), str(d / "stream.csv"), "-o",
                 str(tmp_path / "t.csv"), "--picks", str(tmp_path / "plain.csv")]) == 0
    for name in ("truth.csv", "belt.csv"):
        rows = (d / name).read_text().splitlines()
        quoted = [",".join(f'"{c}"' for c in r.split(",")) for r in rows]
        (d / name).write_bytes(("\ufeff" + "\r\n".join(quoted) + "\r\n").encode())
    assert main(["replay", str(d / "calibration.json"), str(d / "stream.csv"), "-o",
                 str(tmp_path / "t.csv"), "--picks", str(tmp_path / "excel.csv")]) == 0
    assert (tmp_path / "excel.csv").read_text() == (tmp_path / "plain.csv").read_text()


# --- commission: gauge heights the arms cannot reach ----------------------------------------------

@pytest.fixture(scope="module")
def empty_session(tmp_path_factory):
    import json

    from tests.helpers import session_doc
    doc = session_doc()
    doc["observations"] = []
    path = tmp_path_factory.mktemp("empty") / "s.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("command", [["next"], ["next", "--json"], ["serve", "--port", "0"]])
def test_commission_refuses_a_gauge_block_beyond_the_arms_reach(empty_session, capsys, command,
                                                               monkeypatch):
    """Before: `--heights 0,2000` (2 m above the belt, the arms are 1.35 m) was advised on,
    exit 0 (and served); `check` refuses a touch at that height."""
    import calib.commission.server as server

    def no_serving(*_, **__):
        raise AssertionError("started serving")
    monkeypatch.setattr(server, "make_server", no_serving)
    status = main(["commission", command[0], str(empty_session), "--heights", "0,2000",
                   *command[1:]])
    out, err = capsys.readouterr()
    assert status == 2 and "field '--heights'" in err and "arms reach" in err, err
    assert out == "" or json.loads(out)["field"] == "--heights"      # --json: the error object


def test_commission_serve_logs_plain_access_lines_to_a_file(empty_session, tmp_path):
    """Before: werkzeug's access lines carried its colour codes ('\\x1b[33mGET /nothing …
    \\x1b[0m' for a 404) in a log file; SIGTERM still ends the server with exit 0."""
    import os
    import signal
    import subprocess
    import sys
    import time
    import urllib.error
    import urllib.request
    log = tmp_path / "serve.log"
    with log.open("w") as sink:
        p = subprocess.Popen([sys.executable, "-m", "calib.cli", "commission", "serve",
                              str(empty_session), "--port", "0"], stdout=sink, stderr=sink,
                             env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + 90
        while "serving" not in log.read_text() and time.monotonic() < deadline:
            assert p.poll() is None, log.read_text()
            time.sleep(0.1)
        url = log.read_text().split(" on ")[1].split()[0]
        with pytest.raises(urllib.error.HTTPError):
            urllib.request.urlopen(url + "nothing", timeout=20)
        while "/nothing" not in log.read_text() and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        p.send_signal(signal.SIGTERM)
        status = p.wait(timeout=30)
    text = log.read_text()
    assert '"GET /nothing HTTP/1.1" 404' in text and "\x1b" not in text, text
    assert status == 0


# --- outputs that are devices ---------------------------------------------------------------------

@pytest.fixture(scope="module")
def cell(tmp_path_factory):
    import json

    from tests.helpers import small_cell
    d = tmp_path_factory.mktemp("cell7")
    c = small_cell()
    (d / "session.json").write_text(json.dumps(c.session))
    rows = c.sightings_rows("pixel")
    (d / "sightings.csv").write_text("\n".join([",".join(rows[0])] + [
        ",".join(str(r[k]) for k in rows[0]) for r in rows]) + "\n")
    assert main(["calibrate", str(d / "session.json"), "-o", str(d / "cal.json"), "--method",
                 "paper-lsq", "--quiet"]) == 0
    return d


def test_an_output_that_is_a_fifo_is_written_into_not_replaced(cell, tmp_path):
    """Before: the atomic write renamed its temporary file onto the FIFO (as root onto
    /dev/null or /dev/full too: the device node became a regular file, exit 0)."""
    import stat
    import threading
    fifo = tmp_path / "out.csv"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()), daemon=True)
    reader.start()
    try:
        status = main(["predict", str(cell / "cal.json"), str(cell / "sightings.csv"), "-o",
                       str(fifo)])
    finally:
        if reader.is_alive():                 # unblock the reader if nothing opened the FIFO
            try:                              # (not blocking: a reader just done would leave
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))   # this open waiting)
            except OSError:                   # ENXIO: no reader any more
                pass
        reader.join(10)
    assert status == 0 and stat.S_ISFIFO(fifo.stat().st_mode)
    assert got and got[0].startswith("id,x,y,z,cmd_x"), got


@pytest.mark.skipif(os.geteuid() != 0, reason="a device node of our own needs root")
def test_an_output_device_that_is_full_is_exit_2_and_stays_a_device(cell, tmp_path, capsys):
    """Before: `-o /dev/full` (as root): exit 0, and /dev/full replaced by a regular file."""
    import stat
    full = tmp_path / "full"
    os.mknod(full, 0o666 | stat.S_IFCHR, os.makedev(1, 7))
    assert main(["calibrate", str(cell / "session.json"), "-o", str(full), "--method",
                 "paper-lsq", "--quiet"]) == 2
    assert "full: cannot write: No space left on device" in capsys.readouterr().err
    assert stat.S_ISCHR(full.stat().st_mode)


def test_a_disk_that_fills_up_while_writing_is_exit_2_and_leaves_nothing(cell, tmp_path, capsys,
                                                                         monkeypatch):
    """Before: OSError (ENOSPC) from the atomic write was a traceback."""
    import errno

    def full(_fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(os, "fsync", full)
    out = tmp_path / "p.csv"
    assert main(["predict", str(cell / "cal.json"), str(cell / "sightings.csv"), "-o",
                 str(out)]) == 2
    assert "p.csv: cannot write: No space left on device" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# --- an output path that is an input, or another output --------------------------------------------

@pytest.mark.parametrize("argv, field, other", [
    (["predict", "{d}/cal.json", "{d}/sightings.csv", "-o", "{d}/sightings.csv"], "-o",
     "SIGHTINGS"),
    (["calibrate", "{d}/session.json", "-o", "{d}/session.json", "--method", "paper"], "-o",
     "SESSION"),
    (["predict", "{d}/cal.json", "{d}/sightings.csv", "-o", "{d}/./cal.json"], "-o",
     "CALIBRATION"),
    (["calibrate", "{d}", "-o", "{d}/session.json", "--method", "paper"], "-o", "SESSION")])
def test_an_output_that_is_an_input_or_another_output_is_refused(cell, capsys, argv, field,
                                                                 other):
    """Before: `predict CAL IN.csv -o IN.csv` replaced the sightings by the predictions and
    `calibrate S.json -o S.json` the session by its calibration (exit 0)."""
    before = {p.name: p.read_bytes() for p in cell.iterdir()}
    assert main([a.format(d=cell) for a in argv]) == 2
    err = capsys.readouterr().err
    assert f"field '{field}': is also {other} of this command" in err, err
    assert {p.name: p.read_bytes() for p in cell.iterdir()} == before


def test_two_outputs_on_one_new_file_are_refused(line, tmp_path, capsys):
    out = tmp_path / "t.csv"
    assert main(["replay", str(line / "calibration.json"), str(line / "stream.csv"), "-o",
                 str(out), "--picks", str(tmp_path / "." / "t.csv")]) == 2
    assert "field '--picks': is also -o" in capsys.readouterr().err and not out.exists()
    assert main(["replay", str(line / "calibration.json"), str(line / "stream.csv"), "-o",
                 os.devnull, "--picks", os.devnull]) == 0        # discarding both is fine


# --- --json: a JSON document on every exit path ---------------------------------------------------

@pytest.mark.parametrize("argv, status, field", [
    (["commission", "next", "{missing}", "--json"], 2, None),
    (["commission", "next", "{empty}", "--json", "--heights", "0,2000"], 2, "--heights"),
    (["commission", "next", "{empty}", "--json", "--heights", "1000"], 3, None),
    (["commission", "next", "{empty}", "--json", "--tolerance", "abc"], 2, None),
    (["study", "score", "{missing}", "{missing}", "--json"], 2, None),
    (["detect", "{missing}", "--json"], 2, None),
    (["study", "table1", "--json", "--bogus"], 2, None)])
def test_json_output_is_json_on_exit_2_and_3(empty_session, tmp_path, capsys, argv, status,
                                             field):
    """Before: with --json, a bad input, a usage error or an untrusted session printed nothing
    on stdout (a program reading it got an empty document)."""
    import json
    args = [a.format(missing=tmp_path / "none.json", empty=empty_session) for a in argv]
    try:
        got = main(args)
    except SystemExit as exc:                # argparse's usage errors
        got = exc.code
    out = capsys.readouterr().out
    doc = json.loads(out)
    assert got == status and doc["format"] == "sortcal-error/1" and doc["exit"] == status, out
    assert doc["error"] and doc.get("field") == field


# --- a file from another command's exit 3 ---------------------------------------------------------

def test_a_flagged_camera_stays_flagged_in_the_calibration_and_its_predictions(cell, tmp_path,
                                                                              capsys):
    """Before: `calibrate` warned once, then the calibration file forgot the flag and
    `predict` (and replay, run) used it without a word."""
    import json
    doc = json.loads((cell / "session.json").read_text())
    doc["camera"].update(trusted=False, warnings=["too few views: 4 < 8"])
    session = tmp_path / "s.json"
    session.write_text(json.dumps(doc))
    cal = tmp_path / "cal.json"
    assert main(["calibrate", str(session), "-o", str(cal), "--method", "paper-lsq",
                 "--quiet"]) == 3                          # written, flagged (round 8: was 0)
    assert json.loads(cal.read_text())["provenance"]["camera_flagged"] == ["too few views: 4 < 8"]
    capsys.readouterr()
    assert main(["predict", str(cal), str(cell / "sightings.csv"), "-o",
                 str(tmp_path / "p.csv")]) == 3            # written, flagged (round 8: was 0)
    err = capsys.readouterr().err
    assert "cal.json: calibrated with a camera flagged by sortcal intrinsics" in err, err
    assert "too few views: 4 < 8" in err
    assert main(["predict", str(cell / "cal.json"), str(cell / "sightings.csv"), "-o",
                 str(tmp_path / "q.csv")]) == 0
    assert "flagged" not in capsys.readouterr().err


# --- options given twice --------------------------------------------------------------------------

@pytest.mark.parametrize("argv, option", [
    (["calibrate", "{d}/session.json", "-o", "{t}/a.json", "-o", "{t}/b.json"], "-o/--output"),
    (["calibrate", "{d}/session.json", "-o", "{t}/a.json", "--method", "paper", "--meth",
      "joint"], "--method"),
    (["predict", "{d}/cal.json", "{d}/sightings.csv", "--output={t}/a.csv", "-o",
      "{t}/b.csv"], "-o/--output")])
def test_a_single_valued_option_given_twice_is_a_usage_error(cell, tmp_path, capsys, argv,
                                                             option):
    """Before: the last one won silently (`-o a.json -o b.json` wrote b.json only)."""
    with pytest.raises(SystemExit) as stop:
        main([a.format(d=cell, t=tmp_path) for a in argv])
    assert stop.value.code == 2 and list(tmp_path.iterdir()) == []
    assert f"argument {option}: given twice" in capsys.readouterr().err


def test_options_meant_to_repeat_still_do(tmp_path, capsys):
    assert main(["simulate", "-o", str(tmp_path / "c"), "--set", "belt_yaw_deg=1", "--set",
                 "target_margin_mm=100", "--targets", "6"]) == 0


# --- SIGTERM ---------------------------------------------------------------------------------------

def test_sigterm_cleans_up_like_ctrl_c(tmp_path):
    """Before: SIGTERM killed `demo -o DIR` at once: its half-built temporary folder
    (.DIR.PID….tmp) stayed behind next to DIR; now exit 143, nothing left, no traceback."""
    import signal
    import subprocess
    import sys
    import time
    p = subprocess.Popen([sys.executable, "-m", "calib.cli", "demo", "-o", "d"], cwd=tmp_path,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".d.*.tmp")) and time.monotonic() < deadline:
        assert p.poll() is None, p.stderr.read()
        time.sleep(0.05)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 143 and "terminated" in err and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []


def test_sigterm_during_mcmc_waits_for_the_chunk():
    """Before: only Ctrl-C waited; SIGTERM (as the command's Terminated) was raised inside
    emcee's log-probability (its traceback and the walkers on stdout)."""
    import signal

    from calib.cli import Terminated
    from calib.uncertainty.mcmc import _interrupt_between_chunks

    def terminate(*_):
        raise Terminated
    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        with pytest.raises(Terminated):
            with _interrupt_between_chunks():
                os.kill(os.getpid(), signal.SIGTERM)
                inside = True
        assert inside and signal.getsignal(signal.SIGTERM) is terminate
    finally:
        signal.signal(signal.SIGTERM, previous)


# --- the commissioning page's entries ------------------------------------------------------------

@pytest.mark.parametrize("body, status, words", [
    ("[" * 100000 + "]" * 100000, 400, "nested too deeply"),
    ('{"target": "' + "a" * (2 << 20) + '"}', 413, "Too Large")], ids=["deep", "large"])
def test_the_page_refuses_an_entry_too_deep_or_too_large(empty_session, tmp_path, body, status,
                                                         words):
    """Before: a deeply nested entry was a RecursionError (500, a traceback in the log) and
    any size was read into memory."""
    pytest.importorskip("flask")
    from calib.commission.server import CommissionState, create_app
    path = tmp_path / "s.json"
    path.write_bytes(empty_session.read_bytes())
    client = create_app(CommissionState(path)).test_client()
    r = client.post("/api/touch", data=body, content_type="application/json")
    assert r.status_code == status and words in r.get_data(as_text=True)
    assert path.read_bytes() == empty_session.read_bytes()


def test_the_loopback_page_refuses_another_sites_name(empty_session, tmp_path):
    """Before: without a token the page answered (and stored entries) for any Host: a site
    whose name re-resolves to 127.0.0.1 (DNS rebinding) could write touches into the session
    from the operator's browser."""
    pytest.importorskip("flask")
    from calib.commission.server import CommissionState, create_app
    path = tmp_path / "s.json"
    path.write_bytes(empty_session.read_bytes())
    client = create_app(CommissionState(path)).test_client()
    for host in ("127.0.0.1:8080", "localhost:8080", "[::1]:8080"):
        assert client.get("/api/state", headers={"Host": host}).status_code == 200
    r = client.post("/api/touch", json={"target": "T1"}, headers={"Host": "evil.example:8080"})
    assert r.status_code == 403 and path.read_bytes() == empty_session.read_bytes()


# --- run --log on a disk that fills up ------------------------------------------------------------

def test_a_run_log_that_cannot_be_written_stops_the_log_not_the_sorter(tmp_path, capsys):
    """Before: OSError (ENOSPC) from the log's flush ended `sortcal run` with a traceback in
    the middle of the line; now the log stops, the run goes on, and its exit status is 3."""
    import errno

    from runtime.cli import log_lost
    from runtime.run import JsonLog

    class FullDisk:
        def write(self, *_):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        flush = close = write
    log = JsonLog(tmp_path / "run.jsonl")
    log.write("start")
    log.fh.close()
    log.fh = FullDisk()
    log.write("target", id=1)             # no exception
    log.write("target", id=2)
    log.close()
    assert log.failed == "No space left on device" and log_lost(log) == 3
    err = capsys.readouterr().err
    assert err.count("cannot write the log") == 1 and "log is incomplete" in err
    assert (tmp_path / "run.jsonl").read_text().count("\n") == 1


# --- a port another program holds ------------------------------------------------------------------

@pytest.fixture
def busy_port():
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


@pytest.mark.parametrize("argv, field", [
    (["commission", "serve", "{empty}", "--port", "{port}"], "--port"),
    (["controller-sim", "--listen", "tcp://127.0.0.1:{port}", "--cell", "{cal}"], "--listen"),
    (["run", "--calibration", "{cal}", "--source", "{stream}", "--controller",
      "tcp://127.0.0.1:9", "--status-http", "127.0.0.1:{port}"], "--status-http")])
def test_a_port_in_use_is_exit_2_naming_the_option(empty_session, line, busy_port, capsys, argv,
                                                   field):
    """Before: controller-sim and run --status-http ended with an OSError traceback, serve
    with werkzeug's own words and exit 1."""
    args = [a.format(empty=empty_session, port=busy_port, cal=line / "calibration.json",
                     stream=line / "stream.csv") for a in argv]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"field '{field}': cannot listen" in err and "Traceback" not in err, err


# --- options another option makes meaningless ------------------------------------------------------

@pytest.mark.parametrize("argv, field", [
    (["detect", "{img}", "--no-classify", "--classifier", "{img}"], "--classifier"),
    (["intrinsics", "{img}", "--board", "chessboard", "--squares", "10", "7", "--square-mm", "25",
      "--marker-mm", "20", "-o", "{t}/c.json"], "--marker-mm"),
    (["intrinsics", "{img}", "--board", "chessboard", "--squares", "10", "7", "--square-mm", "25",
      "--dictionary", "DICT_4X4_50", "-o", "{t}/c.json"], "--dictionary"),
    (["intrinsics", "{img}", "--board", "charuco", "--squares", "5", "7", "--square-mm", "40",
      "--marker-mm", "20", "--dot-mm", "5", "-o", "{t}/c.json"], "--dot-mm"),
    (["run", "--calibration", "{cal}", "--source", "{stream}", "--controller",
      "tcp://127.0.0.1:9", "--status-token", "abc"], "--status-token")])
def test_an_option_the_others_make_meaningless_is_refused(line, tmp_path, capsys, argv, field):
    """Before: ignored, exit 0 (or the run went on): `--no-classify --classifier M.json`
    classified nothing, `--dictionary` on a chessboard, `--status-token` without an endpoint."""
    from pathlib import Path
    img = Path(__file__).parent / "data" / "chessboard" / "left01.jpg"
    args = [a.format(img=img, t=tmp_path, cal=line / "calibration.json",
                     stream=line / "stream.csv") for a in argv]
    assert main(args) == 2
    assert f"field '{field}'" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# --- study montecarlo / crb: the scheduler, the workers, failed cells ---------------------------

@pytest.mark.parametrize("argv, field", [
    (["study", "montecarlo", "-o", "{t}/r.csv", "--scheduler", "nonsense"], "--scheduler"),
    (["study", "montecarlo", "-o", "{t}/r.csv", "--scheduler", "tcp://127.0.0.1:9",
      "--workers", "3"], "--workers"),
    (["study", "crb", "-o", "{t}/c.json", "--scheduler", "tcp://127.0.0.1:9", "--workers", "0"],
     "--workers")])
def test_study_scheduler_and_workers_are_checked(tmp_path, capsys, argv, field):
    """Before: a scheduler address that is none was a ValueError traceback (an unreachable one
    an OSError after 30 s), and --workers beside --scheduler was ignored."""
    assert main([a.format(t=tmp_path) for a in argv]) == 2
    assert f"field '{field}'" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_study_unreachable_scheduler_is_exit_2(tmp_path, capsys, monkeypatch):
    distributed = pytest.importorskip("distributed")

    def unreachable(address, *_, **__):
        raise OSError(f"Timed out trying to connect to {address} after 30 s")
    monkeypatch.setattr(distributed, "Client", unreachable)
    assert main(["study", "montecarlo", "-o", str(tmp_path / "r.csv"), "--scheduler",
                 "tcp://127.0.0.1:9", "--no-progress"]) == 2
    assert "field '--scheduler': no dask scheduler there: Timed out" in capsys.readouterr().err


def test_study_with_failed_cells_is_exit_3(tmp_path, capsys, monkeypatch):
    """Before: exit 1 (the status of a closed pipe) for a results file missing cells."""
    import studies.montecarlo.runner as runner
    import studies.montecarlo.store as store
    summary = {"cells_run": 1, "cells_skipped": 0, "rows_written": 0, "seconds": 1.0,
               "workers": 1, "task_errors": ["yaw3 seed 0: LinAlgError"]}
    monkeypatch.setattr(runner, "run_study", lambda *a, **k: summary)
    monkeypatch.setattr(store, "read_results", lambda path: None)
    assert main(["study", "montecarlo", "-o", str(tmp_path / "r.csv"), "--conditions", "yaw3",
                 "--no-progress"]) == 3
    assert "results are incomplete" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["predict", "{d}/cal.json", "{d}/sightings.csv", "-o", "-"],
    ["calibrate", "{d}/session.json", "-o", "-", "--method", "paper", "--quiet"],
    ["simulate", "-o", "-", "--targets", "6"]])
def test_dash_as_an_output_is_refused_not_a_file_named_dash(cell, tmp_path, capsys, monkeypatch,
                                                            argv):
    """Before: `-o -` (standard output, by Unix habit) wrote a file named '-' (exit 0)."""
    monkeypatch.chdir(tmp_path)
    assert main([a.format(d=cell) for a in argv]) == 2
    assert "field '-o': '-' (standard output) is not an output here" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("draws", ["0", "1", "-5"])
def test_study_crb_refuses_too_few_draws(tmp_path, capsys, draws):
    """Before: `--draws 0` was a RuntimeError traceback ('no noise draw could be calibrated')."""
    assert main(["study", "crb", "-o", str(tmp_path / "c.json"), "--draws", draws,
                 "--workers", "0", "--no-progress"]) == 2
    assert "field '--draws'" in capsys.readouterr().err and list(tmp_path.iterdir()) == []


def test_study_crb_without_a_fitted_draw_is_exit_3(tmp_path, capsys, monkeypatch):
    import studies.crb as crb

    def none_fitted(*_, **__):
        raise RuntimeError("no noise draw could be calibrated")
    monkeypatch.setattr(crb, "run_crb_study", none_fitted)
    assert main(["study", "crb", "-o", str(tmp_path / "c.json"), "--draws", "2", "--workers", "0",
                 "--no-progress"]) == 3
    assert "nothing written (exit 3)" in capsys.readouterr().err and list(tmp_path.iterdir()) == []


def test_the_page_keeps_what_is_on_disk_when_the_write_fails(tmp_path, monkeypatch):
    """Before: the entry stayed in the page's session when the file could not be written (a
    full disk): the page counted a touch the session on disk did not have."""
    pytest.importorskip("flask")
    import errno

    from calib.commission.server import CommissionState, create_app
    from studies.cell import make_cell
    doc = make_cell(seed=3, n_targets=8, n_touches=14).session
    touch = {k: v for k, v in doc["observations"].pop().items() if k != "type"}
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    state = CommissionState(path)
    client = create_app(state).test_client()
    touches = len(state.session.touches)

    def full(_fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(os, "fsync", full)
    r = client.post("/api/touch", json=touch)
    assert r.status_code == 400 and "No space left on device" in r.json["error"], r.json
    assert len(state.session.touches) == touches and len(state.doc["observations"]) == \
        len(doc["observations"])
    monkeypatch.undo()
    assert client.post("/api/touch", json=touch).status_code == 200
    assert len(json.loads(path.read_text())["observations"]) == len(doc["observations"]) + 1


def test_run_names_a_missing_source_not_another_option(line, capsys):
    """Before: `--source nothere.mp4 --encoder-csv belt.csv` said --encoder-csv was only for a
    video (the missing file was taken for a STREAM.csv)."""
    assert main(["run", "--calibration", str(line / "calibration.json"), "--source",
                 "nothere.mp4", "--controller", "tcp://127.0.0.1:9", "--encoder-csv",
                 str(line / "belt.csv")]) == 2
    assert "nothere.mp4, field '--source': no such file" in capsys.readouterr().err


def test_commission_repeats_a_flagged_cameras_warnings(empty_session, tmp_path, capsys):
    """Before: `check` and `calibrate` repeated them, `commission next` advised in silence."""
    doc = json.loads(empty_session.read_text())
    doc["camera"].update(trusted=False, warnings=["too few views: 4 < 8"])
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    assert main(["commission", "next", str(path), "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["format"] == "sortcal-advice/1"
    assert "flagged by sortcal intrinsics" in err and "too few views: 4 < 8" in err


def test_study_figures_writes_each_png_whole(tmp_path, monkeypatch):
    """Before: savefig wrote the PNG in place: Ctrl-C (or a full disk) left half a figure
    under its final name, replacing the previous one."""
    pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt

    from studies.figures import _save
    (tmp_path / "a.png").write_bytes(b"previous figure")
    fig = plt.figure()

    def cut(self, path, **_):
        Path(path).write_bytes(b"\x89PNG half")
        raise KeyboardInterrupt
    from pathlib import Path
    monkeypatch.setattr(type(fig), "savefig", cut)
    with pytest.raises(KeyboardInterrupt):
        _save(fig, tmp_path, "a.png")
    assert (tmp_path / "a.png").read_bytes() == b"previous figure"
    assert [p.name for p in tmp_path.iterdir()] == ["a.png"]


@pytest.mark.parametrize("option, field", [(["--seeds", "1000000000"], "--seeds"),
                                           (["--seed-start", "-5"], "--seed-start")])
def test_study_montecarlo_seeds_no_study_can_run(tmp_path, capsys, option, field):
    """Before: 10**9 seeds built a task list until memory ran out; a negative first seed
    failed in every worker (numpy seeds are ≥ 0)."""
    assert main(["study", "montecarlo", "-o", str(tmp_path / "r.csv"), "--workers", "1",
                 "--no-progress", *option]) == 2
    assert f"field '{field}'" in capsys.readouterr().err and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("option", [["--folds", "0"], ["--folds", "1"], ["--augment-jpeg", "0"],
                                    ["--min-region-px", "0"], ["--ood-quantile", "2"]])
def test_train_classifier_options_are_named_before_the_images_are_read(tmp_path, capsys, option):
    """Before: --folds 0 failed after every image was read (the error blamed the images
    folder); the other settings' messages named no field."""
    assert main(["train-classifier", "--images", str(tmp_path / "none"), "--masks",
                 str(tmp_path / "none"), "--classes", str(tmp_path / "c.json"), "-o",
                 str(tmp_path / "m.json"), *option]) == 2
    assert f"field '{option[0]}'" in capsys.readouterr().err


@pytest.mark.parametrize("option", [["--contrast", "0"], ["--min-area", "0"],
                                    ["--belt-level", "300"]])
def test_detect_settings_errors_name_the_option(tmp_path, capsys, option):
    """Before: the message carried the option's name in its text only (no field)."""
    import cv2
    import numpy as np
    image = tmp_path / "g.png"
    cv2.imwrite(str(image), np.full((64, 64), 100, np.uint8))
    assert main(["detect", str(image), *option]) == 2
    assert f"field '{option[0]}'" in capsys.readouterr().err


def test_an_output_that_is_a_symlink_writes_the_file_it_points_to(cell, tmp_path):
    """Before: the atomic rename replaced the link itself by a regular file (`latest.csv` →
    `run-12.csv`: the link was gone, run-12.csv kept the old predictions)."""
    real = tmp_path / "run-12.csv"
    real.write_text("old\n")
    link = tmp_path / "latest.csv"
    link.symlink_to(real.name)
    assert main(["predict", str(cell / "cal.json"), str(cell / "sightings.csv"), "-o",
                 str(link)]) == 0
    assert link.is_symlink() and real.read_text().startswith("id,x,y,z")


def test_study_score_without_a_command_is_exit_3_and_json_stays_json(tmp_path, capsys):
    """Before: predictions without any command printed `{"mean_mm": NaN, …}` (not JSON) and
    'mean nan mm', exit 0."""
    import csv
    assert main(["simulate", "-o", str(tmp_path / "c"), "--targets", "6", "--validation",
                 "5"]) == 0
    truth = tmp_path / "c" / "truth.json"
    ids = [v["id"] for v in json.loads(truth.read_text())["validation"]]
    path = tmp_path / "p.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "cmd_x", "cmd_y", "cmd_z", "u95_mm"])
        w.writerows([[i, "", "", "", ""] for i in ids])
    capsys.readouterr()
    assert main(["study", "score", str(truth), str(path), "--json"]) == 3
    out, err = capsys.readouterr()
    assert json.loads(out)["mean_mm"] is None and "nothing to score (exit 3)" in err


def test_an_endless_input_is_refused_not_read_until_memory_runs_out(monkeypatch, capsys):
    """Before: `sortcal check /dev/zero` read until memory ran out (a FIFO such as <(…) is
    still read)."""
    import calib.session
    monkeypatch.setattr(calib.session, "MAX_INPUT_BYTES", 1 << 16)
    assert main(["check", "/dev/zero"]) == 2
    assert "/dev/zero: larger than" in capsys.readouterr().err

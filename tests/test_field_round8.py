"""A demanding new user, round 8: the leftovers of round 7 and what a sweep of the line, the
streams, the controller link and the studies found, each checked to fail on the code before
its fix."""

import json
import socket
import urllib.request

import pytest

from calib.cli import main


def _has_ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
        return True
    except OSError:
        return False


needs_ipv6 = pytest.mark.skipif(not _has_ipv6_loopback(), reason="no IPv6 loopback here")


# --- IPv6 loopback is loopback everywhere ---------------------------------------------------------

@pytest.mark.parametrize("host, loopback", [
    ("127.0.0.1", True), ("127.3.0.9", True), ("localhost", True), ("LOCALHOST", True),
    ("::1", True), ("[::1]", True), ("0:0:0:0:0:0:0:1", True), ("::ffff:127.0.0.1", True),
    ("0.0.0.0", False), ("::", False), ("10.0.0.1", False), ("fe80::1", False),
    ("example.com", False), ("localhost.example.com", False), ("", False)])
def test_the_one_loopback_rule(host, loopback):
    """Before: the status endpoint and controller-sim listed ('127.0.0.1', 'localhost', '::1')
    and the status endpoint compared the bracketed '[::1]' with it: not loopback."""
    from runtime.hostport import is_loopback
    assert is_loopback(host) is loopback


@pytest.mark.parametrize("text, parsed", [
    ("127.0.0.1:8088", ("127.0.0.1", 8088)), ("[::1]:0", ("::1", 0)),
    ("localhost:65535", ("localhost", 65535)), ("::1:80", None), ("[::1]", None),
    ("[::1]80", None), ("127.0.0.1:", None), (":80", None), ("host:65536", None),
    ("host:٨٠", None), ("host:-1", None)])
def test_host_port_parser(text, parsed):
    from runtime.hostport import split_hostport
    if parsed is None:
        with pytest.raises(ValueError):
            split_hostport(text)
    else:
        assert split_hostport(text) == parsed


@needs_ipv6
def test_status_endpoint_on_ipv6_loopback_needs_no_token():
    """Before: '[::1]:0' was 'beyond 127.0.0.1' (needs --status-token) and '::1:0' failed with
    'Address family for hostname not supported' (an IPv4 server)."""
    from runtime.status_http import StatusServer
    srv = StatusServer("[::1]:0", lambda: {"frames": 3})
    try:
        assert srv.url.startswith("http://[::1]:")
        with urllib.request.urlopen(srv.url, timeout=5) as reply:
            assert json.loads(reply.read()) == {"frames": 3}
    finally:
        srv.close()


def test_status_endpoint_off_loopback_still_needs_a_token():
    from calib.errors import InputError
    from runtime.status_http import StatusServer
    for where in ("0.0.0.0:0", "[::]:0"):
        with pytest.raises(InputError, match="needs --status-token"):
            StatusServer(where, dict)


@needs_ipv6
def test_controller_link_listens_and_connects_on_ipv6_loopback():
    """Before: ``controller-sim --listen tcp://[::1]:0`` exited 2 ('Address family for hostname
    not supported'): the server socket was always IPv4."""
    from runtime.link.tcp import TcpServer

    class Quiet:
        def on_message(self, conn, msg):
            pass

        def on_disconnect(self, conn):
            pass

    server = TcpServer("::1", 0, Quiet())
    try:
        with socket.create_connection(("::1", server.port), timeout=5):
            pass
    finally:
        server.close()


def test_controller_sim_refuses_the_ipv6_plant_network():
    from calib.errors import InputError
    from studies.cli.controller import run

    class Args:
        listen, allow_remote, pki = "tcp://[::]:0", False, None
    with pytest.raises(InputError, match="loopback"):
        run(Args())


@needs_ipv6
def test_commission_page_on_ipv6_loopback_needs_no_token(tmp_path):
    pytest.importorskip("flask")
    from calib.commission.server import CommissionState, create_app, make_server
    from tests.helpers import session_doc
    doc = session_doc()
    doc["observations"] = []
    path = tmp_path / "session.json"
    path.write_text(json.dumps(doc))
    state = CommissionState(path, heights_mm=(0.0,))     # (one height: the advice in 0.5 s)
    server = make_server(state, "::1", 0, None)
    server.server_close()
    client = create_app(state, None).test_client()
    assert client.get("/", headers={"Host": "[::1]:8080"}).status_code == 200


# --- the uncertainty report's two files: both or neither ------------------------------------------

def _stub_report(monkeypatch):
    """``write_report`` with its plots and page stubbed (the pair of writes is under test)."""
    import types

    import calib.uncertainty.analysis as analysis
    import calib.uncertainty.report as report
    for name in ("plot_intervals", "plot_residuals", "plot_corner", "plot_maps",
                 "plot_next_touches", "plot_paper", "plot_trace"):
        monkeypatch.setattr(report, name, lambda *a: None)
    monkeypatch.setattr(report, "_png", lambda fig: "")
    monkeypatch.setattr(analysis, "key_parameters", lambda *a: [])
    monkeypatch.setattr(report, "render_html", lambda res, images: "<p>new</p>")
    return report, types.SimpleNamespace(summary={"run": "new"}, ctx=None, laplace_map=None)


def _fail_second_fsync(monkeypatch, atomic, failure):
    """The second file's flush to disk fails (a full disk, or Ctrl-C arriving there)."""
    calls = []

    def fsync(fd):
        calls.append(fd)
        if len(calls) == 2:
            raise failure
    monkeypatch.setattr(atomic.os, "fsync", fsync)


@pytest.mark.parametrize("failure", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_uncertainty_report_pair_is_written_whole_or_not_at_all(tmp_path, monkeypatch, failure):
    """Before: index.html was renamed into place, then summary.json written: a full disk or
    Ctrl-C between the two left a new page beside the previous run's summary."""
    import os as _os

    import calib.atomic as atomic
    from calib.errors import InputError
    report, res = _stub_report(monkeypatch)
    d = tmp_path / "report"
    d.mkdir()
    (d / "index.html").write_text("<p>old</p>")
    (d / "summary.json").write_text('{"run": "old"}')
    _fail_second_fsync(monkeypatch, atomic, failure)
    with pytest.raises((InputError, KeyboardInterrupt)):
        report.write_report(res, d)
    assert (d / "index.html").read_text() == "<p>old</p>"
    assert json.loads((d / "summary.json").read_text()) == {"run": "old"}
    assert sorted(p.name for p in d.iterdir()) == ["index.html", "summary.json"]   # no temporaries
    monkeypatch.setattr(atomic.os, "fsync", _os.fsync)
    report.write_report(res, d)
    assert (d / "index.html").read_text() == "<p>new</p>"
    assert json.loads((d / "summary.json").read_text()) == {"run": "new"}


def test_a_full_disk_under_the_report_pair_is_bad_input_with_nothing_written(tmp_path, monkeypatch):
    import os as _os

    import calib.atomic as atomic
    from calib.errors import InputError
    report, res = _stub_report(monkeypatch)
    d = tmp_path / "report"
    _fail_second_fsync(monkeypatch, atomic, OSError(28, "No space left on device"))
    with pytest.raises(InputError, match="nothing written"):
        report.write_report(res, d)
    monkeypatch.setattr(atomic.os, "fsync", _os.fsync)
    assert list(d.iterdir()) == []


# --- a flagged camera: written, flagged, exit 3 ---------------------------------------------------

@pytest.fixture(scope="module")
def flagged(tmp_path_factory):
    """A session whose camera ``sortcal intrinsics`` flagged, its sightings, and a stream."""
    from tests.helpers import small_cell
    d = tmp_path_factory.mktemp("flagged8")
    c = small_cell()
    doc = json.loads(json.dumps(c.session))
    doc["camera"].update(trusted=False, warnings=["too few views: 4 < 8"])
    (d / "session.json").write_text(json.dumps(doc))
    rows = c.sightings_rows("pixel")
    (d / "sightings.csv").write_text("\n".join([",".join(rows[0])] + [
        ",".join(str(r[k]) for k in rows[0]) for r in rows]) + "\n")
    return d


def test_calibrate_with_a_flagged_camera_writes_a_flagged_file_and_exits_3(flagged, tmp_path,
                                                                          capsys):
    """Before: exit 0 with a warning (SPEC-level rule: exit 0 means usable)."""
    cal = tmp_path / "cal.json"
    assert main(["calibrate", str(flagged / "session.json"), "-o", str(cal), "--method",
                 "paper-lsq", "--quiet"]) == 3
    assert json.loads(cal.read_text())["provenance"]["camera_flagged"] == ["too few views: 4 < 8"]
    assert "written, but through a camera flagged" in capsys.readouterr().err
    out = tmp_path / "p.csv"
    assert main(["predict", str(cal), str(flagged / "sightings.csv"), "-o", str(out)]) == 3
    assert len(out.read_text().splitlines()) > 10                      # written all the same
    err = capsys.readouterr().err
    assert "too few views: 4 < 8" in err and "(exit 3)" in err
    assert main(["check", str(flagged / "session.json")]) == 0   # a valid session: warned only


def test_replay_through_a_flagged_calibration_writes_and_exits_3(flagged, tmp_path, capsys):
    assert main(["simulate-stream", "-o", str(tmp_path / "line"), "--lumps", "4"]) == 0
    cal = json.loads((tmp_path / "line" / "calibration.json").read_text())
    cal.setdefault("provenance", {})["camera_flagged"] = ["too few views: 4 < 8"]
    (tmp_path / "cal.json").write_text(json.dumps(cal))
    targets = tmp_path / "t.csv"
    assert main(["replay", str(tmp_path / "cal.json"), str(tmp_path / "line" / "stream.csv"),
                 "-o", str(targets)]) == 3
    assert targets.exists() and "(exit 3)" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "cal.json"), str(tmp_path / "line" / "stream.csv"),
                 "-o", str(targets), "--picks", str(tmp_path / "picks.csv")]) == 3
    assert (tmp_path / "picks.csv").exists()


def test_uncertainty_of_a_flagged_camera_is_not_valid(flagged, monkeypatch):
    """The bound rests on the lens: its verdict is NOT VALID, so `uncertainty` exits 3 (before:
    a warning, and GO with exit 0 possible)."""
    import types

    import calib.verdict as verdict
    from calib.session import load_session
    from calib.uncertainty.analysis import not_valid_because
    monkeypatch.setattr(verdict, "assess", lambda cal: types.SimpleNamespace(problems=[]))
    session = load_session(flagged / "session.json")
    cal = types.SimpleNamespace(method="joint", provenance={})
    ctx = types.SimpleNamespace(session=session, calibration=cal)
    reasons = not_valid_because(ctx, {"ok": True})
    assert len(reasons) == 1 and "flagged by sortcal intrinsics" in reasons[0], reasons
    unflagged = types.SimpleNamespace(session=types.SimpleNamespace(raw={}), calibration=cal)
    assert not_valid_because(unflagged, {"ok": True}) == []
    cal.provenance["camera_flagged"] = ["too few views: 4 < 8"]
    assert "4 < 8" in not_valid_because(unflagged, {"ok": True})[0]


# --- the controller link: garbage from the peer is counted, never fatal ---------------------------

def _wait(predicate, timeout_s=5.0):
    import time
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and not predicate():
        time.sleep(0.02)
    return predicate()


def _fake_controller(payload: bytes):
    """A controller that answers the hello, sends ``payload`` once, then heartbeats."""
    import threading
    import time
    listener = socket.create_server(("127.0.0.1", 0))
    accepted = []

    def beat(conn):
        while True:
            try:
                conn.sendall(b'{"type":"heartbeat","seq":1}\n')
            except OSError:
                return
            time.sleep(0.05)

    def serve():
        while True:
            try:
                conn, _ = listener.accept()
            except OSError:
                return
            accepted.append(conn)
            conn.recv(65536)
            conn.sendall(b'{"type":"hello","proto":"sortcal-link/1","boot":"b1"}\n' + payload)
            threading.Thread(target=beat, args=(conn,), daemon=True).start()
    threading.Thread(target=serve, daemon=True).start()
    return listener, accepted


@pytest.mark.parametrize("payload", [
    b"x" * 70000,                                            # a line past 64 KiB, no newline yet
    b"[" * 60000 + b"\n",                                    # nested past the parser's stack
    b'{"type":"ack","id":' + b"9" * 5000 + b"}\n",           # an integer of 5000 digits
    b"\xff\xfe\x00garbage\n"],                               # not JSON, right after the hello
    ids=["long-line", "deep", "huge-int", "after-hello"])
def test_the_sorters_link_survives_a_garbage_line(payload):
    """Before: the first three killed the link's thread (a traceback; the sorter then showed
    the link up, or down for good, and never reconnected); the fourth dropped the connection
    and leaked its socket, one per attempt."""
    from runtime.link.tcp import TcpLink
    listener, accepted = _fake_controller(payload)
    link = TcpLink("127.0.0.1", listener.getsockname()[1])
    try:
        assert _wait(lambda: link.health["bad_messages"] >= 1), link.health
        assert link._thread.is_alive() and link.connected
        assert link.health["connects"] == 1 and len(accepted) == 1
    finally:
        link.close()
        listener.close()


def test_line_reader_drops_an_over_long_line_and_goes_on():
    from runtime.link import messages
    from runtime.link.tcp import LineReader
    reader, out = LineReader(), []
    for chunk in (b'{"a":1}\n' + b"y" * 40000, b"y" * 40000, b"y" * 100000, b'tail\n{"b":2}\n',
                  b'{"c"', b":3}\n"):
        out += reader.feed(chunk)
    assert [len(x) > messages.MAX_LINE_BYTES or x for x in out] == [b'{"a":1}', True, b'{"b":2}',
                                                                    b'{"c":3}']
    with pytest.raises(messages.MessageError, match="line too long"):
        messages.decode(out[1])


def test_the_controllers_end_survives_a_garbage_line_from_a_sorter():
    """Before: an over-long line killed the connection's thread on the controller (its
    connection never closed nor removed); a deep one did the same through RecursionError."""
    from runtime.link.tcp import TcpServer
    got = []

    class Record:
        def on_message(self, conn, msg):
            got.append(msg["type"])

        def on_disconnect(self, conn):
            got.append("gone")

    server = TcpServer("127.0.0.1", 0, Record())
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
            s.sendall(b"[" * 60000 + b"\n" + b"z" * 70000 + b'\n{"type":"heartbeat","seq":3}\n')
            assert _wait(lambda: "heartbeat" in got), got
            assert "gone" not in got and len(server.conns) == 1
    finally:
        server.close()


# --- streams ----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def line(tmp_path_factory):
    d = tmp_path_factory.mktemp("line8") / "line"
    assert main(["simulate-stream", "-o", str(d), "--lumps", "40", "--seed", "3"]) == 0
    return d


def _copy_line(line, tmp_path, stream_text=None):
    d = tmp_path / "line"
    d.mkdir()
    for name in ("stream.csv", "truth.csv", "belt.csv", "calibration.json"):
        (d / name).write_bytes((line / name).read_bytes())
    if stream_text is not None:
        (d / "stream.csv").write_text(stream_text)
    return d


def _replay_picks(d, tmp_path, capsys, *extra):
    status = main(["replay", str(d / "calibration.json"), str(d / "stream.csv"), "-o",
                   str(tmp_path / "t.csv"), "--picks", str(tmp_path / "p.csv"), *extra])
    err = capsys.readouterr().err
    return status, (tmp_path / "t.csv").read_text() if status in (0, 3) else None, err


def test_a_detection_sent_twice_is_one_lump_not_two(line, tmp_path, capsys):
    """Before: every detection row written twice in its frame (a message resent) doubled the
    targets (40 lumps → 80) and the robot picked lumps already picked, exit 0."""
    lines = (line / "stream.csv").read_text().splitlines()
    head = lines[0].split(",")
    doubled = [lines[0]]
    for row in lines[1:]:
        doubled.append(row)
        if row.split(",")[head.index("u")]:
            doubled.append(row)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    base = _replay_picks(_copy_line(line, tmp_path / "a"), tmp_path / "a", capsys)
    twice = _replay_picks(_copy_line(line, tmp_path / "b", "\n".join(doubled) + "\n"),
                          tmp_path / "b", capsys)
    assert base[0] == twice[0] == 0
    assert twice[1] == base[1]                                # the same targets, row for row
    assert (tmp_path / "b" / "p.csv").read_text() == (tmp_path / "a" / "p.csv").read_text()


@pytest.mark.parametrize("picks", [False, True])
def test_frames_lost_to_an_internal_error_make_replay_exit_3(line, tmp_path, capsys, monkeypatch,
                                                             picks):
    """Before: the sorter's own bug on every frame (counted in dropped['internal'], the line
    goes on) gave `replay` 0 targets and exit 0."""
    from runtime.pipeline import Sorter
    real = Sorter._frame

    def broken(self, encoder, *args):
        if self.frames % 7 == 3:
            self.frames += 1
            raise IndexError("a bug")
        return real(self, encoder, *args)
    monkeypatch.setattr(Sorter, "_frame", broken)
    out = tmp_path / "t.csv"
    extra = ["--picks", str(tmp_path / "p.csv")] if picks else []
    assert main(["replay", str(line / "calibration.json"), str(line / "stream.csv"), "-o",
                 str(out), *extra]) == 3
    err = capsys.readouterr().err
    assert "dropped on an internal error of the sorter" in err and "(exit 3)" in err
    assert out.exists()


def test_a_stream_with_a_header_only_is_refused(line, tmp_path, capsys):
    """Before: `replay` of a header-only stream (a truncated export) wrote an empty TARGETS.csv
    and exited 0, as if the belt had been empty; `run` ran nothing and exited 0."""
    header = (line / "stream.csv").read_text().splitlines()[0]
    (tmp_path / "s.csv").write_text(header + "\n")
    out = tmp_path / "t.csv"
    assert main(["replay", str(line / "calibration.json"), str(tmp_path / "s.csv"), "-o",
                 str(out)]) == 2
    err = capsys.readouterr().err
    assert "s.csv: no frames" in err and "Traceback" not in err
    assert not out.exists()
    (tmp_path / "s.csv").write_text(header + "\n0,0.0,10,,,,,,\n")      # one empty frame: fine
    assert main(["replay", str(line / "calibration.json"), str(tmp_path / "s.csv"), "-o",
                 str(out)]) == 0
    assert out.read_text().splitlines() == ["target,frame,encoder,x_belt,y_belt,height,"
                                            "sightings,class"]


# --- an output folder the disk refuses (full, a quota, a folder that only looks writable) --------

def _disk_full(*_a, **_k):
    raise OSError(28, "No space left on device")


@pytest.mark.parametrize("command, patch", [
    (["simulate", "--targets", "4", "--validation", "2"], "calib.atomic.tempfile.mkdtemp"),
    (["simulate-stream", "--lumps", "2"], "pathlib.Path.mkdir")])
def test_an_output_folder_the_disk_refuses_is_bad_input(tmp_path, monkeypatch, capsys, command,
                                                        patch):
    """Before: a traceback (exit 1) from mkdtemp / mkdir — os.access had said the folder
    was writable (root on /sys, a full disk, a quota)."""
    monkeypatch.setattr(patch, _disk_full)
    assert main([*command, "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "cannot write: No space left on device (nothing written)" in err
    assert "Traceback" not in err and list(tmp_path.iterdir()) == []


def test_a_log_the_disk_refuses_is_bad_input(tmp_path):
    """Before: `run --log` on such a folder ended in a PermissionError traceback."""
    from calib.errors import InputError
    from runtime.run import JsonLog
    (tmp_path / "file").write_text("")
    with pytest.raises(InputError, match="cannot write") as exc:
        JsonLog(tmp_path / "file" / "log.jsonl")
    assert exc.value.field == "--log"


def test_a_report_folder_the_disk_refuses_is_bad_input(tmp_path, monkeypatch):
    from calib.errors import InputError
    report, res = _stub_report(monkeypatch)
    monkeypatch.setattr("pathlib.Path.mkdir", _disk_full)
    with pytest.raises(InputError, match="No space left") as exc:
        report.write_report(res, tmp_path / "report")
    assert exc.value.field == "--report"


def test_an_output_folder_that_only_looks_writable_is_refused_before_any_work(tmp_path,
                                                                             monkeypatch):
    """Before: os.access passed (root on /sys): `controller-sim --picks` served a whole run and
    lost its picks at the end, `uncertainty --report` ran its MCMC first."""
    import calib.atomic as atomic
    from calib.errors import InputError
    atomic.check_writable_parent(tmp_path / "picks.csv", "--picks")
    assert list(tmp_path.iterdir()) == []                    # the probe is removed
    monkeypatch.setattr(atomic.tempfile, "mkstemp", _disk_full)
    with pytest.raises(InputError, match="cannot write") as exc:
        atomic.check_writable_parent(tmp_path / "picks.csv", "--picks")
    assert exc.value.field == "--picks"


def test_controller_sim_gives_back_the_signal_handlers(line):
    """Before: `serve` left its SIGINT/SIGTERM handlers (they only set its stop event) after it
    returned or failed (a port in use): a later Ctrl-C was swallowed — in the test suite, a
    later test's Ctrl-C check failed depending on the order."""
    import signal
    import threading

    from studies.controller_sim import Controller, load_cell, serve
    cell = load_cell(str(line / "calibration.json"))
    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    stop = threading.Event()
    stop.set()
    with socket.create_server(("127.0.0.1", 0)) as taken:
        with pytest.raises(OSError):
            serve(Controller(cell), f"tcp://127.0.0.1:{taken.getsockname()[1]}",
                  stop=stop)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    serve(Controller(cell), "tcp://127.0.0.1:0", stop=stop)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before


@pytest.mark.parametrize("text, status, said", [
    ("", 2, "empty file (a header is required)"),
    ("id,x,y,z\nV0000,1,2,3\n", 2, "missing column(s) cmd_x, cmd_y, cmd_z"),
    ("id,x,y,z,cmd_x,cmd_y,cmd_z,reachable,u95_mm\n", 3, "nothing to score")])
def test_study_score_of_an_empty_or_foreign_predictions_file(tmp_path, capsys, text, status,
                                                             said):
    """Before: an empty file or a header only ended in a numpy broadcast traceback (exit 1)."""
    assert main(["simulate", "-o", str(tmp_path / "c"), "--targets", "4",
                 "--validation", "2"]) == 0
    (tmp_path / "p.csv").write_text(text)
    assert main(["study", "score", str(tmp_path / "c" / "truth.json"),
                 str(tmp_path / "p.csv")]) == status
    err = capsys.readouterr().err
    assert said in err and "Traceback" not in err


def test_study_figures_of_a_results_file_short_of_columns(tmp_path, capsys):
    """Before: a results file with `ok` and `reason` but not the rest (an older or foreign
    CSV) ended in a KeyError traceback (exit 1) and left the figures folder begun."""
    from studies.montecarlo.conditions import COLUMNS
    from studies.montecarlo.store import read_results
    row = {c: "0" for c in COLUMNS} | {"condition": "default", "method": "joint", "ok": "True",
                                       "reason": "", "group": "g", "touch_heights_mm": "0"}
    full = tmp_path / "full.csv"
    full.write_text(",".join(COLUMNS) + "\n" + ",".join(row[c] for c in COLUMNS) + "\n")
    assert len(read_results(full)) == 1
    short = [c for c in COLUMNS if c != "bin_n_x0"]
    (tmp_path / "r.csv").write_text(",".join(short) + "\n" + ",".join(row[c] for c in short)
                                    + "\n")
    assert main(["study", "figures", str(tmp_path / "r.csv"), "-o", str(tmp_path / "f")]) == 2
    err = capsys.readouterr().err
    assert "no column(s) bin_n_x0" in err and "Traceback" not in err
    assert not (tmp_path / "f").exists()


@pytest.mark.parametrize("frames_csv, said", [("", "empty file (a header is required)"),
                                              ("image,encoder\n", "no frames: a header only")])
def test_an_image_folder_without_frames_is_refused(line, tmp_path, capsys, frames_csv, said):
    """Before: `run --source DIR` with an empty or header-only frames.csv ran no frame and
    ended in a TypeError traceback (its status line formatted t_s None)."""
    d = tmp_path / "images"
    d.mkdir()
    (d / "frames.csv").write_text(frames_csv)
    assert main(["run", "--calibration", str(line / "calibration.json"), "--source", str(d),
                 "--controller", "tcp://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert f"frames.csv: {said}" in err and "Traceback" not in err


def test_the_status_line_before_the_first_frame(line):
    """The status line of a run stopped before its first frame (no line time yet)."""
    import io
    import types

    from calib.calfile import load_calibration
    from runtime.run import LineProcess
    link = types.SimpleNamespace(status=lambda: {"outbox": 0, "connected": False})
    out = io.StringIO()
    proc = LineProcess(load_calibration(line / "calibration.json"), link, ["coal", "gangue"],
                       status_out=out)
    proc._status(force=True)
    assert out.getvalue().startswith("t=-s frames=0 targets=0 "), out.getvalue()


def test_replay_truth_given_a_file(line, tmp_path, capsys):
    """Before: `--truth truth.csv` (the file, not its folder) said 'truth.csv/truth.csv: truth.csv
    not found'."""
    status = main(["replay", str(line / "calibration.json"), str(line / "stream.csv"), "-o",
                   str(tmp_path / "t.csv"), "--picks", str(tmp_path / "p.csv"), "--truth",
                   str(line / "truth.csv")])
    err = capsys.readouterr().err
    assert status == 2 and "field '--truth': is not a directory" in err, err
    assert not (tmp_path / "t.csv").exists()


@pytest.mark.parametrize("setting, said", [
    ("encoder_bits=64", "encoder_bits must be 1–62"),
    ("encoder_bits=0", "encoder_bits must be 1–62"),
    ("encoder_scale_mm_per_count=-0.05", "must be > 0")])
def test_simulate_refuses_a_cell_its_files_could_not_carry(tmp_path, capsys, setting, said):
    """Before: `--set encoder_bits=64` wrote (exit 0) a session every reader refuses
    ('expected 1..62'); a negative scale a truth against docs/spec.md §1 (f > 0); encoder_bits=0
    said numpy's 'high <= 0'."""
    assert main(["simulate", "-o", str(tmp_path / "c"), "--targets", "4", "--validation", "2",
                 "--set", setting]) == 2
    err = capsys.readouterr().err
    assert said in err and "field '--set'" in err
    assert not (tmp_path / "c").exists()


def test_simulate_with_the_widest_counter_the_readers_take(tmp_path):
    assert main(["simulate", "-o", str(tmp_path / "c"), "--targets", "4", "--validation", "2",
                 "--set", "encoder_bits=62"]) == 0
    assert main(["check", str(tmp_path / "c" / "session.json")]) == 0


# --- helper field9: the leftovers of the new-user sweep ------------------------------------------

@pytest.mark.parametrize("url, said", [
    ("tcp://127.0.0.1:PORT/x?y", "a path and a query would be ignored"),
    ("tcp://127.0.0.1:PORT/sortcal/", "a path would be ignored"),
    ("opc.tcp://127.0.0.1:PORT/other", "a path would be ignored"),
    ("tcp://127.0.0.1:PORT?", "a query would be ignored"),
    ("tcp://127.0.0.1:PORT#top", "a fragment would be ignored"),
    ("tcp://me:secret@127.0.0.1:PORT", "a user name would be ignored")])
@pytest.mark.parametrize("command", ["controller-sim", "run"])
def test_a_link_url_with_parts_the_link_ignores_is_refused(line, capsys, command, url, said):
    """Before: `controller-sim --listen tcp://127.0.0.1:PORT/x?y` listened on PORT, the path
    and query silently dropped (the same parser reads `run --controller`). A port in use and
    a missing --source make the code before the fix end at once, with another message."""
    with socket.create_server(("127.0.0.1", 0)) as taken:
        url = url.replace("PORT", str(taken.getsockname()[1]))
        args = (["controller-sim", "--listen", url, "--cell", str(line / "calibration.json")]
                if command == "controller-sim" else
                ["run", "--calibration", str(line / "calibration.json"), "--source",
                 str(line / "no-such-stream.csv"), "--controller", url])
        assert main(args) == 2
    err = capsys.readouterr().err
    field = "--listen" if command == "controller-sim" else "--controller"
    assert f"field '{field}'" in err and said in err and "Traceback" not in err, err


@pytest.mark.parametrize("url", ["tcp://127.0.0.1:7700", "tcp://127.0.0.1:7700/",
                                 "opc.tcp://127.0.0.1:4840/sortcal/", "tcp://[::1]:7700"])
def test_a_plain_link_url_is_still_taken(url):
    from runtime.link import parse_url
    assert parse_url(url)[2] in (7700, 4840)


@pytest.mark.parametrize("words, belt_y", [(["-1e9", "1e9"], [-1e9, 1e9]),
                                           (["-2.5E+2", "-1e-3"], [-250.0, -0.001]),
                                           (["-12", "-.5"], [-12.0, -0.5])])
def test_negative_numbers_with_an_exponent_are_values_of_two_value_options(words, belt_y):
    """Before: `--belt-y -1e9 1e9` said 'expected 2 arguments' (argparse's own test of a
    negative number, '^-\\d+$|^-\\d*\\.\\d+$', has no exponent: '-1e9' was an option)."""
    from calib.cli import build_parser
    args = build_parser().parse_args(["uncertainty", "s.json", "c.json", "--report", "r",
                                      "--belt-y", *words, "--heights", words[0]])
    assert args.belt_y == belt_y and args.heights == [belt_y[0]]


@pytest.mark.parametrize("words", [["-1e9"], ["-1e9", "-x"], ["-e9", "1"]])
def test_what_is_not_a_negative_number_is_still_not_a_value(words, capsys):
    from calib.cli import build_parser
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["uncertainty", "s.json", "c.json", "--report", "r",
                                   "--belt-y", *words])
    assert exc.value.code == 2 and "--belt-y" in capsys.readouterr().err


def test_intrinsics_of_a_flat_image_says_it_is_flat(tmp_path, caplog):
    """Before: a uniform image (a capped lens) was 'blurred: its sharpest edges are inf px
    wide'."""
    import logging

    import cv2
    import numpy as np
    flat = tmp_path / "flat.png"
    cv2.imwrite(str(flat), np.full((120, 160), 128, np.uint8))
    with caplog.at_level(logging.WARNING, logger="perception.intrinsics"):
        assert main(["intrinsics", str(flat), "--board", "chessboard", "--squares", "9", "6",
                     "--square-mm", "25", "-o", str(tmp_path / "cam.json")]) == 2
    said = " ".join(r.getMessage() for r in caplog.records)
    assert "flat.png: board not found; flat: no edges at all (grey 128 almost everywhere)" in said
    assert "inf" not in said and "blurred" not in said
    assert not (tmp_path / "cam.json").exists()


@pytest.mark.parametrize("second_id, status", [("V1", 2), (" V1 ", 2), ("V2", 0)])
def test_predict_refuses_an_id_given_twice(line, tmp_path, capsys, second_id, status):
    """Before: two sightings with one id gave two output rows with that id, exit 0: a reader
    joining the output on id (`study score`, a controller's table) mixes them up."""
    sightings = tmp_path / "s.csv"
    sightings.write_text("id,encoder_seen,encoder_now,cam_x,cam_y,cam_z\n"
                         "V1,1000,2000,10,20,900\n"
                         f"{second_id},1500,2500,-30,5,900\n")
    out = tmp_path / "p.csv"
    assert main(["predict", str(line / "calibration.json"), str(sightings), "-o",
                 str(out)]) == status
    err = capsys.readouterr().err
    if status == 2:
        assert "s.csv, row 2, field 'id': 'V1' is the id of row 1 too" in err, err
        assert not out.exists()
    else:
        assert [r.split(",")[0] for r in out.read_text().splitlines()] == ["id", "V1", "V2"]


def test_a_ctrl_c_while_the_study_workers_start_is_not_lost():
    """Before: SIGINT was ignored while the dask cluster started (~1–3 s, so that the workers
    inherit the ignore): a Ctrl-C then was lost and the study ran to its end, exit 0. Now it
    is held pending and raised when the start is over (a process spawned meanwhile, as dask's
    nanny does, starts multiprocessing's resource tracker, which unblocked SIGINT). Sent to
    the main thread: a terminal's Ctrl-C goes to the process, which the kernel may hand to any
    thread not blocking it, e.g. one an earlier test left running (the study's process has none;
    measured: Ctrl-C at 0.6 and 0.8 s, in the start, exit 130 at 1.4 s)."""
    import multiprocessing
    import signal
    import threading
    import time

    from studies.montecarlo.runner import _workers_ignore_ctrl_c
    reached = False
    with pytest.raises(KeyboardInterrupt):
        with _workers_ignore_ctrl_c():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            child = multiprocessing.get_context("spawn").Process(target=time.sleep, args=(0,))
            child.start()
            child.join()
            signal.pthread_kill(threading.main_thread().ident, signal.SIGINT)
            time.sleep(0.05)
            reached = True
    assert reached and child.exitcode == 0
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])


@pytest.mark.parametrize("body", ["", "\n\n"])
def test_predict_refuses_a_header_only_file(line, tmp_path, capsys, body):
    """Before (round 9): a sightings file with a header only gave an empty output, exit 0 —
    the wrong file passed for a run with no target (replay refuses a header-only stream)."""
    sightings = tmp_path / "s.csv"
    sightings.write_text("id,encoder_seen,encoder_now,cam_x,cam_y,cam_z\n" + body)
    out = tmp_path / "p.csv"
    assert main(["predict", str(line / "calibration.json"), str(sightings), "-o", str(out)]) == 2
    assert "s.csv, row 1, field 'id': no sightings: a header only" in capsys.readouterr().err
    assert not out.exists()

"""The sorter against the virtual controller over both transports, every fault flag; the
command line end to end; a long run with a controller restart in the middle (slow)."""
import json
import signal
import subprocess
import sys
import time

import pytest

from studies.bench.line import FAULTS, hour_stream, run_line

TRANSPORTS = ["tcp", "opcua"]


@pytest.fixture(scope="module")
def stream():
    cal, s, belt = hour_stream(0.7, seed=5, with_belt=True)   # ≈ 40 s of production (≈ 70 targets)
    return cal, s, belt


FAULT_NAMES = ["none", "drop", "restart", "ack-delay", "duplicate"]
# the default run: every fault on TCP (every encoder mode among them), OPC UA under a restart
# with the controller's readings and with pushed ones; the rest of the fault × transport ×
# encoder matrix is slow
DEFAULT = {("none", "tcp", "controller"), ("none", "tcp", "stream"), ("drop", "tcp", "controller"),
           ("restart", "tcp", "stream"), ("ack-delay", "tcp", "controller"), ("duplicate", "tcp", "stream"),
           ("restart", "opcua", "controller"), ("none", "tcp", "pushed"), ("drop", "tcp", "pushed"),
           ("restart", "tcp", "pushed"), ("restart", "opcua", "pushed")}
MATRIX = [pytest.param(f, t, e, id=f"{f}-{t}-{e}", marks=() if (f, t, e) in DEFAULT else pytest.mark.slow)
          for t in TRANSPORTS for f in FAULT_NAMES for e in ("stream", "controller", "pushed")]


def faults_for(name):
    f = dict(FAULTS[name])
    if "drop_at_s" in f:
        f["drop_at_s"] = 10.0
    if "restart_at_s" in f:
        f["restart_at_s"] = 10.0
    return f


@pytest.mark.parametrize("fault, transport, encoder", MATRIX)
def test_line_under_faults(stream, pki, transport, fault, encoder):
    cal, s, belt = stream
    out = run_line(cal, s, transport, faults_for(fault), pki_dir=pki if transport == "opcua" else None,
                   belt=belt, encoder=encoder)
    c, lk = out["controller"], out["link"]
    assert out["targets_sent"] > 40
    assert out["duplicate_picks"] == 0
    assert out["lost_reachable"] == 0, out["lost_ids"]
    assert out["miss"] == 0                      # same calibration on both ends: no gripper misses
    # every target the sorter sent has exactly one outcome, or never left before its deadline
    assert out["success"] + out["expired"] + lk["expired_unsent"] == out["targets_sent"]
    if fault == "none":
        assert out["success"] == out["targets_sent"] and c["connections"] == 1
    if fault == "drop":
        assert c["drops"] == 1 and lk["connects"] == 2 and lk["resent"] >= 0
    if fault == "restart":
        assert c["restarts"] == 1 and lk["controller_restarts"] == 1
    if fault == "duplicate":
        assert c["sent_twice"] > 0 and (lk["duplicate_outcomes"] + lk["duplicate_acks"]) > 0
    if fault in ("ack-delay", "duplicate"):
        assert out["success"] == out["targets_sent"]
    if encoder == "controller":
        r = out["encoder_readings"]
        assert r["used"] >= out["targets_sent"] and r["stale"] == 0
        assert r["missing"] == 0 if fault in ("none", "ack-delay", "duplicate") else r["missing"] >= 0
        assert r["clock_resets"] == (1 if fault == "restart" else 0)
        assert r["offset_s"] is not None
    if encoder == "pushed":
        r = out["encoder_readings"]
        assert r["used"] >= out["targets_sent"] and r["pushes"] > 0
        assert out["controller"]["pushes"] >= r["pushes"] and out["controller"]["reads"] == 0
        # on the simulated clock the readings come in the replies to the heartbeats (§12.6)
        assert 0 < lk["reading_replies"] <= c["reading_replies"] <= c["pushes"]
        if fault in ("none", "ack-delay", "duplicate"):
            assert r["stale"] == r["missing"] == 0
        assert r["clock_resets"] == (1 if fault == "restart" else 0)
        # the controller's first boot is 3,600 s before line time 0 (one-way estimate: ≤ transit)
        assert r["offset_s"] == pytest.approx(3600.0 if fault != "restart" else r["offset_s"], abs=0.01)


def test_a_wrong_calibration_misses(stream):
    """The controller judges the real TCP against the lump: a sorter whose belt frame is 25 mm
    off across the belt (beyond the 15 mm gripper tolerance) misses."""
    import numpy as np
    cal, s, _ = stream
    from dataclasses import replace
    H = np.array(cal.belt_to_robot, float)
    H[1, 3] += 25.0
    wrong = replace(cal, belt_to_robot=H)
    from studies.bench.line import start_controller
    from runtime.link import connect
    from runtime.run import LineProcess, StreamSource
    ctl, url, stop, th = start_controller(cal, "tcp")       # the true cell
    link = connect(url, conveyor={"mm_per_count": 0.05, "belt_dir": [1.0, 0.0, 0.0]})
    try:
        link.wait_connected(5)
        proc = LineProcess(wrong, link, s["class_names"], status_every_s=1e9)
        st = proc.run(StreamSource(s))
    finally:
        link.close()
        stop.set()
        th.join(5)
    # never a success; every target misses, or expires when the robot, busy with misses, can
    # no longer meet it (seen 0–1 times in 43, more often on a loaded machine)
    assert st["success"] == 0 and st["miss"] > 20
    assert st["miss"] + st["expired"] == st["targets"] == st["link"]["outcomes"]


def _start_controller_cli(args, tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "calib.cli", "controller-sim", *args],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    line = p.stdout.readline()
    assert line.startswith("listening on "), p.stderr.read()
    return p, line.split()[-1]


@pytest.mark.parametrize("encoder", ["controller", "pushed"])
def test_command_line_end_to_end(tmp_path, encoder):
    from studies.stream import StreamConfig, simulate_stream, write_stream
    sim = simulate_stream(StreamConfig(lumps=150, seed=3))
    paths = write_stream(sim, tmp_path)
    ctl, url = _start_controller_cli(["--listen", "tcp://127.0.0.1:0", "--cell", paths["calibration"],
                                      "--picks", "picks.csv", "--duplicate", "0.3", "--belt", paths["belt"]],
                                     tmp_path)
    try:
        run = subprocess.run([sys.executable, "-m", "calib.cli", "run", "--calibration", paths["calibration"],
                              "--source", paths["stream"], "--controller", url, "--log", "run.jsonl",
                              "--encoder", encoder],
                             capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert run.returncode == 0, run.stderr
        summary = json.loads(run.stdout.strip().splitlines()[-1])
        assert "success=" in run.stderr                       # the status line
    finally:
        ctl.send_signal(signal.SIGTERM)
        out, err = ctl.communicate(timeout=30)
    assert ctl.returncode == 0, err
    csum = json.loads(out.strip().splitlines()[-1])
    assert summary["success"] == summary["targets"] == csum["picked"] > 10
    assert csum["duplicate_picks"] == 0
    assert summary["encoder_readings"]["used"] >= summary["targets"]
    pushes = summary["encoder_readings"].get("pushes")
    assert csum["reads"] > 0 if encoder == "controller" else csum["pushes"] >= pushes > 0
    rows = (tmp_path / "picks.csv").read_text().splitlines()
    assert rows[0].startswith("pick,robot,target,t_dispatch_s,t_grasp_s,encoder_grasp")
    assert len(rows) - 1 == csum["picks"]
    assert len({r.split(",")[2] for r in rows[1:]}) == len(rows) - 1   # one pick per target id
    events = [json.loads(x)["event"] for x in (tmp_path / "run.jsonl").read_text().splitlines()]
    assert events.count("target") == summary["targets"] and events[-1] == "summary"


def test_sigterm_stops_gracefully_without_losing_reachable_targets(tmp_path):
    from studies.stream import StreamConfig, simulate_stream, write_stream
    sim = simulate_stream(StreamConfig(lumps=150, seed=4))
    paths = write_stream(sim, tmp_path)
    ctl, url = _start_controller_cli(["--listen", "tcp://127.0.0.1:0", "--cell", paths["calibration"]],
                                     tmp_path)
    try:
        run = subprocess.Popen([sys.executable, "-m", "calib.cli", "run", "--calibration",
                                paths["calibration"], "--source", paths["stream"], "--controller", url,
                                "--realtime", "--log", "run.jsonl"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, cwd=tmp_path)
        log_path, t_end = tmp_path / "run.jsonl", time.monotonic() + 60
        while time.monotonic() < t_end and not (log_path.exists() and '"target"' in log_path.read_text()):
            time.sleep(0.1)                                # until the first target is on its way
        time.sleep(0.3)
        run.send_signal(signal.SIGTERM)
        out, err = run.communicate(timeout=60)
    finally:
        ctl.send_signal(signal.SIGTERM)
        ctl.communicate(timeout=30)
    assert run.returncode == 0, err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["targets"] > 0 and summary["frames"] < 300
    # every target sent got its outcome before the process left
    assert summary["success"] + summary["miss"] + summary["expired"] == summary["targets"]
    assert summary["link"]["outbox"] == 0
    log = [json.loads(x) for x in (tmp_path / "run.jsonl").read_text().splitlines()]
    assert any(e["event"] == "stopping" and e["reason"] == "signal" for e in log)


@pytest.mark.slow
@pytest.mark.parametrize("transport", TRANSPORTS)
def test_long_run_with_a_controller_restart_in_the_middle(pki, transport):
    cal, s = hour_stream(20.0, seed=11)
    out = run_line(cal, s, transport, {"restart_at_s": 600.0}, pki_dir=pki if transport == "opcua" else None)
    assert out["controller"]["restarts"] == 1
    assert out["duplicate_picks"] == 0 and out["lost_reachable"] == 0
    assert out["success"] + out["expired"] + out["link"]["expired_unsent"] == out["targets_sent"] > 1100


def test_controller_cell_from_truth_json(tmp_path):
    """``--cell truth.json`` (sortcal simulate) gives the true Delta and belt."""
    import numpy as np

    from studies.cell import CellConfig, make_cell
    from studies.controller_sim import load_cell
    cell = make_cell(CellConfig(seed=2))
    (tmp_path / "truth.json").write_text(json.dumps(cell.truth_dict()))
    c = load_cell(tmp_path / "truth.json")
    assert np.allclose(c.belt_to_robot, cell.belt_to_robot)
    assert np.allclose(c.robot.upper_arm, cell.true_robot.upper_arm)
    assert c.encoder_scale_mm_per_count == cell.encoder_scale_mm_per_count


def _frames(s, k0, k1):
    """Frames [k0, k1) of a parsed stream, as a stream of their own."""
    import numpy as np
    st = np.asarray(s["starts"])
    a, b = int(st[k0]), int(st[k1])
    out = dict(s, n_frames=k1 - k0, starts=st[k0:k1 + 1] - a)
    for key in ("encoder", "frame", "t_s"):
        if s.get(key) is not None:
            out[key] = s[key][k0:k1]
    for key in ("u", "v", "radius_px", "height", "cls"):
        out[key] = s[key][a:b]
    return out


def test_a_restarted_sorter_is_not_taken_for_a_duplicate(stream):
    """The sorter restarts while the controller stays up: the second run's targets are new
    (their ids must not repeat the first run's, which the controller remembers) and are
    picked. Ids counted from 1 in every run had the second run's targets dropped as
    duplicates (success 0, exit 0)."""
    cal, s, _ = stream
    from runtime.link import connect
    from runtime.run import LineProcess, StreamSource
    from studies.bench.line import start_controller
    ctl, url, stop, th = start_controller(cal, "tcp")
    half = s["n_frames"] // 2
    runs = []
    try:
        for part in (_frames(s, 0, half), _frames(s, half, s["n_frames"])):
            link = connect(url, conveyor={"mm_per_count": 0.05, "belt_dir": [1.0, 0.0, 0.0]})
            try:
                link.wait_connected(5)
                proc = LineProcess(cal, link, s["class_names"], status_every_s=1e9)
                runs.append(proc.run(StreamSource(part)))
            finally:
                link.close()
    finally:
        stop.set()
        th.join(5)
    first, second = runs
    assert first["targets"] > 10 and second["targets"] > 10
    summary = ctl.summary()
    assert summary["duplicate_targets"] == 0          # with ids from 1 again: all of run 2's
    assert summary["duplicate_picks"] == 0
    # a lump planned across the restart can expire (the restarted sorter has no track of it
    # yet); the rest of the second run is picked — with repeated ids almost none was
    assert second["success"] >= 0.75 * second["targets"], second

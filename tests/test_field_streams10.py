"""Round 9 (streams10): streams unlike ours through ``sortcal replay --picks``, judged against
the simulator's truth (docs/benchmarks.md, row "round 9, streams10")."""
from __future__ import annotations

import csv
import logging

import pytest


from calib.cli import main as sortcal_main
from studies.stream import StreamConfig, simulate_stream, write_stream


def _stream(tmp_path, name="s", **kw):
    d = tmp_path / name
    write_stream(simulate_stream(StreamConfig(**{"lumps": 60, "seed": 2, **kw})), d)
    return d


def _rewrite(d, change, name="stream.csv"):
    """Apply ``change(row)`` (a dict of one row, changed in place) to every row of a file."""
    path = d / name
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        change(r)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _replay(d, *extra):
    return sortcal_main(["replay", str(d / "calibration.json"), str(d / "stream.csv"), "-o",
                         str(d / "targets.csv"), "--picks", str(d / "picks.csv"), *extra])


def _outcomes(d):
    with open(d / "picks.csv", newline="") as fh:
        return [r["outcome"] for r in csv.DictReader(fh)]


def test_a_camera_latching_late_is_flagged_not_silent(tmp_path, capsys):
    """The camera latches the encoder 20 ms before its exposure (10 mm at 0.5 m/s): the robot's
    readings stand 10 mm off the frames'. Before: every plan call's reading was a 'glitch', no
    pick was made, exit 0. Now the offset is found, the picks are planned from the robot's
    readings (they land within the 15 mm gripper) and the run is flagged (exit 3) naming it."""
    d = _stream(tmp_path)

    def late(r):
        r["encoder"] = str((int(r["encoder"]) - 200) % (1 << 32))   # 200 counts = 10 mm
    _rewrite(d, late)
    assert _replay(d) == 3
    err = capsys.readouterr().err
    assert "mm off the camera's encoder latches" in err
    off = float(err.split("readings stood ")[1].split(" mm")[0])
    assert 7.0 < off < 13.0
    out = _outcomes(d)
    assert len(out) >= 15 and out.count("success") >= 0.9 * len(out)


def test_a_16_bit_counter_is_judged_across_its_wrap(tmp_path, capsys):
    """A 16-bit counter at 0.05 mm/count wraps every 3.3 m; its half range (1.6 m) is shorter
    than camera to robot. The runtime carries lumps frame to frame, so its picks are right;
    the line simulator's judge took the counter difference to each lump's reference reading
    modulo the range and called good picks misses (11 of 96 on a 300-lump stream)."""
    from studies.stream import truth_calibration
    cal = truth_calibration(0)
    cal.encoder_bits = 16
    d = tmp_path / "bits16"
    write_stream(simulate_stream(StreamConfig(lumps=100, seed=2, encoder_start=(1 << 16) - 20000),
                                 cal=cal), d)
    assert _replay(d) == 0
    out = _outcomes(d)
    assert len(out) >= 25 and out.count("success") == len(out)


def test_a_belt_at_8_m_s_is_tracked_and_no_pick_is_not_exit_0(tmp_path, capsys):
    """8 m/s at 60 fps (a mine belt): every reading implied more than the belt-motion limit of
    6 m/s, every frame was dropped as a glitch: 0 targets, exit 0. Now (limit 15 m/s) the lumps
    are tracked; none can be intercepted at that speed, and a run that sends no pick of the
    gangue it saw is exit 3 saying so."""
    d = _stream(tmp_path, lumps=40, belt_speed_mm_s=8000.0, fps=60.0)
    assert _replay(d) == 3
    err = capsys.readouterr().err
    assert "no pick sent of the" in err and "8000 mm/s" in err
    with open(d / "targets.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) >= 38
    assert _outcomes(d) == []


def test_a_pause_of_the_frames_is_named_not_taken_for_a_fast_belt(tmp_path, caplog):
    """A 3 s camera outage in a 7 fps stream: the belt's 1.5 m of travel over the pause was
    taken for one frame's step ('belt too fast for the frame rate: 1571 mm per frame … frame
    rate needed: 4.0 fps') and lumps were confirmed on one sighting. Now the pause is named."""
    d = _stream(tmp_path)
    path = d / "stream.csv"
    lines = path.read_text().splitlines()
    keep = [ln for ln in lines[1:] if not 40 <= int(ln.split(",")[0]) < 61]
    path.write_text("\n".join(lines[:1] + keep) + "\n")
    with caplog.at_level(logging.WARNING):
        assert _replay(d) == 0
    assert "no frame for 3.14 s before frame 61" in caplog.text
    assert "too fast" not in caplog.text


def test_reading_a_stream_holds_a_few_bytes_per_byte_of_file(tmp_path):
    """Huge streams: the reader held the whole file as rows of strings, 14 bytes of memory per
    byte of file (13 MB: 267 MB resident; the 1 GiB it accepts: ~14 GiB). It now parses the
    rows to numbers a block at a time (traced peak ≈ 4 bytes per byte)."""
    import tracemalloc

    from runtime.replay import read_stream
    row = "{f},{t:.6f},{e},1203.512,884.250,150.125,62.50,gangue,{f}\n"
    lines = ["frame,t_s,encoder,u,v,radius_px,height,class,truth_id\n"]
    lines += [row.format(f=k // 3, t=(k // 3) / 7, e=4_000_000_000 + 1429 * (k // 3))
              for k in range(30_000)]
    path = tmp_path / "stream.csv"
    path.write_text("".join(lines))
    size = path.stat().st_size
    tracemalloc.start()
    try:
        s = read_stream(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert s["n_frames"] == 10_000 and s["n_detections"] == 30_000
    assert peak < 6 * size, f"{peak / size:.1f} bytes per byte of file"


def test_an_encoder_counting_down_is_refused_for_picks_naming_the_camera(tmp_path, capsys):
    """An encoder wired the other way counts down as the belt runs: by docs/spec.md §1 the
    calibration's X_C then points upstream and the camera lies at belt x > 0, past the robot.
    The runtime carries lumps along +X_C: before, it tracked all 60 and picked none, exit 0.
    Picks are now refused up front (exit 2 naming camera_to_belt and what to do); belt
    positions (plain replay) are still written."""
    import json

    import numpy as np
    d = _stream(tmp_path)
    cal = json.loads((d / "calibration.json").read_text())
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])
    cal["belt_to_robot"] = (np.array(cal["belt_to_robot"]) @ flip).tolist()
    cal["camera_to_belt"] = (flip @ np.array(cal["camera_to_belt"])).tolist()
    (d / "calibration.json").write_text(json.dumps(cal))
    down = lambda r: r.update(encoder=str(-int(r["encoder"]) % (1 << 32)))   # noqa: E731
    _rewrite(d, down)
    _rewrite(d, lambda r: (down(r), r.update(travel_mm=str(-float(r["travel_mm"])))), "belt.csv")
    _rewrite(d, lambda r: (down(r), r.update(x_belt=str(-float(r["x_belt"])),
                                             y_belt=str(-float(r["y_belt"])))), "truth.csv")
    assert _replay(d) == 2
    err = capsys.readouterr().err
    assert "field 'camera_to_belt'" in err and "counts down" in err
    assert not (d / "picks.csv").exists()
    assert sortcal_main(["replay", str(d / "calibration.json"), str(d / "stream.csv"), "-o",
                         str(d / "targets.csv")]) == 0


def _run_against_controller_sim(d, encoder="pushed"):
    import json
    import signal
    import subprocess
    import sys
    ctl = subprocess.Popen([sys.executable, "-m", "calib.cli", "controller-sim", "--listen",
                            "tcp://127.0.0.1:0", "--cell", str(d / "calibration.json"), "--belt",
                            str(d / "belt.csv")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        url = ctl.stdout.readline().split()[-1]
        run = subprocess.run([sys.executable, "-m", "calib.cli", "run", "--calibration",
                              str(d / "calibration.json"), "--source", str(d / "stream.csv"),
                              "--controller", url, "--encoder", encoder],
                             capture_output=True, text=True, timeout=120)
    finally:
        ctl.send_signal(signal.SIGTERM)
        out, _ = ctl.communicate(timeout=30)
    return run, json.loads(out.strip().splitlines()[-1])


@pytest.mark.slow                   # two controller-sim + run pairs: ~19 s on the shared machine
def test_run_flags_a_latch_offset_and_a_belt_no_robot_can_follow(tmp_path):
    """`sortcal run` against controller-sim: a camera latching 20 ms late picked 2 lumps of
    ~25, exit 0 (pushed readings); now all are picked and the run is exit 3 naming the offset.
    A 5 m/s belt: nothing sent, exit 0; now exit 3 'no pick sent'."""
    d = _stream(tmp_path)
    _rewrite(d, lambda r: r.update(encoder=str((int(r["encoder"]) - 200) % (1 << 32))))
    run, ctl = _run_against_controller_sim(d)
    assert run.returncode == 3 and "off the camera's encoder latches" in run.stderr
    assert ctl["picked"] >= 15 and ctl["duplicate_picks"] == 0
    fast = _stream(tmp_path, "fast", lumps=40, belt_speed_mm_s=5000.0, fps=30.0)
    run, ctl = _run_against_controller_sim(fast)
    assert run.returncode == 3 and "no pick sent of the" in run.stderr and ctl["picks"] == 0


def test_a_slipping_encoder_is_said(tmp_path, caplog):
    """The encoder wheel slips: it under-counts the belt by 30 % for 40 frames. Lumps were not
    where its travel put them and were lost (13 of 300 on the sweep's stream) — before round 10
    without a word, then said ('not seen where the encoder's travel puts them'). Since round 12
    the camera measures the slip and carries the lumps through it (tests/test_encoder_slip.py):
    said as a slip, no lump taken for lost; the clean stream says nothing of it."""
    d = _stream(tmp_path, lumps=100)
    state = {"prev": None, "lost": 0}

    def slip(r):
        e = int(r["encoder"])
        if state["prev"] is not None and state["prev"][0] != r["frame"]:
            if 40 <= int(r["frame"]) < 80:
                state["lost"] += int(0.3 * ((e - state["prev"][1]) % (1 << 32)))
        if state["prev"] is None or state["prev"][0] != r["frame"]:
            state["prev"] = (r["frame"], e)
        r["encoder"] = str((e - state["lost"]) % (1 << 32))
    with caplog.at_level(logging.WARNING):
        clean = sortcal_main(["replay", str(d / "calibration.json"), str(d / "stream.csv"), "-o",
                              str(d / "targets.csv")])
    assert clean == 0 and "encoder's travel" not in caplog.text and "slips" not in caplog.text
    _rewrite(d, slip)
    with caplog.at_level(logging.WARNING):
        assert sortcal_main(["replay", str(d / "calibration.json"), str(d / "stream.csv"), "-o",
                             str(d / "targets.csv")]) == 0
    assert "the encoder's wheel slips" in caplog.text
    assert "not seen where the encoder's travel puts them" not in caplog.text

"""Round 10 (streams12): the faults round 9's stream sweep left, and the second sweep's
(docs/bench-runtime.md §11, docs/benchmarks.md row "round 10, streams12")."""
from __future__ import annotations

import gzip
import io
import logging

import numpy as np
import pytest

from calib.errors import InputError
from runtime.belt_motion import BeltMotion
from runtime.replay import read_stream, replay
from studies.stream import StreamConfig, simulate_stream, write_stream

M32 = 1 << 32


def _simulated(d, **kw):
    """(calibration, parsed stream) of a simulated stream written to ``d``."""
    sim = simulate_stream(StreamConfig(**{"lumps": 60, "seed": 2, **kw}))
    write_stream(sim, d)
    return sim["cal"], read_stream(d / "stream.csv")


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    return _simulated(tmp_path_factory.mktemp("s"))


def _lumps_per_target(cal, stream):
    """Per target, the set of true lumps its sightings came from."""
    res = replay(cal, stream, record=True)
    tid = stream["truth_id"]
    ids = {t[0] for t in res["targets"]}
    return [{int(tid[k]) for k in keys} - {-1} for t, keys in res["sorter"].tracker.members.items()
            if t in ids], res


def _twice(per_target) -> int:
    seen: dict = {}
    for lumps in per_target:
        for k in lumps:
            seen[k] = seen.get(k, 0) + 1
    return sum(1 for c in seen.values() if c > 1)


def _stream_copy(stream, **changes):
    out = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in stream.items()}
    out.update(changes)
    return out


@pytest.mark.parametrize("new_reading", [lambda e, e0: e - e0,              # reset to 0
                                         lambda e, e0: e + 10**6])          # a jump of its count
def test_a_counter_reset_keeps_the_lumps_tracks(sim, caplog, new_reading):
    """The counter reset to 0 (or jumped 10^6 counts) mid-stream while the belt ran on: before,
    its readings were glitches, then a resync moved every track by the jump, and the lumps in
    view came back as new targets (1 of 300 twice: a lump that could be picked twice). Now the
    readings standing off the belt's motion by one amount are a counter jump: travel carried
    across, no lump in two targets, as many targets as without the reset."""
    cal, st = sim
    ref, _ = _lumps_per_target(cal, st)
    enc = st["encoder"].copy()
    k0 = len(enc) // 2
    enc[k0:] = new_reading(enc[k0:], int(enc[k0])) % M32
    with caplog.at_level(logging.WARNING):
        per_target, res = _lumps_per_target(cal, _stream_copy(st, encoder=enc))
    assert _twice(ref) == 0
    assert _twice(per_target) == 0
    assert len(per_target) == len(ref)
    assert res["sorter"].flagged["counter_jumps"] == 1
    assert "count jumped" in caplog.text and "too fast" not in caplog.text


def test_stale_readings_are_not_a_counter_jump():
    """Three latches repeating the last reading stand off the belt's motion by a growing
    amount (the belt moved on): not one offset, so not a counter jump (a resync as before)."""
    mo = BeltMotion()
    for k in range(30):
        mo.observe(k / 7, 500 * k / 7 + 0.2 * (-1) ** k)
    for k in range(30, 33):
        mo.observe(k / 7, 500 * 29 / 7)
    assert mo.stats["counter_jumps"] == 0 and mo.jump_mm == 0.0
    mo2 = BeltMotion()
    for k in range(30):
        mo2.observe(k / 7, 500 * k / 7)
    for k in range(30, 33):
        mo2.observe(k / 7, 500 * k / 7 - 12345.0)
    assert mo2.stats["counter_jumps"] == 1 and abs(mo2.jump_mm + 12345.0) < 1.0
    assert abs(mo2.speed_mm_s() - 500) < 1.0


def _with_blobs(stream, frames, n, seed=1):
    """``n`` random blobs (truth −1) added to each frame index of ``frames``."""
    rng = np.random.default_rng(seed)
    cols = {c: [] for c in ("u", "v", "radius_px", "height", "cls", "truth_id")}
    starts = [0]
    st = stream["starts"]
    for k in range(stream["n_frames"]):
        a, b = st[k], st[k + 1]
        for c in ("u", "v", "radius_px", "height", "cls", "truth_id"):
            cols[c].append(stream[c][a:b])
        m = n if k in frames else 0
        cols["u"].append(rng.uniform(300, 2300, m))
        cols["v"].append(rng.uniform(100, 1950, m))
        cols["radius_px"].append(rng.uniform(5, 20, m))
        cols["height"].append(rng.uniform(10, 40, m))
        cols["cls"].append(np.ones(m, dtype=np.int64))
        cols["truth_id"].append(np.full(m, -1, dtype=np.int64))
        starts.append(starts[-1] + (b - a) + m)
    return _stream_copy(stream, starts=np.array(starts), **{c: np.concatenate(v)
                                                             for c, v in cols.items()})


def test_a_flood_of_blobs_makes_no_targets(sim, caplog):
    """Frames of 1,000 random blobs (a flash, a mask gone wrong): random blobs that dense line
    up from frame to frame and were confirmed (5 such frames: 1,030 spurious targets of 300, 2
    wasted picks). Now a frame with more than 4× the most detections of the last 10 frames is a
    flood, dropped whole: no spurious target, the lumps' targets as without it."""
    cal, st = sim
    ref, _ = _lumps_per_target(cal, st)
    with caplog.at_level(logging.WARNING):
        per_target, res = _lumps_per_target(cal, _with_blobs(st, {100, 101, 102}, 1000))
    assert sum(1 for t in per_target if not t) == 0
    assert len(per_target) >= len(ref) - 1
    assert res["sorter"].flagged["floods"] == 3 and res["dropped"]["flood"] > 3000
    assert "flooded with spurious blobs" in caplog.text


def test_a_dense_belt_is_not_a_flood(tmp_path):
    """Lumps touching (5 mm gaps, 30-40 mm radius: up to ~30 a frame), and the same belt after
    empty frames: no frame is taken for a flood."""
    cal, s = _simulated(tmp_path, lumps=150, seed=3, gap_mean_mm=5.0, r_max_mm=40.0)
    assert replay(cal, s)["sorter"].flagged["floods"] == 0
    st = s["starts"].copy()
    cut = st[30]
    emptied = _stream_copy(s, starts=np.concatenate([np.zeros(30, dtype=st.dtype), st[30:] - cut]),
                           **{c: s[c][cut:] for c in ("u", "v", "radius_px", "height", "cls",
                                                      "truth_id")})
    res = replay(cal, emptied)
    assert res["sorter"].flagged["floods"] == 0 and res["dropped"]["flood"] == 0
    assert len(res["targets"]) > 0


def test_a_wave_of_fine_lumps_after_an_empty_belt_is_taken(tmp_path, caplog):
    """A belt of fine lumps (12-18 mm, 76-105 detections a frame) arriving after 20 empty
    frames: every frame of it is more than 4x the last ten's most. Dropped as floods for ever
    before (47 targets of the 641 lumps seen after the wave's first 10 frames); now a level held
    10 frames in a row is the belt's new load: those 10 frames are lost, the rest is tracked."""
    cal, s = _simulated(tmp_path, lumps=800, seed=3, gap_mean_mm=2.0, r_min_mm=12.0,
                        r_max_mm=18.0)
    k, st = 20, s["starts"]
    cut = st[k]
    wave = _stream_copy(s, starts=np.concatenate([np.zeros(k, dtype=st.dtype), st[k:] - cut]),
                        **{c: s[c][cut:] for c in ("u", "v", "radius_px", "height", "cls",
                                                   "truth_id")})
    later = set(np.unique(wave["truth_id"][wave["starts"][k + 10]:]).tolist()) - {-1}
    with caplog.at_level(logging.WARNING):
        res = replay(cal, wave)
    assert res["sorter"].flagged["floods"] == 11      # 10 dropped, the 11th taken
    assert len(res["targets"]) >= 0.95 * len(later)
    assert "the belt's new load" in caplog.text


ROW = "{f},{t:.6f},{e},1203.512,884.250,150.125,62.50,gangue,{f}\n"
HEADER = "frame,t_s,encoder,u,v,radius_px,height,class,truth_id\n"


def _write(tmp_path, frames=40, t_scale=1.0, end="", name="stream.csv"):
    text = HEADER + "".join(ROW.format(f=k, t=t_scale * k / 7, e=4_000_000 + 1429 * k)
                            for k in range(frames))
    p = tmp_path / name
    p.write_bytes((text[:-1] + end).encode() if end != "\n" else text.encode())
    return p


def test_t_s_in_milliseconds_is_refused_naming_t_s(tmp_path):
    """A 7 fps stream whose t_s is in ms reads as a frame every 143 s on a 0.5 mm/s belt:
    before, a slow belt, exit 0; belts that slow exist, cameras that slow do not track them."""
    assert read_stream(_write(tmp_path, end="\n"))["n_frames"] == 40
    with pytest.raises(InputError) as e:
        read_stream(_write(tmp_path, t_scale=1000.0, end="\n"))
    assert e.value.field == "t_s" and "milliseconds" in str(e.value)
    assert "142.857 s" in str(e.value)


def test_a_file_cut_inside_its_last_field_is_refused(tmp_path):
    """A recording stopped mid-write ends without a line end: its last row may be cut inside
    its last field (here truth_id 39 → 3) and read as whole (before: exit 0). A missing final
    line end is now refused naming the row; cut mid-row, the field count error says so too."""
    p = _write(tmp_path, end="\n")
    p.write_bytes(p.read_bytes()[:-2])                  # '…,gangue,39\n' → '…,gangue,3'
    with pytest.raises(InputError) as e:
        read_stream(p)
    assert e.value.row == 40 and "without a line end" in str(e.value)
    p.write_bytes(p.read_bytes()[:-30])                 # mid-row
    with pytest.raises(InputError) as e:
        read_stream(p)
    assert "expected 9 fields" in str(e.value) and "ends inside this row" in str(e.value)


TRICKY = ('\ufeffa,b,c\r\n1,"x\r\ny",2\r\n3,"q""uote",4\r\n' + "".join(
    f"{k},{'é' * (k % 7)},{k * 0.5}\r\n" for k in range(3000)) + "\r\n5,,6\r\n")


@pytest.mark.parametrize("chunk", [7, 64, 1 << 16])
@pytest.mark.parametrize("ends", ["\r\n", "\n", "\r"])
def test_one_decoder_gives_the_rows_csv_gives(monkeypatch, chunk, ends):
    """calib.csv_rows.CsvRows, the decoder of both decode_csv (sessions, predict, truth files)
    and read_stream, gives csv.reader's rows of the whole text across chunk boundaries (UTF-8
    characters and CRLF split between chunks, quoted line ends, a BOM)."""
    import csv

    import calib.csv_rows as cr
    from calib.session import decode_csv
    text = TRICKY.replace("\r\n", ends)
    monkeypatch.setattr(cr, "CHUNK_BYTES", chunk)
    want = list(csv.reader(io.StringIO(text.lstrip("\ufeff"), newline="")))
    assert decode_csv(text.encode(), "f.csv") == want


H = HEADER.encode()


@pytest.mark.parametrize("data, words", [
    (H + b"1,2\n3,\xff\n", f"not a UTF-8 text file (byte {len(H) + 6})"),
    (b"\xef\xbb\xbf" + H + b"\xc3\n", f"not a UTF-8 text file (byte {len(H)})"),
    (H + b"1," + b"x" * 200_000 + b"\n", "row 1: malformed CSV: field larger than field limit"),
    (gzip.compress(H + b"1,2\n", mtime=0), "not a UTF-8 text file: gzip-compressed"),
    ((HEADER + "1,2\n").encode("utf-16"), "not a UTF-8 text file: UTF-16")])
def test_both_readers_refuse_alike(tmp_path, data, words):
    """The same bytes, the same message from decode_csv and read_stream (before: the stream
    reader said 'not a UTF-8 text file' at a row the decoder had read ahead to, decode_csv the
    byte; gzip and UTF-16 were 'not UTF-8' at byte 1 or 0)."""
    from calib.session import decode_csv
    with pytest.raises(InputError) as a:
        decode_csv(data, "f.csv")
    p = tmp_path / "f.csv"
    p.write_bytes(data)
    with pytest.raises(InputError) as b:
        read_stream(p)
    assert words in str(a.value) and words in str(b.value)
    assert str(a.value).split("f.csv")[1] == str(b.value).split("f.csv")[1]


def test_a_clock_step_forward_is_named_not_taken_for_lost_frames(sim, caplog):
    """The frames' clock steps 30 s forward (NTP setting a wall clock) while the belt moves one
    frame's travel: before, 'no frame for 30.14 s … lumps that passed meanwhile were not seen'
    (none had). Now it is named a clock step; the targets are those of the stream without it."""
    cal, st = sim
    t = st["t_s"].copy()
    t[len(t) // 2:] += 30.0
    with caplog.at_level(logging.WARNING):
        res = replay(cal, _stream_copy(st, t_s=t))
    assert res["sorter"].flagged["clock_steps"] == 1 and res["sorter"].flagged["frame_gaps"] == 0
    assert "clock stepped forward 30." in caplog.text
    assert len(res["targets"]) == len(replay(cal, st)["targets"])
    keep = np.ones(st["n_frames"], bool)             # a real pause: 3 s, the belt moving on
    keep[40:61] = False
    with caplog.at_level(logging.WARNING):
        res = replay(cal, _frames_kept(st, keep))
    assert res["sorter"].flagged["clock_steps"] == 0 and res["sorter"].flagged["frame_gaps"] == 1


def _frames_kept(stream, keep):
    """The stream with only the frames ``keep`` (mask)."""
    st = stream["starts"]
    rows = np.concatenate([np.arange(st[k], st[k + 1]) for k in np.nonzero(keep)[0]])
    counts = np.diff(st)[keep]
    per_det = ("u", "v", "radius_px", "height", "cls", "truth_id", "row")
    return _stream_copy(stream, starts=np.concatenate([[0], np.cumsum(counts)]),
                        n_frames=int(keep.sum()),
                        **{c: stream[c][keep] for c in ("frame", "encoder", "t_s", "frame_row")},
                        **{c: stream[c][rows] for c in per_det})


def test_two_cameras_interleaved_are_flagged(tmp_path, capsys):
    """Two cameras' frames on one frame counter: every frame sees the other camera's lumps
    missing. Before: 557 targets of 300 lumps, 51 of 101 picks missed, exit 0. Now known lumps
    unseen in most of their chances for 40 frames in a row: exit 3 naming why."""
    from calib.cli import main
    from studies.bench.stream_sweep import _interleaved
    a, b = tmp_path / "a", tmp_path / "b"
    write_stream(simulate_stream(StreamConfig(lumps=60, seed=2)), a)
    write_stream(simulate_stream(StreamConfig(lumps=60, seed=3)), b)
    d = _interleaved(a, b, tmp_path / "ab")
    args = ["replay", str(d / "calibration.json"), str(d / "stream.csv"), "-o",
            str(tmp_path / "t.csv")]
    assert main(args) == 3
    assert "not one camera's view of this belt" in capsys.readouterr().err
    args[2] = str(a / "stream.csv")
    assert main(args) == 0


@pytest.mark.parametrize("counts, said", [(0, False), (50, True), (-50, True)])
def test_a_latch_offset_under_the_jitter_allowance_is_measured(tmp_path, capsys, counts, said):
    """A camera latching 5 ms late or early (2.5 mm at 0.5 m/s): under the 4 mm one robot
    reading may stand off the frames' belt motion, so no reading was refused and nothing was
    said (before). The accepted readings' mean residual is now measured (±1.5 mm, 4 standard
    errors off zero) and said; the picks are usable (exit 0). None on the true latch."""
    from calib.cli import main
    d = tmp_path / "s"
    write_stream(simulate_stream(StreamConfig(lumps=150, seed=2)), d)
    if counts:
        text = (d / "stream.csv").read_text().splitlines()
        rows = [text[0]] + [",".join(r[:2] + [str((int(r[2]) - counts) % M32)] + r[3:])
                            for r in (ln.split(",") for ln in text[1:])]
        (d / "stream.csv").write_text("\n".join(rows) + "\n")
    assert main(["replay", str(d / "calibration.json"), str(d / "stream.csv"), "-o",
                 str(d / "t.csv"), "--picks", str(d / "p.csv")]) == 0
    err = capsys.readouterr().err
    assert ("on average off the camera's encoder latches" in err) == said, err
    if said:
        mean = float(err.split("readings stand ")[1].split(" ±")[0])
        assert 0.8 < mean * np.sign(counts) < 2.5

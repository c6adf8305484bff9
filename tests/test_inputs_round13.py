"""Inputs round 12 left (closing12.md): an option the stream cannot honour, files in metres
where mm are expected. Each case failed on the code before: exit 0 with targets or a
calibration from the wrong numbers."""
import re

import pytest

from calib.cli import main
from tests.helpers import refused


_refused = refused


@pytest.fixture(scope="module")
def stream_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("stream") / "s"
    assert main(["simulate-stream", "-o", str(d), "--lumps", "20"]) == 0
    return d


def test_replay_refuses_min_hits_the_stream_cannot_give(capsys, stream_dir, tmp_path):
    """--min-hits 1000 on a stream where a lump is in view a few frames: the runtime confirmed
    on what it got, wrote the targets, exit 0 with a warning blaming the belt. Now exit 2
    naming --min-hits and the most it can honour, nothing written; that many is taken."""
    out = tmp_path / "t.csv"
    argv = ["replay", str(stream_dir / "calibration.json"), str(stream_dir / "stream.csv"),
            "-o", str(out), "--min-hits"]
    err = _refused(capsys, [*argv, "1000"], "--min-hits")
    assert not out.exists()
    most = int(re.search(r"at most (\d+) can be honoured", err).group(1))
    assert 1 <= most < 1000
    _refused(capsys, [*argv, str(most + 1)], "--min-hits")
    assert not out.exists()
    assert main([*argv, str(most)]) == 0 and out.exists()
    capsys.readouterr()


def _scaled_csv(src, dst, columns, factor=1e-3):
    """``src`` with ``columns`` multiplied by ``factor`` (lengths in metres, no unit said)."""
    import csv
    rows = list(csv.reader(src.read_text().splitlines()))
    cols = [rows[0].index(c) for c in columns]
    for r in rows[1:]:
        for j in cols:
            if j < len(r) and r[j].strip():
                r[j] = f"{float(r[j]) * factor:.6g}"
    dst.write_text("\n".join(",".join(r) for r in rows) + "\n")
    return dst


@pytest.mark.parametrize("command", ["replay", "run"])
def test_a_stream_with_heights_in_metres_is_refused(capsys, stream_dir, tmp_path, command):
    """Heights of 0.02–0.11 (mm, so lumps flat on the belt): every position was off by the
    parallax of the true height, exit 0."""
    src = _scaled_csv(stream_dir / "stream.csv", tmp_path / "stream.csv", ["height"])
    cal = str(stream_dir / "calibration.json")
    argv = (["replay", cal, str(src), "-o", str(tmp_path / "t.csv")] if command == "replay" else
            ["run", "--calibration", cal, "--source", str(src), "--controller", "tcp://127.0.0.1:1"])
    err = _refused(capsys, argv, "height")
    assert "metres?" in err and f"{src}, row " in err
    assert not (tmp_path / "t.csv").exists()


def test_sightings_with_heights_in_metres_are_refused(capsys, stream_dir, tmp_path):
    cal = str(stream_dir / "calibration.json")
    head = "id,encoder_seen,encoder_now,height,u,v\n"
    rows = ["A,4289967283,4289968720,{},600,500", "B,4289967283,4289968720,{},700,500"]
    metres = tmp_path / "m.csv"
    metres.write_text(head + "\n".join(r.format(h) for r, h in zip(rows, ("0.05", "0.07"), strict=True))
                      + "\n")
    err = _refused(capsys, ["predict", cal, str(metres), "-o", str(tmp_path / "p.csv")], "height")
    assert "row 2" in err and "metres?" in err and not (tmp_path / "p.csv").exists()
    # one thickness (a printed sheet 0.3 mm thick) and the same rows in mm are taken
    for hs in (("0.3", "0.3"), ("50", "70")):
        ok = tmp_path / "ok.csv"
        ok.write_text(head + "\n".join(r.format(h) for r, h in zip(rows, hs, strict=True)) + "\n")
        assert main(["predict", cal, str(ok), "-o", str(tmp_path / "p.csv")]) == 0
    capsys.readouterr()


@pytest.mark.parametrize("name, column", [("belt.csv", "travel_mm"), ("truth.csv", "height_mm")])
def test_the_line_truth_in_metres_is_refused(capsys, stream_dir, tmp_path, name, column):
    """``replay --picks --truth DIR``: a belt.csv whose travel is in metres read as a wheel
    that lost almost all of its count; lumps' true heights in metres judged every pick against
    lumps flat on the belt. Both ran to exit 0."""
    import shutil
    truth = tmp_path / "truth"
    shutil.copytree(stream_dir, truth)
    _scaled_csv(stream_dir / name, truth / name, [column])
    err = _refused(capsys, ["replay", str(stream_dir / "calibration.json"),
                            str(stream_dir / "stream.csv"), "-o", str(tmp_path / "t.csv"),
                            "--picks", str(tmp_path / "p.csv"), "--truth", str(truth)], column)
    assert "metres?" in err and f"{name}, row " in err
    assert not (tmp_path / "t.csv").exists() and not (tmp_path / "p.csv").exists()

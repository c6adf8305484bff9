"""Inputs round 12 left (closing12.md): an option the stream cannot honour, files in metres
where mm are expected. Each case failed on the code before: exit 0 with targets or a
calibration from the wrong numbers."""
import re

import pytest

from calib.cli import main


def _refused(capsys, argv, field):
    status = main(argv)
    err = capsys.readouterr().err
    assert status == 2, err
    assert f"field '{field}'" in err, err
    assert "Traceback" not in err
    return err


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

"""Numeric command-line settings outside their plausible range: exit 2 naming the option."""
import pytest

from calib.cli import main


@pytest.fixture(scope="module")
def stream_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("stream") / "s"
    assert main(["simulate-stream", "-o", str(d), "--lumps", "20"]) == 0
    return d


@pytest.mark.parametrize("option, value", [("--min-hits", "99999999999999999999"),
                                           ("--min-hits", "0"), ("--r-max-mm", "nan"),
                                           ("--gate-mm", "-1"), ("--delta-mm", "inf")])
def test_replay_settings(stream_dir, tmp_path, capsys, option, value):
    out = tmp_path / "t.csv"
    code = main(["replay", str(stream_dir / "calibration.json"), str(stream_dir / "stream.csv"),
                 "-o", str(out), option, value])
    assert code == 2 and f"field '{option}'" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("option, value", [("--fps", "nan"), ("--fps", "inf"),
                                           ("--belt-speed-mm-s", "nan"), ("--p-miss", "2"),
                                           ("--lumps", "-1"), ("--seed", "-1")])
def test_simulate_stream_settings(tmp_path, capsys, option, value):
    lumps = [] if option == "--lumps" else ["--lumps", "20"]     # an option is given once
    code = main(["simulate-stream", "-o", str(tmp_path / "s"), *lumps, option, value])
    assert code == 2 and f"field '{option}'" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_intrinsics_refuses_a_board_no_one_owns(tmp_path, capsys):
    """99999 × 2 squares used to build the board for minutes; now refused at once."""
    from pathlib import Path
    images = sorted(str(p) for p in (Path(__file__).parent / "data" / "charuco").glob("img_0*.jpg"))
    code = main(["intrinsics", *images, "--board", "charuco", "--squares", "99999", "2",
                 "--square-mm", "40", "--marker-mm", "20", "--dictionary", "DICT_6X6_250",
                 "-o", str(tmp_path / "cam.json")])
    err = capsys.readouterr().err
    assert code == 2 and "field '--squares': 99999 outside the plausible range [2, 100]" in err
    assert not (tmp_path / "cam.json").exists()

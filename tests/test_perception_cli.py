"""`sortcal detect`."""
import json

import cv2
import pytest

from calib.cli import main
from perception.evaluate import match_lumps
from perception.lumps import detect_lumps
from perception.render import render_belt_frame


@pytest.fixture(scope="module")
def frame_file(tmp_path_factory):
    frame = render_belt_frame(21, 10)
    path = tmp_path_factory.mktemp("img") / "frame.png"
    assert cv2.imwrite(str(path), frame.image)
    return frame, str(path)


def test_detect_json(frame_file, capsys, tmp_path):
    frame, path = frame_file
    out = tmp_path / "det.jsonl"
    assert main(["detect", path, path, "--json", "-o", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2
    rec = json.loads(lines[0])
    assert set(rec) == {"image", "ms", "detections", "motion_blur_px_estimated",
                        "centroid_trusted"} and rec["image"] == path
    assert rec["centroid_trusted"] is True and rec["motion_blur_px_estimated"] < 12
    assert rec["ms"] > 0
    lumps = detect_lumps(frame.image)
    assert len(rec["detections"]) == len(lumps) > 0
    truth = {m.lump.u: m.truth for m in match_lumps(frame, lumps)[0]}
    for d, lump in zip(rec["detections"], lumps, strict=False):
        assert set(d) == {"u", "v", "area_px", "radius_px", "extent_px", "border", "class", "score"}
        assert d["extent_px"] >= d["radius_px"] > 0
        assert d["u"] == pytest.approx(lump.u, abs=1e-3) and d["border"] == lump.border
        assert d["class"] in ("coal", "gangue", "unknown") and 0.0 <= d["score"] <= 1.0
        assert d["border"] == truth[lump.u].cut
    assert [json.loads(x) for x in out.read_text().splitlines()][1]["image"] == path


def test_detect_table(frame_file, capsys):
    _, path = frame_file
    assert main(["detect", path, "--no-classify"]) == 0
    text = capsys.readouterr().out
    assert "lumps" in text and "border" in text and "unknown" in text


def test_bad_input_exit_status_2(tmp_path, capsys, frame_file):
    bad = tmp_path / "not-an-image.png"
    bad.write_text("hello")
    assert main(["detect", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "not-an-image.png" in err and "cannot read" in err
    assert main(["detect", str(tmp_path / "missing.png")]) == 2
    assert main(["detect", frame_file[1], "--contrast", "-3"]) == 2
    assert main(["detect", frame_file[1], "--contrast", "20"]) == 2      # a fraction now
    assert main(["detect", frame_file[1], "--belt-image", str(tmp_path / "none.png")]) == 2
    assert main(["detect", frame_file[1], "--classifier", "nope"]) == 2
    import numpy as np
    deep = tmp_path / "deep.png"
    cv2.imwrite(str(deep), np.full((50, 60), 1000, np.uint16))
    assert main(["detect", str(deep)]) == 2
    assert "8-bit" in capsys.readouterr().err


def test_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["detect", "--help"])
    assert exc.value.code == 0
    assert "IMAGE" in capsys.readouterr().out


def test_classifier_model_file_option(frame_file, capsys):
    from perception.classify import DEFAULT_MODEL_PATH
    _, path = frame_file
    assert main(["detect", path, "--json", "--classifier", str(DEFAULT_MODEL_PATH)]) == 0
    with_file = json.loads(capsys.readouterr().out)
    assert main(["detect", path, "--json"]) == 0
    default = json.loads(capsys.readouterr().out)
    assert [d["class"] for d in with_file["detections"]] == \
        [d["class"] for d in default["detections"]]

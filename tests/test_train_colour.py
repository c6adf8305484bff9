"""`sortcal train-classifier` and `sortcal detect --classifier` on colour images."""
import json
import shutil

import cv2
import numpy as np
import pytest

from calib.cli import main
from perception.colour import to_grey
from perception.render import COAL, colour_scene
from tests.test_classify_colour import render_small

COLOURS = {"coal": [128, 0, 0], "gangue": [0, 128, 0]}


@pytest.fixture(scope="module")
def colour_set(tmp_path_factory):
    """12 small colour frames of the overlap scene with masks painted from the truth, and the
    same frames in grey (their luma)."""
    root = tmp_path_factory.mktemp("colour")
    for d in ("images", "grey", "masks"):
        (root / d).mkdir()
    look, clook = colour_scene("overlap")
    for i in range(12):
        frame = render_small(500 + i, 9, appearance=look, colour=clook)
        mask = np.zeros(frame.image.shape + (3,), np.uint8)
        for t in frame.lumps:
            r, g, b = COLOURS["coal" if t.cls == COAL else "gangue"]
            mask[frame.labels == t.index + 1] = (b, g, r)
        assert cv2.imwrite(str(root / "images" / f"f{i:02d}.png"), frame.colour)
        assert cv2.imwrite(str(root / "grey" / f"f{i:02d}.png"), to_grey(frame.colour))
        assert cv2.imwrite(str(root / "masks" / f"f{i:02d}.png"), mask)
    (root / "classes.json").write_text(json.dumps(COLOURS))
    return root


def train(root, images, out, *extra):
    return main(["train-classifier", "--images", str(root / images), "--masks",
                 str(root / "masks"), "--classes", str(root / "classes.json"), "-o", str(out),
                 "--folds", "3", "--json", *extra])


def test_colour_model_trained_used_and_refusing_grey(colour_set, tmp_path, capsys):
    model = tmp_path / "colour.json"
    assert train(colour_set, "images", model, "--augment-jpeg", "80") == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    saved = json.loads(model.read_text())
    assert saved["feature_names"][-2:] == ["a_spread", "b_spread"]
    assert saved["training"]["features"] == "colour"
    assert saved["training"]["augment_jpeg"] == [80]
    assert saved["training"]["lumps"] == report["n"] >= 30     # scored on the originals only
    assert report["accuracy"] >= 0.8                           # grey alone: near chance here
    image = str(colour_set / "images" / "f01.png")
    assert main(["detect", image, "--json", "--classifier", str(model)]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["detections"]
    assert {d["class"] for d in rec["detections"]} <= {"coal", "gangue", "unknown"}
    grey = str(colour_set / "grey" / "f01.png")
    assert main(["detect", grey, "--classifier", str(model)]) == 2
    err = capsys.readouterr().err
    assert "f01.png" in err and "colour.json" in err and "grey image" in err


def test_grey_model_on_a_colour_image_uses_its_grey(colour_set, capsys):
    image, grey = (str(colour_set / d / "f03.png") for d in ("images", "grey"))
    assert main(["detect", image, "--json"]) == 0
    on_colour = json.loads(capsys.readouterr().out)["detections"]
    assert main(["detect", grey, "--json"]) == 0
    on_grey = json.loads(capsys.readouterr().out)["detections"]
    assert on_colour and on_colour == on_grey


def test_colour_and_grey_sets_are_not_mixed(colour_set, tmp_path, capsys):
    assert train(colour_set, "grey", tmp_path / "m.json", "--features", "colour") == 2
    assert "grey" in capsys.readouterr().err
    mixed = tmp_path / "mixed"
    shutil.copytree(colour_set / "images", mixed)
    shutil.copy(colour_set / "grey" / "f05.png", mixed / "f05.png")
    (tmp_path / "set").mkdir()
    for name in ("masks", "classes.json"):
        src = colour_set / name
        (shutil.copytree if src.is_dir() else shutil.copy)(src, tmp_path / "set" / name)
    shutil.move(str(mixed), tmp_path / "set" / "images")
    assert train(tmp_path / "set", "images", tmp_path / "m.json") == 2
    err = capsys.readouterr().err
    assert "f05.png" in err and "mixed" in err
    assert train(colour_set, "images", tmp_path / "m.json", "--augment-jpeg", "0") == 2
    assert not (tmp_path / "m.json").exists()

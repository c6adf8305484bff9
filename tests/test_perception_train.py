"""`sortcal train-classifier` on a small generated data set, and `detect --classifier`."""
import json
import shutil

import cv2
import numpy as np
import pytest

from calib.cli import main
from perception.render import COAL, conditions, render_belt_frame

COLOURS = {"coal": [128, 0, 0], "gangue": [0, 128, 0]}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """8 rendered frames (uneven light and dark belt) with masks painted from the truth."""
    root = tmp_path_factory.mktemp("data")
    (root / "images").mkdir()
    (root / "masks").mkdir()
    for i in range(8):
        look = conditions("uneven" if i % 2 else "dark")
        frame = render_belt_frame(400 + i, 12, appearance=look)
        mask = np.zeros(frame.image.shape + (3,), np.uint8)
        for t in frame.lumps:
            r, g, b = COLOURS["coal" if t.cls == COAL else "gangue"]
            mask[frame.labels == t.index + 1] = (b, g, r)
        assert cv2.imwrite(str(root / "images" / f"f{i:02d}.png"), frame.image)
        assert cv2.imwrite(str(root / "masks" / f"f{i:02d}.png"), mask)
    (root / "classes.json").write_text(json.dumps(COLOURS))
    return root


def test_train_then_detect_with_the_model(dataset, tmp_path, capsys):
    model = tmp_path / "model.json"
    assert main(["train-classifier", "--images", str(dataset / "images"), "--masks",
                 str(dataset / "masks"), "--classes", str(dataset / "classes.json"),
                 "-o", str(model), "--folds", "4", "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["folds"] == 4 and report["n"] >= 50
    assert report["accuracy"] >= 0.8
    assert set(report["per_class"]) == {"coal", "gangue"}
    assert sum(map(sum, report["confusion"]["matrix"])) == report["n"]
    saved = json.loads(model.read_text())
    assert saved["format"] == "sortcal-lump-classifier/2"
    assert saved["training"]["kfold"]["accuracy"] == report["accuracy"]
    image = str(dataset / "images" / "f01.png")
    assert main(["detect", image, "--json", "--classifier", str(model)]) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec["detections"]
    assert {d["class"] for d in rec["detections"]} <= {"coal", "gangue", "unknown"}


def test_bad_data_sets_exit_2(dataset, tmp_path, capsys):
    base = ["train-classifier", "--images", str(dataset / "images"), "--masks",
            str(dataset / "masks"), "-o", str(tmp_path / "m.json")]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"coal": [128, 0], "gangue": [0, 128, 0]}))
    assert main(base + ["--classes", str(bad)]) == 2
    assert "bad.json" in capsys.readouterr().err
    one = tmp_path / "one.json"
    one.write_text(json.dumps({"coal": [128, 0, 0]}))
    assert main(base + ["--classes", str(one)]) == 2
    empty_masks = tmp_path / "masks"
    empty_masks.mkdir()
    assert main(["train-classifier", "--images", str(dataset / "images"), "--masks",
                 str(empty_masks), "--classes", str(dataset / "classes.json"),
                 "-o", str(tmp_path / "m.json")]) == 2
    assert "no mask" in capsys.readouterr().err
    two = tmp_path / "two"                   # more folds than images: two images say it
    for d in ("images", "masks"):
        (two / d).mkdir(parents=True)
        for name in ("f00.png", "f01.png"):
            shutil.copy(dataset / d / name, two / d / name)
    assert main(["train-classifier", "--images", str(two / "images"), "--masks", str(two / "masks"),
                 "--classes", str(dataset / "classes.json"), "-o", str(tmp_path / "m.json"),
                 "--folds", "50"]) == 2
    assert "--folds 50: need 2 ≤ folds ≤ the number of images" in capsys.readouterr().err
    assert not (tmp_path / "m.json").exists()

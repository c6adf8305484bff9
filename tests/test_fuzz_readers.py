"""Fuzzing the readers the first fuzzer did not reach (round 6): the truth file and predictions
of ``study score``, a lump classifier model (``detect --classifier``), a commissioning session
with its ``layout`` (``commission next``) and the controller's ``belt.csv``. Same judgement as
``tests/test_fuzz.py``: exit 0, 2 or 3, no traceback, no hang."""
import json
import random
from pathlib import Path

import numpy as np
import pytest

from calib.errors import InputError
from tests.fuzzing import Tally, mutate_csv, mutate_json, run_cli, Outcome

CASES = {"score_truth": 25, "score_predictions": 25, "classifier": 25, "commission": 8}


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    import cv2
    root = tmp_path_factory.mktemp("fuzz-readers")
    cell, line = root / "cell", root / "line"
    for argv in (["simulate", "-o", cell, "--seed", "3", "--targets", "8", "--validation", "20"],
                 ["calibrate", cell / "session.json", "-o", cell / "cal.json", "--method",
                  "paper-lsq", "--quiet"],
                 ["predict", cell / "cal.json", cell / "sightings.csv", "-o", cell / "pred.csv"],
                 ["simulate-stream", "-o", line, "--lumps", "5"]):
        status, tb, _, err = run_cli(argv, timeout_s=120)
        assert status == 0 and tb is None, (argv, err)
    img = np.full((120, 160, 3), 150, np.uint8)
    cv2.circle(img, (80, 60), 25, (40, 40, 40), -1)
    cv2.imwrite(str(root / "frame.png"), img)
    empty = json.loads((cell / "session.json").read_text())
    empty["observations"] = []
    empty["layout"] = {"belt_z_mm": -890.0, "camera_upstream_mm": 1500.0}
    model = Path(__file__).parents[1] / "perception" / "models" / "lump_classifier.json"
    return {"root": root, "cell": cell, "line": line, "image": root / "frame.png",
            "truth": json.loads((cell / "truth.json").read_text()),
            "pred": (cell / "pred.csv").read_bytes(), "empty": empty,
            "model": json.loads(model.read_text())}


def _argv(surface, rng, seeds, inp):
    cell = seeds["cell"]
    if surface == "score_truth":
        (inp / "truth.json").write_bytes(mutate_json(rng, seeds["truth"]))
        return ["study", "score", inp / "truth.json", cell / "pred.csv", "--json"]
    if surface == "score_predictions":
        (inp / "pred.csv").write_bytes(mutate_csv(rng, seeds["pred"]))
        return ["study", "score", cell / "truth.json", inp / "pred.csv"]
    if surface == "classifier":
        (inp / "model.json").write_bytes(mutate_json(rng, seeds["model"]))
        return ["detect", seeds["image"], "--classifier", inp / "model.json", "--json"]
    (inp / "s.json").write_bytes(mutate_json(rng, seeds["empty"]))
    return ["commission", "next", inp / "s.json", "--json"]


@pytest.mark.parametrize("surface", list(CASES))
def test_fast_profile_of_the_other_readers(seeds, tmp_path, surface):
    tally = Tally()
    for i in range(CASES[surface]):
        argv = _argv(surface, random.Random(f"readers-{surface}-{i}"), seeds, tmp_path)
        status, tb, hung, _ = run_cli(argv, timeout_s=60)
        tally.add(Outcome(surface, [str(a) for a in argv], status, tb, hung))
    assert not tally.failures, [(f.argv, f.status, (f.traceback or "")[-800:])
                                for f in tally.failures[:2]]
    assert tally.status[2] >= 1, tally.summary()     # the mutations reach the refusals


def test_belt_table_check_and_controller_agree(seeds, tmp_path):
    """Any mutated belt.csv: refused naming the file (InputError), or read into arrays the
    controller's encoder accepts (the check is the reader)."""
    from runtime.options import check_belt_csv
    from studies.controller_sim import BeltEncoder, LineClock
    data = (seeds["line"] / "belt.csv").read_bytes()
    refused = 0
    for i in range(150):
        path = tmp_path / "belt.csv"
        path.write_bytes(mutate_csv(random.Random(f"belt-{i}"), data))
        try:
            t_s, raw = check_belt_csv(str(path), 32, False)
        except InputError as exc:
            assert "belt.csv" in str(exc)
            refused += 1
            continue
        BeltEncoder(np.array(t_s, float), np.array(raw, np.int64), LineClock(32, False))
    assert 0 < refused < 150


STREAM_OPTIONS = ["--seed", "--belt-speed-mm-s", "--fps", "--p-miss", "--spurious-per-frame",
                  "--stop-every-s", "--reverse-every-s", "--reverse-mm", "--stop-s",
                  "--accel-mm-s2", "--ramp-to-mm-s", "--ramp-period-s", "--p-glitch", "--k1"]
VALUES = ["0", "-1", "1", "3", "0.5", "1e9", "nan", "inf", "abc", "", "1_0", "٣", "+2", ".5",
          "1e-12", "-0", "100", "2000"]


def test_simulate_stream_option_combinations(tmp_path):
    """Random subsets of the belt-profile options with hostile values (and --from-cell):
    exit 0 or 2, never a traceback; exit 0 leaves a stream replay reads."""
    tally = Tally()
    for i in range(40):
        rng = random.Random(f"stream-options-{i}")
        out = tmp_path / f"s{i}"
        argv = ["simulate-stream", "-o", out, "--lumps", str(rng.choice([1, 3]))]
        for opt in rng.sample(STREAM_OPTIONS, k=rng.randint(1, 4)):
            argv += [opt, rng.choice(VALUES)]
        if rng.random() < 0.2:
            argv.append("--from-cell")
        status, tb, hung, _ = run_cli(argv, timeout_s=60)
        tally.add(Outcome("simulate-stream", [str(a) for a in argv], status, tb, hung))
        if status == 0:
            status, tb, hung, _ = run_cli(["replay", out / "calibration.json", out / "stream.csv",
                                           "-o", out / "t.csv"], timeout_s=60)
            tally.add(Outcome("replay", [str(out)], status, tb, hung))
    assert not tally.failures, [(f.argv, f.status, (f.traceback or "")[-800:])
                                for f in tally.failures[:2]]
    assert tally.status[2] >= 5 and tally.status[0] >= 2, tally.summary()

"""The `sortcal` command line end to end (docs/spec.md §5), and exit status 2 on bad input."""
import csv
import json
import subprocess
import sys

import pytest

from calib.cli import build_parser, main


def run(*args):
    return subprocess.run([sys.executable, "-m", "calib.cli", *args], capture_output=True,
                          text=True, timeout=300)


@pytest.fixture(scope="module")
def cell_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cell")
    assert main(["simulate", "-o", str(d), "--seed", "3", "--targets", "12", "--touches", "26",
                 "--validation", "30"]) == 0
    return d


HELP_OF_EACH = """
import contextlib, io, json, sys
from calib.cli import main
said = {}
for name in sys.argv[1:]:
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):
            code = main([name, "--help"])
    except SystemExit as exc:
        code = exc.code
    said[name] = [code, out.getvalue()]
print(json.dumps(said))
"""


def test_every_subcommand_has_help():
    """``sortcal NAME --help`` for every subcommand, in one fresh interpreter (not 15): exit 0
    and a usage text."""
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    r = subprocess.run([sys.executable, "-c", HELP_OF_EACH, *sub.choices], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    said = json.loads(r.stdout)
    assert list(said) == list(sub.choices)
    for name, (code, text) in said.items():
        assert code in (0, None) and text.startswith("usage: ") and f" {name} " in text, name


def test_simulate_writes_three_files(cell_dir):
    session = json.loads((cell_dir / "session.json").read_text())
    truth = json.loads((cell_dir / "truth.json").read_text())
    assert session["format"] == "sortcal-session/1"
    assert len(truth["validation"]) == 30
    rows = list(csv.DictReader((cell_dir / "sightings.csv").open()))
    assert set(rows[0]) >= {"id", "encoder_seen", "encoder_now", "height", "u", "v"}


def test_check_calibrate_predict(cell_dir, capsys):
    assert main(["check", str(cell_dir / "session.json")]) == 0
    out = capsys.readouterr().out
    assert "touch              26" in out and "largest joints/tcp disagreement" in out
    for method in ("joint", "paper-lsq"):
        cal = cell_dir / f"{method}.json"
        assert main(["calibrate", str(cell_dir / "session.json"), "-o", str(cal),
                     "--method", method, "--quiet"]) == 0
        pred = cell_dir / f"{method}.csv"
        assert main(["predict", str(cal), str(cell_dir / "sightings.csv"), "-o", str(pred)]) == 0
        rows = list(csv.DictReader(pred.open()))
        assert len(rows) == 30
        assert list(rows[0]) == ["id", "x", "y", "z", "cmd_x", "cmd_y", "cmd_z", "reachable", "u95_mm"]
        u95 = [r["u95_mm"] for r in rows]
        if method == "joint":
            assert all(float(u) > 0 for u in u95)
            assert rows[0]["cmd_x"] != rows[0]["x"]
        else:
            assert all(u == "" for u in u95) and rows[0]["cmd_x"] == rows[0]["x"]


def test_bad_input_exits_2_with_a_named_error(cell_dir, tmp_path):
    doc = json.loads((cell_dir / "session.json").read_text())
    doc["observations"][5]["encoder"] = "soon"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    r = run("check", str(bad))
    assert r.returncode == 2
    assert "observation 5" in r.stderr and "'encoder'" in r.stderr and "bad.json" in r.stderr
    out = tmp_path / "never.json"
    r = run("calibrate", str(bad), "-o", str(out))
    assert r.returncode == 2 and not out.exists()
    r = run("predict", str(tmp_path / "missing.json"), str(cell_dir / "sightings.csv"))
    assert r.returncode == 2 and "cannot read" in r.stderr


def test_table1_json_shape():
    r = run("study", "table1", "--json")
    assert r.returncode == 0
    doc = json.loads(r.stdout)
    assert set(doc) >= {"rows", "notes"}
    assert set(doc["rows"][0]) == {"serial", "comprehensive_error_mm", "traditional_error_mm",
                                   "printed_comprehensive_error_mm", "printed_traditional_error_mm"}


def test_demo_runs_and_reports_every_method(capsys):
    assert main(["demo", "--targets", "12", "--touches", "26", "--validation", "40"]) == 0
    out = capsys.readouterr().out
    for method in ("joint", "joint-rigid", "paper-lsq", "traditional", "(truth)"):
        assert method in out


def test_score_predictions_against_truth(cell_dir, capsys):
    cal, pred = cell_dir / "s-joint.json", cell_dir / "s-joint.csv"
    assert main(["calibrate", str(cell_dir / "session.json"), "-o", str(cal), "--quiet"]) == 0
    assert main(["predict", str(cal), str(cell_dir / "sightings.csv"), "-o", str(pred)]) == 0
    capsys.readouterr()
    assert main(["study", "score", str(cell_dir / "truth.json"), str(pred), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["n"] == 30 and s["p95_mm"] < 1.0 and s["u95_coverage"] is not None
    # a wrong command is scored as wrong
    rows = list(csv.DictReader(pred.open()))
    rows[0]["cmd_x"] = str(float(rows[0]["cmd_x"]) + 5.0)
    bad = cell_dir / "bad.csv"
    with bad.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    assert main(["study", "score", str(cell_dir / "truth.json"), str(bad), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["max_mm"] > 4.0


def test_a_sigterm_swallowed_by_a_finaliser_still_ends_the_command():
    """SIGTERM during a ``__del__`` or weakref callback was 'Exception ignored in …' with a
    traceback, and `sortcal uncertainty` ran on (found by the option scan's stop at its time
    limit): it is sent again and ends the command (Terminated in its own code)."""
    code = ("import time\nfrom calib import cli\ncli._terminate_like_ctrl_c()\n"
            "class D:\n    def __del__(self):\n        raise cli.Terminated\n"
            "try:\n    D()\n    time.sleep(2)\n    print('ran on')\n"
            "except cli.Terminated:\n    print('terminated')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip() == "terminated" and "Traceback" not in r.stderr

"""Scan of a new user's inputs that :mod:`studies.bench.option_scan` does not cover.

Three kinds of case, each a working command of ``option_scan.BASE`` changed in one place:

* ``text`` — options holding numbers as text (``--heights``, ``HOST:PORT``, URLs, ``--set
  FIELD=VALUE``, ``--squares C R``, ``--belt-y MIN MAX``, comma lists such as ``--conditions``):
  malformed, empty, duplicated, NaN / inf, huge, negative, Unicode digits, blanks;
* ``combo`` — options that contradict each other or the data (one board's options on another
  board, an option that only acts with another one left out, a tolerance below the noise floor,
  more folds than images);
* ``file`` — files of the wrong kind in every file argument: each of the file types sortcal
  reads or writes (docs/spec.md §§ 3, 4, 5, 10, 13) where another is expected, a session or
  calibration of another format version, a PNG that is not a photo, a CSV with shuffled
  columns or lengths in metres.

Each case says what a right answer is: ``refuse`` (exit 2 naming the option or the file),
``flag`` (exit 2 naming it, or exit 3: the result is not to be trusted) or ``any`` (a
decision: exit 0 is fine too — a duplicated gauge height, columns in another order). It is
run by :func:`studies.bench.option_scan.run_case` (a subprocess, a time limit, inputs watched
for overwrites, the output folder for debris) and classified as there; a command that ran to
exit 0 (or 3) on a case it should have refused is ``silent`` (``exit 3`` when it flagged
instead of refusing).

``python -m studies.bench.input_scan [--kinds control,text,combo,file] [--commands run,detect]
[--jobs 2] [--json FILE] [--tree DIR]`` prints the counts per kind and class, and every case
that is not right (``--rerun SCAN.json --sample N``: only a saved scan's wrong cases and N of
its right ones). The control cases run each working command as it is: where it already exits
3 (``intrinsics`` on the chessboard photos, ``uncertainty``'s NO-GO), a case's exit 3 says
nothing.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from studies.bench import option_scan
from studies.bench.option_scan import BASE, Case, make_fixtures, run_case

RIGHT = {"refuse": ("refused",), "flag": ("refused", "flagged"),
         "any": ("refused", "flagged", "accepted")}


@dataclass
class InputCase(Case):
    expect: str = "refuse"          # 'refuse', 'flag' or 'any'


# ---- building cases --------------------------------------------------------------------------

def _base(words: tuple, fx: dict) -> list:
    return [str(a) for a in BASE[words](fx, Path("{out}"))]


def with_options(argv: list, options, drop: dict | None = None) -> list:
    """``argv`` with each option of ``options`` (a dict, or (option, values) pairs: an option
    given twice) given the values listed, the option's old values (as many) removed first;
    the options of ``drop`` (option: its number of values) removed."""
    pairs = list(options.items()) if isinstance(options, dict) else list(options)
    out, i = [], 0
    width = {o: len(v) for o, v in pairs} | (drop or {})
    while i < len(argv):
        if argv[i] in width:
            i += 1 + width[argv[i]]
            continue
        out.append(argv[i])
        i += 1
    for option, values in pairs:
        out += [option, *values]
    return out


def case(kind, words, what, value, argv, named, expect="refuse") -> InputCase:
    return InputCase(tuple(words), what, value, kind, argv=argv, named=tuple(named), expect=expect)


def option_text_cases(fx: dict, words, option: str, values: list, extra=(), drop=None,
                      base=None) -> list:
    """A case per text ``values`` (a string, or a list for an option of several words;
    ``(value, expectation)`` where exit 0 is a decision) of ``option`` in ``words``'s working
    command (or ``base``; plus ``extra`` words, less the options of ``drop``)."""
    out = []
    for v in values:
        expect = "refuse"
        if isinstance(v, tuple):
            v, expect = v
        words_v = v if isinstance(v, list) else [v]
        argv = with_options(base or _base(words, fx), {option: words_v}, drop) + list(extra)
        out.append(case("text", words, option, " ".join(words_v) if isinstance(v, list) else v,
                        argv, (option,), expect))
    return out


# the text of a list of numbers gone wrong; (value, expectation) where exit 0 is a decision
NUMBER_LIST_TEXTS = ["", " ", ",", "0,,50", "0;50", "0 50", "0,50,", "nan", "0,inf", "-inf",
                     "-50", "1e300", "0," + "9" * 400, "1_00", "٥٠", "0x10", "50e", "+",
                     "0,-0,nan", ("0,0,50", "any"), (" 0 , 50 ", "any"), ("50", "any"),
                     "100000"]
HOSTPORT_TEXTS = ["", ":", "127.0.0.1", "127.0.0.1:", ":0", "127.0.0.1:-1", "127.0.0.1:65536",
                  "127.0.0.1:" + "9" * 30, "127.0.0.1:٨٠٨٠", "127.0.0.1: 0", "127.0.0.1:0 ",
                  "::1:0", "[::1]", "[::1:0", "127.0.0.1:0:0", "127.0.0.1:1e3", "127.0.0.1:nan",
                  "127.0.0.1:+0", "256.1.1.1:0", "no-such-host.invalid:0", "http://127.0.0.1:0",
                  "0.0.0.0:0", ("[::1]:0", "any"), ("localhost:0", "any")]
URL_TEXTS = ["", "tcp://", "tcp://127.0.0.1", "tcp://127.0.0.1:", "tcp://:7700",
             "tcp://127.0.0.1:-1", "tcp://127.0.0.1:65536", "tcp://127.0.0.1:٧٧٠٠",
             "tcp://127.0.0.1:7700/x", "tcp://127.0.0.1:7700?x=1", "tcp://user@127.0.0.1:7700",
             "http://127.0.0.1:7700", "127.0.0.1:7700", "tcp://[::1", "tcp://::1:7700",
             "tcp://127.0.0.1:nan", "tcp://127.0.0.1:1e3", "tcp:// 127.0.0.1:7700",
             "tcp://256.1.1.1:7700", "opc.tcp://127.0.0.1"]
LISTEN_TEXTS = [u.replace(":7700", ":0") for u in URL_TEXTS] + [
    "tcp://0.0.0.0:0", "tcp://no-such-host.invalid:0", ("tcp://[::1]:0", "any"),
    ("tcp://localhost:0", "any")]


def text_cases(fx: dict) -> list:
    c = []
    for words in (("commission", "next"), ("commission", "serve")):
        c += option_text_cases(fx, words, "--heights", NUMBER_LIST_TEXTS)
    c += option_text_cases(fx, ("uncertainty",), "--heights",
                           [["nan"], ["0", "inf"], ["-5"], ["1e300"], ["١٠"], ["0", "0,50"],
                            (["0", "0", "0"], "any"), (["150", "0"], "any"), ["5000"]])
    for words in (("calibrate",), ("uncertainty",)):
        c += option_text_cases(fx, words, "--belt-y",
                               [["5", "-5"], ["1", "1"], ["nan", "1"], ["-inf", "inf"],
                                ["-1e300", "1e300"], ["٠", "5"], ("-1e3 1e3".split(), "any")])
    c += option_text_cases(fx, ("calibrate",), "--xyz-noise",
                           [["nan", "0.4"], ["0.4", "inf"], ["٠.1", "0.4"]])
    c += option_text_cases(fx, ("intrinsics",), "--squares",
                           [["10", "٧"], ["1", "7"], ["10", "1"], ["-10", "7"], ["10", "7.5"],
                            (["7", "10"], "any"),     # OpenCV finds the board either way round
                            ["10", "10"], ["1e1", "7"], ([" 10", "7"], "any")])
    c += option_text_cases(fx, ("run",), "--status-http", HOSTPORT_TEXTS)
    c += option_text_cases(fx, ("run",), "--status-token", [""], extra=["--status-http",
                                                                        "127.0.0.1:0"])
    c += option_text_cases(fx, ("run",), "--controller", URL_TEXTS)
    c += option_text_cases(fx, ("run",), "--pick-class", ["", "nosuch", "GANGUE"])
    c += option_text_cases(fx, ("controller-sim",), "--listen", LISTEN_TEXTS)
    c += option_text_cases(fx, ("commission", "serve"), "--controller", URL_TEXTS)
    c += option_text_cases(fx, ("commission", "serve"), "--host",
                           ["", " 127.0.0.1", "127.0.0.1:80", "256.1.1.1", "no-such-host.invalid",
                            "0.0.0.0", ("::1", "any"), ("localhost", "any")])
    c += option_text_cases(fx, ("commission", "serve"), "--token", [""],
                           extra=["--host", "0.0.0.0"])
    c += option_text_cases(fx, ("study", "montecarlo"), "--conditions",
                           ["", ",", "nosuch", "default,,yaw", "DEFAULT", ("default,default", "any"),
                            ("default, yaw", "any")])
    c += option_text_cases(fx, ("study", "montecarlo"), "--methods",
                           ["", ",", "nosuch", "JOINT", "joint,", ("joint,joint", "any")])
    c += option_text_cases(fx, ("study", "montecarlo"), "--scheduler",
                           ["", "nosuch", "tcp://127.0.0.1:99999", "tcp://127.0.0.1:٨"],
                           drop={"--workers": 1})
    c += option_text_cases(fx, ("study", "crb"), "--condition",
                           ["", "nosuch", "default,yaw", "DEFAULT"])
    c += option_text_cases(fx, ("study", "crb"), "--scheduler", ["", "tcp://127.0.0.1:99999"],
                           drop={"--workers": 1})
    c += option_text_cases(fx, ("simulate",), "--set",
                           ["", "=", "belt_yaw_deg", "nosuch=1", "belt_yaw_deg=", "belt_yaw_deg=NaN",
                            "belt_yaw_deg=Infinity", "belt_yaw_deg=1e300", "belt_yaw_deg=١",
                            "belt_yaw_deg=[1,2", "belt_yaw_deg=true", "camera_height_mm=-900",
                            "camera_height_mm=0", "focal_mm=0", "focal_mm=-16", "pixel_um=0",
                            "image_size=[2592]", "image_size=[0,0]", "image_size=[1e9,1e9]",
                            "dist=[nan,0,0,0,0]", "dist=[1,2]", "touch_heights_mm=[-50]",
                            "touch_heights_mm=[1e6]", "validation_height_mm=[150,0]",
                            "belt_width_mm=-500", "belt_width_mm=0", "sightings_per_target=0",
                            "sightings_per_target=1e9", "misplaced_touches=-1",
                            "misplaced_touches=100", "joint_resolution_deg=-1",
                            "encoder_scale_spread=-1", "noise_seed=-1", "noise_seed=1.5",
                            "radius_sigma_mm=-1", "misplace_mm=NaN", "belt_z_mm=0",
                            "belt_z_mm=-1e9", "camera_upstream_mm=-1500", "seed=-1",
                            "n_targets=1e9", "sighting=\"nosuch\"", "nominal={}",
                            ("belt_yaw_deg=2.5", "any")])
    c += option_text_cases(fx, ("detect",), "--classifier",
                           ["", ":", "nosuch:x", "os:getcwd", "json:loads", "perception:nosuch",
                            "perception.classify"])
    c += option_text_cases(fx, ("intrinsics",), "--dictionary",
                           ["", "DICT_NOSUCH", "4x4_50", "dict_4x4_50", "CharucoBoard",
                            "__doc__", "DICT_6X6_250 ", ("DICT_6X6_250", "any")],
                           base=charuco_command())
    return c


def charuco_command() -> list:
    """``intrinsics`` on the real ChArUco photos (tests/data/charuco: 5 × 7, 40 / 20 mm)."""
    images = sorted((option_scan.REPO / "tests" / "data" / "charuco").glob("img_0*.jpg"))
    return ["intrinsics", *map(str, images), "--board", "charuco", "--squares", "5", "7",
            "--square-mm", "40", "--marker-mm", "20", "--dictionary", "DICT_6X6_250", "-o",
            "{out}/cam.json"]


def combo_cases(fx: dict) -> list:
    """Options that contradict each other or the data."""
    c = []

    def add(words, what, options, named, expect="refuse"):
        argv = with_options(_base(words, fx), options)
        pairs = options.items() if isinstance(options, dict) else options
        c.append(case("combo", words, what, " ".join(
            f"{o} {' '.join(v)}".strip() for o, v in pairs), argv, named, expect))
    _perception_and_runtime_combos(add, fx)
    _calibration_and_study_combos(add, fx)
    return c


def _perception_and_runtime_combos(add, fx: dict) -> None:
    add(("intrinsics",), "chessboard + --marker-mm", {"--marker-mm": ["18"]}, ("--marker-mm",))
    add(("intrinsics",), "chessboard + --dot-mm", {"--dot-mm": ["5"]}, ("--dot-mm",))
    add(("intrinsics",), "chessboard + --dictionary", {"--dictionary": ["DICT_4X4_50"]},
        ("--dictionary",))
    add(("intrinsics",), "chessboard + --legacy-pattern", {"--legacy-pattern": []},
        ("--legacy-pattern",))
    add(("intrinsics",), "a charuco board of chessboard photos",
        {"--board": ["charuco"], "--marker-mm": ["18"]}, ("--board", "charuco"), "flag")
    add(("intrinsics",), "circles + --square-mm only", {"--board": ["circles"]},
        ("--board", "--dot-mm", "circles"), "flag")
    add(("detect",), "--no-classify + --classifier",
        {"--no-classify": [], "--classifier": [str(fx["model"])]}, ("--classifier", "--no-classify"))
    add(("detect",), "--json + -o", {"--json": []}, ("--json",), "any")
    add(("replay",), "--dedup paper + --min-hits", {"--dedup": ["paper"], "--min-hits": ["3"]},
        ("--min-hits",))
    add(("replay",), "--dedup paper + --gate-mm", {"--dedup": ["paper"], "--gate-mm": ["5"]},
        ("--gate-mm",))
    add(("replay",), "--dedup track + --delta-mm", {"--delta-mm": ["5"]}, ("--delta-mm",))
    add(("replay",), "--sieve bbox + --r-max-mm", {"--r-max-mm": ["50"]}, ("--r-max-mm",))
    for opt, val in (("--robots", "2"), ("--spacing-mm", "900"), ("--controller", "ptp"),
                     ("--scheduler", "urgent"), ("--tolerance-mm", "10"),
                     ("--truth", str(fx["stream"]))):
        add(("replay",), f"{opt} without --picks", {opt: [val]}, (opt, "--picks"))
    for opt, vals in (("--dedup", ["paper"]), ("--min-hits", ["3"])):
        add(("replay",), f"--picks + {opt}", {"--picks": ["{out}/picks.csv"], opt: vals}, (opt,))
    add(("replay",), "--min-hits above the stream's frames", {"--min-hits": ["1000"]},
        ("--min-hits",), "flag")
    add(("run",), "--status-token without --status-http", {"--status-token": ["t"]},
        ("--status-token",))
    add(("run",), "--push-period-ms without --encoder pushed", {"--push-period-ms": ["20"]},
        ("--push-period-ms",))
    add(("run",), "--encoder-csv with a STREAM.csv", {"--encoder-csv": [str(fx["stream"] /
                                                                          "belt.csv")]},
        ("--encoder-csv",))
    add(("run",), "--pki with tcp://", {"--pki": [str(fx["dir"])]}, ("--pki",))
    add(("run",), "--fps with a stream that has t_s", {"--fps": ["30"]}, ("--fps",), "any")



def _calibration_and_study_combos(add, fx: dict) -> None:
    add(("commission", "serve"), "--pki without --controller", {"--pki": [str(fx["dir"])]},
        ("--pki",))
    add(("commission", "serve"), "--host 0.0.0.0 without a token", {"--host": ["0.0.0.0"]},
        ("--token", "--host", "SORTCAL_TOKEN"))
    # answered with status cannot_reach and the reachable_u95_mm the cell can reach, exit 0
    # (spec §11, round 12: the advice is true and usable), so exit 0 is a decision here
    add(("commission", "next"), "--tolerance below the noise floor", {"--tolerance": ["0.01"]},
        ("--tolerance",), "any")
    add(("calibrate",), "--tolerance-mm below the noise floor", {"--tolerance-mm": ["0.001"]},
        ("--tolerance-mm",), "flag")
    add(("calibrate",), "--method paper + --loss cauchy", {"--method": ["paper"],
                                                          "--loss": ["cauchy"]}, ("--loss",))
    add(("calibrate",), "--method traditional + --prior-length",
        {"--method": ["traditional"], "--prior-length": ["3"]}, ("--prior-length",))
    add(("calibrate",), "--method paper-lsq + --belt-y",
        {"--method": ["paper-lsq"], "--belt-y": ["-300", "300"]}, ("--belt-y",))
    add(("calibrate",), "--belt-y beside the belt", {"--belt-y": ["5000", "6000"]},
        ("--belt-y",), "flag")
    add(("uncertainty",), "--no-mcmc + --max-mcmc-seconds", {"--max-mcmc-seconds": ["10"]},
        ("--max-mcmc-seconds",))
    add(("uncertainty",), "--map-step-mm wider than the workspace", {"--map-step-mm": ["1000"]},
        ("--map-step-mm",), "flag")
    add(("uncertainty",), "--heights beyond the data", {"--heights": ["900"]}, ("--heights",),
        "flag")
    add(("study", "montecarlo"), "--scheduler + --workers",
        {"--scheduler": ["tcp://127.0.0.1:1"]}, ("--scheduler", "--workers"))
    add(("study", "crb"), "--scheduler + --workers", {"--scheduler": ["tcp://127.0.0.1:1"]},
        ("--scheduler", "--workers"))
    add(("train-classifier",), "--folds above the images", {"--folds": ["9"]}, ("--folds",))
    add(("train-classifier",), "--folds far above the images", {"--folds": ["1000"]},
        ("--folds",))
    add(("train-classifier",), "--min-region-px above every region",
        {"--min-region-px": ["10000000"]}, ("--min-region-px",), "flag")
    add(("simulate",), "--targets and --set n_targets",
        {"--set": ["n_targets=10"]}, ("--set", "--targets", "n_targets"))
    add(("simulate",), "--set the same figure twice",
        [("--set", ["belt_yaw_deg=1"]), ("--set", ["belt_yaw_deg=2"])], ("--set",))
    add(("simulate-stream",), "--reverse-mm without --reverse-every-s", {"--reverse-mm": ["50"]},
        ("--reverse-mm",))
    add(("simulate-stream",), "--stop-s without --stop-every-s", {"--stop-s": ["5"]},
        ("--stop-s",))
    add(("simulate-stream",), "--ramp-period-s without --ramp-to-mm-s",
        {"--ramp-period-s": ["5"]}, ("--ramp-period-s",))
    add(("controller-sim",), "--drop-for without --drop-at", {"--drop-for": ["5"]},
        ("--drop-for",))
    add(("controller-sim",), "--pki with tcp://", {"--pki": [str(fx["dir"])]}, ("--pki",))


# ---- files of the wrong kind -----------------------------------------------------------------

def make_more_fixtures(fx: dict) -> dict:
    """The file types ``option_scan``'s fixtures lack (made once by the command line): a
    camera file, a picks and a targets CSV, a classifier model, a detections file, an
    advice, a CSV session folder; and files that look like one kind and are another."""
    root = Path(fx["root"])
    more = root / "more"
    fx = dict(fx, model=more / "model.json")
    names = {"camera": "camera.json", "picks": "picks.csv", "targets": "targets.csv",
             "model": "model.json", "detections": "detections.json", "advice": "advice.json",
             "csv session": "csv-session", "session v2": "session-v2.json",
             "calibration v2": "cal-v2.json", "session in m": "session-m.json",
             "grey png": "grey.png", "tiny png": "tiny.png", "text as png": "text.png",
             "json list": "list.json", "binary": "binary.bin", "utf16 session": "utf16.json",
             "stream shuffled": "stream-shuffled.csv", "stream in m": "stream-m.csv",
             "sightings in m": "sightings-m.csv", "predictions shuffled": "pred-shuffled.csv",
             "belt in m": "belt-m.csv", "jsonl log": "log.jsonl"}
    for k, n in names.items():
        fx[k] = more / n
    if (more / "done").exists():
        return fx
    more.mkdir(exist_ok=True)
    env = option_scan._env()

    def sortcal(*argv, stdout=None):
        r = subprocess.run([sys.executable, "-m", "calib.cli", *map(str, argv)], env=env,
                           capture_output=True, text=True, cwd=more, timeout=600)
        if stdout is not None:
            Path(stdout).write_text(r.stdout)
        return r
    sortcal("intrinsics", *sorted(option_scan.CHESSBOARD.glob("left0*.jpg")), "--board",
            "chessboard", "--squares", "10", "7", "--square-mm", "25", "-o", fx["camera"])
    sortcal("replay", fx["stream"] / "calibration.json", fx["stream"] / "stream.csv", "-o",
            fx["targets"], "--picks", fx["picks"], "--truth", fx["stream"])
    sortcal("train-classifier", "--images", fx["data"] / "images", "--masks",
            fx["data"] / "masks", "--classes", fx["data"] / "classes.json", "-o", fx["model"],
            "--folds", "2")
    sortcal("detect", fx["data"] / "images" / "f00.png", "-o", fx["detections"], "--no-classify")
    sortcal("commission", "next", fx["cell"] / "session.json", "--json", stdout=fx["advice"])
    session = json.loads((fx["cell"] / "session.json").read_text())
    _csv_session(session, fx["csv session"])
    fx["session v2"].write_text(json.dumps({**session, "format": "sortcal-session/2"}))
    cal = json.loads((fx["cell"] / "cal.json").read_text())
    fx["calibration v2"].write_text(json.dumps({**cal, "format": "sortcal-calibration/2"}))
    fx["session in m"].write_text(json.dumps(_in_metres(session)))
    fx["utf16 session"].write_bytes(json.dumps(session).encode("utf-16"))
    import cv2
    import numpy as np
    cv2.imwrite(str(fx["grey png"]), np.full((480, 640), 128, np.uint8))
    cv2.imwrite(str(fx["tiny png"]), np.zeros((1, 1), np.uint8))
    fx["text as png"].write_text("not an image\n")
    fx["json list"].write_text("[1, 2, 3]\n")
    fx["binary"].write_bytes(bytes(range(256)) * 8)
    _csv_variant(fx["stream"] / "stream.csv", fx["stream shuffled"], shuffle=True)
    _csv_variant(fx["stream"] / "stream.csv", fx["stream in m"], metres=("height",))
    _csv_variant(fx["cell"] / "sightings.csv", fx["sightings in m"],
                 metres=("height", "cam_x", "cam_y", "cam_z"))
    _csv_variant(fx["predictions"], fx["predictions shuffled"], shuffle=True)
    _csv_variant(fx["stream"] / "belt.csv", fx["belt in m"], metres=("travel_mm",))
    fx["jsonl log"].write_text('{"event": "start"}\n{"event": "stop"}\n')
    (more / "done").write_text("")
    return fx


def _csv_session(session: dict, folder: Path) -> None:
    """The session as a CSV folder (spec §3): session.json without observations + 2 CSVs."""
    folder.mkdir(exist_ok=True)
    head = {k: v for k, v in session.items() if k != "observations"}
    (folder / "session.json").write_text(json.dumps(head))
    touches = ["target,encoder,height,j1,j2,j3,x,y,z"]
    sights = ["target,encoder,height,u,v,cam_x,cam_y,cam_z"]
    for o in session["observations"]:
        if o["type"] == "touch":
            j, t = o.get("joints_deg", [""] * 3), o.get("tcp", [""] * 3)
            touches.append(",".join(map(str, [o["target"], o["encoder"], o.get("height", 0),
                                              *j, *t])))
        else:
            p, c = o.get("pixel", [""] * 2), o.get("camera_xyz", [""] * 3)
            sights.append(",".join(map(str, [o["target"], o["encoder"], o.get("height", 0),
                                             *p, *c])))
    (folder / "touches.csv").write_text("\n".join(touches) + "\n")
    (folder / "sightings.csv").write_text("\n".join(sights) + "\n")


def _in_metres(session: dict) -> dict:
    """The session with its lengths in metres (heights, tcp) but no ``units`` saying so."""
    doc = json.loads(json.dumps(session))
    for o in doc["observations"]:
        if "height" in o:
            o["height"] = o["height"] / 1000
        if "tcp" in o:
            o["tcp"] = [v / 1000 for v in o["tcp"]]
            o.pop("joints_deg", None)
    return doc


def _csv_variant(src: Path, dst: Path, shuffle=False, metres=()) -> None:
    import csv
    rows = list(csv.reader(src.read_text().splitlines()))
    header = rows[0]
    order = list(reversed(range(len(header)))) if shuffle else list(range(len(header)))
    out = []
    for i, r in enumerate(rows):
        r = r + [""] * (len(header) - len(r))
        if i and metres:
            r = [f"{float(v) / 1000:.6g}" if header[j] in metres and v.strip() else v
                 for j, v in enumerate(r)]
        out.append(",".join(r[j] for j in order))
    dst.write_text("\n".join(out) + "\n")


# the file types, by family: an argument of a family is given every type of it and one or
# two of each other family (a JSON where a CSV is read fails the same way whichever JSON)
JSON_KINDS = ("session", "calibration", "runtime calibration", "truth", "camera", "classes",
              "model", "detections", "advice", "session v2", "calibration v2", "session in m",
              "json list", "utf16 session", "jsonl log")
CSV_KINDS = ("sightings", "predictions", "stream", "belt", "stream truth", "targets", "picks",
             "results", "stream shuffled", "stream in m", "sightings in m",
             "predictions shuffled", "belt in m")
IMAGE_KINDS = ("image", "mask", "grey png", "tiny png", "text as png")
FAMILIES = {"json": JSON_KINDS, "csv": CSV_KINDS, "image": IMAGE_KINDS}
OTHERS = {"json": ("stream", "image", "binary"), "csv": ("session", "image", "binary"),
          "image": ("session", "stream", "binary")}
FILE_KINDS = JSON_KINDS + CSV_KINDS + IMAGE_KINDS + ("binary", "csv session")


def kind_paths(fx: dict) -> dict:
    base = {"session": fx["cell"] / "session.json", "calibration": fx["cell"] / "cal.json",
            "runtime calibration": fx["stream"] / "calibration.json",
            "truth": fx["cell"] / "truth.json", "sightings": fx["cell"] / "sightings.csv",
            "predictions": fx["predictions"], "stream": fx["stream"] / "stream.csv",
            "belt": fx["stream"] / "belt.csv", "stream truth": fx["stream"] / "truth.csv",
            "results": fx["results"], "classes": fx["data"] / "classes.json",
            "image": fx["data"] / "images" / "f00.png", "mask": fx["data"] / "masks" / "f00.png"}
    return {k: str(base.get(k, fx.get(k))) for k in FILE_KINDS}


# (words, argument, family, kinds taken, kinds where exit 0 is a decision); the argument is
# the option or the position of the path among the working command's words
SESSION = ("session", "csv session")
FILE_ARGUMENTS = [
    (("check",), 1, "json", SESSION, ("utf16 session",)),
    (("calibrate",), 1, "json", SESSION, ("utf16 session",)),
    (("predict",), 1, "json", ("calibration", "runtime calibration"), ()),
    (("predict",), 2, "csv", ("sightings",),
     ("predictions", "predictions shuffled")),
    (("study", "score"), 2, "json", ("truth",), ()),
    (("study", "score"), 3, "csv", ("predictions", "predictions shuffled"), ()),
    (("study", "figures"), 2, "csv", ("results",), ()),
    (("uncertainty",), 1, "json", SESSION, ("utf16 session",)),
    (("uncertainty",), 2, "json", ("calibration",), ()),
    (("replay",), 1, "json", ("runtime calibration", "calibration"), ()),
    (("replay",), 2, "csv", ("stream", "stream shuffled"), ()),
    (("run",), "--calibration", "json", ("runtime calibration", "calibration"), ()),
    (("run",), "--source", "csv", ("stream", "stream shuffled"), ("image",)),
    (("train-classifier",), "--classes", "json", ("classes",), ()),
    (("detect",), 1, "image", ("image", "mask", "grey png"), ()),
    (("detect",), "--classifier", "json", ("model",), ()),
    (("detect",), "--belt-image", "image", ("image", "mask", "grey png"), ()),
    (("controller-sim",), "--cell", "json", ("runtime calibration", "truth", "calibration"), ()),
    (("controller-sim",), "--belt", "csv", ("belt",), ("belt in m",)),
    (("commission", "next"), 2, "json", SESSION, ("utf16 session",)),
    (("commission", "serve"), 2, "json", SESSION, ("utf16 session",)),
]


def make_round13_fixtures(fx: dict) -> dict:
    """Round 13's: ``replay --truth DIR`` folders (the judge's truth.csv and belt.csv) in metres
    or without a belt, made from the scan's stream folder (a marker of their own: an older
    fixture folder is completed, not rebuilt)."""
    import shutil
    root = Path(fx["root"]) / "round13"
    dirs = {"truth dir, belt travel in m": root / "belt-m", "truth dir, heights in m":
            root / "truth-m", "truth dir without belt.csv": root / "no-belt"}
    fx = dict(fx, **dirs)
    if (root / "done").exists():
        return fx
    for d in dirs.values():
        shutil.rmtree(d, ignore_errors=True)
        shutil.copytree(fx["stream"], d)
    _csv_variant(fx["stream"] / "belt.csv", dirs["truth dir, belt travel in m"] / "belt.csv",
                 metres=("travel_mm",))
    _csv_variant(fx["stream"] / "truth.csv", dirs["truth dir, heights in m"] / "truth.csv",
                 metres=("height_mm",))
    (dirs["truth dir without belt.csv"] / "belt.csv").unlink()
    (root / "done").write_text("")
    return fx


def round13_file_cases(fx: dict) -> list:
    """File arguments the round-12 scan lacked: ``replay --picks P --truth DIR`` given a folder
    of the wrong kind, and ``intrinsics``'s images (a text file named .png, a binary, a session;
    a grey or 1×1 PNG among the photos: a view without a board, a decision)."""
    out = []
    base = with_options(_base(("replay",), fx), {"--picks": [str(Path("{out}") / "p.csv")]})
    for kind in ("truth dir, belt travel in m", "truth dir, heights in m",
                 "truth dir without belt.csv", "dir"):
        path = str(fx[kind])
        out.append(case("file", ("replay",), "--truth", kind,
                        with_options(base, {"--truth": [path]}), (path,)))
    paths = kind_paths(fx)
    for kind in ("text as png", "binary", "session", "grey png", "tiny png"):
        argv = _base(("intrinsics",), fx)
        argv[1] = paths[kind]
        out.append(case("file", ("intrinsics",), "positional 1", kind, argv, (paths[kind],),
                        "any" if kind in ("grey png", "tiny png") else "refuse"))
    return out


def file_cases(fx: dict, commands=None) -> list:
    paths = kind_paths(fx)
    out = []
    for words, where, family, takes, decided in FILE_ARGUMENTS:
        if commands and " ".join(words) not in commands:
            continue
        base = _base(words, fx)
        for kind in FAMILIES[family] + OTHERS[family]:
            if kind in takes:
                continue
            path = paths[kind]
            if isinstance(where, int):
                argv = list(base)
                argv[where] = path
                what = f"positional {where}"
            else:
                argv = with_options(base, {where: [path]})
                what = where
            expect = "any" if kind in decided else "refuse"
            out.append(case("file", words, what, kind, argv, (path,), expect))
    return out


# ---- running and counting --------------------------------------------------------------------

def judge(c: InputCase) -> InputCase:
    """``option_scan``'s class, then against the case's expectation: an ``accepted`` case is
    ``flagged`` (exit 3) or ``accepted`` (exit 0) where allowed, else ``silent`` / ``exit 3``."""
    if c.outcome == "accepted":
        if c.status == 3:
            c.outcome = "flagged" if c.expect != "refuse" else "exit 3"
        elif c.expect != "any":
            c.outcome = "silent"
    return c


def is_right(c) -> bool:
    outcome, expect = (c["outcome"], c["expect"]) if isinstance(c, dict) else (c.outcome, c.expect)
    return outcome in RIGHT[expect]


def control_cases(fx: dict) -> list:
    """Each working command as it is: its own exit status (a command whose working command
    already exits 3 cannot show a flag)."""
    return [case("control", words, "as is", "", _base(words, fx), (), "any") for words in BASE]


def all_cases(fx: dict, kinds=("control", "text", "combo", "file"), commands=None) -> list:
    made = {"control": control_cases, "text": text_cases, "combo": combo_cases,
            "file": lambda fx: file_cases(fx, commands) + round13_file_cases(fx)}
    cases = [c for k in kinds for c in made[k](fx)]
    return [c for c in cases if not commands or " ".join(c.words) in commands]


def scan(kinds=("control", "text", "combo", "file"), commands=None, jobs=2, fixtures=None,
         progress=None, timeout=option_scan.TIMEOUT_S, only=None) -> list:
    """Every case (of ``kinds``, ``commands``; or only those keyed in ``only``: (kind,
    command, what, value)), judged."""
    fx = make_round13_fixtures(make_more_fixtures(make_fixtures(
        fixtures or Path(tempfile.gettempdir()) / "sortcal-option-scan")))
    cases = all_cases(fx, kinds, commands)
    if only is not None:
        cases = [c for c in cases if (c.kind, " ".join(c.words), c.what, c.value) in only]
    with concurrent.futures.ThreadPoolExecutor(jobs) as pool:
        done = concurrent.futures.as_completed(
            [pool.submit(lambda c: judge(run_case(c, fx, timeout)), c) for c in cases])
        for i, future in enumerate(done):
            if progress:
                progress(i + 1, len(cases), future.result())
    return cases


def row(c: InputCase) -> dict:
    return {"kind": c.kind, "command": " ".join(c.words), "what": c.what, "value": c.value,
            "expect": c.expect, "outcome": c.outcome, "status": c.status,
            "seconds": round(c.seconds, 2), "stderr": c.tail}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m studies.bench.input_scan",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--kinds", default="control,text,combo,file", help="control,text,combo,file")
    ap.add_argument("--commands", help="comma list of subcommands, e.g. 'run,study montecarlo'")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--fixtures", help="folder of the inputs (made once, reused)")
    ap.add_argument("--tree", help="run this source tree's sortcal (e.g. a worktree of main)")
    ap.add_argument("--json", help="write every case here")
    ap.add_argument("--timeout", type=float, default=option_scan.TIMEOUT_S)
    ap.add_argument("--rerun", metavar="SCAN.json",
                    help="run only the cases of a saved scan that were not right, and --sample "
                         "N of its right ones (drawn with seed 0): the fixes' check")
    ap.add_argument("--sample", type=int, default=0)
    args = ap.parse_args(argv)
    only = _rerun_keys(Path(args.rerun), args.sample) if args.rerun else None
    if args.tree:
        option_scan.REPO = Path(args.tree).resolve()
    commands = {c.strip() for c in args.commands.split(",")} if args.commands else None
    t0 = time.monotonic()

    partial = Path(args.json + ".partial") if args.json else None
    if partial:
        partial.write_text("")

    def progress(i, n, c):
        if partial:                   # every case as it ends (a long scan may be cut short)
            with partial.open("a") as f:
                f.write(json.dumps(row(c)) + "\n")
        if not is_right(c):
            print(f"[{i}/{n}] {c.kind} {' '.join(c.words)} {c.what} {c.value!r}: {c.outcome} "
                  f"(exit {c.status}, {c.seconds:.1f} s) {c.tail[-200:]!r}", flush=True)
    cases = scan(tuple(args.kinds.split(",")), commands, args.jobs,
                 Path(args.fixtures) if args.fixtures else None, progress, args.timeout, only)
    rows = [row(c) for c in cases]
    print_counts(rows, f" ({time.monotonic() - t0:.0f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


def _rerun_keys(path: Path, sample: int) -> set:
    import random
    text = path.read_text()
    rows = json.loads(text) if text.lstrip().startswith("[") else [
        json.loads(line) for line in text.splitlines() if line.strip()]
    key = lambda r: (r["kind"], r["command"], r["what"], r["value"])    # noqa: E731
    right = sorted(key(r) for r in rows if is_right(r))
    return {key(r) for r in rows if not is_right(r)} | set(
        random.Random(0).sample(right, min(sample, len(right))))


def print_counts(rows: list, suffix: str = "") -> None:
    table: dict = {}
    for r in rows:
        key = "right" if is_right(r) else r["outcome"]
        row = table.setdefault(r["kind"], {})
        row[key] = row.get(key, 0) + 1
    for kind, row in table.items():
        print(f"{kind:6s} {sum(row.values())} cases: "
              + ", ".join(f"{k} {v}" for k, v in sorted(row.items())))
    print(f"total  {len(rows)} cases, {sum(is_right(r) for r in rows)} right{suffix}")


if __name__ == "__main__":
    sys.exit(main())

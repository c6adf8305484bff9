"""The fuzzing engine of ``tests/test_fuzz*.py``: mutate real files and run the CLI on them.

Seed files come from ``sortcal simulate`` (session JSON, its CSV-directory form, predict CSV,
calibrations) and ``sortcal simulate-stream`` (stream CSV, its calibration). A case mutates one
file (structure-aware JSON/CSV edits plus raw byte damage), runs ``calib.cli.main`` in-process
with stdout/stderr captured and a wall-clock alarm, and judges the run:

- no Python traceback (an exception escaping ``main``, or "Traceback" on stderr);
- exit status in {0, 2, 3} (argparse's own usage errors are 2);
- no hang (``SIGALRM`` after ``timeout_s``);
- nothing half-written: the output file is absent, or complete and valid; no ``.tmp`` debris;
  a refusal (status 2) writes nothing.
"""
from __future__ import annotations

import contextlib
import copy
import csv
import io
import json
import random
import signal
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from calib.cli import main

ALLOWED_STATUS = {0, 2, 3}

NASTY_VALUES = [None, True, False, 0, -1, 1, 0.5, -0.0, 3.14, 2 ** 31, 2 ** 40, 2 ** 63,
                2 ** 64 + 1, -(2 ** 63) - 1, 10 ** 400, 1e308, -1e308, 5e-324, 1e9 + 1, "0", "",
                "x", "nan", "T000", [], {}, [1, 2], [[[]]], {"a": 1}, [0, 0, 0], [1e308] * 3,
                [[1, 0, 0], [0, 1, 0], [0, 0, 1]], [0.001, 0.002, -0.89], [0.3, 0.5, 0.4]]

NASTY_CELLS = ["", " ", "nan", "NaN", "inf", "-inf", "1e999", "-1", "-5", "0", "1.5", "2.5e3",
               str(2 ** 40), str(2 ** 63), str(2 ** 64), "9" * 5000, "9" * 25, "0x1F", "1_000",
               "١٢٣", "abc", "true", '"', "T000", "-0", "1e-320", "1e308", "4294967296",
               "-2147483649", "x" * 200, "1e5", "99999", "-99999", "3000", "0.0001"]


@dataclass
class Outcome:
    surface: str
    argv: list
    status: int | None = None
    traceback: str | None = None
    hang: bool = False
    half_written: str | None = None

    @property
    def ok(self) -> bool:
        return (self.traceback is None and not self.hang and self.half_written is None
                and self.status in ALLOWED_STATUS)


@dataclass
class Tally:
    """Figures of a fuzzing run: cases per surface, tracebacks, hangs, exit statuses."""

    cases: Counter = field(default_factory=Counter)
    status: Counter = field(default_factory=Counter)
    failures: list = field(default_factory=list)

    def add(self, outcome: Outcome) -> None:
        self.cases[outcome.surface] += 1
        self.status[outcome.status if not outcome.hang else "hang"] += 1
        if not outcome.ok:
            self.failures.append(outcome)

    def summary(self) -> dict:
        return {"cases": dict(self.cases), "total": sum(self.cases.values()),
                "tracebacks": sum(f.traceback is not None for f in self.failures),
                "hangs": sum(f.hang for f in self.failures),
                "half_written": sum(f.half_written is not None for f in self.failures),
                "bad_status": sum(f.status not in ALLOWED_STATUS and not f.hang
                                  and f.traceback is None for f in self.failures),
                "exit_status": {str(k): v for k, v in sorted(self.status.items(), key=str)}}


class _Hang(BaseException):
    """Raised by the alarm; a BaseException so that no ``except Exception`` swallows it."""


def run_cli(argv: list, timeout_s: float = 30.0) -> tuple[int | None, str | None, bool, str]:
    """(status, traceback or None, hung, stderr) of ``sortcal ARGV`` run in-process."""
    out, err = io.StringIO(), io.StringIO()

    def alarm(signum, frame):
        raise _Hang()

    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout_s)
    status, tb, hung = None, None, False
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            status = main([str(a) for a in argv])
    except SystemExit as exc:       # argparse: --help 0, usage errors 2
        status = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    except _Hang:
        hung = True
    except BaseException:           # noqa: BLE001 - every escape is what we count
        tb = traceback.format_exc()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    text = err.getvalue()
    if tb is None and "Traceback (most recent call last)" in text:
        tb = text
    return status, tb, hung, text


# --- seed files ---------------------------------------------------------------------------
def make_seeds(root: Path) -> dict:
    """Real files written by the CLI itself: the fuzzer's starting points."""
    cell, stream = root / "cell", root / "stream"
    root.mkdir(parents=True, exist_ok=True)
    for argv in (["simulate", "-o", cell, "--seed", "5", "--targets", "8", "--validation", "20"],
                 ["calibrate", cell / "session.json", "-o", cell / "cal-joint.json", "--quiet"],
                 ["calibrate", cell / "session.json", "-o", cell / "cal-paper-lsq.json",
                  "--method", "paper-lsq", "--quiet"],
                 ["simulate-stream", "-o", stream, "--lumps", "12", "--seed", "2"]):
        status, tb, _, err = run_cli(argv, timeout_s=120)
        assert status == 0 and tb is None, (argv, err, tb)
    doc = json.loads((cell / "session.json").read_text())
    csv_dir = root / "session-csv"
    write_csv_session(doc, csv_dir)
    return {"session": doc, "csv_dir": csv_dir, "cell": cell, "stream": stream,
            "cal_joint": json.loads((cell / "cal-joint.json").read_text()),
            "cal_stream": json.loads((stream / "calibration.json").read_text()),
            "sightings": (cell / "sightings.csv").read_bytes(),
            "stream_csv": (stream / "stream.csv").read_bytes()}


def write_csv_session(doc: dict, out: Path) -> None:
    """The CSV-directory form (README) of a JSON session."""
    out.mkdir(parents=True, exist_ok=True)
    head = {k: v for k, v in doc.items() if k != "observations"}
    (out / "session.json").write_text(json.dumps(head))
    touches = [["target", "encoder", "height", "j1", "j2", "j3", "x", "y", "z"]]
    sights = [["target", "encoder", "height", "u", "v", "cam_x", "cam_y", "cam_z"]]
    for o in doc["observations"]:
        base = [o["target"], o["encoder"], o.get("height", 0)]
        if o["type"] == "touch":
            touches.append(base + list(o.get("joints_deg", ["", "", ""])) + list(o.get("tcp", ["", "", ""])))
        else:
            sights.append(base + list(o.get("pixel", ["", ""])) + list(o.get("camera_xyz", ["", "", ""])))
    for name, rows in (("touches.csv", touches), ("sightings.csv", sights)):
        buf = io.StringIO()
        csv.writer(buf, lineterminator="\n").writerows(rows)
        (out / name).write_text(buf.getvalue())


# --- mutations ----------------------------------------------------------------------------
def _slots(node, out, depth=0):
    """Every (container, key) in a JSON document (bounded depth)."""
    if depth > 8:
        return out
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        out.append((node, k))
        _slots(v, out, depth + 1)
    return out


def _mutate_value(rng: random.Random, value):
    if isinstance(value, (int, float)) and not isinstance(value, bool) and rng.random() < 0.5:
        return value * rng.choice([1e-3, 1e3, -1, 0, 1 + 1e-7, 1 + 1e-3, 1 - 1e-2, 2, 1e12])
    if isinstance(value, list) and value and rng.random() < 0.5:
        v = list(value)
        how = rng.randrange(4)
        if how == 0:
            v.pop()
        elif how == 1:
            v.append(copy.deepcopy(v[0]))
        elif how == 2:
            rng.shuffle(v)
        else:                                   # a random subset, order kept (still valid)
            v = [x for x in v if rng.random() < 0.5]
        return v
    return copy.deepcopy(rng.choice(NASTY_VALUES))


def mutate_json(rng: random.Random, doc) -> bytes:
    """1–3 structural edits (replace, delete, duplicate, rename, relabel), sometimes byte damage."""
    doc = copy.deepcopy(doc)
    for _ in range(rng.randint(1, 3)):
        slots = _slots(doc, [])
        if not slots:
            break
        node, key = rng.choice(slots)
        op = rng.random()
        if op < 0.6:
            node[key] = _mutate_value(rng, node[key])
        elif op < 0.75:
            del node[key]
        elif op < 0.85 and isinstance(node, list):
            node.insert(rng.randrange(len(node) + 1), copy.deepcopy(node[key]))   # duplicate
        elif isinstance(node, dict):
            node[key + rng.choice(["_", "X", ""])] = node.pop(key)
    text = json.dumps(doc, allow_nan=True).encode()
    return damage_bytes(rng, text) if rng.random() < 0.15 else text


def damage_bytes(rng: random.Random, data: bytes) -> bytes:
    """Raw damage: truncation, invalid UTF-8, NUL, a huge field, huge digits, deep nesting."""
    i = rng.randrange(len(data) + 1)
    return rng.choice([
        lambda: data[:i],
        lambda: data[:i] + b"\xff\xfe\xc3" + data[i:],
        lambda: data[:i] + b"\x00" + data[i:],
        lambda: data[:i] + b"A" * 200_000 + data[i:],
        lambda: data[:i] + b"9" * 6000 + data[i:],
        lambda: b"[" * 100_000 + data,
        lambda: data.replace(b",", b";", 3),
        lambda: data[i:] + data[:i],
    ])()


def mutate_csv(rng: random.Random, data: bytes) -> bytes:
    """Cell, column and row edits on a CSV file, sometimes byte damage."""
    rows = list(csv.reader(io.StringIO(data.decode())))
    for _ in range(rng.randint(1, 3)):
        op = rng.random()
        r = rng.randrange(len(rows))
        c = rng.randrange(max(len(rows[r]), 1))
        if op < 0.55 and rows[r]:
            rows[r][c] = rng.choice(NASTY_CELLS)
        elif op < 0.65:                           # drop or rename a column
            if rng.random() < 0.5:
                rows = [row[:c] + row[c + 1:] for row in rows]
            elif rows[0]:
                rows[0][c] = rng.choice(["", "target", "x", "height", rows[0][c].upper()])
        elif op < 0.8 and len(rows) > 1:          # duplicate, delete or move a data row
            k, how = rng.randrange(1, len(rows)), rng.randrange(3)
            if how == 0:
                rows.insert(k, list(rows[k]))
            else:
                moved = rows.pop(k)
                if how == 2:
                    rows.insert(1, moved)
        elif op < 0.9:                            # a ragged row
            rows[r] = rows[r] + ["1"] if rng.random() < 0.5 else rows[r][:-1]
        else:                                     # duplicate a column in the header
            rows[0] = rows[0] + [rng.choice(rows[0] or ["x"])]
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    text = buf.getvalue().encode()
    return damage_bytes(rng, text) if rng.random() < 0.15 else text


# --- judging outputs -----------------------------------------------------------------------
def output_problem(path: Path | None, status, kind: str) -> str | None:
    """Why the output is half-written or invalid, or None."""
    if path is None:
        return None
    debris = [p.name for p in path.parent.iterdir() if p.name.endswith((".tmp", ".old"))]
    if debris:
        return f"temporary files left behind: {debris}"
    if not path.exists():
        return None
    if status == 2:
        return "a refused input (status 2) still wrote the output"
    try:
        if kind == "calibration":
            from calib.calfile import load_calibration
            load_calibration(path)
        else:
            rows = list(csv.reader(path.open(encoding="utf-8")))
            want = {"predict": "id", "targets": "target"}[kind]
            if not rows or rows[0][0] != want or any(len(r) != len(rows[0]) for r in rows):
                return f"{kind} output is not a complete table"
    except Exception as exc:                      # noqa: BLE001
        return f"output does not load: {exc}"
    return None


# --- the five file surfaces and the command line -------------------------------------------
SURFACES = ("session_json", "session_csv", "predict_csv", "stream_csv", "calibration_json",
            "cli_args")


class Fuzzer:
    """Builds and judges cases; ``case(surface, rng)`` returns an :class:`Outcome`."""

    def __init__(self, seeds: dict, work: Path, timeout_s: float = 30.0):
        self.seeds, self.work, self.timeout_s = seeds, Path(work), timeout_s
        self.inp, self.out = self.work / "in", self.work / "out"
        self.inp.mkdir(parents=True, exist_ok=True)

    def _fresh_out(self) -> Path:
        import shutil
        shutil.rmtree(self.out, ignore_errors=True)
        self.out.mkdir(parents=True)
        return self.out

    def case(self, surface: str, rng: random.Random) -> Outcome:
        out = self._fresh_out()
        argv, target, kind = getattr(self, f"_{surface}")(rng, out)
        status, tb, hung, _ = run_cli(argv, self.timeout_s)
        outcome = Outcome(surface, [str(a) for a in argv], status, tb, hung)
        if not hung and tb is None:
            outcome.half_written = output_problem(target, status, kind)
        return outcome

    def _session_command(self, rng, path, out):
        r = rng.random()
        if r < 0.55:
            return ["check", path], None, None
        method = ("paper-lsq" if r < 0.8 else "joint" if r < 0.92
                  else rng.choice(["paper", "traditional", "joint-rigid"]))
        cal = out / "cal.json"
        return ["calibrate", path, "-o", cal, "--method", method, "--quiet"], cal, "calibration"

    def _session_json(self, rng, out):
        path = self.inp / "session.json"
        path.write_bytes(mutate_json(rng, self.seeds["session"]))
        return self._session_command(rng, path, out)

    def _session_csv(self, rng, out):
        import shutil
        d = self.inp / "session-dir"
        shutil.rmtree(d, ignore_errors=True)
        shutil.copytree(self.seeds["csv_dir"], d)
        name = rng.choices(["touches.csv", "sightings.csv", "session.json"], [4, 4, 2])[0]
        data = (d / name).read_bytes()
        (d / name).write_bytes(mutate_json(rng, json.loads(data)) if name.endswith(".json")
                               else mutate_csv(rng, data))
        return self._session_command(rng, d, out)

    def _predict_csv(self, rng, out):
        path = self.inp / "rows.csv"
        path.write_bytes(mutate_csv(rng, self.seeds["sightings"]))
        cal = self.seeds["cell"] / rng.choice(["cal-joint.json", "cal-paper-lsq.json"])
        if rng.random() < 0.2:
            return ["predict", cal, path], None, None           # to standard output
        return ["predict", cal, path, "-o", out / "p.csv"], out / "p.csv", "predict"

    def _stream_csv(self, rng, out):
        path = self.inp / "stream.csv"
        path.write_bytes(mutate_csv(rng, self.seeds["stream_csv"]))
        extra = rng.choice([[], [], ["--dedup", "paper"], ["--sieve", "paper"]])
        return (["replay", self.seeds["stream"] / "calibration.json", path, "-o", out / "t.csv",
                 *extra], out / "t.csv", "targets")

    def _calibration_json(self, rng, out):
        path = self.inp / "cal.json"
        if rng.random() < 0.65:
            path.write_bytes(mutate_json(rng, self.seeds["cal_joint"]))
            return (["predict", path, self.seeds["cell"] / "sightings.csv", "-o", out / "p.csv"],
                    out / "p.csv", "predict")
        path.write_bytes(mutate_json(rng, self.seeds["cal_stream"]))
        return (["replay", path, self.seeds["stream"] / "stream.csv", "-o", out / "t.csv"],
                out / "t.csv", "targets")

    def _cli_args(self, rng, out):
        return cli_argv(rng, self.seeds, out)


CLI_VALUES = ["0", "-1", "1", "2", "3", "10", "25", "1e9", "nan", "inf", "-inf", "abc", "", "0.5",
              "1e-12", "-0", "1e300", "1e-300", "0.25"]


def cli_argv(rng: random.Random, seeds: dict, out: Path):
    """A command line from the fast commands' grammar, with hostile values and paths."""
    cell, stream = seeds["cell"], seeds["stream"]
    paths = [cell / "session.json", cell / "cal-joint.json", cell / "sightings.csv",
             stream / "stream.csv", stream / "calibration.json", seeds["csv_dir"], out,
             out / "missing" / "x.json", "/proc/sortcal-nope/x", "", "-", "/dev/null",
             cell / "no-such-file.json"]
    grammar = {
        "check": (1, []),
        "calibrate": (1, ["-o", "--method", "--loss", "--touch-noise", "--pixel-noise",
                          "--prior-length", "--prior-angle", "--xyz-noise", "--quiet"]),
        "predict": (2, ["-o"]),
        "replay": (2, ["-o", "--dedup", "--sieve", "--delta-mm", "--r-max-mm", "--gate-mm",
                       "--min-hits", "--fps"]),
        "simulate": (0, ["-o", "--seed", "--targets", "--touches", "--validation", "--sighting",
                         "--wrap", "--delta-error-scale", "--touch-noise", "--pixel-noise",
                         "--set"]),
        "simulate-stream": (0, ["-o", "--lumps", "--seed", "--p-miss", "--k1"]),
    }
    command = rng.choice(list(grammar) + ["study", "nonsense"])
    if command == "study":
        return ["study", "table1", *rng.choice([[], ["--json"], ["--bogus"]])], None, None
    if command == "nonsense":
        return [rng.choice(["", "--", "-o", "--version", "--help", "frobnicate"])], None, None
    n_pos, options = grammar[command]
    usual = {"check": [cell / "session.json"], "calibrate": [cell / "session.json"],
             "predict": [cell / "cal-joint.json", cell / "sightings.csv"],
             "replay": [stream / "calibration.json", stream / "stream.csv"]}.get(command, [])
    argv = [command] + (usual if rng.random() < 0.6 else [rng.choice(paths) for _ in range(n_pos)])
    for opt in rng.sample(options, k=rng.randint(0, min(4, len(options)))):
        argv.append(opt)
        if opt in ("--quiet", "--wrap"):
            continue
        if opt == "-o":
            argv.append(rng.choice([out / "o", out / "missing" / "o", "/proc/sortcal-nope/o", out]))
        elif opt == "--xyz-noise":
            argv += [rng.choice(CLI_VALUES), rng.choice(CLI_VALUES)]
        elif opt == "--set":
            argv.append(rng.choice(["belt_yaw_deg=2.5", "nope=1", "belt_yaw_deg=abc",
                                    "n_validation=-3", "pixel_noise_px=null", "seed=\"x\""]))
        elif command == "simulate-stream" and opt == "--lumps":
            argv.append(rng.choice(["0", "1", "5", "-2", "abc"]))
        else:
            argv.append(rng.choice(CLI_VALUES + ["paper", "joint", "track", "pixel", "huber"]))
    if command in ("simulate", "simulate-stream") and "-o" not in argv:
        argv += ["-o", out / "o"]
    return argv, None, None

"""Range scan of every command-line option of every ``sortcal`` subcommand.

The parser is walked (nested groups such as ``study`` and ``commission`` too), so an option
added later is scanned without a change here. For each numeric option every hostile value of
:data:`HOSTILE` is given in place of the option's value in the subcommand's working command
(:data:`BASE`); for each file or folder argument the hostile paths of :func:`path_cases`. Each
case runs ``python -m calib.cli`` in a subprocess of its own, with a time limit; a command that
serves (``controller-sim``, ``commission serve``) is stopped by SIGTERM once it says it listens
(always on 127.0.0.1, port 0). ``run`` gets a controller-sim of its own per case.

A case is classified:

* ``traceback`` — "Traceback" on stderr or an exit status outside {0, 2, 3};
* ``hang`` — not finished (or, serving, not listening) within the time limit;
* ``unnamed`` — exit 2 whose message names neither the option nor the path;
* ``overwritten`` — an input file changed (an output path equal to an input);
* ``debris`` — a refused case (exit 2) left a file in its output folder;
* ``accepted`` — exit 0 or 3 with a hostile numeric value (each one is judged: a value the
  option's declared range, :mod:`calib.option_range`, takes is a decision; one outside it is a
  finding);
* ``refused`` — exit 2 naming the option or path: right.

``python -m studies.bench.option_scan [--commands run,detect] [--jobs 2] [--json FILE]``
prints the counts per command and class, and every case that is not ``refused``.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

HOSTILE = ("-1", "0", "1e-300", "1e300", str(2**63))
HOSTILE_INT_EXTRA = ("0.5",)          # a fractional value for an integer option
TIMEOUT_S = 150.0                     # a command that has not ended by then hangs (wall time:
                                      # uncertainty takes 6 s of CPU, 60 s at a load of 16)
SERVE_GRACE_S = 2.0                   # a server listening this long took its options

REPO = Path(__file__).resolve().parents[2]
CHESSBOARD = REPO / "tests" / "data" / "chessboard"


def walk(parser: argparse.ArgumentParser, words=()):
    """(subcommand words, its parser) of every leaf subcommand."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield tuple(words), parser
    for a in subs:
        for name, child in a.choices.items():
            yield from walk(child, (*words, name))


def number_kind(action) -> str | None:
    """'float' or 'int' for a numeric option, else None."""
    name = getattr(action.type, "__name__", "")
    return name if name in ("float", "int") and action.option_strings else None


def numeric_options(parser: argparse.ArgumentParser) -> list:
    """(words, action, kind) of every numeric option of every subcommand."""
    return [(words, a, number_kind(a)) for words, p in walk(parser) for a in p._actions
            if number_kind(a)]


# ---- the working command of each subcommand ------------------------------------------------

def make_fixtures(root: Path) -> dict:
    """Small inputs every working command reads, made by the command line itself."""
    root.mkdir(parents=True, exist_ok=True)
    done = root / "done"
    fx = {"root": root, "cell": root / "cell", "stream": root / "stream", "data": root / "data",
          "results": root / "mc.csv", "predictions": root / "cell" / "predictions.csv",
          "empty": root / "empty.json", "dir": root / "a-folder"}
    if done.exists():
        return fx
    env = _env()

    def sortcal(*argv):
        subprocess.run([sys.executable, "-m", "calib.cli", *map(str, argv)], check=True, env=env,
                       capture_output=True, cwd=root, timeout=300)
    sortcal("simulate", "-o", fx["cell"], "--targets", "6", "--touches", "14", "--validation", "5")
    sortcal("calibrate", fx["cell"] / "session.json", "-o", fx["cell"] / "cal.json", "--quiet")
    sortcal("predict", fx["cell"] / "cal.json", fx["cell"] / "sightings.csv", "-o",
            fx["predictions"])
    sortcal("simulate-stream", "-o", fx["stream"], "--lumps", "30")
    sortcal("study", "montecarlo", "-o", fx["results"], "--seeds", "1", "--methods", "joint",
            "--no-crb", "--no-progress", "--workers", "1")
    _images(fx["data"])
    fx["empty"].write_text("")
    fx["dir"].mkdir(exist_ok=True)
    done.write_text("")
    return fx


def _images(data: Path) -> None:
    """Eight rendered belt frames with their label masks (train-classifier, detect: four
    frames held 4 gangue examples, fewer than the classifier's 8, and train-classifier's
    working command was refused by itself)."""
    import cv2
    import numpy as np

    from perception.render import COAL, conditions, render_belt_frame
    colours = {"coal": [128, 0, 0], "gangue": [0, 128, 0]}
    for d in ("images", "masks"):
        (data / d).mkdir(parents=True, exist_ok=True)
    for i in range(8):
        frame = render_belt_frame(400 + i, 10, appearance=conditions("uneven" if i % 2 else "dark"))
        mask = np.zeros(frame.image.shape + (3,), np.uint8)
        for t in frame.lumps:
            r, g, b = colours["coal" if t.cls == COAL else "gangue"]
            mask[frame.labels == t.index + 1] = (b, g, r)
        cv2.imwrite(str(data / "images" / f"f{i:02d}.png"), frame.image)
        cv2.imwrite(str(data / "masks" / f"f{i:02d}.png"), mask)
    (data / "classes.json").write_text(json.dumps(colours))


# a working command per subcommand: fx (fixtures) and out (a fresh folder) -> argv.
# ``{controller}`` is replaced by a controller-sim's URL (``run``).
BASE = {
    ("check",): lambda fx, out: ["check", fx["cell"] / "session.json"],
    ("calibrate",): lambda fx, out: ["calibrate", fx["cell"] / "session.json", "-o",
                                     out / "cal.json", "--quiet"],
    ("predict",): lambda fx, out: ["predict", fx["cell"] / "cal.json",
                                   fx["cell"] / "sightings.csv", "-o", out / "p.csv"],
    ("simulate",): lambda fx, out: ["simulate", "-o", out / "sim", "--targets", "6",
                                    "--touches", "14", "--validation", "5"],
    ("demo",): lambda fx, out: ["demo", "-o", out / "demo", "--targets", "6", "--touches", "14",
                                "--validation", "5"],
    ("study", "table1"): lambda fx, out: ["study", "table1"],
    ("study", "score"): lambda fx, out: ["study", "score", fx["cell"] / "truth.json",
                                         fx["predictions"]],
    ("study", "montecarlo"): lambda fx, out: ["study", "montecarlo", "-o", out / "mc.csv",
                                              "--seeds", "1", "--methods", "joint", "--no-crb",
                                              "--no-progress", "--workers", "1"],
    ("study", "figures"): lambda fx, out: ["study", "figures", fx["results"], "-o", out / "fig"],
    ("study", "crb"): lambda fx, out: ["study", "crb", "-o", out / "crb.json", "--draws", "2",
                                       "--workers", "0", "--no-progress"],
    ("uncertainty",): lambda fx, out: ["uncertainty", fx["cell"] / "session.json",
                                       fx["cell"] / "cal.json", "--report", out / "rep",
                                       "--no-mcmc", "--quiet", "--map-step-mm", "100"],
    ("replay",): lambda fx, out: ["replay", fx["stream"] / "calibration.json",
                                  fx["stream"] / "stream.csv", "-o", out / "t.csv"],
    ("run",): lambda fx, out: ["run", "--calibration", fx["stream"] / "calibration.json",
                               "--source", fx["stream"] / "stream.csv", "--controller",
                               "{controller}"],
    ("simulate-stream",): lambda fx, out: ["simulate-stream", "-o", out / "s", "--lumps", "20"],
    ("train-classifier",): lambda fx, out: ["train-classifier", "--images",
                                            fx["data"] / "images", "--masks",
                                            fx["data"] / "masks", "--classes",
                                            fx["data"] / "classes.json", "-o", out / "m.json",
                                            "--folds", "2"],
    ("detect",): lambda fx, out: ["detect", fx["data"] / "images" / "f00.png", "-o",
                                  out / "d.json"],
    ("intrinsics",): lambda fx, out: ["intrinsics", *sorted(CHESSBOARD.glob("left0*.jpg")),
                                      "--board", "chessboard", "--squares", "10", "7",
                                      "--square-mm", "25", "-o", out / "cam.json"],
    ("controller-sim",): lambda fx, out: ["controller-sim", "--listen", "tcp://127.0.0.1:0",
                                          "--cell", fx["stream"] / "calibration.json"],
    ("commission", "next"): lambda fx, out: ["commission", "next", fx["cell"] / "session.json"],
    ("commission", "serve"): lambda fx, out: ["commission", "serve", fx["cell"] / "session.json",
                                              "--port", "0"],
}
SERVING = {("controller-sim",), ("commission", "serve")}
LISTENING = ("listening on ", "serving ")       # what a server prints once it listens


# ---- cases -----------------------------------------------------------------------------------

@dataclass
class Case:
    words: tuple
    what: str                 # the option or argument scanned
    value: str                # the hostile value (or a path case's name)
    kind: str                 # 'number' or 'path'
    argv: list = field(default_factory=list)     # with {out} placeholders resolved per run
    named: tuple = ()         # strings of which one must be in an exit-2 message
    outcome: str = ""
    status: int | None = None
    seconds: float = 0.0
    tail: str = ""


def _replace_option(argv: list, action, values: list) -> list:
    """``argv`` with ``action``'s values replaced by ``values`` (appended when absent)."""
    out, i = [], 0
    n = action.nargs if isinstance(action.nargs, int) else 1
    while i < len(argv):
        if str(argv[i]) in action.option_strings:
            i += 1 + n
            continue
        out.append(argv[i])
        i += 1
    return [*out, action.option_strings[-1], *values]


def number_cases(parser, commands=None) -> list:
    """A case per numeric option and hostile value."""
    cases = []
    for words, action, kind in numeric_options(parser):
        if commands and " ".join(words) not in commands:
            continue
        values = HOSTILE + (HOSTILE_INT_EXTRA if kind == "int" else ())
        n = action.nargs if isinstance(action.nargs, int) else 1
        for v in values:
            cases.append(Case(words, action.option_strings[-1], v, "number",
                              argv=[action, [v] * n], named=tuple(action.option_strings)))
    return cases


def _is_output(action) -> bool:
    from calib.cli import OUTPUT_OPTIONS
    return action.dest in OUTPUT_OPTIONS and action.nargs != 0


def path_cases(parser, fx: dict, commands=None) -> list:
    """A case per file argument of each working command: inputs as a folder, a missing file,
    an empty file; outputs with a missing parent, unwritable (/proc), a folder, an input."""
    cases = []
    scratch = Path("{out}")
    for words, sub in walk(parser):
        if words not in BASE or (commands and " ".join(words) not in commands):
            continue
        base = [str(a) for a in BASE[words](fx, scratch)]
        inputs = [i for i, a in enumerate(base) if os.path.isfile(a) or
                  (os.path.isdir(a) and a != str(scratch))]
        for i in inputs:
            name = _argument_at(sub, base, i)
            for label, path in (("a folder", fx["dir"]), ("missing", fx["root"] / "nope.json"),
                                ("empty", fx["empty"])):
                if label == "a folder" and os.path.isdir(base[i]):
                    continue
                argv = list(base)
                argv[i] = str(path)
                cases.append(Case(words, name, label, "path", argv=argv,
                                  named=(name, str(path))))
        for a in sub._actions:
            if not _is_output(a) or not a.option_strings:
                continue
            name = a.option_strings[0]
            first_input = base[inputs[0]] if inputs else None
            for label, path in (("missing parent", "{out}/no/such/folder/x"),
                                ("unwritable", "/proc/sortcal-scan-x"),
                                ("a folder", str(fx["dir"])),
                                ("an input", first_input)):
                if path is None or (label == "a folder" and a.metavar == "DIR"):
                    continue
                argv = _replace_option(base, a, [path])
                cases.append(Case(words, name, label, "path", argv=argv,
                                  named=tuple(a.option_strings) + (path,)))
    return cases


def _argument_at(sub, argv: list, i: int) -> str:
    """The option before position ``i`` (or 'positional')."""
    prev = str(argv[i - 1]) if i else ""
    return prev if prev.startswith("-") and any(prev in a.option_strings for a in sub._actions) \
        else "positional"


# ---- running one case ------------------------------------------------------------------------

def _env() -> dict:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(REPO))
    env.pop("SORTCAL_TOKEN", None)
    return env


def _digest(fx: dict) -> dict:
    return {p: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in Path(fx["root"]).rglob("*") if p.is_file()}


def _resolve(case: Case, fx: dict, out: Path) -> list:
    if case.kind == "number":
        action, values = case.argv
        argv = _replace_option([str(a) for a in BASE[case.words](fx, out)], action, values)
    else:
        argv = [str(a) for a in case.argv]
    return [a.replace("{out}", str(out)) for a in argv]


def _start_controller(fx: dict, out: Path):
    p = subprocess.Popen([sys.executable, "-m", "calib.cli", "controller-sim", "--listen",
                          "tcp://127.0.0.1:0", "--cell", str(fx["stream"] / "calibration.json")],
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=_env(),
                         cwd=out)
    line = p.stdout.readline()
    return p, line.split()[-1] if line.startswith("listening on ") else "tcp://127.0.0.1:1"


def _stop(p: subprocess.Popen, timeout: float = 15.0):
    """SIGTERM, then the outputs; (status, stdout, stderr, hung)."""
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    try:
        out, err = p.communicate(timeout=timeout)
        return p.returncode, out, err, False
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        return p.returncode, out, err, True


def run_case(case: Case, fx: dict, timeout: float = TIMEOUT_S) -> Case:
    out = Path(tempfile.mkdtemp(prefix="scan-"))
    controller = None
    try:
        argv = _resolve(case, fx, out)
        if "{controller}" in argv:
            controller, url = _start_controller(fx, out)
            argv = [url if a == "{controller}" else a for a in argv]
        before = _digest(fx)
        t0 = time.monotonic()
        hung = False
        if case.words in SERVING:
            status, stdout, stderr, hung = _serve(argv, out, timeout)
        else:
            p = subprocess.Popen([sys.executable, "-m", "calib.cli", *argv],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env=_env(), cwd=out)
            try:
                stdout, stderr = p.communicate(timeout=timeout)
                status = p.returncode
            except subprocess.TimeoutExpired:
                status, stdout, stderr, _ = _stop(p, 5.0)
                hung = True
        case.seconds = time.monotonic() - t0
        case.status = status
        case.tail = (stderr or "").strip()[-300:]
        changed = [str(k) for k, v in _digest(fx).items() if before.get(k) != v]
        case.outcome = _classify(case, status, stderr or "", hung, changed, out)
        if changed:
            case.tail = f"changed {', '.join(changed)}; {case.tail}"
    finally:
        if controller is not None:
            _stop(controller, 10.0)
        shutil.rmtree(out, ignore_errors=True)
    return case


def _serve(argv: list, out: Path, timeout: float):
    """Start a server, wait for it to say it listens (or to end), then SIGTERM it; its output
    goes to files beside ``out`` (a pipe read line by line loses what its buffer held)."""
    logs = Path(tempfile.mkdtemp(prefix="scan-serve-"))
    try:
        with open(logs / "out", "w") as o, open(logs / "err", "w") as e:
            p = subprocess.Popen([sys.executable, "-m", "calib.cli", *argv], stdout=o, stderr=e,
                                 text=True, env=_env(), cwd=out)
            end, hung = time.monotonic() + timeout, False
            while p.poll() is None and time.monotonic() < end:
                if any(w in (logs / "out").read_text() + (logs / "err").read_text()
                       for w in LISTENING):
                    time.sleep(SERVE_GRACE_S)
                    hung = _stop(p)[3]
                    break
                time.sleep(0.2)
            else:
                if p.poll() is None:          # neither listening nor ended: a hang
                    _stop(p, 5.0)
                    hung = True
            p.wait()
        return p.returncode, (logs / "out").read_text(), (logs / "err").read_text(), hung
    finally:
        shutil.rmtree(logs, ignore_errors=True)


def _classify(case: Case, status, stderr: str, hung: bool, changed: list, out: Path) -> str:
    if hung:
        return "hang"
    if "Traceback" in stderr or status not in (0, 2, 3):
        return "traceback"
    if changed:
        return "overwritten"
    if status == 2:
        if not any(n and str(n) in stderr for n in case.named):
            return "unnamed"
        left = [p for p in out.rglob("*") if p.is_file()]
        return "debris" if left else "refused"
    return "accepted"


# ---- judging a value by the declared ranges --------------------------------------------------

def parser_verdict(sub, action, text: str) -> str:
    """'refused' (by the number grammar or the declared range, naming the option) or
    'accepted': what ``calib.cli`` does with ``text`` for ``action`` before any work."""
    from calib.errors import InputError
    from calib.option_range import check_number_options
    try:
        value = sub._get_value(action, text)
    except argparse.ArgumentError as exc:
        assert any(o in str(exc) for o in action.option_strings), exc
        return "refused"
    chosen = argparse.Namespace(**{a.dest: a.default for a in sub._actions})
    n = action.nargs if isinstance(action.nargs, int) else 1
    setattr(chosen, action.dest, value if action.nargs in (None, "?") else [value] * n)
    try:
        check_number_options(sub._actions, chosen)
    except InputError as exc:
        assert exc.field == action.option_strings[-1], (exc.field, action.option_strings)
        return "refused"
    return "accepted"


def rejudge(rows: list, parser) -> list:
    """Saved cases (``--json`` of a scan, e.g. of an older tree) with ``accepted`` numeric
    cases that this tree's ranges refuse marked ``silent``: the command ran (exit 0 or 3) on
    a value now called meaningless."""
    leaves = dict(walk(parser))
    out = []
    for r in rows:
        r = dict(r)
        words = tuple(r["command"].split())
        if r["outcome"] == "accepted" and r["kind"] == "number" and words in leaves:
            action = next(a for a in leaves[words]._actions if r["what"] in a.option_strings)
            if parser_verdict(leaves[words], action, r["value"]) == "refused":
                r["outcome"] = "silent"
        out.append(r)
    return out


# ---- the study -------------------------------------------------------------------------------

def scan(commands=None, jobs: int = 2, fixtures: Path | None = None, kinds=("number", "path"),
         progress=None, timeout: float = TIMEOUT_S) -> list:
    from calib.cli import build_parser
    parser = build_parser()
    fx = make_fixtures(fixtures or Path(tempfile.gettempdir()) / "sortcal-option-scan")
    cases = (number_cases(parser, commands) if "number" in kinds else []) + \
        (path_cases(parser, fx, commands) if "path" in kinds else [])
    missing = sorted({" ".join(w) for w, _ in walk(parser) if w not in BASE})
    if missing:
        print(f"no working command for: {', '.join(missing)}", file=sys.stderr)
    cases = [c for c in cases if c.words in BASE]
    with concurrent.futures.ThreadPoolExecutor(jobs) as pool:
        for i, c in enumerate(pool.map(lambda c: run_case(c, fx, timeout), cases)):
            if progress:
                progress(i + 1, len(cases), c)
    return cases


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m studies.bench.option_scan",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--commands", help="comma list of subcommands, e.g. 'run,study montecarlo'")
    ap.add_argument("--kinds", default="number,path", help="number,path")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--fixtures", help="folder of the inputs (made once, reused)")
    ap.add_argument("--json", help="write every case here")
    ap.add_argument("--timeout", type=float, default=TIMEOUT_S, help="seconds before a hang")
    ap.add_argument("--rejudge", nargs="+", metavar="SCAN.json",
                    help="count saved scans (later files replace earlier cases) by this tree's "
                         "ranges instead of running one")
    args = ap.parse_args(argv)
    if args.rejudge:
        return _print_rejudged(args.rejudge)
    commands = {c.strip() for c in args.commands.split(",")} if args.commands else None
    t0 = time.monotonic()

    def progress(i, n, c):
        if c.outcome != "refused":
            print(f"[{i}/{n}] {' '.join(c.words)} {c.what} {c.value}: {c.outcome} "
                  f"(exit {c.status}, {c.seconds:.1f} s) {c.tail[-160:]!r}", flush=True)
    cases = scan(commands, args.jobs, Path(args.fixtures) if args.fixtures else None,
                 tuple(args.kinds.split(",")), progress, args.timeout)
    rows = [{"command": " ".join(c.words), "what": c.what, "value": c.value, "kind": c.kind,
             "outcome": c.outcome, "status": c.status, "seconds": round(c.seconds, 2),
             "stderr": c.tail} for c in cases]
    _print_counts(rows, f" ({time.monotonic() - t0:.0f} s)")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


def _print_rejudged(paths: list) -> int:
    from calib.cli import build_parser
    merged: dict = {}
    for path in paths:               # the n-th case of a (command, option, value) replaces
        seen: dict = {}
        for r in json.loads(Path(path).read_text()):
            key = (r["command"], r["what"], r["value"], r["kind"])
            seen[key] = seen.get(key, 0) + 1
            merged[key + (seen[key],)] = r
    rows = rejudge(list(merged.values()), build_parser())
    _print_counts(rows, "")
    for r in rows:
        if r["outcome"] not in ("refused", "accepted"):
            print(f"  {r['command']} {r['what']} {r['value']}: {r['outcome']} (exit {r['status']}) "
                  f"{r['stderr'][-140:]!r}")
    return 0


def _print_counts(rows: list, suffix: str) -> None:
    table: dict = {}
    for r in rows:
        row = table.setdefault(r["command"], {})
        row[r["outcome"]] = row.get(r["outcome"], 0) + 1
    total: dict = {}
    for cmd, row in sorted(table.items()):
        print(f"{cmd:22s} " + ", ".join(f"{k} {v}" for k, v in sorted(row.items())))
        for k, v in row.items():
            total[k] = total.get(k, 0) + v
    print(f"{'total':22s} {len(rows)} cases: "
          + ", ".join(f"{k} {v}" for k, v in sorted(total.items())) + suffix)


if __name__ == "__main__":
    sys.exit(main())

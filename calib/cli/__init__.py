"""The ``sortcal`` command line.

Each subcommand lives with the package that does the work, in that package's one
``<package>.cli`` (``calib.cli`` itself is a subpackage: this entry point,
:mod:`calib.cli.calibrate` and :mod:`calib.cli.uncertainty`); this module only wires them up.
A command module exposes ``add_parser(subparsers)`` which registers one subcommand and sets
``func`` to a callable ``func(args) -> int`` (the exit status). Heavy imports happen inside
``func`` so that ``sortcal --help`` stays fast.

Exit status: 0 the result is usable; 2 bad input (an :class:`calib.errors.InputError`, printed
on stderr naming the file, observation or row, and field; also argparse's usage errors);
3 the result cannot be trusted (the command says why). Output options (``-o``, ``--report``,
``--picks``, ``--json FILE``) are checked before any work: their folder must exist and be
writable (``-o DIR`` commands create DIR itself, never its parents). A reader that closes
standard output early (``sortcal … | head -1``) ends the command quietly (status 1, as
Python's documentation recommends for SIGPIPE).
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from pathlib import Path

from calib.errors import InputError

OUTPUT_OPTIONS = ("output", "report", "picks", "json", "log")   # dests naming a file/DIR

# module paths that provide ``add_parser``; order = order in ``--help``. Each package's commands
# live in its one ``<package>.cli`` (a module, or a subpackage with one module per command group;
# the studies groups are listed one by one because their commands sit between others in --help)
COMMAND_MODULES = [
    "calib.cli.calibrate",     # check, calibrate, predict
    "studies.cli.simulate",    # simulate, demo, study ...
    "calib.cli.uncertainty",   # uncertainty
    "runtime.cli",             # replay, run
    "studies.cli.stream",      # simulate-stream (+ replay's line-simulator options)
    "perception.cli",          # train-classifier, detect, intrinsics
    "studies.cli.controller",  # controller-sim
    "calib.commission.cli",    # commission next, commission serve
]


def _chosen_actions(parser: argparse.ArgumentParser, args) -> list:
    """The argparse actions of the subcommand that runs (nested groups like ``study`` too)."""
    actions = parser._actions
    while True:
        sub = next((a for a in actions if isinstance(a, argparse._SubParsersAction)), None)
        chosen = getattr(args, sub.dest, None) if sub is not None else None
        if chosen not in (sub.choices if sub is not None else {}):
            return actions
        actions = sub.choices[chosen]._actions


def check_number_options(parser: argparse.ArgumentParser, args) -> None:
    """No numeric option of any subcommand takes NaN or an infinity (``--belt-y -inf 5``,
    ``simulate --touch-noise inf``), nor a value outside its declared range
    (:mod:`calib.option_range`): refused naming the option, exit 2, before any work."""
    from calib.option_range import check_number_options as check
    check(_chosen_actions(parser, args), args)


def check_text_options(parser: argparse.ArgumentParser, args) -> None:
    """No text option is given an empty or blank value: ``--status-http ''`` served nothing,
    ``--conditions ''`` ran every condition, ``--classifier ''`` used the built-in model, each
    exit 0 as if the option were left out. Refused naming the option, exit 2."""
    for action in _chosen_actions(parser, args):
        if action.type is not None or not action.option_strings or action.nargs == 0:
            continue
        value = getattr(args, action.dest, None)
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, str) and not v.strip() and v is not action.default:
                raise InputError("an empty value (leave the option out for its default)",
                                 field=action.option_strings[-1])


def check_outputs(parser: argparse.ArgumentParser, args) -> None:
    """Refuse, before any work, output paths whose folder is missing or not writable."""
    from calib.atomic import check_writable_parent

    for action in _chosen_actions(parser, args):
        value = getattr(args, action.dest, None)
        if action.dest not in OUTPUT_OPTIONS or not isinstance(value, str) or value == "":
            continue
        option = action.option_strings[0] if action.option_strings else action.dest
        if value == "-":                     # was a file named '-' in the current folder
            raise InputError("'-' (standard output) is not an output here: give a file name"
                             + (" (or leave the option out to print)" if not action.required
                                and action.dest == "output" else ""), source=value, field=option)
        check_writable_parent(value, option)
        if action.metavar != "DIR" and Path(value).is_dir():
            raise InputError("is a directory, expected a file name", source=value, field=option)
        if action.metavar == "DIR" and Path(value).exists() and not Path(value).is_dir():
            raise InputError("exists and is not a directory (a folder of output files goes "
                             "here)", source=value, field=option)
    _check_outputs_apart(parser, args)


def _file_values(args, dests) -> list:
    """(dest, path) of the string (or list of strings) values of ``dests`` that name files."""
    out = []
    for dest in dests:
        value = getattr(args, dest, None)
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, str) and v not in ("", "-") and os.path.isfile(v):
                out.append((dest, v))
            elif isinstance(v, str) and os.path.isdir(v):      # a CSV session, an image folder
                out += [(dest, os.path.join(v, n)) for n in FOLDER_INPUTS
                        if os.path.isfile(os.path.join(v, n))]
    return out


FOLDER_INPUTS = ("session.json", "touches.csv", "sightings.csv", "frames.csv")


def _check_outputs_apart(parser: argparse.ArgumentParser, args) -> None:
    """An output file is neither an input of the command nor another of its outputs (`predict
    CAL IN.csv -o IN.csv` replaced the sightings by the predictions, exit 0)."""
    from calib.atomic import is_device
    actions = {a.dest: a for a in _chosen_actions(parser, args) if a.dest != "help"}
    inputs = _file_values(args, [d for d in actions if d not in OUTPUT_OPTIONS])
    written = {}
    for dest in (d for d in actions if d in OUTPUT_OPTIONS):
        value = getattr(args, dest, None)
        if not isinstance(value, str) or value in ("", "-") or is_device(value):
            continue                              # /dev/null twice is fine
        same = [o for o, path in inputs if os.path.isfile(value) and os.path.samefile(value, path)]
        same += [o for o, path in written.items() if os.path.realpath(value) == path]
        if same:
            raise InputError(f"is also {_shown(actions[same[0]])} of this command: writing it "
                             "would replace it (choose another file name)", source=value,
                             field=_shown(actions[dest]))
        written[dest] = os.path.realpath(value)


def _shown(action) -> str:
    """How the user names an argument: its option (``-o``) or its metavar (``SESSION``)."""
    if action.option_strings:
        return action.option_strings[0]
    return action.metavar if isinstance(action.metavar, str) else action.dest.upper()


def _quiet_broken_pipe() -> int:
    """stdout's reader went away: point stdout at devnull so the exit flush cannot fail."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):   # stdout without a file descriptor
        pass
    return 1


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="sortcal",
        description="Calibrate and run vision-guided conveyor-tracking Delta robots.")
    from calib import __version__
    parser.add_argument("--version", action="version", version=f"sortcal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a package still being built is simply absent
            if exc.name == name:
                continue
            raise
        module.add_parser(sub)
    _strict_number_options(parser)
    return parser


class _StoreOnce(argparse._StoreAction):
    """A single-valued option given twice is a usage error: `-o a.json -o b.json` or
    `--method paper … --method joint` took the last one silently."""

    def __call__(self, parser, namespace, values, option_string=None):
        given = namespace.__dict__.setdefault("_options_given", set())
        if self.dest in given:
            parser.error(f"argument {'/'.join(self.option_strings)}: given twice (which one "
                         "did you mean?)")
        given.add(self.dest)
        super().__call__(parser, namespace, values, option_string)


def _strict_number_options(parser: argparse.ArgumentParser) -> None:
    """Every ``type=float`` / ``type=int`` option of every subcommand reads its value by the
    number grammar of text fields (docs/spec.md §3): ``--port 80_80`` or ``--seed ١٢`` are
    typos, not 8080 and 12; a single-valued option may be given once (:class:`_StoreOnce`)."""
    from calib.number_text import option_float, option_int
    for action in parser._actions:
        if type(action) is argparse._StoreAction and action.option_strings:
            action.__class__ = _StoreOnce
        if action.type is float:
            action.type = option_float
        elif action.type is int:
            action.type = option_int
        for child in (action.choices or {}).values() if isinstance(
                action, argparse._SubParsersAction) else ():
            _strict_number_options(child)


# heavy modules → the extra of pyproject.toml that installs them
EXTRA_OF_MODULE = {"casadi": "calib", "pinocchio": "calib", "emcee": "calib", "matplotlib": "calib",
                   "tqdm": "calib", "cv2": "perception", "dask": "studies", "distributed": "studies",
                   "pandas": "studies", "pyarrow": "studies", "asyncua": "link",
                   "cryptography": "link", "flask": "web", "scipy": "core (reinstall sortcal)"}


EXIT_INTERRUPTED = 130     # the shell's status for a command ended by SIGINT (128 + 2)
EXIT_TERMINATED = 143      # … and by SIGTERM (128 + 15)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so that the same clean-up runs (no temporary files left)."""


def _terminate_like_ctrl_c() -> None:
    """SIGTERM ends a command as Ctrl-C does (its default killed the process at once, leaving
    the temporary files and folders of the atomic writes); commands that serve set their own."""
    import signal
    import threading
    if threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
        def handler(*_):
            raise Terminated
        signal.signal(signal.SIGTERM, handler)
        sys.unraisablehook = _stop_not_swallowed


def _stop_not_swallowed(unraisable) -> None:
    """A SIGTERM or Ctrl-C that arrives while Python runs a ``__del__`` or a weakref callback
    is swallowed there ("Exception ignored in …", a traceback on stderr) and the command ran on
    (`sortcal uncertainty` under SIGTERM printed that traceback and was still running 5 s
    later): the signal is sent again, to end the command in its own code."""
    import signal
    import threading
    if isinstance(unraisable.exc_value, KeyboardInterrupt):     # again once the hook is left
        sig = signal.SIGTERM if isinstance(unraisable.exc_value, Terminated) else signal.SIGINT
        threading.Timer(0.05, os.kill, (os.getpid(), sig)).start()
        return
    sys.__unraisablehook__(unraisable)


class _Parser(argparse.ArgumentParser):
    """argparse's parser, remembering its usage error for the ``--json`` error object, and
    reading every negative number of the grammar (``-1e9``, not only ``-1`` and ``-1.5``) as a
    value, not an option (its subcommands' parsers are of this class too)."""

    last_error = ""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        from calib.number_text import NEGATIVE_DECIMAL
        self._negative_number_matcher = NEGATIVE_DECIMAL      # argparse's own attribute

    def error(self, message):
        _Parser.last_error = f"{self.prog}: error: {message}"
        super().error(message)


def json_error(status: int, message: str, exc: InputError | None = None, **more) -> None:
    """With ``--json``, the way a command ends without its result is JSON too (stdout), so that
    a program reading it never gets an empty or cut document: ``sortcal-error/1`` with the exit
    status, the message and, for bad input, the file, observation, row and field."""
    import json
    doc = {"format": "sortcal-error/1", "exit": status, "error": message}
    if exc is not None:
        doc.update({k: v for k, v in (("source", exc.source), ("observation", exc.index),
                                      ("row", exc.row), ("field", exc.field)) if v is not None})
    print(json.dumps({**doc, **more}), flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:              # a usage error: argparse has said why on stderr
        if exc.code == 2 and "--json" in (sys.argv[1:] if argv is None else argv):
            json_error(2, _Parser.last_error)
        raise
    wants_json = getattr(args, "json", None) is True
    _terminate_like_ctrl_c()
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="sortcal: %(levelname)s: %(message)s")
    try:
        check_number_options(parser, args)
        check_text_options(parser, args)
        check_outputs(parser, args)
        status = int(args.func(args) or 0)
        sys.stdout.flush()
        return status
    except BrokenPipeError:
        return _quiet_broken_pipe()
    except KeyboardInterrupt as exc:       # Ctrl-C: outputs are atomic, none is half-written
        status, what = ((EXIT_TERMINATED, "terminated") if isinstance(exc, Terminated)
                        else (EXIT_INTERRUPTED, "interrupted"))
        print(f"\nsortcal {args.command}: {what}: no output file was changed by the "
              f"unfinished step (exit {status})", file=sys.stderr)
        if wants_json:
            json_error(status, what)
        return status
    except InputError as exc:
        print(f"sortcal {args.command}: error: {exc}", file=sys.stderr)
        if wants_json:
            json_error(2, exc.reason, exc)
        return 2
    except ModuleNotFoundError as exc:     # a light install without the command's extra
        extra = EXTRA_OF_MODULE.get((exc.name or "").split(".")[0])
        if extra is None:
            raise
        message = (f"needs the '{extra}' extra (module {exc.name} is missing): pip install "
                   f"'sortcal[{extra}]'")
        print(f"sortcal {args.command}: error: {message}", file=sys.stderr)
        if wants_json:
            json_error(2, message)
        return 2

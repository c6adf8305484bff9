"""The ``sortcal study ...`` subcommands: table1, score, montecarlo, figures, crb.

A command module in the sense of :mod:`calib.cli`: argument definitions and ``run_*`` functions
only, each importing the work it does when it runs, so that building ``sortcal --help`` loads
neither numpy nor the studies themselves.
"""
from __future__ import annotations

import logging
import os
import sys

from calib.option_range import SEED_RANGE, declare_ranges

log = logging.getLogger(__name__)

# before numpy is loaded (NOTES-api: two BLAS threads on a busy 2-core machine make small fits up
# to 18x slower); set by the commands that need it, never at import: importing this module must
# not change how every other ``sortcal`` command runs
SINGLE_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def single_threaded_blas() -> None:
    """Ask for one BLAS thread in this process (and the processes it starts), unless the user
    set the variables; logged when numpy is already loaded, where it is too late for this one."""
    for var in SINGLE_THREAD_ENV:
        os.environ.setdefault(var, "1")
    if "numpy" in sys.modules:
        log.debug("numpy already loaded: BLAS thread count of this process unchanged")


def quiet_dask_logs() -> None:
    """dask.distributed's INFO lines (scheduler and nanny start, every worker registered and
    closed: ~30 per run) are not for a user, who sees the progress bar: its warnings and errors
    only. Set after importing distributed, whose import sets its loggers' levels."""
    import distributed  # noqa: F401
    logging.getLogger("distributed").setLevel(logging.WARNING)


def _command(sub, name: str, func, **texts):
    """A subcommand parser that runs ``func(args) -> exit status``."""
    p = sub.add_parser(name, **texts)
    p.set_defaults(func=func)
    return p


def add_parser(study_sub) -> None:
    """Register every ``sortcal study`` subcommand under the ``study`` group's subparsers."""
    _add_table1_parser(study_sub)
    _add_score_parser(study_sub)
    _add_montecarlo_parsers(study_sub)


def _add_table1_parser(study_sub) -> None:
    p = _command(study_sub, "table1", run_table1,
        help="recompute the paper's Table 1 errors and an lsq belt-line fit",
        description="``sortcal study table1``: recompute Table 1 of Shang et al. (2020) from "
                    "its printed coordinates.")
    p.add_argument("--json", action="store_true", help="print the result as JSON")


def run_table1(args) -> int:
    """Print Table 1 (JSON with ``--json``, readable text otherwise); exit status 0."""
    import json

    from studies.table1 import compute_table1, format_table1
    result = compute_table1()
    if getattr(args, "json", False):
        print(json.dumps(result, indent=2))
    else:
        print(format_table1(result))
    return 0


def _add_score_parser(study_sub) -> None:
    p = _command(study_sub, "score", run_score,
        help="score predictions against a simulated cell's truth",
        description="Held-out command error of `sortcal predict` output against the truth.json "
                    "of `sortcal simulate`: |FK_true(IK_nominal(cmd)) − true target| per id; "
                    "rows without a command count as misses.")
    p.add_argument("truth", help="truth.json of `sortcal simulate`")
    p.add_argument("predictions", help="output CSV of `sortcal predict`")
    p.add_argument("--json", action="store_true")


def run_score(args) -> int:
    import json

    import math

    from studies.score import score
    s = score(args.truth, args.predictions)
    s = {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in s.items()}
    if args.json:
        print(json.dumps(s))                # no NaN: not JSON (null when nothing was scored)
    elif s["n"]:
        cov = "" if s["u95_coverage"] is None else f", u95 covers {100 * s['u95_coverage']:.1f} %"
        print(f"held-out physical command error over {s['n']} targets ({s['n_missing']} without "
              f"a command): mean {s['mean_mm']:.3f} mm, p95 {s['p95_mm']:.3f} mm, "
              f"max {s['max_mm']:.3f} mm{cov}")
    if not s["n"]:
        print(f"sortcal study score: {args.predictions}: no target with a command "
              f"({s['n_missing']} without): nothing to score (exit 3)", file=sys.stderr)
        return 3
    return 0


MAX_SEEDS = 100_000       # per condition: 10**9 built a task list until memory ran out
MAX_WORKERS = 256         # LocalCluster processes (--workers 2**63 hung: still starting at 150 s)
MAX_CRB_DRAWS = 100_000


def _seed_range(args):
    from calib.errors import InputError
    if args.seed_start + args.seeds - 1 > SEED_RANGE[1]:
        raise InputError(f"seeds must lie in 0 … 2**32 − 1, got {args.seed_start}…",
                         field="--seed-start")
    return range(args.seed_start, args.seed_start + args.seeds)


def _add_montecarlo_parsers(sub) -> None:
    from studies.montecarlo.conditions import ALL_METHODS, CONDITIONS

    cond_help = "; ".join(
        f"{k} ({v[0]}: {', '.join(f'{a}={b}' for a, b in v[1].items()) or 'docs/spec.md §7'})"
        for k, v in CONDITIONS.items())
    p = _command(sub, "montecarlo", run_montecarlo,
        help="every method over many simulated cells and conditions (dask)",
        description="Monte Carlo study: simulate cells (condition × seed), calibrate each with "
                    "every method, score the held-out command error against the truth. Runs on "
                    "dask.distributed (a LocalCluster of --workers processes unless --scheduler "
                    "is given); rows stream to the results file as cells finish, and a rerun "
                    "with the same file skips every (condition, seed, method) already there. "
                    f"Conditions: {cond_help}.")
    p.add_argument("-o", "--output", required=True, metavar="RESULTS",
                   help="results file: *.csv (appended row by row) or *.parquet (a directory "
                        "of part files)")
    p.add_argument("--conditions", default="default", metavar="NAME,...",
                   help="comma-separated condition names, or 'all' (default: default)")
    p.add_argument("--seeds", type=int, default=10, metavar="N", help="seeds per condition (10)")
    p.add_argument("--seed-start", type=int, default=0, metavar="S", help="first seed (0)")
    p.add_argument("--methods", default="all", metavar="M,...",
                   help=f"comma-separated, or 'all' ({','.join(ALL_METHODS)})")
    p.add_argument("--workers", type=int, metavar="N",
                   help="LocalCluster worker processes (2); not with --scheduler")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="an existing dask scheduler, e.g. tcp://10.0.0.5:8786 (its workers "
                        "need sortcal installed and OPENBLAS_NUM_THREADS=1)")
    p.add_argument("--no-crb", action="store_true",
                   help="skip the per-cell Cramér–Rao prediction on joint rows")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    declare_ranges(p, {"seeds": (1, MAX_SEEDS), "seed_start": SEED_RANGE,
                       "workers": (1, MAX_WORKERS)})

    p = _command(sub, "figures", run_figures,
        help="figures and tables from Monte Carlo results",
        description="Figures (PNG) from a results file: error vs position along the belt, "
                    "vs touches, vs noise, vs misalignment, vs the other conditions, u95 "
                    "coverage, and the joint method against the Cramér–Rao bound; plus "
                    "tables.md (headline and per-condition tables).")
    p.add_argument("results", metavar="RESULTS", help="*.csv or *.parquet from `study montecarlo`")
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--crb", metavar="CRB.json",
                   help="also plot a fixed-truth bound study from `sortcal study crb`")

    p = _command(sub, "crb", run_crb,
        help="the joint method against the Cramér–Rao bound on one cell",
        description="Fix the truth of the default cell (or --cell-seed), draw only the "
                    "measurement noise anew --draws times, fit the joint method each time and "
                    "compare its held-out RMS command error with the bound propagated to "
                    "the same held-out targets. Writes JSON.")
    p.add_argument("-o", "--output", required=True, metavar="CRB.json")
    p.add_argument("--draws", type=int, default=60, metavar="N", help="noise draws (60)")
    p.add_argument("--cell-seed", type=int, default=0, metavar="S", help="seed of the truth (0)")
    p.add_argument("--condition", default="default", help="condition of the cell (default)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="LocalCluster workers (2); 0 runs in this process; not with --scheduler")
    p.add_argument("--scheduler", metavar="ADDRESS")
    p.add_argument("--no-progress", action="store_true")
    declare_ranges(p, {"draws": (2, MAX_CRB_DRAWS), "cell_seed": SEED_RANGE,
                       "workers": (0, MAX_WORKERS)})      # draws: the ratio's interval needs two


def run_montecarlo(args) -> int:
    single_threaded_blas()
    from studies.montecarlo.conditions import parse_conditions, parse_methods
    from studies.montecarlo.runner import run_study
    from studies.montecarlo.store import read_results
    from studies.montecarlo.tables import format_headline, headline_table

    quiet_dask_logs()
    conditions = parse_conditions(args.conditions)
    methods = parse_methods(args.methods)
    _check_workers(args)
    summary = run_study(args.output, conditions, _seed_range(args), methods,
                        workers=args.workers, scheduler=args.scheduler,
                        progress=not args.no_progress, with_crb=not args.no_crb)
    cells = summary["cells_run"]
    print(f"{cells} cells run, {summary['cells_skipped']} already done, "
          f"{summary['rows_written']} rows written to {args.output} in {summary['seconds']:.1f} s"
          + (f" ({summary['seconds'] / cells:.3f} s/cell wall, {summary['workers']} workers)"
             if cells else ""))
    for msg in summary["task_errors"]:
        print(f"task error (not written; rerun to retry): {msg}")
    df = read_results(args.output)
    if "default" in conditions:
        print(format_headline(headline_table(df, "default", methods)))
    if summary["task_errors"]:
        print(f"sortcal study montecarlo: {len(summary['task_errors'])} cell(s) failed: the results "
              "are incomplete (rerun the same command to retry them; exit 3)", file=sys.stderr)
        return 3
    return 0


def _check_workers(args) -> None:
    """``--workers`` (default 2) only without ``--scheduler`` (the cluster has its own)."""
    from calib.errors import InputError
    if args.scheduler and args.workers is not None:
        raise InputError("the scheduler's cluster has its own workers: give one or the other",
                         field="--workers")
    if args.workers is None:
        args.workers = 2


def run_figures(args) -> int:
    from pathlib import Path

    from calib.errors import InputError
    from studies.figures import make_figures

    if args.crb:
        check_crb_file(args.crb)          # the small file first: before the results are read
    if not Path(args.results).exists():
        raise InputError("no such results file", source=args.results)
    from studies.montecarlo.store import read_results
    try:
        read_results(args.results)
    except (ValueError, OSError) as exc:     # not UTF-8, not CSV/Parquet, a column missing
        raise InputError(f"not a Monte Carlo results file: {exc}", source=args.results) from None
    written = make_figures(args.results, args.output, crb_json=args.crb)
    for path in written:
        print(path)
    return 0


CRB_NUMBERS = ("predicted_rms_mm", "empirical_rms_mm", "ratio", "calibration_part_ratio")
CRB_LISTS = ("per_target_predicted_rms_mm", "per_target_empirical_rms_mm")


def check_crb_file(path: str) -> None:
    """``--crb`` of ``study figures``: what ``study crb`` writes and the figures read (a missing
    file, bad JSON or a missing key was a traceback after the results were read)."""
    from pathlib import Path

    from calib.session import _Where, parse_json_bytes, read_bytes
    doc = parse_json_bytes(read_bytes(Path(path)), path)
    where = _Where(path)
    if not isinstance(doc, dict):
        raise where.error("ratio", "not a `sortcal study crb` file (a JSON object)")
    for key in CRB_NUMBERS:
        where.number(doc.get(key), key)
    where.vector(doc.get("ratio_ci95"), 2, "ratio_ci95")
    where.integer(doc.get("n_ok"), "n_ok")
    sizes = {len(doc[k]) if isinstance(doc.get(k), list) else -1 for k in CRB_LISTS}
    n = max(sizes)
    for key in CRB_LISTS:
        where.vector(doc.get(key), n, key)
    config = doc.get("config")
    if not isinstance(config, dict):
        raise where.error("config", "expected the cell's config object")
    where.integer(config.get("seed"), "config.seed")



def run_crb(args) -> int:
    single_threaded_blas()
    import json

    from calib.atomic import write_json_atomic
    from studies.crb import run_crb_study
    from studies.montecarlo.conditions import cell_config, parse_conditions
    from studies.montecarlo.runner import start_client

    cond = parse_conditions(args.condition, "--condition")
    if len(cond) != 1:
        from calib.errors import InputError
        raise InputError("give one condition", field="--condition")
    _check_workers(args)
    cfg = cell_config(cond[0], args.cell_seed)
    client = cluster = None
    if args.scheduler or args.workers > 0:
        quiet_dask_logs()
        client, cluster = start_client(args.workers, args.scheduler)
    try:
        result = run_crb_study(cfg, args.draws, client=client, progress=not args.no_progress)
    except RuntimeError as exc:                 # no draw could be fitted: no bound to compare
        print(f"sortcal study crb: {exc}: nothing written (exit 3)", file=sys.stderr)
        return 3
    finally:
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    result["condition"] = cond[0]
    write_json_atomic(args.output, result)
    keys = ("predicted_rms_mm", "empirical_rms_mm", "ratio", "ratio_ci95",
            "calibration_part_ratio", "goal_met")
    print(json.dumps({k: result[k] for k in keys}))
    return 0

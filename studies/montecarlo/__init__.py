"""Monte Carlo study: every calibration method over many simulated cells and conditions.

One **task** is one cell (a named condition × a seed): the cell is simulated once and every
requested method calibrates the same session, so the methods are compared on identical data.
Each task returns one row per method (:data:`~studies.montecarlo.conditions.COLUMNS`): the
condition's figures, the seed, the method, ``ok`` (or the reason it failed: e.g. ``paper``
refuses coplanar Eq. 15 points), the held-out physical command error against the truth (mean,
p95, max, RMS over the cell's held-out targets), the fit time, the ``u95`` coverage where the
method reports ``u95``, the error by position along the belt in the workspace and, for the
joint method, the Cramér–Rao prediction of its RMS error at the cell's truth
(:mod:`studies.crb`).

The study in five modules, one job each:

- :mod:`~studies.montecarlo.conditions` — the named conditions, methods and result columns
  (standard library only: the CLI reads them to build its ``--help``);
- :mod:`~studies.montecarlo.task` — one cell, every method → rows;
- :mod:`~studies.montecarlo.store` — the results file (CSV appended row by row, or a Parquet
  directory), what is done already, reading it back;
- :mod:`~studies.montecarlo.runner` — the tasks on dask.distributed (a LocalCluster or an
  existing scheduler), resuming, progress;
- :mod:`~studies.montecarlo.tables` — headline and per-condition tables.

``sortcal study montecarlo`` (:mod:`studies.cli.study`) is the command and the benchmark.
The names below stay importable from the package (``from studies import montecarlo as mc;
mc.run_cell(...)``); each is loaded from its module on first use, so importing the package
itself costs nothing.
"""
from __future__ import annotations

import importlib

_HOME = {
    "conditions": ("ALL_METHODS", "CONDITIONS", "CONDITION_FIELDS", "X_BIN_EDGES_MM", "N_BINS",
                   "BIN_COLUMNS", "COLUMNS", "parse_conditions", "parse_methods",
                   "cell_config"),
    "task": ("run_cell",),
    "store": ("ResultStore", "read_results"),
    "runner": ("WORKER_ENV", "plan", "start_client", "warmup", "check_worker_env",
               "run_study"),
    "tables": ("headline_table", "format_headline", "condition_table"),
}
_MODULE_OF = {name: module for module, names in _HOME.items() for name in names}
__all__ = sorted(_MODULE_OF)


def __getattr__(name: str):
    if name not in _MODULE_OF:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_MODULE_OF[name]}"), name)

"""Monte Carlo study: every calibration method over many simulated cells and conditions.

One **task** is one cell (a named condition × a seed): the cell is simulated once and every
requested method calibrates the same session, so the methods are compared on identical data.
Each task returns one row per method (:data:`COLUMNS`): the condition's figures, the seed, the
method, ``ok`` (or the reason it failed: e.g. ``paper`` refuses coplanar Eq. 15 points), the
held-out physical command error against the truth (mean, p95, max, RMS over the cell's
held-out targets), the fit time, the ``u95`` coverage where the method reports ``u95``, the
error by position along the belt in the workspace (:data:`X_BIN_EDGES_MM`) and, for the joint
method, the Cramér–Rao prediction of its RMS error at the cell's truth (:mod:`studies.crb`).

Tasks run on dask.distributed (a LocalCluster by default, or an existing scheduler); rows are
appended to the results file as tasks finish (CSV: append + flush + fsync per cell; Parquet: a
directory of part files), and a restarted study skips every (condition, seed, method) already
in the file. ``python -m studies.montecarlo`` is the benchmark entry point; the CLI lives in
:mod:`studies.montecarlo_cli`.
"""
from __future__ import annotations

import csv
import logging
import io
import math
import os
import sys
import time
import uuid
import warnings
from pathlib import Path

# Before numpy is imported anywhere in this process (NOTES-api: 2 BLAS threads on a busy 2-core
# machine are up to 18× slower); worker processes inherit it and get it through `env` too.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

import numpy as np  # noqa: E402

ALL_METHODS = ("paper", "paper-lsq", "traditional", "joint-rigid", "joint")

# --- conditions ------------------------------------------------------------------------------
# name → (what it varies, CellConfig overrides). The default cell is docs/spec.md §7: yaw 1°, pitch
# 0.25°, roll 0.2°, touch σ 0.25 mm, pixel σ 0.3 px, 25 targets / 55 touches on gauge blocks
# 0–150 mm, mm-level Delta errors, encoder scale within ±1 % of nominal.
CONDITIONS: dict[str, tuple[str, dict]] = {
    "default": ("docs/spec.md §7 cell", {}),
    "yaw0": ("belt yaw", {"belt_yaw_deg": 0.0}),
    "yaw3": ("belt yaw", {"belt_yaw_deg": 3.0}),
    "tilt0": ("belt tilt", {"belt_pitch_deg": 0.0, "belt_roll_deg": 0.0}),
    "tilt1": ("belt tilt", {"belt_pitch_deg": 1.0, "belt_roll_deg": 0.8}),
    "touch0.1": ("pendant noise", {"touch_noise_mm": 0.1}),
    "touch0.5": ("pendant noise", {"touch_noise_mm": 0.5}),
    "pixel0.1": ("camera noise", {"pixel_noise_px": 0.1}),
    "pixel1.0": ("camera noise", {"pixel_noise_px": 1.0}),
    "touches30": ("touches", {"n_targets": 14, "n_touches": 30}),
    "touches75": ("touches", {"n_targets": 34, "n_touches": 75}),
    "heights0": ("heights", {"touch_heights_mm": (0.0,)}),
    "delta0": ("Delta error", {"delta_error_scale": 0.0}),
    "delta2": ("Delta error", {"delta_error_scale": 2.0}),
    "encoder0": ("encoder scale error", {"encoder_scale_spread": 0.0}),
    "encoder5": ("encoder scale error", {"encoder_scale_spread": 0.05}),
}
# the CellConfig figures written on every row (the values the cell really used)
CONDITION_FIELDS = ("belt_yaw_deg", "belt_pitch_deg", "belt_roll_deg", "touch_noise_mm",
                    "pixel_noise_px", "n_targets", "n_touches", "touch_heights_mm",
                    "delta_error_scale", "encoder_scale_spread")
# held-out error by robot-frame x of the target at the grasp (position along the belt in the
# workspace; the belt runs ≈ along robot x). Default workspace: x ≈ −750…+800 mm; the two
# outer bins also take the few targets beyond the outer edges.
X_BIN_EDGES_MM = tuple(float(x) for x in range(-800, 801, 200))
N_BINS = len(X_BIN_EDGES_MM) - 1
BIN_COLUMNS = tuple(f"{kind}_x{k}" for k in range(N_BINS) for kind in ("bin_n", "bin_mean",
                                                                       "bin_rms"))
COLUMNS = (("condition", "group", "seed", "method", "ok", "reason")
           + CONDITION_FIELDS
           + ("n_heldout", "n_missing", "mean_mm", "p95_mm", "max_mm", "rms_mm", "fit_s",
              "eval_s", "cell_s", "coverage_u95", "mean_u95_mm", "crb_rms_mm",
              "travel_min_mm", "travel_max_mm")
           + BIN_COLUMNS + ("worker_pid",))


def _parse_names(text: str | None, known, what: str, option: str) -> list[str]:
    """``"a,b"`` → names checked against ``known``; ``"all"`` or None → all of them."""
    if not text or text.strip() == "all":
        return list(known)
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [n for n in names if n not in known]
    if unknown:
        from calib.errors import InputError
        raise InputError(f"unknown {what}(s) {', '.join(unknown)}; known: {', '.join(known)}",
                         field=option)
    return names


def parse_conditions(text: str | None) -> list[str]:
    """``"default,yaw3"`` → names; ``"all"`` or None → every condition."""
    return _parse_names(text, list(CONDITIONS), "condition", "--conditions")


def parse_methods(text: str | None) -> list[str]:
    return _parse_names(text, list(ALL_METHODS), "method", "--methods")


def cell_config(condition: str, seed: int):
    from studies.cell import CellConfig
    return CellConfig(seed=int(seed), **CONDITIONS[condition][1])


def _fmt_value(v):
    if isinstance(v, (tuple, list)):
        return "|".join(f"{float(x):g}" for x in v)
    return v


# --- one task: one cell, every method ------------------------------------------------------
def _bins(err, x):
    out = {}
    idx = np.clip(np.digitize(x, X_BIN_EDGES_MM) - 1, 0, N_BINS - 1)   # outer bins open
    for k in range(N_BINS):
        e = err[(idx == k) & np.isfinite(err)]
        out[f"bin_n_x{k}"] = int(e.size)
        out[f"bin_mean_x{k}"] = float(e.mean()) if e.size else math.nan
        out[f"bin_rms_x{k}"] = float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan
    return out


def run_cell(condition: str, seed: int, methods, with_crb: bool = True) -> list[dict]:
    """Simulate one cell and calibrate it with every method; one result row per method.

    Never raises for a method or a cell that cannot be done: the row says ``ok=False`` and why.
    """
    from calib.errors import InputError

    cfg = cell_config(condition, seed)
    base = {"condition": condition, "group": CONDITIONS[condition][0], "seed": int(seed),
            "worker_pid": os.getpid()}
    base.update({k: _fmt_value(getattr(cfg, k)) for k in CONDITION_FIELDS})
    t0 = time.perf_counter()
    try:
        from calib.session import session_from_dict
        from studies.cell import make_cell
        cell = make_cell(cfg)
        session = session_from_dict(cell.session, f"<cell {condition} seed {seed}>")
    except Exception as exc:   # a cell the simulator cannot build (reported, not fatal)
        return [dict(base, method=m, ok=False, reason="cell: " + _exc_text(exc)) for m in methods]
    cell_s = time.perf_counter() - t0
    from studies.evaluate import physical_errors_mm, summarize
    from studies.methods import calibrate_method

    v = cell.validation
    x_grasp = v["target_robot"][:, 0]
    from kinematics.belt import belt_travel_mm
    travel = belt_travel_mm(v["encoder_now"], v["encoder_seen"],
                            cell.encoder_scale_mm_per_count, cfg.encoder_bits)
    rows = []
    for method in methods:
        row = dict(base, method=method, cell_s=round(cell_s, 4),
                   travel_min_mm=float(travel.min()), travel_max_mm=float(travel.max()))
        t1 = time.perf_counter()
        try:
            with warnings.catch_warnings():   # e.g. NaN normals: the row records the failure
                warnings.simplefilter("ignore", RuntimeWarning)
                cal = calibrate_method(session, method)
        except InputError as exc:
            rows.append(dict(row, ok=False, reason=exc.reason[:300],
                             fit_s=round(time.perf_counter() - t1, 4)))
            continue
        except Exception as exc:   # a solver failure is a result of the study, not a crash
            rows.append(dict(row, ok=False, reason=_exc_text(exc),
                             fit_s=round(time.perf_counter() - t1, 4)))
            continue
        fit_s = time.perf_counter() - t1
        t2 = time.perf_counter()
        try:
            pe = physical_errors_mm(cal, cell)
        except Exception as exc:
            rows.append(dict(row, ok=False, reason="evaluation: " + _exc_text(exc),
                             fit_s=round(fit_s, 4)))
            continue
        err = np.asarray(pe["error_mm"], dtype=float)
        s = summarize(err)
        fin = np.isfinite(err)
        row.update(ok=bool(s["n"] > 0), reason="" if s["n"] else "no reachable held-out target",
                   n_heldout=s["n"], n_missing=s["n_missing"], mean_mm=s["mean_mm"],
                   p95_mm=s["p95_mm"], max_mm=s["max_mm"],
                   rms_mm=float(np.sqrt(np.mean(err[fin] ** 2))) if fin.any() else math.nan,
                   fit_s=round(fit_s, 4))
        u95 = pe.get("u95_mm")
        if u95 is not None:
            u = np.asarray(u95, dtype=float)
            both = fin & np.isfinite(u)
            if both.any():
                row["coverage_u95"] = float(np.mean(err[both] <= u[both]))
                row["mean_u95_mm"] = float(np.mean(u[both]))
        row.update(_bins(err, x_grasp))
        if with_crb and method == "joint":
            try:
                from studies.crb import crb_prediction
                pred = crb_prediction(cell, session)
                row["crb_rms_mm"] = float(np.sqrt(np.mean(pred["mse_mm2"][fin])))
            except Exception:   # the bound is a by-product: never lose the row for it
                pass
        row["eval_s"] = round(time.perf_counter() - t2, 4)
        rows.append(row)
    return rows


# --- the results file ------------------------------------------------------------------------
def _exc_text(exc) -> str:
    t = type(exc)
    name = t.__name__ if t.__module__ == "builtins" else f"{t.__module__}.{t.__name__}"
    return f"{name}: {exc}"[:300]


def _key(condition, seed, method):
    return (str(condition), int(seed), str(method))


class ResultStore:
    """Rows appended as cells finish; ``done()`` tells a restarted study what to skip.

    ``*.csv``: one file, header once, every cell's rows appended, flushed and fsynced; a line
    cut by a crash (no final newline) is dropped on reopening. ``*.parquet``: a directory of
    ``part-*.parquet`` files, one written (atomically) every ``parquet_every`` cells or
    ``parquet_seconds`` seconds and at the end; a crash loses at most the unwritten part.
    """

    def __init__(self, path, parquet_every: int = 25, parquet_seconds: float = 30.0):
        self.path = Path(path)
        self.parquet = self.path.suffix.lower() in (".parquet", ".pq")
        self.parquet_every, self.parquet_seconds = parquet_every, parquet_seconds
        self._buffer: list[dict] = []
        self._buffer_cells = 0
        self._last_flush = time.monotonic()
        self._fh = None
        if not self.parquet:
            self._repair_csv()

    # reading
    def _repair_csv(self):
        if not self.path.exists() or self.path.stat().st_size == 0:
            return
        data = self.path.read_bytes()
        if not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            with open(self.path, "r+b") as fh:
                fh.truncate(cut)
        with open(self.path, newline="", encoding="utf-8") as fh:
            header = next(csv.reader(fh), None)
        if header is not None and tuple(header) != COLUMNS:
            from calib.errors import InputError
            raise InputError("results file has other columns than this version writes; "
                             "use a new file", source=str(self.path))

    def read_rows(self) -> list[dict]:
        if self.parquet:
            if not self.path.is_dir():
                return []
            import pyarrow.parquet as pq
            out = []
            for part in sorted(self.path.glob("part-*.parquet")):
                out.extend(pq.read_table(part).to_pylist())
            return out
        if not self.path.exists():
            return []
        with open(self.path, newline="", encoding="utf-8") as fh:
            return list(csv.DictReader(fh))

    def done(self) -> set:
        return {_key(r["condition"], r["seed"], r["method"]) for r in self.read_rows()}

    # writing
    def append(self, rows: list[dict]) -> None:
        if self.parquet:
            self._buffer.extend(rows)
            self._buffer_cells += 1
            if (self._buffer_cells >= self.parquet_every
                    or time.monotonic() - self._last_flush > self.parquet_seconds):
                self.flush()
            return
        if self._fh is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            new = not self.path.exists() or self.path.stat().st_size == 0
            self._fh = open(self.path, "a", newline="", encoding="utf-8")
            self._writer = csv.DictWriter(self._fh, fieldnames=COLUMNS, lineterminator="\n",
                                          extrasaction="ignore")
            if new:
                self._writer.writeheader()
        for r in rows:
            self._writer.writerow({k: _csv_value(r.get(k)) for k in COLUMNS})
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def flush(self) -> None:
        if self.parquet and self._buffer:
            import pyarrow as pa
            import pyarrow.parquet as pq
            self.path.mkdir(parents=True, exist_ok=True)
            table = pa.Table.from_pylist([{k: _parquet_value(k, r.get(k)) for k in COLUMNS}
                                          for r in self._buffer], schema=_parquet_schema())
            name = f"part-{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}.parquet"
            tmp = self.path / f".{name}.tmp"
            pq.write_table(table, tmp)
            os.replace(tmp, self.path / name)
            self._buffer, self._buffer_cells = [], 0
        self._last_flush = time.monotonic()

    def close(self) -> None:
        self.flush()
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _csv_value(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if not math.isfinite(v) else repr(round(v, 6))
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    return v


_STRING_COLUMNS = {"condition", "group", "method", "reason", "touch_heights_mm"}
_INT_COLUMNS = {"seed", "n_targets", "n_touches", "n_heldout", "n_missing", "worker_pid"} | {
    c for c in BIN_COLUMNS if c.startswith("bin_n_")}


def _parquet_schema():
    import pyarrow as pa
    fields_ = []
    for k in COLUMNS:
        if k in _STRING_COLUMNS:
            t = pa.string()
        elif k == "ok":
            t = pa.bool_()
        elif k in _INT_COLUMNS:
            t = pa.int64()
        else:
            t = pa.float64()
        fields_.append(pa.field(k, t))
    return pa.schema(fields_)


def _parquet_value(k, v):
    if v is None:
        return None
    if k in _STRING_COLUMNS:
        return str(v)
    if k == "ok":
        return bool(v)
    if k in _INT_COLUMNS:
        return int(v)
    v = float(v)
    return v if math.isfinite(v) else None


def read_results(path):
    """The results file as a pandas DataFrame (CSV file or Parquet directory/file)."""
    import pandas as pd
    p = Path(path)
    if p.suffix.lower() in (".parquet", ".pq"):
        df = pd.read_parquet(p)
    else:
        df = pd.read_csv(p, dtype={"touch_heights_mm": str, "reason": str})
    if df["ok"].dtype != bool:
        df["ok"] = df["ok"].astype(str).str.lower().isin(("true", "1"))
    df["reason"] = df["reason"].fillna("")
    return df


# --- running the study -----------------------------------------------------------------------
def plan(conditions, seeds, methods, done: set) -> list[tuple[str, int, list[str]]]:
    """(condition, seed, methods still to do) for every cell with something left to do."""
    tasks = []
    for cond in conditions:
        for seed in seeds:
            todo = [m for m in methods if _key(cond, seed, m) not in done]
            if todo:
                tasks.append((cond, int(seed), todo))
    return tasks


def start_client(workers: int = 2, scheduler: str | None = None):
    """A dask Client: on ``scheduler`` if given, else on a fresh LocalCluster of processes with
    one thread each and single-threaded BLAS. Returns (client, cluster or None)."""
    from distributed import Client, LocalCluster
    if scheduler:
        client = Client(scheduler)
        return client, None
    cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                           env=dict(WORKER_ENV), dashboard_address=None,
                           silence_logs=logging.ERROR)
    return Client(cluster), cluster


def warmup() -> float:
    """Build and load the solvers' compiled functions in this process (so that the first
    cell's fit time is not a compile time); returns the seconds it took."""
    t0 = time.perf_counter()
    run_cell("default", 999_999, ALL_METHODS, with_crb=True)
    return time.perf_counter() - t0


def check_worker_env(client) -> dict:
    """OPENBLAS_NUM_THREADS on every worker (a warning if a foreign cluster did not set it)."""
    return client.run(lambda: os.environ.get("OPENBLAS_NUM_THREADS"))


def run_study(output, conditions=("default",), seeds=range(10), methods=ALL_METHODS,
              workers: int = 2, scheduler: str | None = None, client=None,
              progress: bool = True, with_crb: bool = True, warm: bool = True,
              log=None) -> dict:
    """Run (or resume) a study; rows stream to ``output``. Returns a summary dict."""
    log = log or (lambda msg: print(msg, file=sys.stderr))
    conditions = list(conditions)
    methods = list(methods)
    seeds = [int(s) for s in seeds]
    store = ResultStore(output)
    done = store.done()
    tasks = plan(conditions, seeds, methods, done)
    total_cells = len(conditions) * len(seeds)
    summary = {"output": str(output), "cells": total_cells, "cells_skipped": total_cells - len(tasks),
               "cells_run": 0, "rows_written": 0, "task_errors": [], "seconds": 0.0}
    if not tasks:
        log(f"nothing to do: all {total_cells} cells × {len(methods)} methods are in {output}")
        return summary
    own = client is None
    cluster = None
    t0 = time.perf_counter()
    if own:
        client, cluster = start_client(workers, scheduler)
    try:
        env = check_worker_env(client)
        bad = [w for w, v in env.items() if v != "1"]
        if bad:
            log(f"warning: OPENBLAS_NUM_THREADS is not 1 on {len(bad)} worker(s); start them "
                "with OPENBLAS_NUM_THREADS=1 (multi-threaded BLAS slows small fits badly)")
        summary["workers"] = len(env)
        if warm:
            summary["warmup_s"] = max(client.run(warmup).values())
        from distributed import as_completed
        futures = {}
        for cond, seed, todo in tasks:
            fut = client.submit(run_cell, cond, seed, todo, with_crb, pure=False,
                                key=f"montecarlo-{cond}-{seed}-{uuid.uuid4().hex[:8]}")
            futures[fut] = (cond, seed)
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=len(tasks), unit="cell", desc="montecarlo", file=sys.stderr,
                       smoothing=0.05)
        failed_rows = 0
        for fut in as_completed(list(futures)):
            cond, seed = futures.pop(fut)
            try:
                rows = fut.result()
            except Exception as exc:   # infrastructure (worker lost…): not written, so redone
                summary["task_errors"].append(f"{cond} seed {seed}: {type(exc).__name__}: {exc}")
                if bar is not None:
                    bar.update(1)
                continue
            store.append(rows)
            summary["cells_run"] += 1
            summary["rows_written"] += len(rows)
            failed_rows += sum(1 for r in rows if not r.get("ok"))
            if bar is not None:
                bar.set_postfix(failed=failed_rows, refresh=False)
                bar.update(1)
        if bar is not None:
            bar.close()
    finally:
        store.close()
        if own:
            client.close()
            if cluster is not None:
                cluster.close()
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    return summary


# --- tables ----------------------------------------------------------------------------------
def headline_table(df, condition: str = "default", methods=ALL_METHODS) -> list[dict]:
    """Per method on one condition: cells, failures, pooled mean/p95/max error, RMS, fit time,
    u95 coverage. mean = mean of the cells' means; p95 = median over cells of the cell's p95
    (and the 95th percentile of cell p95s); max = the largest error seen."""
    out = []
    d = df[df["condition"] == condition]
    for m in methods:
        dm = d[d["method"] == m]
        if dm.empty:
            continue
        ok = dm[dm["ok"]]
        n_w = ok["n_heldout"].astype(float)
        row = {"method": m, "cells": int(len(dm)), "failed": int((~dm["ok"]).sum())}
        if len(ok):
            row.update(
                mean_mm=float(np.average(ok["mean_mm"], weights=n_w)),
                p95_mm=float(ok["p95_mm"].median()),
                p95_cells_p95_mm=float(np.percentile(ok["p95_mm"], 95)),
                max_mm=float(ok["max_mm"].max()),
                rms_mm=float(np.sqrt(np.average(ok["rms_mm"] ** 2, weights=n_w))),
                fit_s=float(ok["fit_s"].mean()),
                coverage_u95=(float(np.nanmean(ok["coverage_u95"].astype(float)))
                              if ok["coverage_u95"].notna().any() else None))
            if m == "joint" and "crb_rms_mm" in ok and ok["crb_rms_mm"].notna().any():
                c = ok[ok["crb_rms_mm"].notna()]
                w = c["n_heldout"].astype(float)
                row["crb_rms_mm"] = float(np.sqrt(np.average(c["crb_rms_mm"] ** 2, weights=w)))
                row["rms_over_crb"] = float(np.sqrt(np.average(c["rms_mm"] ** 2, weights=w))
                                            / row["crb_rms_mm"])
        out.append(row)
    return out


def format_headline(rows: list[dict]) -> str:
    """Markdown table of :func:`headline_table`."""
    buf = io.StringIO()
    buf.write("| method | cells | failed | mean mm | p95 mm (median cell) | max mm | RMS mm "
              "| fit s | u95 coverage |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|\n")

    def f(v, fmt="{:.3f}"):
        return "–" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)

    for r in rows:
        buf.write(f"| {r['method']} | {r['cells']} | {r['failed']} | {f(r.get('mean_mm'))} | "
                  f"{f(r.get('p95_mm'))} | {f(r.get('max_mm'))} | {f(r.get('rms_mm'))} | "
                  f"{f(r.get('fit_s'), '{:.3f}')} | {f(r.get('coverage_u95'), '{:.3f}')} |\n")
    return buf.getvalue()


def condition_table(df, methods=ALL_METHODS) -> str:
    """Markdown: mean error (mm) per condition × method, failures in brackets."""
    buf = io.StringIO()
    buf.write("| condition | varies | " + " | ".join(methods) + " |\n")
    buf.write("|---|---|" + "---:|" * len(methods) + "\n")
    for cond in [c for c in CONDITIONS if c in set(df["condition"])]:
        d = df[df["condition"] == cond]
        cells = []
        for m in methods:
            dm = d[d["method"] == m]
            ok = dm[dm["ok"]]
            if dm.empty:
                cells.append("")
                continue
            txt = (f"{np.average(ok['mean_mm'], weights=ok['n_heldout'].astype(float)):.3f}"
                   if len(ok) else "–")
            nf = int((~dm["ok"]).sum())
            cells.append(txt + (f" ({nf} failed)" if nf else ""))
        buf.write(f"| {cond} | {CONDITIONS[cond][0]} | " + " | ".join(cells) + " |\n")
    return buf.getvalue()


# --- benchmark entry point ---------------------------------------------------------------------
def main(argv=None) -> int:
    import argparse
    p = argparse.ArgumentParser(
        prog="python -m studies.montecarlo",
        description="Benchmark: run a Monte Carlo study and print its timing and headline "
                    "table (same code as `sortcal study montecarlo`).")
    p.add_argument("-o", "--output", default="montecarlo-results.csv")
    p.add_argument("--conditions", default="all")
    p.add_argument("--seeds", type=int, default=63, help="seeds per condition (63 × 16 ≈ 1,000)")
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument("--methods", default="all")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--scheduler", default=None)
    p.add_argument("--no-crb", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    conds = parse_conditions(args.conditions)
    methods = parse_methods(args.methods)
    summary = run_study(args.output, conds, range(args.seed_start, args.seed_start + args.seeds),
                        methods, workers=args.workers, scheduler=args.scheduler,
                        progress=not args.no_progress, with_crb=not args.no_crb)
    cells = summary["cells_run"]
    print(f"{cells} cells × {len(methods)} methods in {summary['seconds']:.1f} s "
          f"({summary['seconds'] / max(cells, 1):.3f} s/cell wall, "
          f"{summary.get('workers', '?')} workers); skipped {summary['cells_skipped']} done cells; "
          f"task errors: {len(summary['task_errors'])}")
    df = read_results(args.output)
    print(format_headline(headline_table(df, "default", methods)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

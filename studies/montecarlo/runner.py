"""Run (or resume) a study on dask.distributed: plan, submit, collect, write.

Workers start with single-threaded BLAS (:data:`WORKER_ENV`; NOTES-api: 2 BLAS threads on a busy
2-core machine are up to 18× slower); this process does not set it for itself — the command
(:mod:`studies.cli.study`) does, before numpy is loaded.
"""
from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
import uuid

from studies.montecarlo.conditions import ALL_METHODS
from studies.montecarlo.store import ResultStore, result_key
from studies.montecarlo.task import run_cell

log = logging.getLogger(__name__)

WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def plan(conditions, seeds, methods, done: set) -> list[tuple[str, int, list[str]]]:
    """(condition, seed, methods still to do) for every cell with something left to do."""
    tasks = []
    for cond in conditions:
        for seed in seeds:
            todo = [m for m in methods if result_key(cond, seed, m) not in done]
            if todo:
                tasks.append((cond, int(seed), todo))
    return tasks


def start_client(workers: int = 2, scheduler: str | None = None):
    """A dask Client: on ``scheduler`` if given, else on a fresh LocalCluster of processes with
    one thread each and single-threaded BLAS. Returns (client, cluster or None)."""
    from distributed import Client, LocalCluster
    if scheduler:
        try:
            return Client(scheduler), None
        except (OSError, ValueError) as exc:     # unreachable (after 30 s), or not an address
            from calib.errors import InputError
            raise InputError(f"no dask scheduler there: {exc}", field="--scheduler") from None
    cluster = None
    try:
        with _workers_ignore_ctrl_c():
            cluster = LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                                   env=dict(WORKER_ENV), dashboard_address=None,
                                   silence_logs=logging.ERROR,   # the scheduler's HTTP server:
                                   scheduler_kwargs={"dashboard_address": "127.0.0.1:0"})  # any port
        return Client(cluster), cluster
    except BaseException:                   # a Ctrl-C during the start: close what started
        if cluster is not None:
            cluster.close()
        raise


@contextlib.contextmanager
def _workers_ignore_ctrl_c():
    """Worker processes started in here ignore SIGINT (inherited): Ctrl-C reaches the whole
    process group, and each worker printed a traceback; the study closes them itself. A Ctrl-C
    meanwhile is not lost: SIGINT is also blocked in this thread (and the threads it starts),
    so Linux keeps it pending instead of discarding it, and it is raised on the way out. The
    resource tracker is started first: its start unblocks SIGINT in the thread that starts it."""
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    from multiprocessing import resource_tracker
    resource_tracker.ensure_running()
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler if previous is None else previous)
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)    # a pending Ctrl-C arrives now


def warmup() -> float:
    """Build and load the solvers' compiled functions in this process (so that the first
    cell's fit time is not a compile time); returns the seconds it took."""
    t0 = time.perf_counter()
    run_cell("default", 999_999, ALL_METHODS, with_crb=True)
    return time.perf_counter() - t0


def check_worker_env(client) -> dict:
    """OPENBLAS_NUM_THREADS on every worker (a warning if a foreign cluster did not set it)."""
    return client.run(lambda: os.environ.get("OPENBLAS_NUM_THREADS"))


def _submit(client, tasks, with_crb) -> dict:
    """Every task as a dask future → its (condition, seed)."""
    futures = {}
    for cond, seed, todo in tasks:
        fut = client.submit(run_cell, cond, seed, todo, with_crb, pure=False,
                            key=f"montecarlo-{cond}-{seed}-{uuid.uuid4().hex[:8]}")
        futures[fut] = (cond, seed)
    return futures


def _collect(futures: dict, store: ResultStore, summary: dict, progress: bool) -> None:
    """Write each cell's rows as it finishes; a task that failed for infrastructure reasons
    (a worker lost…) is not written, so a rerun does it again."""
    from distributed import as_completed
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(futures), unit="cell", desc="montecarlo", file=sys.stderr,
                   smoothing=0.05)
    failed_rows = 0
    for fut in as_completed(list(futures)):
        cond, seed = futures.pop(fut)
        try:
            rows = fut.result()
        except Exception as exc:
            summary["task_errors"].append(f"{cond} seed {seed}: {type(exc).__name__}: {exc}")
            log.warning("cell %s seed %s not done: %s: %s", cond, seed, type(exc).__name__, exc)
        else:
            store.append(rows)
            summary["cells_run"] += 1
            summary["rows_written"] += len(rows)
            failed_rows += sum(1 for r in rows if not r.get("ok"))
        if bar is not None:
            bar.set_postfix(failed=failed_rows, refresh=False)
            bar.update(1)
    if bar is not None:
        bar.close()


def _prepare_workers(client, summary: dict, warm: bool) -> None:
    env = check_worker_env(client)
    bad = [w for w, v in env.items() if v != "1"]
    if bad:
        log.warning("OPENBLAS_NUM_THREADS is not 1 on %d worker(s); start them with "
                    "OPENBLAS_NUM_THREADS=1 (multi-threaded BLAS slows small fits badly)", len(bad))
    summary["workers"] = len(env)
    if warm:
        summary["warmup_s"] = max(client.run(warmup).values())


def run_study(output, conditions=("default",), seeds=range(10), methods=ALL_METHODS,
              workers: int = 2, scheduler: str | None = None, client=None,
              progress: bool = True, with_crb: bool = True, warm: bool = True) -> dict:
    """Run (or resume) a study; rows stream to ``output``. Returns a summary dict."""
    conditions, methods, seeds = list(conditions), list(methods), [int(s) for s in seeds]
    store = ResultStore(output)
    tasks = plan(conditions, seeds, methods, store.done())
    total_cells = len(conditions) * len(seeds)
    summary = {"output": str(output), "cells": total_cells, "cells_skipped": total_cells - len(tasks),
               "cells_run": 0, "rows_written": 0, "task_errors": [], "seconds": 0.0}
    if not tasks:
        log.info("nothing to do: all %d cells × %d methods are in %s", total_cells, len(methods),
                 output)
        return summary
    own = client is None
    cluster = None
    t0 = time.perf_counter()
    if own:
        client, cluster = start_client(workers, scheduler)
    try:
        _prepare_workers(client, summary, warm)
        _collect(_submit(client, tasks, with_crb), store, summary, progress)
    finally:
        store.close()
        if own:
            client.close()
            if cluster is not None:
                cluster.close()
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    return summary

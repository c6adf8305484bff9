"""Covariance or bias? A Monte Carlo of one guided design: ``python -m studies.bench.commission_mc
RUNS.jsonl [--draws N] [--tolerance T]``.

``RUNS.jsonl``: the runs a field bench wrote (``python -m studies.bench.commission --field
--json F`` writes ``F.runs.jsonl``). For each run, the steps the advice gave are carried out
again on the same cell by an operator whose places, belt runs and tolerances are those of the
run's seed, the pendant's and the camera's noise drawn afresh ``--draws`` times
(:class:`studies.operator.Operator` ``noise_seed``), and once without noise. Each session is
fitted (joint, its Laplace covariance as ``sortcal commission next`` builds it) and scored on
the cell's 200 held-out targets against the truth:

- **noise-free**: the largest calibration error with exact observations (the model and the
  priors' pull: 0 when neither biases the fit);
- **bias**: the largest norm of the mean calibration error over the draws (→ 0 as draws grow
  when the fit is unbiased; its Monte Carlo noise is σ/√draws);
- **covariance**: the draws' covariance of the calibration error against the Laplace one
  (median ratio of traces; Mahalanobis² of each draw's error, 3 on average when right);
- the held-out figures of each draw: max, u95 cover, and the share of draws whose held-out max
  is within ``--tolerance`` (what `done` promises, :mod:`studies.bench.commission_field`).

The calibration error of a held-out target is where the true robot goes with the fit's command
less where it goes with the truth's, for the same sighting: the held-out sighting's own noise
drops out.
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import logging

import numpy as np

log = logging.getLogger(__name__)


def replay(name: str, seed: int, steps: list, noise_seed: int | None, noise_scale: float = 1.0):
    """(cell, session dict) of ``steps`` carried out on field cell ``name``."""
    from studies.bench.commission_field import field_cell
    from studies.operator import Operator
    cell, start = field_cell(name, seed)
    op = Operator(cell, seed, noise_seed=noise_seed, noise_scale=noise_scale)
    op.doc = start
    for s in steps:
        op.step(s["y_belt_mm"], s["height_mm"], s["touch_x_belt_mm"], s["sight_x_belt_mm"])
    return cell, op.doc


def draw(cell, doc) -> dict:
    """One session fitted and scored: calibration error (N,3), its Laplace covariance (N,3,3),
    held-out max and u95 cover."""
    from calib.joint import solve_joint
    from calib.predict import SightingRows, predict, targets_robot
    from calib.propagate import error_jacobian
    from calib.session import session_from_dict
    from calib.uncertainty.context import build_context
    session = session_from_dict(doc)
    ctx = build_context(session, solve_joint(session).calibration)
    cal = ctx.calibration_with(ctx.cov_laplace)
    rows = SightingRows.from_dicts(cell.sightings_rows())
    reached = {}
    for key, c in (("fit", cal), ("truth", cell.truth_calibration())):
        p = predict(c, rows)
        reached[key] = cell.true_robot.fk(cell.nominal.ik(p["cmd"]))
        if key == "fit":
            u95 = p["u95_mm"]
    J = error_jacobian(cal, rows, lambda c: targets_robot(c, rows))
    full = np.linalg.norm(reached["fit"] - cell.validation["target_robot"], axis=1)
    return {"error": reached["fit"] - reached["truth"],
            "cov": np.einsum("nik,kl,njl->nij", J, ctx.cov_laplace, J),
            "max": float(np.nanmax(full)), "cover": float(np.nanmean(full <= u95))}


def study(run: dict, draws: int, tolerance: float) -> dict:
    """The figures of the module docstring for one field run."""
    name, seed = run["cell"], run["seed"]
    steps = [r["step"] for r in run["history"] if "step" in r]
    cell, doc = replay(name, seed, steps, noise_seed=0, noise_scale=0.0)
    exact = draw(cell, doc)
    out = [draw(*replay(name, seed, steps, noise_seed=d)) for d in range(1, draws + 1)]
    E = np.array([o["error"] for o in out])
    ok = np.isfinite(E).all(axis=(0, 2))
    E, lap = E[:, ok], np.mean([o["cov"] for o in out], axis=0)[ok]
    bias = E.mean(axis=0)
    emp = np.einsum("dni,dnj->nij", E - bias, E - bias) / (len(E) - 1)
    m2 = np.einsum("dni,nij,dnj->dn", E, np.linalg.pinv(lap), E)
    maxes, cover = np.array([o["max"] for o in out]), np.array([o["cover"] for o in out])
    return {"cell": name, "seed": seed,
            "touches": sum(o["type"] == "touch" for o in doc["observations"]), "draws": draws,
            "noise_free_error_max_mm": float(np.nanmax(np.linalg.norm(exact["error"], axis=1))),
            "bias_max_mm": float(np.linalg.norm(bias, axis=1).max()),
            "trace_ratio_median": float(np.median(np.trace(emp, axis1=1, axis2=2)
                                                  / np.trace(lap, axis1=1, axis2=2))),
            "mahalanobis2_mean": float(m2.mean()),
            "heldout_max_median_mm": float(np.median(maxes)),
            "share_heldout_max_within": float(np.mean(maxes <= tolerance)),
            "cover_median": float(np.median(cover)), "cover_min": float(cover.min())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m studies.bench.commission_mc",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", help="a field bench's .runs.jsonl")
    ap.add_argument("--draws", type=int, default=100)
    ap.add_argument("--tolerance", type=float, default=0.6)
    ap.add_argument("--json", help="write the figures to this file")
    a = ap.parse_args(argv)
    logging.disable(logging.WARNING)
    with open(a.runs) as fh:
        runs = [json.loads(line) for line in fh if line.strip()]
    rows = []
    for run in runs:
        r = study(run, a.draws, a.tolerance)
        rows.append(r)
        print(json.dumps(r), flush=True)
    if a.json:
        from calib.atomic import write_json_atomic
        write_json_atomic(a.json, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

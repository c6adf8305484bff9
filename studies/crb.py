"""The Cramér–Rao bound of the joint calibration, propagated to the held-out command error.

At the true parameters of a simulated cell the joint problem is linearised with the *true*
measurement noise (:class:`calib.joint.JointProblem` with a :class:`~calib.joint.NoiseModel`
built from the cell's figures). The information matrix of the solved globals, the targets'
belt (x, y) eliminated by the Schur complement and the Delta priors added exactly as the joint
fit adds them, is inverted to the bound ``Σ_CRB``. The same chain as ``u95``
(:func:`calib.propagate.grasp_error_covariance`: ``J Σ Jᵀ`` + the held-out sighting's own noise)
turns it into a covariance of each held-out grasp error; its trace is the smallest mean squared
error an unbiased estimator can reach there. With the priors included this is the Bayesian
(van Trees style) bound of a fit that uses those priors, not the classical CRB.

Fixed truth, fresh noise: :func:`make_noise_cell` builds a cell whose truth *and* layout (robot,
belt, camera, encoder scale, where each target sits and where it is touched, the held-out
targets) come from ``config.seed`` while every measurement noise draw (touch landing, pixel,
camera_xyz) comes from a second generator seeded by ``noise_seed``. ``CellConfig.noise_seed``
gives the noise its own generator.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict

import numpy as np

from calib import lsq
from calib.joint import JointProblem, NoiseModel, State
from calib.params import Priors
from kinematics.belt import encoder_delta

log = logging.getLogger(__name__)


# --- fixed truth, fresh measurement noise ------------------------------------------------------
def make_noise_cell(config=None, noise_seed: int = 0, **overrides):
    """A :class:`studies.cell.Cell` whose truth and layout follow ``config.seed`` and whose
    measurement noise follows ``noise_seed`` (``CellConfig.noise_seed``)."""
    from studies.cell import make_cell

    return make_cell(config, **{**overrides, "noise_seed": int(noise_seed)})


# --- the bound -------------------------------------------------------------------------------
def true_noise(cell) -> NoiseModel:
    c = cell.config
    return NoiseModel(touch_mm=c.touch_noise_mm, pixel_px=c.pixel_noise_px,
                      xyz_lateral_mm=c.xyz_noise_lateral_mm, xyz_depth_mm=c.xyz_noise_depth_mm)


def true_state(cell, problem: JointProblem) -> State:
    """The joint problem's state at the cell's truth (targets at their reference readings)."""
    s = problem.session
    f = cell.encoder_scale_mm_per_count
    index = {tid: k for k, tid in enumerate(cell.session_target_ids())}
    targets = np.zeros((len(s.target_ids), 2))
    for j, tid in enumerate(s.target_ids):
        x, y, _ = cell.targets_belt[index[tid]]
        counts = encoder_delta(int(problem.target_ref[j]), int(cell.encoder_ref),
                               s.encoder_bits, s.encoder_signed)
        targets[j] = x + f * float(counts), y
    return State.from_calibration(cell.truth_calibration(), targets)


def information(problem: JointProblem, state: State) -> tuple[np.ndarray, lsq.Linearization]:
    """Fisher information of the solved globals (targets eliminated, priors added)."""
    lin = problem.linearize(state)
    T = len(problem.session.target_ids)
    A, _, B, D, _ = lsq.normal_equations(lin, np.ones(len(lin.r)), T)
    S, _ = lsq.schur(A, B, D)
    return S + lin.prior_J.T @ lin.prior_J, lin


def crb_prediction(cell, session=None, priors: Priors | None = None,
                   noise: NoiseModel | None = None) -> dict:
    """Predicted held-out error of an efficient joint estimator at the cell's truth.

    Returns per-target predicted mean squared error (mm², ``mse_mm2``), its part due to the
    held-out sighting alone (``sighting_mse_mm2``), the predicted RMS over the held-out set
    (``rms_mm``), the bound ``cov`` over ``names`` and the whitened residual mean square at the
    truth (``whitened_ms``, ≈ 1 when the noise model is the truth).
    """
    from calib.predict import SightingRows
    from calib.propagate import grasp_error_covariance, sighting_covariance
    from calib.session import session_from_dict

    if session is None:
        session = session_from_dict(cell.session, "<simulated session>")
    noise = noise or true_noise(cell)
    truth = cell.truth_calibration()
    problem = JointProblem(session, truth, with_delta=True, noise=noise,
                           priors=priors or Priors())
    state = true_state(cell, problem)
    info, lin = information(problem, state)
    cov = np.linalg.pinv(info, rcond=1e-15, hermitian=True)
    truth.covariance = {"names": list(problem.solved), "matrix": cov}
    truth.extra = {"noise": noise.to_dict()}
    truth.residuals = {"sigma2_hat": 1.0}
    rows = SightingRows.from_dicts(cell.sightings_rows())
    total = grasp_error_covariance(truth, rows)
    sight = sighting_covariance(truth, rows)
    mse = np.trace(total, axis1=1, axis2=2)
    mse_sight = np.trace(sight, axis1=1, axis2=2)
    return {"names": list(problem.solved), "cov": cov, "mse_mm2": mse,
            "sighting_mse_mm2": mse_sight, "rms_mm": float(np.sqrt(np.mean(mse))),
            "sighting_rms_mm": float(np.sqrt(np.mean(mse_sight))),
            "whitened_ms": float(np.mean(lin.r ** 2)), "n_rows": int(len(lin.r))}


# --- fixed truth, many noise draws -----------------------------------------------------------
def noise_draw(config_dict: dict, noise_seed: int, method: str = "joint") -> dict:
    """One noise draw of the fixed-truth cell: the method's per-target squared errors."""
    from calib.errors import InputError
    from calib.session import session_from_dict
    from studies.cell import CellConfig
    from studies.evaluate import physical_errors_mm
    from studies.methods import calibrate_method

    cell = make_noise_cell(CellConfig(**config_dict), noise_seed)
    session = session_from_dict(cell.session, "<simulated session>")
    t0 = time.perf_counter()
    try:
        cal = calibrate_method(session, method)
    except InputError as exc:
        return {"noise_seed": noise_seed, "ok": False, "reason": exc.reason}
    fit_s = time.perf_counter() - t0
    err = physical_errors_mm(cal, cell)["error_mm"]
    floor = physical_errors_mm(cell.truth_calibration(), cell)["error_mm"]
    return {"noise_seed": noise_seed, "ok": True, "sq_err": (err ** 2).tolist(),
            "floor_sq_err": (floor ** 2).tolist(), "fit_s": fit_s}


def run_crb_study(config=None, n_draws: int = 60, client=None, progress: bool = False,
                  n_boot: int = 2000) -> dict:
    """Bound vs the joint method's empirical RMS error over ``n_draws`` noise draws of one truth.

    ``client``: a dask.distributed Client (draws are run as tasks), or None to run serially.
    """
    from studies.cell import CellConfig

    cfg = config or CellConfig()
    cfg_dict = asdict(cfg)
    t0 = time.perf_counter()
    # the bound is evaluated on the layout of draw 0 (layout and truth do not change with draws)
    ref_cell = make_noise_cell(cfg, 0)
    pred = crb_prediction(ref_cell)
    draws = []
    if client is None:
        it = (noise_draw(cfg_dict, k) for k in range(n_draws))
        if progress:
            from tqdm import tqdm
            it = tqdm(it, total=n_draws, desc="noise draws", unit="draw")
        draws = list(it)
    else:
        from distributed import as_completed
        futures = [client.submit(noise_draw, cfg_dict, k, pure=False) for k in range(n_draws)]
        it = as_completed(futures)
        if progress:
            from tqdm import tqdm
            it = tqdm(it, total=n_draws, desc="noise draws", unit="draw")
        for fut in it:
            draws.append(fut.result())
        draws.sort(key=lambda d: d["noise_seed"])
    ok = [d for d in draws if d["ok"]]
    if not ok:
        raise RuntimeError("no noise draw could be calibrated")
    sq = np.array([d["sq_err"] for d in ok])              # (draws, targets)
    floor_sq = np.array([d["floor_sq_err"] for d in ok])
    finite = np.all(np.isfinite(sq), axis=0) & np.all(np.isfinite(floor_sq), axis=0)
    sq, floor_sq = sq[:, finite], floor_sq[:, finite]
    pred_mse = pred["mse_mm2"][finite]
    pred_sight = pred["sighting_mse_mm2"][finite]
    emp_rms = float(np.sqrt(sq.mean()))
    pred_rms = float(np.sqrt(pred_mse.mean()))
    per_draw = np.sqrt(sq.mean(axis=1))
    rng = np.random.default_rng(12345)
    boot = np.array([np.sqrt(sq[rng.integers(0, len(sq), len(sq))].mean())
                     for _ in range(n_boot)]) / pred_rms
    # the calibration part alone: the held-out sighting noise removed from both sides
    emp_cal = float(np.sqrt(max(sq.mean() - floor_sq.mean(), 0.0)))
    pred_cal = float(np.sqrt(max(pred_mse.mean() - pred_sight.mean(), 0.0)))
    return {
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg_dict.items()},
        "n_draws": n_draws, "n_ok": len(ok),
        "failures": [{"noise_seed": d["noise_seed"], "reason": d["reason"]}
                     for d in draws if not d["ok"]],
        "n_heldout": int(finite.sum()),
        "predicted_rms_mm": pred_rms,
        "predicted_sighting_rms_mm": float(np.sqrt(pred_sight.mean())),
        "empirical_rms_mm": emp_rms,
        "empirical_floor_rms_mm": float(np.sqrt(floor_sq.mean())),
        "ratio": emp_rms / pred_rms,
        "ratio_ci95": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))],
        "calibration_part_predicted_rms_mm": pred_cal,
        "calibration_part_empirical_rms_mm": emp_cal,
        "calibration_part_ratio": emp_cal / pred_cal if pred_cal > 0 else math.nan,
        "per_draw_rms_mm": per_draw.tolist(),
        "per_target_predicted_rms_mm": np.sqrt(pred_mse).tolist(),
        "per_target_empirical_rms_mm": np.sqrt(sq.mean(axis=0)).tolist(),
        "heldout_x_mm": ref_cell.validation["target_robot"][finite, 0].tolist(),
        "whitened_ms_at_truth": pred["whitened_ms"],
        "fit_s_mean": float(np.mean([d["fit_s"] for d in ok])),
        "seconds": round(time.perf_counter() - t0, 2),
        "goal_ratio_max": 1.2,
        "goal_met": bool(emp_rms / pred_rms <= 1.2),
    }

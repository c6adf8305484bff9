"""Propagate a calibration's covariance to the error of a grasp (``u95_mm``).

For a sighting, the command is computed with the estimate θ̂: joints q̂ = IK_θ̂(target_θ̂). If
the cell really is θ, the robot reaches FK_θ(q̂) while the point is at target_θ, so the error
is e(θ) = FK_θ(q̂) − target_θ, zero at θ̂. Its covariance is J Σ Jᵀ (J by central differences
of the numpy chain, Σ the Laplace covariance) plus the sighting's own noise pushed through
the back-projection. Directions that do not change the command (gauges) drop out by
construction. ``u95_mm`` is the radius holding 95 % of that 3-D Gaussian.
"""
from __future__ import annotations

import logging

import numpy as np
from calib.calfile import Calibration
from calib.noise import NoiseModel
from calib.params import INDEX, TYPICAL, perturb

log = logging.getLogger(__name__)


def radius95(cov) -> np.ndarray:
    """95 % radius (N,) of zero-mean Gaussians with covariances (N,3,3).

    |e|² is a weighted sum of χ²₁ variables; it is matched in mean and variance by c·χ²_ν
    (Patnaik), accurate to about 1 % at the 95 % point.
    """
    from calib import chi2

    cov = np.asarray(cov, dtype=float)
    finite = np.all(np.isfinite(cov), axis=(1, 2))
    lam = np.zeros(cov.shape[:2])
    if np.any(finite):   # rows that cannot be reached carry NaN: their radius is NaN
        lam[finite] = np.clip(np.linalg.eigvalsh(cov[finite]), 0, None)
    s1, s2 = lam.sum(axis=1), (lam ** 2).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = s2 / s1
        nu = s1 ** 2 / s2
        r = np.sqrt(c * chi2.ppf(0.95, nu))
    return np.where(finite, np.where(s1 > 0, r, 0.0), np.nan)


def error_jacobian(cal: Calibration, rows, targets_of) -> np.ndarray:
    """∂e/∂θ (N,3,n) over the covariance's parameters, central differences."""
    names = cal.covariance["names"]
    t0 = targets_of(cal)
    q0 = cal.robot.ik(t0)
    J = np.zeros((len(t0), 3, len(names)))
    for k, name in enumerate(names):
        h = 1e-3 * TYPICAL[INDEX[name]]
        e = []
        for sign in (1.0, -1.0):
            moved = perturb(cal, [name], [sign * h])
            e.append(moved.robot.fk(q0) - targets_of(moved))
        J[:, :, k] = (e[0] - e[1]) / (2 * h)
    return J


def sighting_covariance(cal: Calibration, rows) -> np.ndarray:
    """Covariance (N,3,3) of the robot-frame target caused by the sighting noise alone."""
    from calib.predict import targets_robot

    noise = NoiseModel.from_dict((cal.extra or {}).get("noise"))
    scale2 = (cal.residuals or {}).get("sigma2_hat")
    if not (isinstance(scale2, (int, float)) and np.isfinite(scale2) and scale2 > 0):
        scale2 = 1.0    # no re-estimate (too few degrees of freedom): the assumed noise
    cov = np.zeros((len(rows.ids), 3, 3))
    px = rows.is_pixel
    for idx, field in ((np.flatnonzero(px), "pixel"), (np.flatnonzero(~px), "camera_xyz")):
        if len(idx) == 0:
            continue
        sub = _subset(rows, idx)
        base = targets_robot(cal, sub)
        measured = getattr(sub, field)
        Jz = np.zeros((len(idx), 3, measured.shape[1]))
        for j in range(measured.shape[1]):     # the chain's derivative wrt each measured value
            moved = _subset(rows, idx)
            setattr(moved, field, measured.copy())
            getattr(moved, field)[:, j] += 1e-3
            Jz[:, :, j] = (targets_robot(cal, moved) - base) / 1e-3
        if field == "pixel":
            cz = np.repeat((noise.pixel_px ** 2 * np.eye(2))[None], len(idx), axis=0)
        else:
            cz = noise.camera_xyz_covariance(measured)
        cov[idx] = scale2 * np.einsum("nij,njk,nlk->nil", Jz, cz, Jz)
    return cov


def _subset(rows, idx):
    from calib.predict import SightingRows
    return SightingRows([rows.ids[i] for i in idx], rows.encoder_seen[idx], rows.encoder_now[idx],
                        rows.height_mm[idx], rows.pixel[idx], rows.camera_xyz[idx])


def grasp_error_covariance(cal: Calibration, rows) -> np.ndarray:
    """Covariance (N,3,3) of the physical grasp error for each sighting row (mm²)."""
    from calib.predict import targets_robot

    from calib.intrinsic_uncertainty import intrinsic_covariance

    Sigma = np.asarray(cal.covariance["matrix"], dtype=float)
    J = error_jacobian(cal, rows, lambda c: targets_robot(c, rows))
    return (np.einsum("nik,kl,njl->nij", J, Sigma, J) + sighting_covariance(cal, rows)
            + intrinsic_covariance(cal, rows))


def target_u95_mm(cal: Calibration, rows) -> np.ndarray:
    """95 % radius (mm) of the grasp error for each row of held-out sightings."""
    return radius95(grasp_error_covariance(cal, rows))

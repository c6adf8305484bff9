"""Joint least-squares calibration: belt, camera, encoder scale and Delta geometry together.

The pipeline is visible in :func:`solve_joint`::

    problem = JointProblem.from_session(session)      # observations, initial guesses (paper-lsq)
    result = problem.optimize()                        # see below
    result.calibration                                 # sortcal-calibration/1 with covariance

``optimize``: robust (Huber) solve from the data-only start → flag outliers → plain
least-squares refit without them → re-estimate each observation kind's noise from its
residuals and redundancy (variance components) and refit → test every observation again
against the refined noise (repeat while the flags change) → Laplace covariance,
identifiability, per-observation report.

Unknowns: ``belt_to_robot`` (3 rotations + plane offset: the in-plane origin is fixed by the
SPEC §1 convention), ``camera_to_belt`` (6), the encoder scale, the Delta's per-leg effective
radius, upper arm, forearm, azimuth and joint zero (the gauge: leg 1's azimuth defines robot x,
the tool offset cannot be told from a belt shift), and each target's belt (x, y) at its first
observation (nuisance, eliminated in the solver). Each target's z is its known height.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.stats import chi2

from calib import lsq
from calib.calfile import Calibration
from calib.errors import InputError
from calib.noise import NoiseModel
from calib.params import (DELTA, GAUGE_FIXED, INDEX, N_GLOBAL, NAMES, Priors, delta_vector,
                          exp_so3, geometry_from_vector)
from calib.session import Session
from kinematics.belt import encoder_delta

OUTLIER_QUANTILE = 0.999
OUTLIER_ROUNDS = 3
# variance components: re-estimate each kind's noise from its residuals (a few rounds)
VCE_ROUNDS = 4
VCE_TOLERANCE = 0.02
VCE_MIN_REDUNDANCY = 10.0


@dataclass
class State:
    """Current estimate: belt rotation and plane offset, camera pose, scale, Delta, targets."""

    R_b: np.ndarray
    d: float
    R_c: np.ndarray
    t_c: np.ndarray
    f: float
    delta: np.ndarray      # (18,) calib.params.delta_vector layout
    targets: np.ndarray    # (T,2) belt x, y at each target's reference reading

    def base(self, camera) -> np.ndarray:
        K = camera.K if camera is not None else np.eye(3)
        dist = camera.dist if camera is not None else np.zeros(5)
        return np.concatenate([self.R_b.ravel(order="F"), [self.d], self.R_c.ravel(order="F"),
                               self.t_c, [self.f], self.delta,
                               [K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]], dist])


@dataclass
class ObservationBlocks:
    """The session's observations as model inputs, one array set per kind."""

    kind: str
    obs_index: np.ndarray    # (N,) index in the session
    target: np.ndarray       # (N,)
    data: np.ndarray         # (N, model.DATA_SIZE[kind])
    whiten: object           # square-root information: a scalar, or (N, m, m) matrices


@dataclass
class JointResult:
    calibration: Calibration
    names: list
    covariance: np.ndarray
    sigma2_hat: float
    dof: int
    residuals: dict
    identifiability: dict
    solve_info: dict
    state: State = field(repr=False, default=None)


class JointProblem:
    """Observations and initial guesses of one joint calibration (industrial_calibration style)."""

    def __init__(self, session: Session, initial: Calibration, with_delta: bool = True,
                 noise: NoiseModel = NoiseModel(), priors: Priors = Priors(), loss: str = "huber",
                 exclude=(), screen=None):
        self.session, self.with_delta, self.noise, self.priors = session, with_delta, noise, priors
        self.loss = lsq.Loss(loss)
        self.camera = session.camera
        self.blocks, self.target_ref = self._blocks()
        has_sightings = len(session.sightings) > 0
        solved = [n for n in NAMES if not (
            n in GAUGE_FIXED or (n.startswith("camera.") and not has_sightings)
            or (not with_delta and n in DELTA))]
        self.solved = solved
        self.solved_idx = np.array([INDEX[n] for n in solved])
        self.nominal_delta = delta_vector(session.nominal)
        sig = priors.sigma()
        self.prior_names = [n for n in solved if n in sig]
        self.prior_sigma = np.array([sig[n] for n in self.prior_names])
        obs_order = np.concatenate([b.obs_index for b in self.blocks])
        self.keep = ~np.isin(obs_order, np.asarray(list(exclude), dtype=int))
        self.screen = screen
        self.initial_state = self._initial_state(initial)

    @classmethod
    def from_session(cls, session: Session, **options) -> "JointProblem":
        from calib.paper import calibrate_paper
        from calib.screen import screen_encoder, without
        screen = screen_encoder(session)
        start = without(session, screen.flagged) if screen.flagged else session
        return cls(session, calibrate_paper(start, "paper-lsq"), exclude=screen.flagged,
                   screen=screen, **options)

    # --- observations ------------------------------------------------------------------
    def _counts(self, encoder, target):
        s = self.session
        return encoder_delta(encoder, self.target_ref[target], s.encoder_bits,
                             s.encoder_signed).astype(float)

    def _blocks(self):
        s, nz = self.session, self.noise
        T = len(s.target_ids)
        ref = np.zeros(T, dtype=np.int64)
        first = np.full(T, np.iinfo(np.int64).max)
        for tgt, enc, idx in ((s.touches.target, s.touches.encoder, s.touches.obs_index),
                              (s.sightings.target, s.sightings.encoder, s.sightings.obs_index)):
            for k, e, i in zip(tgt, enc, idx, strict=False):
                if i < first[k]:
                    first[k], ref[k] = i, e
        self.target_ref = ref
        blocks = []
        t = s.touches
        if len(t):
            data = np.column_stack([np.radians(t.joints_deg), self._counts(t.encoder, t.target),
                                    t.height_mm])
            W = 1.0 / nz.touch_mm
            blocks.append(ObservationBlocks("touch", t.obs_index, t.target, data, W))
        sg = s.sightings
        px = sg.is_pixel
        if np.any(px):
            data = np.column_stack([sg.pixel[px], self._counts(sg.encoder[px], sg.target[px]),
                                    sg.height_mm[px]])
            W = 1.0 / nz.pixel_px
            blocks.append(ObservationBlocks("pixel", sg.obs_index[px], sg.target[px], data, W))
        if np.any(~px):
            xyz = sg.camera_xyz[~px]
            data = np.column_stack([xyz, self._counts(sg.encoder[~px], sg.target[~px]),
                                    sg.height_mm[~px]])
            W = nz.camera_xyz_sqrt_information(xyz)
            blocks.append(ObservationBlocks("camera_xyz", sg.obs_index[~px], sg.target[~px],
                                            data, W))
        return blocks, ref

    @property
    def n_blocks(self) -> int:
        return sum(len(b.obs_index) for b in self.blocks)

    # --- initial guess -----------------------------------------------------------------
    def _initial_state(self, cal: Calibration) -> State:
        s = self.session
        H = cal.belt_to_robot
        R_b, d = H[:3, :3].copy(), float(H[:3, 3] @ H[:3, 2])
        if cal.camera_to_belt is not None:
            from kinematics.se3 import orthonormalize
            R_c, t_c = orthonormalize(cal.camera_to_belt[:3, :3]), cal.camera_to_belt[:3, 3].copy()
        else:
            R_c, t_c = np.diag([1.0, -1.0, -1.0]), np.zeros(3)
        f = cal.encoder_scale_mm_per_count
        T = len(s.target_ids)
        sums, n = np.zeros((T, 2)), np.zeros(T)
        t = s.touches
        kept = set(np.concatenate([b.obs_index for b in self.blocks])[self.keep].tolist())
        if len(t):
            p_belt = (t.tcp_mm - H[:3, 3]) @ H[:3, :3]
            p_belt[:, 0] -= f * self._counts(t.encoder, t.target)
            use = np.isin(t.obs_index, list(kept))
            np.add.at(sums, t.target[use], p_belt[use, :2])
            np.add.at(n, t.target[use], 1)
        sg = s.sightings
        alone = (np.flatnonzero((n[sg.target] == 0) & np.isin(sg.obs_index, list(kept)))
                 if len(sg) else [])
        if len(alone) and cal.camera_to_belt is not None:
            k = sg.target[alone]
            px = sg.is_pixel[alone]
            p = np.zeros((len(alone), 3))
            if np.any(px):
                p[px] = cal.sightings_to_belt(sg.height_mm[alone][px], pixels=sg.pixel[alone][px])
            if np.any(~px):
                p[~px] = cal.sightings_to_belt(sg.height_mm[alone][~px],
                                               camera_xyz=sg.camera_xyz[alone][~px])
            p[:, 0] -= f * self._counts(sg.encoder[alone], k)
            np.add.at(sums, k, p[:, :2])
            np.add.at(n, k, 1)
        targets = sums / np.maximum(n, 1)[:, None]
        return State(R_b, d, R_c, t_c, f, delta_vector(s.nominal), targets)

    # --- linearisation and update ------------------------------------------------------
    def linearize(self, state: State, columns=None) -> lsq.Linearization:
        from calib import model

        cols = self.solved_idx if columns is None else columns
        base = state.base(self.camera)
        r_all, Jg_all, Jt_all, tgt_all, blk_all = [], [], [], [], []
        dof = []
        offset = 0
        for b in self.blocks:
            r, Jg, Jt = model.evaluate(b.kind, base, state.targets[b.target], b.data)
            r, Jg, Jt = _whiten(b.whiten, r, Jg[:, :, cols], Jt)
            n, m = r.shape
            block_ids = offset + np.arange(n)
            keep = self.keep[block_ids]
            rows_block = np.repeat(block_ids, m)
            rows_keep = np.repeat(keep, m)
            r_all.append(r.reshape(-1)[rows_keep])
            Jg_all.append(Jg.reshape(n * m, -1)[rows_keep])
            Jt_all.append(Jt.reshape(n * m, 2)[rows_keep])
            tgt_all.append(np.repeat(b.target, m)[rows_keep])
            blk_all.append(rows_block[rows_keep])
            dof.extend([m] * n)
            offset += n
        prior_r, prior_J = self._priors(state, cols)
        return lsq.Linearization(np.concatenate(r_all), np.vstack(Jg_all), np.vstack(Jt_all),
                                 np.concatenate(tgt_all), np.concatenate(blk_all),
                                 np.array(dof), prior_r, prior_J)

    def _priors(self, state: State, cols):
        """Whitened Gaussian priors (manufacturing tolerances) on the solved Delta entries."""
        sig = self.priors.sigma()
        rows = [(j, NAMES[i]) for j, i in enumerate(cols)
                if NAMES[i] in sig and NAMES[i] in self.solved]
        r = np.zeros(len(rows))
        J = np.zeros((len(rows), len(cols)))
        for k, (j, name) in enumerate(rows):
            di = INDEX[name] - INDEX[DELTA[0]]
            r[k] = (state.delta[di] - self.nominal_delta[di]) / sig[name]
            J[k, j] = 1.0 / sig[name]
        return r, J

    def retract(self, state: State, dg: np.ndarray, dt: np.ndarray) -> State:
        g = np.zeros(N_GLOBAL)
        g[self.solved_idx] = dg
        return State(R_b=state.R_b @ exp_so3(g[0:3]), d=state.d + g[3],
                     R_c=state.R_c @ exp_so3(g[4:7]), t_c=state.t_c + g[7:10],
                     f=state.f * (1 + g[10]), delta=state.delta + g[11:29],
                     targets=state.targets + dt)

    # --- the pipeline ------------------------------------------------------------------
    def optimize(self) -> JointResult:
        t0 = time.perf_counter()
        T = len(self.session.target_ids)
        state, lin, _, info1 = lsq.solve(self.linearize, self.retract, self.initial_state,
                                               T, self.loss)
        outliers = self._flag_outliers(lin) | ~self.keep
        assumed = self.noise
        for _ in range(OUTLIER_ROUNDS):
            # refit without the flagged observations, re-estimate each kind's noise, then
            # test every observation again against the refined noise
            self.keep = ~outliers
            state, lin, _, info2 = lsq.solve(self.linearize, self.retract, state, T,
                                             lsq.Loss("linear"))
            for _ in range(VCE_ROUNDS):
                factors = self._variance_factors(lin)
                if all(abs(f - 1) < VCE_TOLERANCE for f in factors.values()):
                    break
                self._rescale_noise(factors)
                state, lin, _, info2 = lsq.solve(self.linearize, self.retract, state, T,
                                                 lsq.Loss("linear"))
            s2, dof = self._block_sq_norms_all(state)
            retested = s2 > chi2.ppf(OUTLIER_QUANTILE, dof)
            if np.array_equal(retested, outliers):
                break
            outliers = retested
        outliers = ~self.keep     # the observations the final fit excluded
        cov, sigma2, dof, _ = lsq.laplace_covariance(lin, T)
        elapsed = time.perf_counter() - t0
        from calib.identifiability import analyse
        ident = analyse(self, state)
        residuals = self._residual_report(state, outliers)
        residuals["noise_assumed"] = assumed.to_dict()
        residuals["noise_estimated"] = self.noise.to_dict()
        if self.screen is not None and self.screen.flagged:
            residuals["encoder_screen"] = [{"observation": o, "reason": self.screen.reasons[o],
                                            "excluded": bool(o in residuals["outlier_index"])}
                                           for o in self.screen.flagged]
        residuals.pop("outlier_index")
        solve_info = {"robust_loss": self.loss.kind, "iterations_robust": info1.iterations,
                      "iterations_refit": info2.iterations, "converged": info2.converged,
                      "status": info2.status, "message": info2.message, "seconds": round(elapsed, 4),
                      "cost": info2.cost}
        cal = self._calibration(state, cov, sigma2, dof, residuals, ident, solve_info)
        return JointResult(cal, list(self.solved), cov, sigma2, dof, residuals, ident,
                           solve_info, state)

    def _variance_factors(self, lin: lsq.Linearization) -> dict:
        """σ̂²/σ² per observation kind: residual sum of squares over the kind's redundancy
        (variance-component estimation). Kinds with little redundancy keep their noise."""
        h = lsq.leverages(lin, len(self.session.target_ids))
        kinds = np.concatenate([[b.kind] * len(b.obs_index) for b in self.blocks])[lin.block]
        out = {}
        for kind in np.unique(kinds):
            rows = kinds == kind
            redundancy = float(np.sum(1 - h[rows]))
            if redundancy >= VCE_MIN_REDUNDANCY:
                out[str(kind)] = float(np.sum(lin.r[rows] ** 2) / redundancy)
        return out

    def _rescale_noise(self, factors: dict) -> None:
        """Scale each kind's assumed σ by √factor and rebuild the whitened blocks."""
        from dataclasses import replace
        nz, k = self.noise, {kind: np.sqrt(f) for kind, f in factors.items()}
        self.noise = replace(nz, touch_mm=nz.touch_mm * k.get("touch", 1.0),
                             pixel_px=nz.pixel_px * k.get("pixel", 1.0),
                             xyz_lateral_mm=nz.xyz_lateral_mm * k.get("camera_xyz", 1.0),
                             xyz_depth_mm=nz.xyz_depth_mm * k.get("camera_xyz", 1.0))
        self.blocks, _ = self._blocks()

    def _block_sq_norms_all(self, state: State):
        """Squared whitened norm and dof of every observation, flagged ones included."""
        from calib import model
        base = state.base(self.camera)
        s2, dof = [], []
        for b in self.blocks:
            r, _, _ = model.evaluate(b.kind, base, state.targets[b.target], b.data)
            w = _whiten(b.whiten, r)
            s2.append(np.sum(w ** 2, axis=1))
            dof.append(np.full(len(r), r.shape[1]))
        return np.concatenate(s2), np.concatenate(dof)

    def _flag_outliers(self, lin: lsq.Linearization) -> np.ndarray:
        """Observations whose whitened norm is beyond the 99.9 % χ² point, with the noise scale
        estimated robustly (median) and never taken below the assumed noise."""
        s2 = lin.block_sq_norms()
        dof = lin.block_dof
        scale2 = float(np.median(s2 / chi2.ppf(0.5, dof)))
        return s2 > chi2.ppf(OUTLIER_QUANTILE, dof) * max(scale2, 1.0)

    def _residual_report(self, state: State, outliers: np.ndarray) -> dict:
        from calib import model
        base = state.base(self.camera)
        per_obs, by_kind = [], {}
        offset = 0
        for b in self.blocks:
            r, _, _ = model.evaluate(b.kind, base, state.targets[b.target], b.data)
            w = np.linalg.norm(_whiten(b.whiten, r), axis=1)
            flag = outliers[offset:offset + len(r)]
            by_kind[b.kind] = r[~flag]
            for k in range(len(r)):
                per_obs.append({"observation": int(b.obs_index[k]), "type": b.kind,
                                "target": self.session.target_ids[b.target[k]],
                                "residual": [round(float(v), 5) for v in r[k]],
                                "whitened_norm": round(float(w[k]), 4),
                                "outlier": bool(flag[k])})
            offset += len(r)
        per_obs.sort(key=lambda o: o["observation"])

        def rms(kind):
            v = by_kind.get(kind)
            return None if v is None or len(v) == 0 else float(np.sqrt(np.mean(np.sum(v ** 2, 1))))

        return {"touch_rms_mm": rms("touch"), "pixel_rms_px": rms("pixel"),
                "camera_xyz_rms_mm": rms("camera_xyz"),
                "outliers": [o for o in per_obs if o["outlier"]],
                "outlier_index": {o["observation"] for o in per_obs if o["outlier"]},
                "per_observation": per_obs}

    def _calibration(self, state, cov, sigma2, dof, residuals, ident, solve_info) -> Calibration:
        s = self.session
        H = np.eye(4)
        H[:3, :3], H[:3, 3] = state.R_b, state.d * state.R_b[:, 2]
        C = None
        if len(s.sightings):
            C = np.eye(4)
            C[:3, :3], C[:3, 3] = state.R_c, state.t_c
        calibrated = geometry_from_vector(state.delta, s.nominal) if self.with_delta else None
        residuals = dict(residuals, sigma2_hat=sigma2, dof=dof)
        return Calibration(
            method="joint" if self.with_delta else "joint-rigid", belt_to_robot=H,
            encoder_scale_mm_per_count=state.f, nominal=s.nominal, encoder_bits=s.encoder_bits,
            encoder_signed=s.encoder_signed, calibrated=calibrated, camera_to_belt=C,
            camera=s.camera, covariance={"names": list(self.solved), "matrix": cov},
            residuals=residuals, provenance={"session_sha256": s.sha256},
            extra={"noise": self.noise.to_dict(), "priors": asdict(self.priors),
                   "identifiability": ident,
                   "solver": solve_info,
                   "covariance_convention": "local perturbations at the stored estimate, mm "
                   "and rad (see calib.params): belt R·Exp(w) and plane offset; camera R·Exp(w) "
                   "and translation in the belt frame; encoder f·(1+s); Delta additive"})


def _whiten(W, r, *jacobians):
    """Apply square-root information: a scalar (isotropic noise) or (N,m,m) matrices."""
    if np.isscalar(W):
        out = [r * W] + [J * W for J in jacobians]
    else:
        out = [np.matmul(W, r[:, :, None])[:, :, 0]] + [np.matmul(W, J) for J in jacobians]
    return out[0] if not jacobians else tuple(out)


def calibrate_joint(session: Session, with_delta: bool = True, loss: str = "huber",
                    noise: NoiseModel | None = None, priors: Priors | None = None) -> Calibration:
    """Calibrate a session with the joint method; returns the calibration (with covariance)."""
    return solve_joint(session, with_delta, loss, noise, priors).calibration


def solve_joint(session: Session, with_delta: bool = True, loss: str = "huber",
                noise: NoiseModel | None = None, priors: Priors | None = None) -> JointResult:
    if len(session.touches) == 0:
        raise InputError("the joint calibration needs touches", source=session.source,
                         field="observations")
    problem = JointProblem.from_session(session, with_delta=with_delta, loss=loss,
                                        noise=noise or NoiseModel(), priors=priors or Priors())
    return problem.optimize()

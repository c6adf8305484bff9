"""Joint least-squares calibration: belt, camera, encoder scale and Delta geometry together.

The pipeline is visible in :func:`solve_joint`::

    problem = JointProblem.from_session(session)      # observations, priors, start (paper-lsq)
    result = problem.optimize()                        # see below; the problem is not changed
    result.status, result.message                      # how the solver ended (calib.lsq.MESSAGES)
    result.calibration                                 # sortcal-calibration/1 with covariance

The start does not trust every encoder reading: :mod:`calib.screen` finds gross ones first,
and they start excluded. ``optimize``: robust (Huber) solve from the data-only start → flag
outliers (each kind against its own robust scale) → plain least-squares refit without them →
re-estimate each observation kind's noise from its residuals and redundancy (variance
components; copies counted once, one that falls below a quarter of the assumed σ not
believed; a kind with little redundancy never below the assumed σ, and above it only when its
residuals show it) and refit → test every
observation again against the refined noise (repeat while the flags change) → Laplace
covariance, identifiability, per-observation report.

Unknowns: ``belt_to_robot`` (3 rotations + plane offset: the in-plane origin is fixed by the
docs/spec.md §1 convention), ``camera_to_belt`` (6), the encoder scale, the Delta's per-leg effective
radius, upper arm, forearm, azimuth and joint zero (the gauge: leg 1's azimuth defines robot x,
the tool offset cannot be told from a belt shift), and each target's belt (x, y) at its first
observation (nuisance, eliminated in the solver). Each target's z is its known height.
"""
from __future__ import annotations

import copy
import logging
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from calib import lsq
from calib.calfile import Calibration
from calib.errors import InputError
from calib.noise import NoiseModel
from calib.params import DELTA, GAUGE_FIXED, INDEX, N_GLOBAL, NAMES, Priors, State, delta_vector
from calib.session import Session
from kinematics.belt import encoder_delta

__all__ = ["JointProblem", "JointResult", "NoiseModel", "State", "calibrate_joint",
           "solve_joint"]

log = logging.getLogger(__name__)

OUTLIER_QUANTILE = 0.999
OUTLIER_ROUNDS = 3
OWN_SCALE_MIN = 8      # kept observations of a kind before its own robust scale is used
# variance components: re-estimate each kind's noise from its residuals (rounds: a camera's σ
# rising from the assumed 0.3 px to its 1–2 px takes 6–12; the default cell 1–2)
VCE_ROUNDS = 12
VCE_TOLERANCE = 0.02
# a kind with less redundancy than this ("scarce") never falls below its assumed σ, and rises
# above it only when its residuals exceed the VCE_RISE_QUANTILE point of χ² on its
# redundancy: one pixel sighting per target leaves the pixels 2–5 rows of redundancy at the
# assumed 0.3 px, too few to lower a σ on, yet 1–2 px sightings show (their redundancy grows
# as their σ does); held at 0.3 px they had left u95 covering 34–57 % of the held-out errors.
# The quantile keeps chance rises off the default cell (coverage 0.959 → 0.961, 50 seeds).
# Not 10: a camera 2 m above the belt gives its pixels 10–20 rows of redundancy, and the σ
# re-estimated on them fell as low as 0.19 px against the true 0.3 (u95 covering 62 %)
VCE_MIN_REDUNDANCY = 30.0
VCE_RISE_QUANTILE = 0.8
# a kind whose re-estimate falls below this share of its assumed σ is not believed and keeps
# the assumed σ: residuals that vanish (near-duplicated observations, as many unknowns as
# data) must not collapse the covariance and u95 with them. Not higher: a 0.1 mm pendant
# (the fit assumes 0.25) was held at 0.125 mm by a floor at half, the camera's σ then fell
# with it and u95 covered 84 % (30 cells); now 0.964
VCE_FLOOR = 0.25
DUPLICATE_RTOL = 1e-6     # observations equal to this (relative, +1) are copies of one
LINEAR = lsq.Loss("linear")


@dataclass(frozen=True)
class ObservationBlocks:
    """The session's observations as model inputs, one array set per kind."""

    kind: str
    obs_index: np.ndarray    # (N,) index in the session
    target: np.ndarray       # (N,)
    data: np.ndarray         # (N, model.DATA_SIZE[kind])
    whiten: object           # square-root information: a scalar, or (N, m, m) matrices
    multiplicity: np.ndarray  # (N,) copies of the same observation (_multiplicity), ≥ 1


@dataclass
class Fit:
    """What one :meth:`JointProblem.optimize` call changes as it goes (the problem does not):
    the noise re-estimate, the blocks whitened with it, the kept observations, the estimate."""

    noise: NoiseModel
    blocks: list
    keep: np.ndarray
    state: State
    lin: lsq.Linearization | None = None
    info: lsq.SolveInfo | None = None
    unbelieved: set = field(default_factory=set)   # kinds held at the assumed σ (VCE_FLOOR)


@dataclass
class JointResult:
    """The outcome of :meth:`JointProblem.optimize`: the calibration, how the solver ended
    (``status``/``message``, :data:`calib.lsq.MESSAGES`), and the final fit's workspace."""

    calibration: Calibration
    names: list
    covariance: np.ndarray
    sigma2_hat: float
    dof: int
    residuals: dict
    identifiability: dict
    solve_info: dict
    state: State = field(repr=False, default=None)
    fit: Fit | None = field(repr=False, default=None)
    problem: "JointProblem | None" = field(repr=False, default=None)
    S_data: np.ndarray | None = field(repr=False, default=None)   # lsq.laplace_covariance's

    @property
    def status(self) -> int:
        return int(self.solve_info["status"])

    @property
    def message(self) -> str:
        return self.solve_info["message"]

    @property
    def success(self) -> bool:
        return self.status > 0


def _screen_problem(session: Session, screen) -> list:
    """The encoder screen's flags as a problem of the start when they are more than a few
    (the share the verdict refuses, :data:`calib.verdict.MAX_EXCLUDED_SHARE`)."""
    from calib.verdict import MAX_EXCLUDED_ANY, MAX_EXCLUDED_SHARE
    n, k = session.n_observations, len(screen.flagged)
    if k <= max(MAX_EXCLUDED_ANY, MAX_EXCLUDED_SHARE * n):
        return []
    return [f"the encoder screen found {k} of {n} readings that disagree with the other "
            "observations of their target, before any fit"]


class JointProblem:
    """Observations, priors and start of one joint calibration; not changed after it is built.

    ``exclude``: observations (session indices) left out from the start — the encoder
    screen's flags, or the outliers of a stored fit; :meth:`optimize` tests them again with
    every other observation. ``keep`` is the resulting mask over the blocks' observations.
    """

    def __init__(self, session: Session, initial: Calibration, with_delta: bool = True,
                 noise: NoiseModel | None = None, priors: Priors | None = None,
                 loss: str = "huber", exclude=(), screen=None):
        self.session, self.with_delta = session, with_delta
        self.noise, self.priors = noise or NoiseModel(), priors or Priors()
        self.loss = lsq.Loss(loss)
        self.camera = session.camera
        self.target_ref = self._target_refs(set(int(o) for o in exclude))
        self.blocks = self.blocks_for(self.noise)
        has_sightings = len(session.sightings) > 0
        self.solved = [n for n in NAMES if not (
            n in GAUGE_FIXED or (n.startswith("camera.") and not has_sightings)
            or (not with_delta and n in DELTA))]
        self.solved_idx = np.array([INDEX[n] for n in self.solved])
        self.nominal_delta = delta_vector(session.nominal)
        sig = self.priors.sigma()
        self.prior_names = [n for n in self.solved if n in sig]
        self.prior_sigma = np.array([sig[n] for n in self.prior_names])
        self.obs_order = np.concatenate([b.obs_index for b in self.blocks])
        keep = ~np.isin(self.obs_order, np.asarray(list(exclude), dtype=int))
        keep.setflags(write=False)
        self.keep = keep
        self.screen = screen
        self.start_problems = []      # what makes the start impossible (from_session's)
        self.initial_state = self._initial_state(initial)

    @classmethod
    def from_session(cls, session: Session, **options) -> "JointProblem":
        """The problem with the paper-lsq start, computed without the readings the encoder
        screen (:mod:`calib.screen`) does not trust."""
        from calib.paper import calibrate_paper
        from calib.screen import screen_encoder, without
        from calib.verdict import inconsistency_problems
        screen = screen_encoder(session)
        start = without(session, screen.flagged) if screen.flagged else session
        initial = calibrate_paper(start, "paper-lsq")
        problem = cls(session, initial, exclude=screen.flagged, screen=screen, **options)
        # the start's own problems; else the screen's flags, if too many (a symptom of either)
        problem.start_problems = (inconsistency_problems(initial)
                                  or _screen_problem(session, screen))
        return problem

    @property
    def n_targets(self) -> int:
        return len(self.session.target_ids)

    # --- observations ------------------------------------------------------------------
    def _counts(self, encoder, target):
        s = self.session
        return encoder_delta(encoder, self.target_ref[target], s.encoder_bits,
                             s.encoder_signed).astype(float)

    def _target_refs(self, exclude: set) -> np.ndarray:
        """Each target's reference reading (T,) int64: its first observation's, the excluded
        ones (a corrupted reading) passed over while the target has others."""
        s = self.session
        ref = np.zeros(len(s.target_ids), dtype=np.int64)
        first = np.full((len(s.target_ids), 2), np.iinfo(np.int64).max)   # (excluded, index)
        for tgt, enc, idx in ((s.touches.target, s.touches.encoder, s.touches.obs_index),
                              (s.sightings.target, s.sightings.encoder, s.sightings.obs_index)):
            for k, e, i in zip(tgt, enc, idx, strict=False):
                rank = (int(i) in exclude, int(i))
                if rank < tuple(first[k]):
                    first[k], ref[k] = rank, e
        return ref

    def blocks_for(self, nz: NoiseModel) -> list:
        """The observations per kind, whitened with the noise model ``nz``. Copies of one
        observation (:func:`_multiplicity`) are counted once: each of k copies weighs 1/k."""
        s = self.session
        blocks = []
        t = s.touches
        if len(t):
            data = np.column_stack([np.radians(t.joints_deg), self._counts(t.encoder, t.target),
                                    t.height_mm])
            blocks.append(_block("touch", t.obs_index, t.target, data, 1.0 / nz.touch_mm))
        sg = s.sightings
        px = sg.is_pixel
        if np.any(px):
            data = np.column_stack([sg.pixel[px], self._counts(sg.encoder[px], sg.target[px]),
                                    sg.height_mm[px]])
            blocks.append(_block("pixel", sg.obs_index[px], sg.target[px], data,
                                 1.0 / nz.pixel_px))
        if np.any(~px):
            xyz = sg.camera_xyz[~px]
            data = np.column_stack([xyz, self._counts(sg.encoder[~px], sg.target[~px]),
                                    sg.height_mm[~px]])
            blocks.append(_block("camera_xyz", sg.obs_index[~px], sg.target[~px], data,
                                 nz.camera_xyz_sqrt_information(xyz)))
        return blocks

    def redundant_rows(self, keep=None) -> int:
        """Residual rows that copies add without adding information (kept ones)."""
        keep = self.keep if keep is None else keep
        extra = np.concatenate([(1 - 1 / b.multiplicity) * _ROWS[b.kind] for b in self.blocks])
        return int(round(float(np.sum(extra[keep]))))

    # --- initial guess -----------------------------------------------------------------
    def _initial_state(self, cal: Calibration) -> State:
        s = self.session
        state = State.from_calibration(cal)
        H, f = cal.belt_to_robot, state.f
        T = len(s.target_ids)
        sums, n = np.zeros((T, 2)), np.zeros(T)
        kept = self.obs_order[self.keep]
        t = s.touches
        if len(t):
            p_belt = (t.tcp_mm - H[:3, 3]) @ H[:3, :3]
            p_belt[:, 0] -= f * self._counts(t.encoder, t.target)
            use = np.isin(t.obs_index, kept)
            np.add.at(sums, t.target[use], p_belt[use, :2])
            np.add.at(n, t.target[use], 1)
        sg = s.sightings
        alone = (np.flatnonzero((n[sg.target] == 0) & np.isin(sg.obs_index, kept))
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
        return replace(state, delta=delta_vector(s.nominal),
                       targets=sums / np.maximum(n, 1)[:, None])

    # --- linearisation and update ------------------------------------------------------
    def linearize(self, state: State, columns=None, blocks=None, keep=None) -> lsq.Linearization:
        """Whitened residuals and Jacobians of the kept observations at ``state``; ``blocks``
        and ``keep`` default to the problem's (assumed noise, its exclusions)."""
        from calib import model

        cols = self.solved_idx if columns is None else columns
        blocks = self.blocks if blocks is None else blocks
        keep_all = self.keep if keep is None else keep
        base = state.base(self.camera)
        r_all, Jg_all, Jt_all, tgt_all, blk_all = [], [], [], [], []
        dof = []
        offset = 0
        for b in blocks:
            r, Jg, Jt = model.evaluate(b.kind, base, state.targets[b.target], b.data)
            r, Jg, Jt = _whiten(b.whiten, r, Jg[:, :, cols], Jt)
            n, m = r.shape
            block_ids = offset + np.arange(n)
            rows_block = np.repeat(block_ids, m)
            rows_keep = np.repeat(keep_all[block_ids], m)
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
        return state.retract(g, dt)

    # --- the pipeline ------------------------------------------------------------------
    def optimize(self, **lm) -> JointResult:
        """The pipeline of the module docstring; ``lm``: keyword arguments of
        :func:`calib.lsq.solve` (its Levenberg–Marquardt constants). Calling it twice gives
        the same result: everything it changes lives in a :class:`Fit`."""
        t0 = time.perf_counter()
        fit = Fit(self.noise, self.blocks, self.keep.copy(), self.initial_state)
        robust = self._solve(fit, self.loss, lm)
        outliers = self._flag_outliers(fit.lin, fit.keep) | ~self.keep
        for _ in range(OUTLIER_ROUNDS):
            # refit without the flagged observations, re-estimate each kind's noise, then
            # test every observation again against the refined noise
            fit.keep = ~outliers
            self._solve(fit, LINEAR, lm)
            self._estimate_noise(fit, lm)
            retested = self._retest(fit)
            if np.array_equal(retested, outliers):
                break
            outliers = retested
        return self._result(fit, robust, time.perf_counter() - t0)

    def as_fitted(self, fit: Fit) -> "JointProblem":
        """This problem as the final fit of :meth:`optimize` solved it: the fit's noise
        re-estimate and the blocks whitened with it, its kept observations, no robust loss —
        what :func:`calib.uncertainty.context.build_context` rebuilds from the stored
        calibration, without building it again (a shallow copy; this problem is unchanged)."""
        fitted = copy.copy(self)
        fitted.noise, fitted.blocks, fitted.keep = fit.noise, fit.blocks, fit.keep.copy()
        fitted.loss = LINEAR
        return fitted

    def _solve(self, fit: Fit, loss: lsq.Loss, lm: dict) -> lsq.SolveInfo:
        fit.state, fit.lin, _, fit.info = lsq.solve(
            lambda st: self.linearize(st, blocks=fit.blocks, keep=fit.keep), self.retract,
            fit.state, self.n_targets, loss, **lm)
        return fit.info

    def _estimate_noise(self, fit: Fit, lm: dict) -> None:
        for _ in range(VCE_ROUNDS):
            noise, fit.unbelieved = self._rescaled(fit.noise, *self._variance_factors(fit))
            old, new = fit.noise.to_dict(), noise.to_dict()
            if all(abs(new[k] / old[k] - 1) < VCE_TOLERANCE / 2 for k in old):
                break
            fit.noise = noise
            fit.blocks = self.blocks_for(fit.noise)
            self._solve(fit, LINEAR, lm)

    def _retest(self, fit: Fit) -> np.ndarray:
        from calib import chi2            # not scipy.stats: 0.7–1.9 s to import

        s2, dof = self._block_sq_norms_all(fit.state, fit.blocks)
        return s2 > chi2.ppf(OUTLIER_QUANTILE, dof)

    def _result(self, fit: Fit, robust: lsq.SolveInfo, elapsed: float) -> JointResult:
        from calib.identifiability import analyse

        final = fit.info
        outliers = ~fit.keep     # the observations the final fit excluded
        cov, sigma2, dof, S_data = lsq.laplace_covariance(
            fit.lin, self.n_targets, redundant_rows=self.redundant_rows(fit.keep))
        ident = analyse(self, fit.state, blocks=fit.blocks, keep=fit.keep)
        residuals = self._residual_report(fit.state, outliers, fit.blocks)
        residuals["noise_assumed"] = self.noise.to_dict()
        residuals["noise_estimated"] = fit.noise.to_dict()
        floored = [name for kind in sorted(fit.unbelieved) for name in _SIGMA_NAMES[kind]]
        if floored:
            residuals["noise_floor"] = floored
            log.info("noise re-estimate of %s below %g of the assumed value: the residuals are "
                     "too small to be believed (duplicated observations?); the assumed noise "
                     "is kept", ", ".join(floored), VCE_FLOOR)
        flagged = {o["observation"] for o in residuals["outliers"]}
        if self.screen is not None and self.screen.flagged:
            residuals["encoder_screen"] = [{"observation": o, "reason": self.screen.reasons[o],
                                            "excluded": o in flagged}
                                           for o in self.screen.flagged]
        solve_info = {"robust_loss": self.loss.kind, "iterations_robust": robust.iterations,
                      "iterations_refit": final.iterations, "converged": final.converged,
                      "status": final.status, "message": final.message,
                      "seconds": round(elapsed, 4), "cost": final.cost}
        if self.start_problems:
            solve_info["start_problems"] = list(self.start_problems)
        if not final.converged:
            log.info("joint fit did not converge: %s", final.message)
        cal = self._calibration(fit, cov, sigma2, dof, residuals, ident, solve_info)
        result = JointResult(cal, list(self.solved), cov, sigma2, dof, residuals, ident,
                             solve_info, fit.state, fit, self, S_data)
        if ident["unidentified_by_data"] and cal.camera_to_belt is not None:
            _add_grasp_shifts(result)
        return result

    def _variance_factors(self, fit: Fit) -> tuple[dict, set]:
        """σ̂²/σ² per observation kind: residual sum of squares over the kind's redundancy
        (variance-component estimation), and the kinds with less redundancy than
        :data:`VCE_MIN_REDUNDANCY`. Duplicated observations add no redundancy."""
        from calib import chi2
        lin = fit.lin
        h = lsq.leverages(lin, self.n_targets)
        kinds = np.concatenate([[b.kind] * len(b.obs_index) for b in fit.blocks])[lin.block]
        copies = np.concatenate([1 - 1 / b.multiplicity for b in fit.blocks])[lin.block]
        out, scarce = {}, set()
        for kind in np.unique(kinds):
            rows = kinds == kind
            redundancy = float(np.sum(1 - h[rows])) - float(np.sum(copies[rows]))
            if redundancy <= 0:
                continue
            factor = float(np.sum(lin.r[rows] ** 2) / redundancy)
            if redundancy < VCE_MIN_REDUNDANCY:
                scarce.add(str(kind))
                at_assumed = _sigma(fit.noise, kind) <= _sigma(self.noise, kind) * (1 + 1e-9)
                if np.any(copies[rows] > 0):     # (copies: the plain χ² on the redundancy)
                    rss, threshold = factor * redundancy, chi2.ppf(VCE_RISE_QUANTILE, redundancy)
                else:
                    factor, rss, threshold = self._scarce_factor(lin, np.flatnonzero(rows))
                if at_assumed and rss < threshold:
                    continue     # not shown to be larger than assumed
            out[str(kind)] = factor
        return out, scarce

    def _scarce_factor(self, lin: lsq.Linearization, rows: np.ndarray) -> tuple:
        """(σ̂²/σ², residual sum of squares, its VCE_RISE_QUANTILE point if σ is right) of a
        scarce kind's rows. The sum is Σ μ_k χ²₁ with μ the eigenvalues of I − H on those rows
        (:func:`calib.lsq.hat_block`), not χ² on Σ μ: a kind whose rows the fit leans on (one
        pixel sighting per target fixes its target) has μ well below 1, and only Σ μ² of its
        sum grows with its own σ — at twice the assumed σ the sum/redundancy ratio rose by
        1.2–1.5, not 4, under the plain χ² gate, and half of the 0.6 px cameras kept 0.3 px
        (u95 covering 70–87 %). The factor solves E[sum] = c²·Σμ² + (Σμ − Σμ²) for c²; the
        quantile is Satterthwaite's (scaled χ², the same mean and variance)."""
        from calib import chi2
        mu = np.clip(np.linalg.eigvalsh(np.eye(len(rows))
                                        - lsq.hat_block(lin, self.n_targets, rows)), 0.0, 1.0)
        s1, s2 = float(mu.sum()), float(np.sum(mu ** 2))
        rss = float(np.sum(lin.r[rows] ** 2))
        factor = max((rss - (s1 - s2)) / s2, 1e-6)
        return factor, rss, (s2 / s1) * chi2.ppf(VCE_RISE_QUANTILE, s1 ** 2 / s2)

    def _rescaled(self, nz: NoiseModel, factors: dict, scarce: set) -> tuple[NoiseModel, set]:
        """Each kind's σ scaled by √factor; a kind in ``scarce`` never below its assumed σ; a
        kind whose σ would fall below :data:`VCE_FLOOR` of the assumed one keeps the assumed
        σ (returned in the set: not believed)."""
        k = {kind: np.sqrt(f) for kind, f in factors.items()}
        a, unbelieved = self.noise, set()

        def scaled(value, assumed, kind):
            new = value * k.get(kind, 1.0)
            if kind in scarce:
                return max(new, assumed)
            if new <= VCE_FLOOR * assumed:
                unbelieved.add(kind)
                return assumed
            return new

        noise = replace(nz, touch_mm=scaled(nz.touch_mm, a.touch_mm, "touch"),
                        pixel_px=scaled(nz.pixel_px, a.pixel_px, "pixel"),
                        xyz_lateral_mm=scaled(nz.xyz_lateral_mm, a.xyz_lateral_mm, "camera_xyz"),
                        xyz_depth_mm=scaled(nz.xyz_depth_mm, a.xyz_depth_mm, "camera_xyz"))
        return noise, unbelieved

    def _block_sq_norms_all(self, state: State, blocks):
        """Squared whitened norm and dof of every observation, flagged ones included."""
        from calib import model
        base = state.base(self.camera)
        s2, dof = [], []
        for b in blocks:
            r, _, _ = model.evaluate(b.kind, base, state.targets[b.target], b.data)
            w = _whiten(b.whiten, r)
            s2.append(np.sum(w ** 2, axis=1))
            dof.append(np.full(len(r), r.shape[1]))
        return np.concatenate(s2), np.concatenate(dof)

    def _flag_outliers(self, lin: lsq.Linearization, keep: np.ndarray) -> np.ndarray:
        """Observations whose whitened norm is beyond the 99.9 % χ² point, with each kind's
        noise scale estimated robustly (the median of its kept observations) and never taken
        below the assumed noise. Per kind, not pooled: a 2 mm pendant against the assumed
        0.25 mm beside sightings as assumed left the pooled median at the sightings' scale and
        flagged 15 of 20 honest touches (34 of 55) before their σ could be re-estimated. A kind
        with fewer than :data:`OWN_SCALE_MIN` kept observations takes the pooled scale."""
        from calib import chi2

        s2 = lin.block_sq_norms()
        ratio = s2 / chi2.ppf(0.5, lin.block_dof)
        kind = np.concatenate([np.full(len(b.target), i) for i, b in enumerate(self.blocks)])
        scale2 = np.full(len(s2), max(float(np.median(ratio[keep])) if keep.any() else 1.0, 1.0))
        for i in range(len(self.blocks)):
            mine = (kind == i) & keep
            if mine.sum() >= OWN_SCALE_MIN:
                scale2[kind == i] = max(float(np.median(ratio[mine])), 1.0)
        return s2 > chi2.ppf(OUTLIER_QUANTILE, lin.block_dof) * scale2

    def _residual_report(self, state: State, outliers: np.ndarray, blocks) -> dict:
        from calib import model
        base = state.base(self.camera)
        per_obs, by_kind = [], {}
        offset = 0
        for b in blocks:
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
                "per_observation": per_obs}

    def _calibration(self, fit: Fit, cov, sigma2, dof, residuals, ident, solve_info) -> Calibration:
        s = self.session
        template = Calibration(
            method="joint" if self.with_delta else "joint-rigid", belt_to_robot=np.eye(4),
            encoder_scale_mm_per_count=fit.state.f, nominal=s.nominal,
            encoder_bits=s.encoder_bits, encoder_signed=s.encoder_signed, camera=s.camera,
            covariance={"names": list(self.solved), "matrix": cov},
            residuals=dict(residuals, sigma2_hat=sigma2, dof=dof),
            provenance={"session_sha256": s.sha256},
            extra={"noise": fit.noise.to_dict(), "priors": asdict(self.priors),
                   "identifiability": ident,
                   "solver": solve_info,
                   "covariance_convention": "local perturbations at the stored estimate, mm "
                   "and rad (see calib.params): belt R·Exp(w) and plane offset; camera R·Exp(w) "
                   "and translation in the belt frame; encoder f·(1+s); Delta additive"})
        return fit.state.to_calibration(template, with_camera=len(s.sightings) > 0,
                                        with_delta=self.with_delta)


def _add_grasp_shifts(result: JointResult) -> None:
    """Each direction the data leave free gets ``grasp_shift_mm``: what it does to the grasps
    over the workspace when moved by 3 prior σ (:func:`calib.precision.free_direction_effects`;
    the verdict calls it harmless or not)."""
    from calib.precision import free_direction_effects
    from calib.uncertainty.context import context_from_fit
    free = result.identifiability["unidentified_by_data"]
    effects = free_direction_effects(context_from_fit(result))
    if effects is None or len(effects) != len(free):
        return
    for direction, effect in zip(free, effects, strict=True):
        if effect is not None:
            direction["grasp_shift_mm"] = {k: (None if v is None else round(v, 4))
                                           for k, v in effect.items()}


_ROWS = {"touch": 3, "pixel": 2, "camera_xyz": 3}


_SIGMA_NAMES = {"touch": ("touch_mm",), "pixel": ("pixel_px",),
                "camera_xyz": ("xyz_lateral_mm", "xyz_depth_mm")}


def _sigma(noise: NoiseModel, kind: str) -> float:
    """The σ of an observation kind (camera_xyz: across the ray; its depth σ scales with it)."""
    return getattr(noise, _SIGMA_NAMES[kind][0])


def _multiplicity(target, data) -> np.ndarray:
    """(N,) how many copies of each observation the block holds: same target, and data equal
    to :data:`DUPLICATE_RTOL` (a re-export that rounded differently is still a copy; two real
    measurements never agree that closely, readings included)."""
    keys = np.column_stack([target, data]).astype(float)
    order = np.lexsort(keys.T[::-1])
    s = keys[order]
    same = np.all(np.abs(np.diff(s, axis=0)) <= DUPLICATE_RTOL * (1 + np.abs(s[1:])), axis=1)
    group = np.concatenate([[0], np.cumsum(~same)])
    mult = np.empty(len(order))
    mult[order] = np.bincount(group)[group]
    return mult


def _block(kind, obs_index, target, data, W) -> ObservationBlocks:
    """One kind's block; copies of one observation (:func:`_multiplicity`) weigh 1/k each."""
    mult = _multiplicity(target, data) if len(target) else np.ones(0)
    if np.any(mult > 1):
        m = _ROWS[kind]
        W = np.asarray(W, dtype=float)
        if W.ndim == 0:
            W = np.repeat((float(W) * np.eye(m))[None], len(mult), axis=0)
        W = W / np.sqrt(mult)[:, None, None]
    return ObservationBlocks(kind, obs_index, target, data, W, mult)


def _whiten(W, r, *jacobians):
    """Apply square-root information: a scalar (isotropic noise) or (N,m,m) matrices."""
    if np.isscalar(W):
        out = [r * W] + [J * W for J in jacobians]
    else:
        out = [np.matmul(W, r[:, :, None])[:, :, 0]] + [np.matmul(W, J) for J in jacobians]
    return out[0] if not jacobians else tuple(out)


# what to check when the start is impossible, by the beginning of the problem's words
START_HINTS = ((("the camera", "camera_to_belt"),
                "check the sightings against the camera: a mirrored or flipped image (u or v "
                "reversed), u and v swapped, camera_xyz in another frame than OpenCV's (x right, "
                "y down, z along the view), or another camera's intrinsics"),
               (("the belt's", "the belt plane", "belt_to_robot"),
                "check the touches: TCP and joints in the robot frame, z up, the belt below the "
                "robot's base"),
               (("the encoder", "the belt carries"),
                "check that touches and sightings read the same encoder, and its bits"))


def start_reason(cal: Calibration) -> str | None:
    """Why the joint fit's start (paper-lsq) cannot be right, with what to check, or
    None; from the ``solver.start_problems`` a fit records (:meth:`JointProblem.from_session`).
    A fit that ends untrusted from such a start says this first: its own problems follow
    from it."""
    return start_words(((cal.extra or {}).get("solver") or {}).get("start_problems"))


def breakdown_words(exc) -> str:
    """The words for a numerical breakdown of the solver (exit 3)."""
    return (f"the solver broke down numerically ({type(exc).__name__}: {exc}): the observations "
            "do not describe one cell; check that touches and sightings read the same encoder "
            "(same counter, same counts per mm)")


def start_words(problems) -> str | None:
    """:func:`start_reason` for a list of the start's problems (or None)."""
    if not problems:
        return None
    hints = [h for starts, h in START_HINTS if any(p.startswith(starts) for p in problems)]
    return ("the joint fit started from a paper-lsq calibration that cannot be right: "
            f"{'; '.join(problems)}" + (f" — {'; '.join(hints)}" if hints else ""))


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
    try:
        return problem.optimize()
    except (np.linalg.LinAlgError, FloatingPointError) as exc:
        exc.start_problems = problem.start_problems     # why it broke down, for the message
        raise

"""The joint problem rebuilt around a stored calibration: the common ground of every analysis.

:func:`build_context` takes the session and the calibration (``sortcal-calibration/1``, method
``joint`` or ``joint-rigid``) and rebuilds what the joint fit had at its solution:

- the :class:`calib.joint.JointProblem` with the same noise model (``cal.extra["noise"]``),
  priors (those stored in the calibration file, else :class:`calib.params.Priors` defaults) and
  the outliers the fit excluded (``cal.residuals["outliers"]`` → the problem's ``exclude``);
- the :class:`calib.joint.State` at the stored estimate, the targets' belt (x, y) profiled at
  the stored globals (Gauss–Newton, targets only);
- the Laplace covariance of the solved globals (σ̂²-scaled, targets marginalised), exactly as
  :func:`calib.lsq.laplace_covariance` computes it for the fit.

Right after a fit, :func:`context_from_fit` gives the same context from the fit itself.

Units: mm and rad inside, the local perturbation coordinates of :mod:`calib.params`.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np

from calib import lsq
from calib.calfile import Calibration
from calib.errors import InputError
from calib.joint import JointProblem, JointResult, NoiseModel, State
from calib.params import Priors
from calib.session import Session

log = logging.getLogger(__name__)


@dataclass
class Context:
    """A calibration and its session, ready for uncertainty analysis.

    ``names`` (n,) solved globals; ``cov_laplace`` (n,n) mm/rad²; ``sigma2_hat`` the fit's
    variance factor; ``dof``; ``lin`` the whitened linearisation at the estimate (kept rows).
    """

    session: Session
    calibration: Calibration
    problem: JointProblem
    state: State
    names: list
    cov_laplace: np.ndarray
    sigma2_hat: float
    dof: int
    lin: lsq.Linearization
    S_data: np.ndarray                       # (n,n) data information, targets eliminated, assumed-noise units
    notes: list = field(default_factory=list)

    @property
    def n_targets(self) -> int:
        return len(self.session.target_ids)

    @property
    def information(self) -> np.ndarray:
        """(n,n) information of the globals used by the Laplace covariance (data/σ̂² + priors)."""
        return self.S_data / self._scale2() + self.lin.prior_J.T @ self.lin.prior_J

    def _scale2(self) -> float:
        s2 = self.sigma2_hat
        return s2 if np.isfinite(s2) and s2 > 0 else 1.0

    @property
    def laplace_std(self) -> np.ndarray:
        return np.sqrt(np.clip(np.diag(self.cov_laplace), 0, None))

    def calibration_with(self, cov: np.ndarray) -> Calibration:
        """The calibration carrying ``cov`` (n,n) over ``names`` (for :mod:`calib.propagate`)."""
        return replace(self.calibration, covariance={"names": list(self.names), "matrix": cov})


def state_from_calibration(cal: Calibration, n_targets: int) -> State:
    """The joint fit's :class:`State` at the calibration's globals (targets zero, profile them)."""
    return State.from_calibration(cal, np.zeros((n_targets, 2)))


def profile_targets(problem: JointProblem, state: State, iterations: int = 6) -> State:
    """Targets' belt (x, y) (T,2) minimising the kept residuals at fixed globals (Gauss–Newton)."""
    T = len(problem.session.target_ids)
    n = len(problem.solved)
    for _ in range(iterations):
        lin = problem.linearize(state)
        _, _, _, D, b_t = lsq.normal_equations(lin, np.ones(len(lin.r)), T)
        dt = -np.linalg.solve(D + 1e-12 * np.eye(2)[None], b_t[:, :, None])[:, :, 0]
        state = problem.retract(state, np.zeros(n), dt)
        if np.max(np.abs(dt)) < 1e-9:
            break
    return state


def context_from_fit(result: JointResult) -> Context:
    """The context of a fit just made (:func:`calib.joint.solve_joint`): the fit's own problem
    as its final fit solved it (:meth:`calib.joint.JointProblem.as_fitted`), its estimate,
    linearisation and Laplace covariance — what :func:`build_context` rebuilds from the
    stored calibration (re-linearised, targets profiled), without rebuilding it."""
    problem = result.problem.as_fitted(result.fit)
    return Context(problem.session, result.calibration, problem, result.state, list(result.names),
                   result.covariance, result.sigma2_hat, result.dof, result.fit.lin, result.S_data)


def build_context(session: Session, cal: Calibration, priors: Priors | None = None) -> Context:
    """Rebuild the joint problem at ``cal``'s estimate (see the module docstring)."""
    if cal.method not in ("joint", "joint-rigid"):
        raise InputError(f"uncertainty analysis needs a joint calibration (method 'joint' or "
                         f"'joint-rigid'), got {cal.method!r}: run 'sortcal calibrate' first",
                         field="method")
    notes = []
    sha = (cal.provenance or {}).get("session_sha256")
    if sha and session.sha256 and sha != session.sha256:
        raise InputError("the calibration was made from another session (session_sha256 differs)",
                         field="provenance.session_sha256")
    noise_doc = (cal.extra or {}).get("noise") or {}
    noise = NoiseModel.from_dict(noise_doc)
    if not noise_doc:
        notes.append("the calibration stores no noise model: docs/spec.md §7 defaults assumed")
    initial = Calibration(method="initial", belt_to_robot=cal.belt_to_robot,
                          encoder_scale_mm_per_count=cal.encoder_scale_mm_per_count,
                          nominal=session.nominal, camera_to_belt=cal.camera_to_belt,
                          camera=session.camera)
    if priors is None:
        stored_priors = (cal.extra or {}).get("priors")
        if stored_priors:
            priors = Priors(**{k: float(v) for k, v in stored_priors.items()
                               if k in Priors.__dataclass_fields__})
        else:
            priors = Priors()
            notes.append("the calibration stores no priors: calib.params.Priors defaults assumed")
    flagged = sorted({int(o["observation"]) for o in (cal.residuals or {}).get("outliers") or []})
    problem = JointProblem(session, initial, with_delta=(cal.method == "joint"), noise=noise,
                           priors=priors, loss="linear", exclude=flagged)
    # the profile starts from the targets the touches and sightings put through the stored
    # chain (the problem's start), not from zero: from (0, 0) a strongly distorted lens
    # (k1 −0.35) folds the far targets' pixels and Gauss–Newton ran off by 2 m
    state = replace(state_from_calibration(cal, len(session.target_ids)),
                    targets=problem.initial_state.targets)
    state = profile_targets(problem, state)
    lin = problem.linearize(state)
    cov, sigma2, dof, S_data = lsq.laplace_covariance(lin, len(session.target_ids),
                                                      redundant_rows=problem.redundant_rows())
    stored = cal.covariance
    if stored is not None and list(stored["names"]) == list(problem.solved):
        M = np.asarray(stored["matrix"], dtype=float)
        rel = float(np.max(np.abs(np.sqrt(np.abs(np.diag(M))) / np.sqrt(np.diag(cov)) - 1)))
        if rel > 0.05:
            notes.append(f"the stored covariance differs from the one recomputed at the estimate "
                         f"(largest std ratio off by {rel:.0%}); the recomputed one is used")
    elif stored is not None:
        notes.append("the stored covariance is over other parameters; recomputed")
    return Context(session, cal, problem, state, list(problem.solved), cov, sigma2, dof, lin,
                   S_data, notes)

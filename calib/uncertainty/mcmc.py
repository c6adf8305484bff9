"""MCMC (emcee) over the joint fit's global parameters, the targets marginalised analytically.

Pipeline::

    ctx = build_context(session, cal)              # calib.uncertainty.context
    post = MarginalPosterior(ctx)                  # log p(z), vectorised over walkers
    run = sample(post.log_prob, post.ndim)         # emcee, DEMove + StretchMove, convergence
    theta = post.to_globals(run.samples)           # (S, n) local perturbations (mm, rad)

**Coordinates.** The sampler works in ``z`` (n,), the joint fit's local perturbation
coordinates (:mod:`calib.params`: belt/camera ``R·Exp(w)``, offsets added, encoder
``f·(1+s)``, Delta added) around the estimate, whitened by the Laplace covariance:
``δθ = L z`` with ``L Lᵀ = Σ_Laplace``. A posterior that is exactly the Laplace Gaussian is then
``N(0, I)``; walkers start from draws of it.

**Likelihood.** The same whitening (assumed noise, ``problem.blocks``), the same variance factor
σ̂² and the same Gaussian priors on the Delta (``problem.priors``) as the joint fit; observations
the fit flagged as outliers (``~problem.keep``) are left out. For fixed globals:

- touch and ``camera_xyz`` residuals are *linear* in the target's belt (x, y): the Gaussian
  integral over the target is exact, ``∫ exp(−½|r(t)|²/σ̂²) dt ∝ exp(−½|r(t*)|²/σ̂²) ·
  det(D_j/σ̂²)^(−½)`` with ``D_j = J_tᵀ J_t`` of the target's rows;
- pixel residuals are not (perspective): the target is *profiled* by a few Gauss–Newton steps
  (``GN_STEPS``) and the same Laplace term ``−½ log det`` of its 2×2 information is added
  (exact for the linear kinds, a Laplace approximation for pixels).

So ``log p(z) = −½ Σ_j |r_j(t_j*)|²/σ̂² − ½ Σ_j log det(D_j/σ̂²) − ½ |r_prior|² + const``, and the
sampler works in tens of dimensions (the globals), not hundreds.

**Vectorised.** ``log_prob`` takes (W, n) and evaluates every walker at once with numpy: the
Delta FK (:func:`kinematics.delta.tcp_from_joints_generic`, legs (W,1) × joints (1,N)) and the
camera projection (:func:`kinematics.camera.project_generic`, its target derivative by complex
step) broadcast over walkers × observations.
"""
from __future__ import annotations

import contextlib
import logging
import math
import time
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from calib.params import (BELT_OFFSET, BELT_ROTATION, CAMERA_ROTATION, CAMERA_TRANSLATION,
                          DELTA_GROUP, DELTA_GROUPS, DELTA_SPAN, ENCODER_SCALE, N_GLOBAL)
from kinematics.camera import project_generic
from kinematics.delta import tcp_from_joints_generic

log = logging.getLogger(__name__)

GN_STEPS = 3                 # Gauss–Newton steps of the pixel targets' profile
CX_STEP = 1e-20              # complex step (exact first derivatives)
NP_OPS = SimpleNamespace(cos=np.cos, sin=np.sin, sqrt=np.sqrt, atan2=np.arctan2,
                         arccos=np.arccos, sign=np.sign)


def exp_so3_batch(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (W,3,3) of rotation vectors (W,3) rad (Rodrigues)."""
    a = np.linalg.norm(w, axis=1)
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    small = a < 1e-8
    a_safe = np.where(small, 1.0, a)
    s = np.where(small, 1.0 - a ** 2 / 6, np.sin(a_safe) / a_safe)
    c = np.where(small, 0.5 - a ** 2 / 24, (1 - np.cos(a_safe)) / a_safe ** 2)
    return np.eye(3)[None] + s[:, None, None] * K + c[:, None, None] * (K @ K)


class MarginalPosterior:
    """Marginal log-posterior of the solved globals, vectorised over walkers (module docstring).

    ``ctx`` a :class:`calib.uncertainty.context.Context`. ``ndim`` = n solved globals.
    """

    def __init__(self, ctx):
        self.ctx = ctx
        p, st = ctx.problem, ctx.state
        self.names = list(ctx.names)
        self.ndim = len(self.names)
        self.solved_idx = np.asarray(p.solved_idx)
        self.scale2 = ctx._scale2()
        self.L = _sqrt_factor(ctx.cov_laplace)
        self.st = st
        self.T = ctx.n_targets
        self.camera = p.camera
        # kept observations per kind
        self.kinds = {}
        offset = 0
        for b in p.blocks:
            n = len(b.obs_index)
            keep = p.keep[offset:offset + n]
            offset += n
            m = {"touch": 3, "pixel": 2, "camera_xyz": 3}[b.kind]
            Wh = np.asarray(b.whiten, dtype=float)
            if Wh.ndim == 0:       # isotropic noise: a scalar square-root information
                Wh = np.repeat((float(Wh) * np.eye(m))[None], n, axis=0)
            self.kinds[b.kind] = SimpleNamespace(target=b.target[keep], data=b.data[keep],
                                                 whiten=Wh[keep])
        present = np.zeros(self.T, bool)
        for k in self.kinds.values():
            present[k.target] = True
        self.present = np.flatnonzero(present)
        self.prior_names = list(p.prior_names)
        from calib.params import INDEX, DELTA
        self.prior_delta_idx = np.array([INDEX[n] - INDEX[DELTA[0]] for n in self.prior_names],
                                        dtype=int)
        self.prior_sigma = np.asarray(p.prior_sigma, dtype=float)
        self.prior_nominal = p.nominal_delta[self.prior_delta_idx] if len(self.prior_names) else None
        self.n_evals = 0
        self.lp0 = 0.0
        self.lp0 = float(self.log_prob(np.zeros((1, self.ndim)))[0])

    # --- coordinates -------------------------------------------------------------------
    def to_globals(self, z: np.ndarray) -> np.ndarray:
        """Local perturbations δθ (S, n) (mm, rad, relative scale) of sampler points z (S, n)."""
        return np.atleast_2d(z) @ self.L.T

    def _unpack(self, z):
        W = len(z)
        g = np.zeros((W, N_GLOBAL))
        g[:, self.solved_idx] = self.to_globals(z)
        st = self.st
        return SimpleNamespace(
            R_b=st.R_b[None] @ exp_so3_batch(g[:, BELT_ROTATION]), d=st.d + g[:, BELT_OFFSET],
            R_c=st.R_c[None] @ exp_so3_batch(g[:, CAMERA_ROTATION]),
            t_c=st.t_c[None] + g[:, CAMERA_TRANSLATION], f=st.f * (1 + g[:, ENCODER_SCALE]),
            delta=st.delta[None] + g[:, DELTA_SPAN], W=W)

    # --- the model, walkers × observations ---------------------------------------------
    def _touch_linear(self, p):
        """Touch residuals as r = a − A t: a (W,N,3) whitened, A (W,N,3,2) whitened."""
        k = self.kinds["touch"]
        dv = p.delta
        starts = [DELTA_GROUP[g].start for g in DELTA_GROUPS]
        legs = tuple([dv[:, s + i][:, None] for i in range(3)] for s in starts[:5])
        tool = [dv[:, starts[5] + i][:, None] for i in range(3)]
        theta = [k.data[:, i][None, :] for i in range(3)]
        with np.errstate(invalid="ignore"):
            x, y, zz = tcp_from_joints_generic(theta, legs, tool, NP_OPS)
        tcp = np.stack([x, y, zz], axis=-1)                               # (W,N,3)
        belt0 = np.zeros((p.W, len(k.data), 3))
        belt0[:, :, 0] = p.f[:, None] * k.data[None, :, 3]
        belt0[:, :, 2] = k.data[None, :, 4]
        a = (tcp - np.einsum("wij,wnj->wni", p.R_b, belt0)
             - p.d[:, None, None] * p.R_b[:, None, :, 2])
        A = np.broadcast_to(p.R_b[:, None, :, :2], (p.W, len(k.data), 3, 2))
        Wh = k.whiten[None]
        return np.einsum("xnij,wnj->wni", Wh, a), np.einsum("xnij,wnjk->wnik", Wh, A)

    def _camera_point(self, p, kind, t):
        """Camera-frame points (W,N,3) of the kind's targets at belt (x, y) t (W,N,2)."""
        k = self.kinds[kind]
        ncol = 2 if kind == "pixel" else 3
        belt = np.stack([t[..., 0] + p.f[:, None] * k.data[None, :, ncol],
                         t[..., 1] + 0 * k.data[None, :, ncol],
                         np.broadcast_to(k.data[None, :, ncol + 1], t.shape[:2]).astype(t.dtype)],
                        axis=-1)
        return np.einsum("wji,wnj->wni", p.R_c, belt - p.t_c[:, None, :])

    def _xyz_linear(self, p):
        """camera_xyz residuals r = a − A t (whitened), linear in t."""
        k = self.kinds["camera_xyz"]
        zero = np.zeros((p.W, len(k.data), 2))
        pc0 = self._camera_point(p, "camera_xyz", zero)
        a = -(pc0 - k.data[None, :, 0:3])
        A = np.broadcast_to(np.transpose(p.R_c, (0, 2, 1))[:, None, :, :2], (p.W, len(k.data), 3, 2))
        Wh = k.whiten[None]
        return np.einsum("xnij,wnj->wni", Wh, a), np.einsum("xnij,wnjk->wnik", Wh, A)

    def _pixel_residual(self, p, t, jac=True):
        """Whitened pixel residuals (W,N,2) at targets t (W,N,2) and their t-Jacobian (W,N,2,2)."""
        k = self.kinds["pixel"]
        cam = self.camera
        K = [[cam.K[0, 0], cam.K[0, 1], cam.K[0, 2]], [0, cam.K[1, 1], cam.K[1, 2]]]

        def proj(tt):
            pc = self._camera_point(p, "pixel", tt)
            u, v = project_generic([pc[..., 0], pc[..., 1], pc[..., 2]], K, cam.dist)
            return np.stack([u - k.data[None, :, 0], v - k.data[None, :, 1]], axis=-1)

        Wh = k.whiten[None]
        r = np.einsum("xnij,wnj->wni", Wh, proj(t))
        if not jac:
            return r, None
        J = np.empty(r.shape + (2,))
        for c in range(2):
            tc = t.astype(complex)
            tc[..., c] += 1j * CX_STEP
            J[..., c] = np.einsum("xnij,wnj->wni", Wh, proj(tc).imag / CX_STEP)
        return r, J

    def _sum_target(self, target, per_obs):
        """Sum (W,N,...) over each target's observations → (W,T,...)."""
        out = np.zeros((per_obs.shape[0], self.T) + per_obs.shape[2:])
        np.add.at(out, (slice(None), target), per_obs)
        return out

    def log_prob(self, z: np.ndarray) -> np.ndarray:
        """Marginal log-posterior (W,) at sampler points z (W, n), up to a constant (0 at z = 0
        after construction); −inf where the model has no solution (unreachable, behind camera)."""
        z = np.atleast_2d(np.asarray(z, dtype=float))
        p = self._unpack(z)
        W, T = p.W, self.T
        self.n_evals += W
        # linear parts: information D0 (W,T,2,2), b0 = Σ Aᵀa (W,T,2), c0 = Σ|a|² (W,)
        D0 = np.zeros((W, T, 2, 2))
        b0 = np.zeros((W, T, 2))
        c0 = np.zeros(W)
        for kind, fn in (("touch", self._touch_linear), ("camera_xyz", self._xyz_linear)):
            if kind not in self.kinds or len(self.kinds[kind].data) == 0:
                continue
            a, A = fn(p)
            tg = self.kinds[kind].target
            D0 += self._sum_target(tg, np.einsum("wnki,wnkj->wnij", A, A))
            b0 += self._sum_target(tg, np.einsum("wnki,wnk->wni", A, a))
            c0 += np.sum(a ** 2, axis=(1, 2))
        if "pixel" in self.kinds and len(self.kinds["pixel"].data):
            tg = self.kinds["pixel"].target
            t = np.broadcast_to(self.st.targets[None], (W, T, 2)).copy()
            for _ in range(GN_STEPS):
                r, J = self._pixel_residual(p, t[:, tg])
                # linear part's gradient at t: D0 t − b0 ; pixel part J^T r
                g = (np.einsum("wtij,wtj->wti", D0, t) - b0
                     + self._sum_target(tg, np.einsum("wnki,wnk->wni", J, r)))
                H = D0 + self._sum_target(tg, np.einsum("wnki,wnkj->wnij", J, J))
                H[:, ~np.isin(np.arange(T), self.present)] = np.eye(2)
                t = t - np.linalg.solve(H, g[..., None])[..., 0]
            r, J = self._pixel_residual(p, t[:, tg])
            H = D0 + self._sum_target(tg, np.einsum("wnki,wnkj->wnij", J, J))
            chi2 = (c0 - 2 * np.einsum("wti,wti->w", b0, t)
                    + np.einsum("wti,wtij,wtj->w", t, D0, t) + np.sum(r ** 2, axis=(1, 2)))
        else:
            H = D0
            Hp = H[:, self.present]
            tp = np.linalg.solve(Hp, b0[:, self.present, :, None])[..., 0]
            chi2 = c0 - np.einsum("wti,wti->w", b0[:, self.present], tp)
        Hp = H[:, self.present] / self.scale2
        sign, logdet = np.linalg.slogdet(Hp)
        lp = -0.5 * chi2 / self.scale2 - 0.5 * np.sum(logdet, axis=1)
        if len(self.prior_names):
            pr = (p.delta[:, self.prior_delta_idx] - self.prior_nominal[None]) / self.prior_sigma
            lp = lp - 0.5 * np.sum(pr ** 2, axis=1)
        bad = ~np.isfinite(lp) | np.any(sign <= 0, axis=1)
        lp = np.where(bad, -np.inf, lp - self.lp0)
        return lp


def _sqrt_factor(cov: np.ndarray) -> np.ndarray:
    """L (n,n) with L Lᵀ = cov (Cholesky; symmetric eigen square root if not positive definite)."""
    cov = 0.5 * (cov + cov.T)
    try:
        return np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(cov)
        lam = np.clip(lam, lam.max() * 1e-14, None)
        return V * np.sqrt(lam)


# --- the sampler ----------------------------------------------------------------------
class LaplaceIndependenceMove:
    """Metropolis–Hastings independence proposal from a Student-t around the Laplace point.

    In the whitened coordinates the Laplace approximation is N(0, I); proposals are drawn from
    a multivariate t (``dof`` degrees of freedom, scale ``scale``: heavier tails than the
    Laplace) independently of the current point, and accepted with the exact MH ratio
    (``factors = log q(old) − log q(new)``), so the chain targets the true posterior whatever
    the proposal. Where the posterior is close to Laplace, acceptance is high and the
    autocorrelation time short; where it is not, acceptance falls and the DE/stretch moves it is
    mixed with carry the chain.
    """

    def __new__(cls, ndim: int, dof: float = 8.0, scale: float = 1.15):
        import emcee

        def log_q(x):
            return -0.5 * (dof + ndim) * np.log1p(np.sum(x ** 2, axis=1) / (dof * scale ** 2))

        def proposal(x0, random):
            W = len(x0)
            g = random.randn(W, ndim)
            u = random.chisquare(dof, size=W)
            x = scale * g / np.sqrt(u / dof)[:, None]
            return x, log_q(x0) - log_q(x)

        return emcee.moves.MHMove(proposal, ndim=ndim)


@dataclass
class MCMCRun:
    """Result of :func:`sample`. ``chain`` (steps, walkers, n) in sampler coordinates; ``samples``
    (S, n) after burn-in and thinning; ``tau`` (n,) integrated autocorrelation time (steps)."""

    chain: np.ndarray
    log_prob: np.ndarray
    samples: np.ndarray
    tau: np.ndarray
    acceptance: np.ndarray
    n_steps: int
    n_walkers: int
    burn: int
    thin: int
    seconds: float
    converged: bool
    reasons: list = field(default_factory=list)
    n_evals: int = 0

    def diagnostics(self) -> dict:
        tau_max = float(np.max(self.tau)) if np.all(np.isfinite(self.tau)) else float("inf")
        return {"converged": self.converged, "reasons": list(self.reasons),
                "n_steps": self.n_steps, "n_walkers": self.n_walkers,
                "tau_max_steps": tau_max, "tau_mean_steps": float(np.mean(self.tau)),
                "steps_per_tau": (self.n_steps / tau_max) if tau_max > 0 else None,
                "acceptance_mean": float(np.mean(self.acceptance)),
                "acceptance_min": float(np.min(self.acceptance)),
                "burn_in_steps": self.burn, "thin": self.thin,
                "n_samples": int(len(self.samples)),
                "effective_samples": float(self.n_walkers * (self.n_steps - self.burn)
                                           / max(tau_max, 1.0)),
                "seconds": round(self.seconds, 2)}


@contextlib.contextmanager
def _interrupt_between_chunks():
    """Ctrl-C (or SIGTERM) during ``run_mcmc`` is raised after the chunk: raised inside the
    log-probability, emcee prints its own traceback and the walkers' parameters first."""
    import signal
    import threading
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    hit = []
    previous = {s: signal.signal(s, lambda n, _f: hit.append(n))
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else
                          signal.default_int_handler if s == signal.SIGINT else signal.SIG_DFL)
    if hit and callable(previous[hit[0]]):
        previous[hit[0]](hit[0], None)       # the command's own handler (SIGTERM: Terminated)
    if hit:
        raise KeyboardInterrupt


def _run_chunk(sampler, state, steps: int):
    with _interrupt_between_chunks():
        return sampler.run_mcmc(state, steps, progress=False)


def sample(log_prob, ndim: int, n_walkers: int | None = None, min_tau_multiple: float = 50.0,
           max_steps: int = 20000, max_seconds: float = 40.0, check_every: int = 200,
           seed: int = 0, progress: bool = True, start: np.ndarray | None = None,
           acceptance_range=(0.1, 0.8)) -> MCMCRun:
    """Run emcee (``vectorize=True``) until converged or a limit.

    Moves: 40 % ``DEMove``, 10 % ``StretchMove``, 50 % :class:`LaplaceIndependenceMove`
    (DE + stretch alone gave τ ≈ 90 steps on the 25-D Delta posterior: 50 τ took > 60 s).

    ``log_prob(z (W, ndim)) → (W,)``. Walkers start from N(0, I) (the Laplace approximation in
    whitened coordinates) unless ``start`` (W, ndim) is given. Converged means: chain length
    ≥ ``min_tau_multiple`` × the largest integrated autocorrelation time, that τ estimate moved
    by < 10 % since the previous check, and the mean acceptance fraction inside
    ``acceptance_range`` with no stuck walker (acceptance < 0.02). The run stops when converged,
    or at ``max_steps`` / ``max_seconds`` (then ``converged`` is False and ``reasons`` say why).
    """
    import emcee

    n_walkers = n_walkers or max(2 * ndim + 2, 32)
    n_walkers += n_walkers % 2
    rng = np.random.default_rng(seed)
    p0 = rng.standard_normal((n_walkers, ndim)) if start is None else np.array(start, float)
    lp0 = log_prob(p0)
    for _ in range(20):            # redraw walkers that start where the model has no solution
        bad = ~np.isfinite(lp0)
        if not np.any(bad):
            break
        p0[bad] = 0.5 * rng.standard_normal((int(bad.sum()), ndim))
        lp0[bad] = log_prob(p0[bad])
    moves = [(emcee.moves.DEMove(), 0.4), (emcee.moves.StretchMove(), 0.1),
             (LaplaceIndependenceMove(ndim), 0.5)]
    sampler = emcee.EnsembleSampler(n_walkers, ndim, log_prob, vectorize=True, moves=moves)
    sampler._random = np.random.mtrand.RandomState(seed)
    t0 = time.perf_counter()
    state = emcee.State(p0, log_prob=lp0)
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=None, desc="MCMC", unit="step", leave=False)
    tau_prev, tau = None, np.full(ndim, np.inf)
    reasons, converged = [], False
    while True:
        state = _run_chunk(sampler, state, check_every)
        n = sampler.iteration
        if bar is not None:
            bar.update(check_every)
            bar.set_postfix(tau=f"{np.max(tau):.0f}" if np.all(np.isfinite(tau)) else "?")
        tau = sampler.get_autocorr_time(tol=0, quiet=True)
        tmax = float(np.max(tau))
        acc = sampler.acceptance_fraction
        long_enough = n >= min_tau_multiple * tmax
        stable = tau_prev is not None and np.all(np.abs(tau - tau_prev) < 0.1 * tau)
        acc_ok = acceptance_range[0] <= np.mean(acc) <= acceptance_range[1] and np.min(acc) >= 0.02
        tau_prev = tau
        if long_enough and stable and acc_ok:
            converged = True
            break
        elapsed = time.perf_counter() - t0
        if n + check_every > max_steps or elapsed * (n + check_every) / n > max_seconds:
            if not long_enough:
                reasons.append(f"chain of {n} steps is shorter than {min_tau_multiple:.0f} τ "
                               f"(τ ≈ {tmax:.0f} steps, need {math.ceil(min_tau_multiple * tmax)})")
            if not stable:
                reasons.append("the autocorrelation time estimate is still changing by > 10 %")
            if not acc_ok:
                reasons.append(f"acceptance fraction {np.mean(acc):.2f} (min {np.min(acc):.2f}) "
                               f"outside {acceptance_range}")
            reasons.append(f"stopped at the limit ({n} steps, {elapsed:.1f} s)")
            break
    if bar is not None:
        bar.close()
    seconds = time.perf_counter() - t0
    tmax = float(np.max(tau))
    burn = int(min(max(2 * tmax, 50), sampler.iteration // 2))
    thin = max(1, int(tmax // 2))
    chain = sampler.get_chain()
    samples = sampler.get_chain(discard=burn, thin=thin, flat=True)
    return MCMCRun(chain, sampler.get_log_prob(), samples, tau, sampler.acceptance_fraction,
                   sampler.iteration, n_walkers, burn, thin, seconds, converged, reasons,
                   n_evals=int(sampler.iteration * n_walkers))

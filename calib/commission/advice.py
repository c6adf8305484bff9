"""The next commissioning step as a ``sortcal-advice/1`` object (docs/spec.md §11).

:func:`advise` reads a session and answers: the current worst 95 % grasp-error bound over the
workspace (null while the session cannot be fitted), the step that lowers it most per touch,
the bound expected after it, and ``done`` once the bound is within the tolerance.

- **Not fittable yet** (fewer than :data:`MIN_TARGETS_TO_FIT` targets both sighted and
  touched, no target touched twice while fewer than :data:`calib.paper.MIN_SIGHTED_TOUCHED`
  are, or the fit does not converge; ``why`` says which): the
  step is the next one of a greedy design on the nominal model
  (:func:`calib.commission.design.nominal_basis`), one step per target already sighted and
  touched. The design's first step touches its target twice (the belt direction and the
  encoder scale need it).
- **Inconsistent** (enough to be fitted, but the solver breaks down numerically or the fit's
  verdict finds an impossible geometry or a counter too short for the travel:
  :func:`calib.verdict.inconsistency_problems`, e.g. touches and sightings read from two
  counters, pixels of a mirrored image): :class:`InconsistentSession`, exit status 3 — advice
  would rest on a wrong cell.
- A fit ``sortcal calibrate`` would refuse for other reasons (directions not identified yet,
  too much excluded) is never ``done``; ``why`` begins with the first reason.
- **Fitted**: the joint fit (:func:`calib.joint.solve_joint`), its Laplace covariance
  (:func:`calib.uncertainty.context.build_context`), the step of best score on that basis
  (:data:`calib.commission.design.STEP_SCORE`).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from calib.commission.design import (BATCH_CONFIDENCE, BATCH_LUMPS, GAUGE_BLOCKS_MM, SIGHTING,
                                     STEP_SCORE, Basis, GeometryError, Layout,
                                     Steps, WorkspaceMap, candidate_steps, choose_step, context_basis,
                                     nominal_basis, plan, workspace_map)
from calib.errors import InputError
from calib.layout import DEFAULT_SIGHTINGS, DEFAULT_TOLERANCE_MM
from calib.noise import NoiseModel
from calib.paper import MIN_SIGHTED_TOUCHED

log = logging.getLogger(__name__)

ADVICE_FORMAT = "sortcal-advice/1"
MIN_TARGETS_TO_FIT = 4
MIN_REDUNDANCY = 8        # degrees of freedom of the fit before its noise estimate is used


@dataclass
class Advice:
    """One answer of :func:`advise`; :meth:`document` is the docs/spec.md §11 object."""

    status: str
    worst_u95_mm: float | None
    expected_worst_u95_mm: float | None
    tolerance_mm: float
    place: dict | None
    touch_x_belt_mm: list | None
    why: str
    basis: Basis = field(repr=False, default=None)
    wmap: WorkspaceMap = field(repr=False, default=None)
    n_touches: int = 0
    sight_x_belt_mm: list | None = None
    reachable_u95_mm: float | None = None     # with status cannot_reach: the figure it can reach

    def document(self) -> dict:
        doc = {"format": ADVICE_FORMAT, "status": self.status,
               "worst_u95_mm": _round(self.worst_u95_mm),
               "expected_worst_u95_mm": _round(self.expected_worst_u95_mm),
               "tolerance_mm": float(self.tolerance_mm)}
        if self.reachable_u95_mm is not None:
            doc["reachable_u95_mm"] = _round(self.reachable_u95_mm)
        if self.place is not None:
            doc["place"] = self.place
            if self.sight_x_belt_mm is not None:
                doc["sight_x_belt_mm"] = self.sight_x_belt_mm
            doc["touch_x_belt_mm"] = self.touch_x_belt_mm
        doc["why"] = self.why
        return doc


def _round(v):
    return None if v is None else round(float(v), 4)


def completed_targets(session) -> list[int]:
    """Indices of targets with a sighting and at least one touch."""
    touched = set(session.touches.target.tolist())
    seen = set(session.sightings.target.tolist())
    return sorted(touched & seen)


class InconsistentSession(GeometryError):
    """The session has enough to be fitted, but the fit says its observations do not describe
    one cell (a numerical breakdown, an impossible geometry, too much excluded): advice on it
    would rest on a wrong cell (exit status 3, like ``sortcal calibrate``); ``args``: the
    reasons."""

    def __str__(self) -> str:
        return "; ".join(self.args)


def fit_basis(session, noise: NoiseModel | None = None) -> Basis | None:
    """The joint fit's basis, or None while the session cannot be fitted (logged why)."""
    return fit_or_reason(session, noise)[0]


def not_fittable_reason(session) -> str | None:
    """Why the session is too small to be fitted yet, or None."""
    done = completed_targets(session)
    twice = any(len(session.touches_of(k)) >= 2 for k in range(len(session.target_ids)))
    if len(done) < MIN_TARGETS_TO_FIT:
        return (f"{len(done)} target(s) both sighted and touched, the fit needs "
                f"{MIN_TARGETS_TO_FIT}")
    if not twice and len(done) < MIN_SIGHTED_TOUCHED:
        return ("no target touched twice yet (the belt direction and the encoder scale need "
                f"one, or {MIN_SIGHTED_TOUCHED} targets both sighted and touched)")
    return None


def fit_or_reason(session, noise: NoiseModel | None = None) -> tuple[Basis | None, str | None]:
    """(the joint fit's basis, None), or (None, why the session cannot be fitted yet); the fit
    assumes ``noise`` (default: docs/spec.md §7's, as ``sortcal calibrate``). Raises
    :class:`InconsistentSession` when it has enough to be fitted and the fit says its
    observations do not describe one cell."""
    from calib.joint import solve_joint
    from calib.uncertainty.context import build_context

    if why := not_fittable_reason(session):
        return None, why
    try:
        res = solve_joint(session, noise=noise)
    except (np.linalg.LinAlgError, FloatingPointError) as exc:
        from calib.joint import breakdown_words, start_words
        raise InconsistentSession(*filter(None, [
            start_words(getattr(exc, "start_problems", None)), breakdown_words(exc)])) from None
    except (InputError, ValueError) as exc:
        return _unfitted(f"the fit failed: {exc}")
    _refuse_inconsistent(res.calibration)
    if not res.solve_info.get("converged", True):
        return _unfitted(f"the joint fit did not converge: {res.solve_info.get('message')}")
    try:
        ctx = build_context(session, res.calibration)
    except (InputError, ValueError, np.linalg.LinAlgError) as exc:
        return _unfitted(f"its covariance failed: {exc}")
    if not np.all(np.isfinite(ctx.cov_laplace)):
        return _unfitted("its covariance is not finite")
    basis = context_basis(ctx, res)
    if not (np.isfinite(res.sigma2_hat) and res.dof >= MIN_REDUNDANCY):
        # too little redundancy to estimate the noise: the assumed noise (docs/spec.md §7) is used
        log.info("the fit has %d degrees of freedom (< %d): assumed noise", res.dof, MIN_REDUNDANCY)
        basis = assumed_noise_basis(ctx, basis)
    return basis, None


def _unfitted(why: str) -> tuple[None, str]:
    log.info("the session cannot be fitted yet (%s): design on the nominal model", why)
    return None, why


def _refuse_inconsistent(cal) -> None:
    """InconsistentSession when the fit's verdict says the session is not one cell: an
    impossible geometry or a counter too short. (Too much excluded is said in ``why`` and
    keeps the cell from ``done``: on the page a few mistyped entries of one target would
    otherwise block the entries that follow.)"""
    from calib.joint import start_reason
    from calib.verdict import inconsistency_problems
    problems = inconsistency_problems(cal, excluded=False)
    if problems:
        raise InconsistentSession(*filter(None, [start_reason(cal), *problems]))


def assumed_noise_basis(ctx, basis: Basis) -> Basis:
    """``basis`` with the covariance of the assumed noise (data information not rescaled)."""
    from dataclasses import replace
    info = ctx.S_data + ctx.lin.prior_J.T @ ctx.lin.prior_J
    Sigma = np.linalg.pinv(info, rcond=1e-15, hermitian=True)
    cal = replace(basis.calibration, covariance={"names": list(ctx.names), "matrix": Sigma},
                  residuals={**(basis.calibration.residuals or {}), "sigma2_hat": 1.0})
    return replace(basis, calibration=cal, Sigma=Sigma, scale2=1.0)


def _step_fields(steps: Steps, k: int) -> tuple[dict, list, list | None]:
    xs = steps.touch_x_mm[k]
    place = {"y_belt_mm": _mm(steps.y_mm[k]), "height_mm": _mm(steps.height_mm[k])}
    sights = None if steps.sight_x_mm is None else [_mm(x) for x in steps.sight_x_mm[k]]
    return place, [_mm(x) for x in xs[np.isfinite(xs)]], sights


def _mm(v) -> float:
    return round(float(v), 1) + 0.0       # + 0.0: never -0.0 in the advice


def _describe(wmap: WorkspaceMap, basis: Basis, place: dict, xs: list,
              unfitted: str | None = None) -> str:
    w = wmap.worst_point()
    where = (f"the worst point of the map is at belt x {w['x_belt_mm']:.0f} mm, "
             f"y {w['y_belt_mm']:.0f} mm, height {w['height_mm']:.0f} mm")
    if not basis.fitted:
        return (f"the session cannot be fitted yet ({unfitted}): step of a design on the "
                f"nominal model (layout priors); {where} under those priors")
    return f"{where}; touches at {', '.join(f'{x:.0f}' for x in xs)} mm inform it most"


def advise(session, tolerance_mm: float = DEFAULT_TOLERANCE_MM, heights_mm=GAUGE_BLOCKS_MM,
           layout: Layout | None = None, touches=(1, 2), score: str = STEP_SCORE,
           sighting: str = SIGHTING, sightings: int = DEFAULT_SIGHTINGS,
           noise: NoiseModel | None = None) -> Advice:
    """The next step for ``session`` (see the module docstring); ``sightings`` per new target
    (> 1: spread over the view, ``sight_x_belt_mm`` of the advice); ``noise`` the measurement
    noise assumed (``--touch-noise``, ``--pixel-noise``; default docs/spec.md §7's)."""
    if not tolerance_mm > 0:
        raise InputError(f"the tolerance must be > 0 mm, got {tolerance_mm}", field="tolerance")
    if isinstance(sightings, bool) or not isinstance(sightings, int) or not 1 <= sightings <= 9:
        raise InputError(f"sightings per target must be an integer 1–9, got {sightings!r}",
                         field="sightings")
    layout = layout or Layout.from_session(session)
    n_touch = len(session.touches)
    (basis, unfitted), wmap = fit_or_reason(session, noise), None
    if basis is not None:
        try:
            wmap = workspace_map(basis, layout)
        except GeometryError as exc:     # a fit that sees no workspace is not to be trusted
            basis, unfitted = _unfitted(f"the fit is not usable: {exc}")
    fitted = basis is not None
    if not fitted:
        basis = nominal_basis(session, layout, noise=noise)
        wmap = workspace_map(basis, layout)
    worst = float(wmap.u95_mm.max()) if fitted else None
    not_yet = _not_trusted_yet(basis, worst, tolerance_mm) if fitted else None
    if fitted and worst <= tolerance_mm and not not_yet:
        not_yet = (_lucky_noise(basis, wmap, worst, tolerance_mm)
                   or _batch_over(basis, wmap, tolerance_mm))
        if not not_yet:
            return Advice("done", worst, worst, tolerance_mm, None, None,
                          f"the worst 95 % grasp-error bound over the workspace, {worst:.3f} mm, "
                          f"is within the tolerance {tolerance_mm} mm", basis, wmap, n_touch)
    steps = candidate_steps(basis, wmap, layout, heights_mm, touches, sighting=sighting,
                            sightings=sightings)
    if fitted:
        k, after = choose_step(wmap, steps, basis.Sigma, score)
    else:
        n_done = len(completed_targets(session))
        twice = any(len(session.touches_of(k)) >= 2 for k in range(len(session.target_ids)))
        # a fit needs a target touched twice: the design's first step is one
        k, after = plan(wmap, steps, basis.Sigma, n_done + 1,
                        several_touches_at={0} if twice else {0, n_done}, score=score)[-1]
    place, xs, sights = _step_fields(steps, k)
    noisy = _noisy_words(basis, not_yet) if fitted else None
    limit = (reach_limit(basis, wmap, steps, n_touch, tolerance_mm)
             if fitted and worst > tolerance_mm else None)
    why = "; ".join(filter(None, [noisy, not_yet, limit and limit[1],
                                  _describe(wmap, basis, place, xs, unfitted)]))
    return Advice("cannot_reach" if limit else "continue", worst, after, tolerance_mm, place, xs,
                  why, basis, wmap, n_touch, sights, reachable_u95_mm=limit and limit[0])


REACH_CHECK_TOUCHES = 24      # touches before the bound's pace is judged (the default cell is
#                               done at 28 median, its bound then ≈ 0.6–0.7 mm at 24)
REACH_BUDGET_TOUCHES = 200    # touches a commissioning is worth
REACH_MARGIN = 1.25           # the budget's designs are pessimistic against the advised steps


def reach_limit(basis: Basis, wmap: WorkspaceMap, steps: Steps, n_touch: int,
                tolerance_mm: float) -> tuple[float, str] | None:
    """(the worst bound the cell can reach, the words) when the information available cannot
    bring the map under the tolerance, or None:

    - the lumps' own sightings (the map's sighting covariance with the calibration exact,
      Σ = 0) already exceed it: no number of touches helps (a 2 px camera: 1.4 mm);
    - from :data:`REACH_CHECK_TOUCHES` touches on, the best of three designs of
      :data:`REACH_BUDGET_TOUCHES` touches in all (:func:`budget_bounds`: the session's own
      information scaled, the touches to come spread evenly over every candidate step, or
      for each map row all spent on the candidate that lowers it most) still leaves the map
      above :data:`REACH_MARGIN` × the tolerance: the instruments' noise or the reach's edge
      sets the pace (a 2 mm pendant, told: 1.3 mm). Not a proof (the advised steps mix
      candidates and can beat all three, hence the margin): each alone raised false alarms —
      24 touches placed by hand on the default cell (worst 2.7 mm) scaled 0.94, a 0.6 px
      camera spread 0.68 mm, a camera 2 m high (guided: 0.648 mm at 40 touches) all three
      0.67 mm."""
    floor = float(wmap.bound(np.zeros_like(basis.Sigma)).max())
    if floor > tolerance_mm:
        return floor, (f"the tolerance {tolerance_mm:g} mm cannot be reached: the lumps' own "
                       f"sightings (the pixel noise at the camera's distance) leave "
                       f"{floor:.3f} mm at the worst point of the map even with the calibration "
                       "exact — a finer camera (closer, more pixels) or a tolerance at least "
                       "that")
    if n_touch < REACH_CHECK_TOUCHES or n_touch >= REACH_BUDGET_TOUCHES:
        return None
    budget = float("inf")
    for b in budget_bounds(basis, wmap, steps, n_touch, REACH_BUDGET_TOUCHES):
        if b <= REACH_MARGIN * tolerance_mm:    # the cheap designs come first: one is enough
            return None
        budget = min(budget, b)
    return budget, (f"the tolerance {tolerance_mm:g} mm is out of reach at this pace: "
                    f"{REACH_BUDGET_TOUCHES - n_touch} more touches would still leave about "
                    f"{budget:.3f} mm "
                    f"(the lumps' own sightings alone {floor:.3f} mm) — finer instruments "
                    "(the touch and pixel noise the fit estimates), or a tolerance at least that")


def budget_bounds(basis: Basis, wmap: WorkspaceMap, steps: Steps, n_touch: int,
                  budget: int):
    """The map's worst bound (mm) with ``budget`` touches in all, one design after the other,
    cheapest first: (a) the session's covariance × n / budget (its information scaled; the
    priors' too), (b) the touches to come spread evenly over every candidate step (each
    informing as the candidates do on average), (c) for each row, all of them spent on the
    candidate that lowers that row most (a bound per candidate: the dear one)."""
    from calib.commission.design import bounds_after_each
    from calib.uncertainty.nextbest import rank_update
    more = budget - n_touch
    yield float(wmap.bound(basis.Sigma * (n_touch / budget)).max())
    per_touch = np.einsum("knr,kmr->nm", steps.U, steps.U) / float(np.sum(steps.n_touches))
    lam, V = np.linalg.eigh(0.5 * (per_touch + per_touch.T))
    spread = rank_update(basis.Sigma, V * np.sqrt(np.clip(lam, 0.0, None) * more)[None])
    yield float(wmap.bound(spread).max())
    copies = np.sqrt(more / steps.n_touches.astype(float))[:, None, None]
    yield float(bounds_after_each(wmap, basis.Sigma, steps.U * copies).min(axis=0).max())


def _noisy_words(basis: Basis, said: str | None) -> str | None:
    """The words for an instrument coarser than assumed (its σ re-estimated more than
    ``calib.precision.NOISY_RATIO`` times), first in ``why``: it, not the next step, is what
    keeps the bound up (a 2 mm pendant: still 2–8 mm at 40 touches); or None, also when
    ``said`` (calibrate's reason: pixels over 4×) says it already."""
    from calib.precision import noisy_kinds
    noisy = [n for n in noisy_kinds(basis.calibration) if f"the {n[0]} scatter" not in (said or "")]
    if not noisy:
        return None
    label, est, ass, unit, option = noisy[0]
    scatter = f"{est:.3g} {unit}, {est / ass:.1f} times the assumed {ass:g} {unit}"
    if option == "--pixel-noise":       # the touches are as assumed, the sightings are not
        return (f"the camera's sightings disagree with the touches: the {label} scatter by "
                f"{scatter} — {CAMERA_BLOCK_WORDS}; if the camera really is that noisy, give "
                f"{option} {est:.2g} (each step then informs less than planned)")
    alone = _touches_alone_sigma(basis) if option == "--touch-noise" else None
    if alone is not None and alone[0] <= NOISY_RATIO_ALONE * alone[1]:
        return (f"the camera's sightings disagree with the touches: the touches alone fit with "
                f"a scatter of {alone[0]:.3g} mm (assumed {alone[1]:g} mm), but with the "
                f"sightings the {label} must scatter by {scatter} — {CAMERA_BLOCK_WORDS}")
    return (f"the {label} scatter by {scatter}: each step informs less than planned and the "
            f"bound may stay above the tolerance however many are added — measure finer, or "
            f"give {option} {est:.2g} if this is the instrument")


CAMERA_BLOCK_WORDS = ("the session's camera block (K, dist) may not be the camera that took "
                      "them (a focal length 5 % off looks so), or the camera moved: check the "
                      "intrinsics against the camera before adding steps")


def _lucky_noise(basis: Basis, wmap: WorkspaceMap, worst: float, tolerance_mm: float) -> str | None:
    """Why a bound within the tolerance is not ``done`` yet: it holds only with a σ the fit
    re-estimated below the assumed one (a lucky draw of a few dozen residuals, not a finer
    instrument: the large Delta said done at 20 touches with the touches at 0.215 mm and the
    pixels at 0.269 px against the true 0.25 / 0.3, held-out max 0.731 mm, u95 covering 68.5 %);
    or None. Under the assumed noise the covariance is at most ``c`` times the fit's, ``c`` the
    largest (assumed / re-estimated)² of any kind, and so is the lumps' sighting part."""
    low = _noise_below_assumed(basis)
    if not low:
        return None
    c = max(low.values())
    floored = float(wmap.bound(c * basis.Sigma, c).max())
    if floored <= tolerance_mm:
        return None
    res = basis.calibration.residuals
    said = ", ".join(f"{k.split('_')[0]} {res['noise_estimated'][k]:.3g} against "
                     f"{res['noise_assumed'][k]:g}" for k in low)
    return (f"the bound, {worst:.3f} mm, is within the tolerance only with the noise "
            f"re-estimated below the assumed ({said}); at the assumed noise it is "
            f"{floored:.3f} mm — give --touch-noise / --pixel-noise if the instruments are finer")


def _noise_below_assumed(basis: Basis) -> dict:
    """{kind: (assumed / re-estimated σ)²} of the kinds the fit re-estimated below the assumed σ."""
    res = basis.calibration.residuals or {}
    assumed, estimated = res.get("noise_assumed") or {}, res.get("noise_estimated") or {}
    return {k: (assumed[k] / estimated[k]) ** 2 for k in assumed
            if k in estimated and 0 < estimated[k] < assumed[k]}


def _batch_over(basis: Basis, wmap: WorkspaceMap, tolerance_mm: float) -> str | None:
    """Why a worst bound within the tolerance is not ``done`` yet: the largest error among
    :data:`calib.commission.design.BATCH_LUMPS` lumps spread over the workspace would exceed
    it at :data:`calib.commission.design.BATCH_CONFIDENCE` (:meth:`WorkspaceMap.batch_bound`,
    at the assumed noise when the fit's is below it); or None. The pointwise bound held on the
    large Delta (0.547 mm at 34 touches) while its 200 held-out lumps reached 0.768 mm: a
    Monte Carlo of that design with fresh noise gave its errors as the covariance says (bias
    0.04 mm, Mahalanobis² 2.92 for 3) and the largest of 200 within 0.6 mm on only 0.80."""
    c = max([1.0, *_noise_below_assumed(basis).values()])
    batch = wmap.batch_bound(c * basis.Sigma, c)
    if batch <= tolerance_mm:
        return None
    return (f"the worst point's bound is within the tolerance, but the largest grasp error "
            f"among {BATCH_LUMPS} lumps spread over the workspace would be within {batch:.3f} "
            f"mm only (at {BATCH_CONFIDENCE:.0%}): the calibration's error is shared by "
            "every grasp")


NOISY_RATIO_ALONE = 2.0   # touches fitted alone this close to their assumed σ are not the noisy kind


def _touches_alone_sigma(basis: Basis) -> tuple[float, float] | None:
    """(touch σ re-estimated by a fit of the touches alone, its assumed σ) mm, or None when the
    session has no sightings or its touches alone cannot be fitted. A camera block 5 % off in
    f made the joint fit of a guided session re-estimate the touches at 6.5 mm (26× the
    assumed 0.25), while the same touches alone fit at 0.26: the sightings, not the pendant,
    disagree; a 2 mm pendant's touches alone fit at 1.75 mm."""
    from calib.joint import solve_joint
    from calib.screen import without
    fit = getattr(basis, "fit", None)
    if fit is None or fit.problem is None or len(basis.session.sightings) == 0:
        return None
    session = basis.session
    assumed = fit.problem.noise
    try:
        alone = solve_joint(without(session, session.sightings.obs_index), noise=assumed)
    except (InputError, ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
        log.info("the touches alone cannot be fitted (%s)", exc)
        return None
    sigma = (alone.calibration.residuals or {}).get("noise_estimated", {}).get("touch_mm")
    return None if sigma is None else (float(sigma), float(assumed.touch_mm))


def _not_trusted_yet(basis: Basis, worst: float, tolerance_mm: float) -> str | None:
    """Why the fit is not done even within the tolerance: 'sortcal calibrate' would refuse it
    (:func:`calib.verdict.assess`, e.g. a direction the data do not pin down, too much of the
    session excluded); or None."""
    from calib.verdict import assess
    problems = assess(basis.calibration).problems
    if not problems:
        return None
    more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
    within = (f"the bound, {worst:.3f} mm, is within the tolerance, but "
              if worst <= tolerance_mm else "")
    return f"{within}'sortcal calibrate' would not trust the fit yet: {problems[0]}{more}"

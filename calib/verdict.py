"""Can this calibration be used? The checks behind ``sortcal calibrate``'s exit status 3.

:func:`assess` reads a :class:`~calib.calfile.Calibration` as written by any method and
returns a :class:`Verdict`:

- **problems** (the result cannot be trusted, exit 3): the solver did not converge (its
  status and message, :data:`calib.lsq.MESSAGES`); a geometrically impossible result — a
  non-positive or non-finite encoder scale, a belt plane whose normal points down or that lies
  above the robot's base, a camera below the belt or looking away from it, a non-positive arm
  length or effective radius, a number that is not finite; directions of the solved
  parameters that the data do not pin down, in words (``unidentified_by_data`` of
  :func:`calib.identifiability.analyse`: a fit that only its priors hold is not a calibration —
  two touched targets gave 5–11 mm held-out errors that way) — unless they do not matter for
  the grasps: moved by 3 prior σ they shift no grasp of the workspace map by more than half
  the line's tolerance, summed (``grasp_shift_mm``, :func:`calib.precision.free_direction_effects`),
  as touches at one height leave the forearms, the camera's x and the encoder scale (0.00 mm
  on the belt plane, ≈ 0.5 mm at 150 mm): then each is a warning;
- **too many observations excluded** (exit 3): when the encoder screen and the outlier test
  together exclude more than :data:`MAX_EXCLUDED_SHARE` of the observations (and more than
  :data:`MAX_EXCLUDED_ANY`), the session itself is inconsistent — a counter declared with the
  wrong ``bits``/``signed``, readings from two counters, target ids reused for different marks —
  and the fit rests on whichever part agreed: a 16-bit counter declared as 32-bit lost 15 of
  80 observations that way and then left 90 of 200 held-out targets without a command;
- **warnings** (worth saying, the result is still usable): gross encoder readings the
  screen excluded (:mod:`calib.screen`). Parameters the priors decide more than the data are
  normal for a Delta (radius and forearm trade off) and stay in the file's identifiability
  block, not on the terminal.

``sortcal calibrate`` writes nothing to ``-o`` when the verdict is not trusted: a file that
exists is a file someone will load.
"""
from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger(__name__)

EXIT_UNTRUSTED = 3
MAX_EXCLUDED_SHARE = 0.10   # more than a tenth of a session excluded is not a few bad entries
MAX_EXCLUDED_ANY = 2        # ... and one or two mis-typed entries in a small session are not either
# pixel sightings re-estimated at more than this many times their assumed σ do not fit the
# camera block as declared: a focal length 5 % off gave 4.7–5.6× (held-out p95 1.3–1.7 mm, u95
# covering 82–94 %), 10 % off 6–11× (p95 2.5–3.8 mm, u95 covering 62–90 %, exit 0 on some
# seeds); 3 % off 3.2–3.5× (p95 0.8–1.1 mm); a camera of 1 px against the assumed 0.3 ≈ 3.3×
PIXEL_MISFIT_RATIO = 4.0


@dataclass
class Verdict:
    problems: list = field(default_factory=list)
    warnings: list = field(default_factory=list)

    @property
    def trusted(self) -> bool:
        return not self.problems


def _geometry_problems(cal) -> list:
    out = []
    f = cal.encoder_scale_mm_per_count
    if not (np.isfinite(f) and f > 0):
        out.append(f"the encoder scale is {f:g} mm/count: it must be positive")
    H = np.asarray(cal.belt_to_robot, dtype=float)
    if not np.all(np.isfinite(H)):
        return out + ["belt_to_robot holds numbers that are not finite"]
    if H[2, 2] <= 0:
        out.append(f"the belt's normal points down in the robot frame (z component "
                   f"{H[2, 2]:+.3f}): the belt frame is upside down")
    if H[2, 3] >= 0:
        out.append(f"the belt plane lies at robot z {H[2, 3]:+.1f} mm, above the robot's base")
    if cal.camera_to_belt is not None:
        C = np.asarray(cal.camera_to_belt, dtype=float)
        if not np.all(np.isfinite(C)):
            return out + ["camera_to_belt holds numbers that are not finite"]
        if C[2, 3] <= 0:
            out.append(f"the camera centre is {C[2, 3]:.1f} mm above the belt: below it")
        if C[2, 2] >= 0:
            tilt = float(np.degrees(np.arccos(np.clip(-C[2, 2], -1, 1))))
            out.append(f"the camera looks away from the belt (view axis {tilt:.0f} deg from "
                       "straight down)")
    robot = cal.calibrated
    if robot is not None:
        for name, values in (("upper arm", robot.upper_arm), ("forearm", robot.forearm),
                             ("effective radius", robot.base_radius - robot.platform_radius)):
            bad = [i + 1 for i, v in enumerate(np.atleast_1d(values)) if not v > 0]
            if bad:
                out.append(f"the {name} of leg(s) {', '.join(map(str, bad))} is not positive")
    return out


def assess(cal) -> Verdict:
    """Problems and warnings of a calibration (see the module docstring)."""
    v = Verdict(problems=_geometry_problems(cal))
    extra = cal.extra or {}
    solver = extra.get("solver") or {}
    if solver and not solver.get("converged", True):
        v.problems.append(f"the solver did not converge: {solver.get('message', 'no message')}")
    ident = extra.get("identifiability") or {}
    by_data = ident.get("unidentified_by_data")
    free = (ident.get("unidentified") or []) if by_data is None else by_data
    harmless = _harmless_words(free)
    for d in free:
        if harmless:
            v.warnings.append(f"not identified by the data: {d['words']} — {harmless}")
        else:
            v.problems.append(f"not identified by the data: {d['words']}")
    floored = (cal.residuals or {}).get("noise_floor")
    if floored:
        v.warnings.append(f"the residuals of {', '.join(floored)} are too small to be believed "
                          "(duplicated observations?): the assumed noise is kept for them")
    for s in (cal.residuals or {}).get("encoder_screen") or []:
        v.warnings.append(f"observation {s['observation']} excluded: {s['reason']}")
    short = _short_counter_problem(cal)
    if short:
        v.problems.append(short)
    misfit = _pixel_misfit_problem(cal.residuals or {})
    if misfit:
        v.problems.append(misfit)
    excluded = _excluded_problem(cal.residuals or {})
    if excluded:
        v.problems.append(excluded)
    if v.problems:
        from calib.joint import start_reason   # an impossible start explains the rest: first
        if why := start_reason(cal):
            v.problems.insert(0, why)
    return v


def _harmless_words(free: list) -> str | None:
    """Why the directions the data leave free do not matter for the grasps, or None: each
    carries its ``grasp_shift_mm`` (:func:`calib.joint._add_grasp_shifts`) and their sum is
    within :data:`calib.precision.HARMLESS_FREE_MM`."""
    from calib.precision import FREE_DIRECTION_SIGMAS, HARMLESS_FREE_MM
    shifts = [d.get("grasp_shift_mm") or {} for d in free]
    worst = [s.get("workspace_mm") for s in shifts]
    if not free or None in worst or not sum(worst) <= HARMLESS_FREE_MM:
        return None
    planes = [s.get("belt_plane_mm") for s in shifts]
    where = "" if None in planes else f" ({sum(planes):.2f} mm on the belt plane)"
    return (f"held by the priors alone, but moved by {FREE_DIRECTION_SIGMAS:g}× their "
            f"tolerances it shifts no grasp of the workspace by more than {sum(worst):.2f} "
            f"mm{where}: usable; touches at other heights or places would pin it down")


def inconsistency_problems(cal, excluded: bool = True) -> list:
    """The problems of :func:`assess` that say the observations do not describe one cell (an
    impossible geometry, a counter too short for the travel and, with ``excluded``, too much
    excluded), as opposed to a fit that only needs more data (not converged, directions not
    identified)."""
    extra = [_excluded_problem(cal.residuals or {})] if excluded else []
    return [p for p in (_geometry_problems(cal) + [_short_counter_problem(cal)] + extra) if p]


def _short_counter_problem(cal) -> str | None:
    """The words for a counter too short for the cell, or None: readings are differences modulo
    2^bits, so a mark carried from the camera to the robot farther than half the counter's range
    cannot be told from one carried the other way."""
    f = cal.encoder_scale_mm_per_count
    if cal.camera_to_belt is None or not (np.isfinite(f) and f > 0):
        return None
    H = np.asarray(cal.belt_to_robot, dtype=float)
    C = np.asarray(cal.camera_to_belt, dtype=float)
    if not (np.all(np.isfinite(H)) and np.all(np.isfinite(C))):
        return None
    robot_in_belt = np.linalg.solve(H, [0.0, 0.0, 0.0, 1.0])[:3]
    travel = abs(float(robot_in_belt[0] - C[0, 3]))
    half = 2.0 ** (int(cal.encoder_bits) - 1) * f
    if travel <= 0.9 * half:
        return None
    return (f"the belt carries a mark {travel:.0f} mm from the camera to the robot, but a "
            f"{cal.encoder_bits}-bit counter at {f:.5g} mm/count spans only ±{half:.0f} mm: "
            "readings taken that far apart cannot be told apart modulo the counter — use a "
            "wider counter or unwrap the readings before the session")


def _pixel_misfit_problem(residuals: dict) -> str | None:
    """The words for pixel sightings that scatter far more than assumed, or None: with one
    camera block per session (docs/spec.md §3), sightings taken by another camera (or another
    zoom) look like a noisy camera to the fit, and the two cannot be told apart from the
    residuals; either way the assumed noise is wrong, and the user says which."""
    from calib.precision import NOISY_RATIO
    if residuals.get("pixel_rms_px") is None:
        return None
    assumed_all = residuals.get("noise_assumed") or {}
    estimated_all = residuals.get("noise_estimated") or {}
    assumed, estimated = assumed_all.get("pixel_px"), estimated_all.get("pixel_px")
    if not (assumed and estimated and estimated > PIXEL_MISFIT_RATIO * assumed):
        return None
    touch = (assumed_all.get("touch_mm"), estimated_all.get("touch_mm"))
    if touch[0] and touch[1] and touch[1] > NOISY_RATIO * touch[0]:
        return None   # a coarse pendant lifts the pixels' σ too (2 mm: 2.5 px on one seed);
        #               the workspace check (calib.precision) names the touches
    return (f"the pixel sightings scatter by {estimated:.2f} px, {estimated / assumed:.1f} times "
            f"the assumed {assumed:g} px: the session's camera block (K, dist) may not be the "
            "camera that took them (another camera's or another zoom's intrinsics: a focal "
            "length 5 % off looks so) — check the intrinsics against the camera; if this camera "
            f"really is that noisy, give --pixel-noise {estimated:.2g}")


def _excluded_problem(residuals: dict) -> str | None:
    """The words for a session of which too much was excluded, or None."""
    per_obs = residuals.get("per_observation") or []
    excluded = {o["observation"] for o in residuals.get("outliers") or []}
    excluded |= {s["observation"] for s in residuals.get("encoder_screen") or []
                 if s.get("excluded", True)}
    n = len(per_obs)
    if not n or len(excluded) <= max(MAX_EXCLUDED_ANY, MAX_EXCLUDED_SHARE * n):
        return None
    return (f"{len(excluded)} of {n} observations were excluded as outliers or gross encoder "
            f"readings (more than {MAX_EXCLUDED_SHARE:.0%}): the session is inconsistent, not "
            "noisy — check the encoder's bits and signed (a counter that wraps sooner than "
            "declared, or one too short for the travel from the camera to the robot: more "
            "than half its range), that all readings come from one counter, and that a target "
            "id names one mark")


def report(cal, quiet: bool = False, stream=None) -> int:
    """Print the verdict's problems and warnings (stderr); 0 if trusted, else 3."""
    stream = stream or sys.stderr
    v = assess(cal)
    if not quiet or not v.trusted:
        for w in v.warnings:
            print(f"warning: {w}", file=stream)
    for p in v.problems:
        print(f"untrusted: {p}", file=stream)
    if not v.trusted:
        log.info("calibration not trusted: %s", "; ".join(v.problems))
        print("the calibration cannot be trusted: nothing written (exit 3)", file=stream)
        return EXIT_UNTRUSTED
    return 0

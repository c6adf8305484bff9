"""A simulated commissioning engineer on a virtual cell (:mod:`studies.cell`).

The operator carries out a step (docs/spec.md §11): puts a target on the belt at the advised belt y
(within ±``place_tolerance_mm``) on the advised gauge block, upstream of the camera; the belt
carries it through the view, where the camera sights it once somewhere in the view, or, when
the advice gives ``sight_x_belt_mm``, once at each of those belt x (within
``place_tolerance_mm``), with the pixel noise of the cell (``pixel_correlation`` ρ > 0 splits it
into a part common to one target's sightings, variance ρσ², and an independent part); the
operator stops the belt when the target is at each advised belt x (within
``place_tolerance_mm``; never upstream of where it already is: the belt only carries it
downstream) and jogs the TCP onto it (pendant touch noise of the cell; the controller reads
the true robot's joints, the pendant shows the nominal TCP). Touches the true robot cannot
make are skipped and counted.

Three ways to choose the steps, for the benchmark (:mod:`studies.bench.commission`):

- ``advice``: follow ``sortcal commission next`` (:func:`calib.commission.advice.advise`);
- ``random``: as the virtual cell's own sessions: a random place across the belt, a random
  gauge block, 1–3 touches spread over the reachable span;
- ``paper``: the paper's procedure: target W1 touched at both ends of the workspace, W2 off
  its line touched once, two more targets sighted and touched once for the camera.

The belt coordinates of an advice are the estimated belt frame's; the operator uses them as
true coordinates (the frames differ by a few mm, less than the ±20 mm docs/spec.md §11 allows).
"""
from __future__ import annotations

import copy
import logging

import numpy as np

from studies.cell import Cell

log = logging.getLogger(__name__)

VIEW_MARGIN_PX = 40.0
SIGHT_SPREAD_MM = 320.0     # where in the view the sighting happens (as the cell's own sessions)


class Operator:
    """Carries out steps on ``cell``; the session grows in :attr:`doc` (a session dict)."""

    def __init__(self, cell: Cell, seed: int = 0, place_tolerance_mm: float = 20.0,
                 pixel_correlation: float = 0.0, noise_seed: int | None = None,
                 noise_scale: float = 1.0):
        """``noise_seed``: the pendant's and the camera's noise from a stream of its own (the
        places, the belt's runs and the tolerances stay those of ``seed``; a Monte Carlo of one
        design: :mod:`studies.bench.commission_mc`); ``noise_scale`` multiplies both σ (0:
        noise-free observations)."""
        if not 0.0 <= pixel_correlation < 1.0:
            raise ValueError(f"pixel_correlation must lie in [0, 1), got {pixel_correlation}")
        self.cell = cell
        self.rng = np.random.default_rng([seed, 0x0BE])
        self.noise_rng = self.rng if noise_seed is None else np.random.default_rng([noise_seed, 0x401])
        self.noise_scale = float(noise_scale)
        self.tol = place_tolerance_mm
        self.rho = float(pixel_correlation)
        self.doc = copy.deepcopy(cell.session)
        self.doc["observations"] = []
        self.encoder = int(cell.encoder_ref)          # unwrapped; readings modulo 2^bits
        self.modulus = 1 << cell.config.encoder_bits
        self.n_targets = 0
        self.skipped = 0
        self.skipped_sightings = 0

    @property
    def n_touches(self) -> int:
        return sum(o["type"] == "touch" for o in self.doc["observations"])

    def _to_robot(self, p_belt):
        H = self.cell.belt_to_robot
        return H[:3, :3] @ np.asarray(p_belt, float) + H[:3, 3]

    def _pixel(self, p_belt):
        Hinv = np.linalg.inv(self.cell.camera_to_belt)
        return self.cell.camera.project(Hinv[:3, :3] @ p_belt + Hinv[:3, 3])[0]

    def _pixel_noise(self, n: int):
        """(n, 2) pixel errors of one target's ``n`` sightings (see the module docstring)."""
        sigma, rng = self.cell.config.pixel_noise_px * self.noise_scale, self.noise_rng
        common = rng.normal(0, sigma * np.sqrt(self.rho), 2) if self.rho else 0.0
        return [common + rng.normal(0, sigma * np.sqrt(1.0 - self.rho), 2) for _ in range(n)]

    def _sight(self, y, h):
        """Belt x where the target is sighted (somewhere in the view), its noisy pixel."""
        x_cam = float(self.cell.camera_to_belt[0, 3])
        for _ in range(200):
            x = x_cam + self.rng.uniform(-SIGHT_SPREAD_MM, SIGHT_SPREAD_MM)
            uv = self._pixel(np.array([x, y, h]))
            if self.cell.camera.in_image(uv, VIEW_MARGIN_PX)[0]:
                return x, uv + self._pixel_noise(1)[0]
        return None, None

    def _sight_at(self, y, h, xs):
        """[(counts after the first, noisy pixel)] of sightings at the belt x ``xs`` (each within
        the place tolerance, never upstream of the one before), the first one's belt x; the
        sightings the true camera cannot make are left out (None if none is left)."""
        f = self.cell.encoder_scale_mm_per_count
        x0 = float(xs[0]) + self.rng.uniform(-self.tol, self.tol)
        counts, out = 0, []
        noise = self._pixel_noise(len(xs))
        for i, (x_goal, e) in enumerate(zip(xs, noise, strict=True)):
            want = x0 if i == 0 else float(x_goal) + self.rng.uniform(-self.tol, self.tol)
            counts = max(counts, int(round((want - x0) / f)))
            uv = self._pixel(np.array([x0 + f * counts, y, h]))
            if self.cell.camera.in_image(uv, VIEW_MARGIN_PX)[0]:
                out.append((counts, uv + e))
            else:
                self.skipped_sightings += 1
        return (out, x0) if out else (None, None)

    def _touch(self, p_belt):
        """A touch observation's joints and TCP, or None where the true robot cannot go."""
        cfg, cell = self.cell.config, self.cell
        landed = self._to_robot(p_belt) + self.noise_rng.normal(
            0, cfg.touch_noise_mm * self.noise_scale, 3)
        joints = cell.true_robot.ik(landed)
        if cfg.joint_resolution_deg > 0:
            joints = np.round(joints / cfg.joint_resolution_deg) * cfg.joint_resolution_deg
        tcp = cell.nominal.fk(joints)
        if not (np.all(np.isfinite(joints)) and cell.nominal.within_limits(joints)
                and np.all(np.isfinite(tcp))):
            return None
        return [float(q) for q in joints], [float(v) for v in tcp]

    def step(self, y_belt_mm: float, height_mm: float, touch_x_belt_mm,
             sight_x_belt_mm=None) -> int:
        """Carry out one step; returns the number of touches made."""
        f = self.cell.encoder_scale_mm_per_count
        y = float(y_belt_mm) + self.rng.uniform(-self.tol, self.tol)
        h = float(height_mm)
        if sight_x_belt_mm:
            sights, x = self._sight_at(y, h, sorted(float(v) for v in sight_x_belt_mm))
        else:
            x, uv = self._sight(y, h)
            sights = None if x is None else [(0, uv)]
        if sights is None:
            self.skipped += len(touch_x_belt_mm)
            return 0
        tid = f"A{self.n_targets:03d}"
        self.n_targets += 1
        self.encoder += int(self.rng.integers(20_000, 200_000))       # the belt ran meanwhile
        obs = self.doc["observations"]
        seen_at = self.encoder
        for counts, uv in sights:
            self.encoder = seen_at + counts
            obs.append({"type": "sight", "target": tid, "height": h,
                        "encoder": self.encoder % self.modulus,
                        "pixel": [round(float(uv[0]), 4), round(float(uv[1]), 4)]})
        x_now, made = x + f * (self.encoder - seen_at), 0
        for x_goal in sorted(float(v) for v in touch_x_belt_mm):
            want = x_goal + self.rng.uniform(-self.tol, self.tol)
            counts = max(0, int(round((want - x_now) / f)))
            self.encoder += counts
            x_now = x + f * (self.encoder - seen_at)
            touch = self._touch([x_now, y, h])
            if touch is None:
                self.skipped += 1
                continue
            obs.append({"type": "touch", "target": tid, "height": h,
                        "encoder": self.encoder % self.modulus, "joints_deg": touch[0],
                        "tcp": [round(v, 4) for v in touch[1]]})
            made += 1
        return made

    # --- placements that do not follow the advice ------------------------------------
    def reach_span(self, y: float, h: float) -> tuple[float, float]:
        """(lo, hi) belt x the true robot reaches at (y, h), 5° inside the joint range."""
        xs = np.linspace(-1200.0, 1200.0, 481)
        pts = np.column_stack([xs, np.full_like(xs, y), np.full_like(xs, h)])
        H = self.cell.belt_to_robot
        ok = self.cell.true_robot.reachable(pts @ H[:3, :3].T + H[:3, 3], 5.0)
        return (float(xs[ok].min()), float(xs[ok].max())) if ok.any() else (0.0, 0.0)

    def random_step(self, y_range, heights_mm) -> int:
        y = float(self.rng.uniform(*y_range))
        h = float(self.rng.choice(heights_mm))
        lo, hi = self.reach_span(y, h)
        xs = np.sort(self.rng.uniform(lo, hi, int(self.rng.integers(1, 4))))
        return self.step(y, h, xs)

    def paper_procedure(self, y_range) -> int:
        """W1 at the belt centre touched near both ends of the workspace, W2 off its line once,
        two more targets across the belt once each (for the camera)."""
        lo_y, hi_y = y_range
        mid = 0.5 * (lo_y + hi_y)
        made = 0
        for y, where in ((mid, (0.1, 0.9)), (hi_y, (0.5,)), (lo_y, (0.3,)), (mid, (0.7,))):
            lo, hi = self.reach_span(y, 0.0)
            made += self.step(y, 0.0, [lo + (hi - lo) * u for u in where])
        return made

"""The virtual cell: a conveyor, a camera and a Delta robot whose true parameters are known.

It produces sessions the way a commissioning engineer collects them (docs/spec.md §7 defaults):
a target is put on the belt in the camera's view and sighted, the belt carries it into the
robot's workspace, and the engineer jogs the TCP onto it 1–3 times at different belt
positions (some targets sit on gauge blocks of known height). The touch lands within
``touch_noise_mm`` of the target, the controller reads the joint angles, and the pendant shows
the TCP of the nominal model. Held-out validation targets are sighted by the camera only; their
true positions at a later encoder reading are kept for scoring.

Every figure is a field of :class:`CellConfig`; the random generator is seeded.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from calib.calfile import Calibration
from calib.layout import DEFAULT_LAYOUT as _LAYOUT
from calib.layout import GAUGE_BLOCKS_MM
from kinematics.belt import belt_frame, belt_rotation, camera_looking_down, encoder_delta
from kinematics.camera import Camera
from kinematics.delta import DeltaGeometry

TRUTH_FORMAT = "sortcal-truth/1"

# how the simulated engineer works (figures of the procedure, not of the cell)
VIEW_SEARCH_HALF_MM = 320.0      # a new target is put down within ± this of the camera's x
VIEW_MARGIN_PX = 40.0            # ... and only where it lands this far inside the image
VIEW_PULL_TO_CENTRE = 0.9        # else its y is pulled this way towards the belt centre
REACH_SEARCH_HALF_MM = 1000.0    # reachable belt x searched within ± this of the belt centre
REACH_SEARCH_SAMPLES = 401
P_EXTRA_TOUCH = 0.6              # chance per pass that a target gets one more touch (≤ 3)
# the belt moves 10–100 mm between two sightings: drawn as counts of the default encoder
# (0.05 mm/count; the same draws as before) and converted to the cell's counts. In counts
# alone, a 1 mm/count cell jogged 200–2000 mm past its camera and its touches bunched
# downstream (median robot x +236 mm against +12)
JOG_COUNTS = (200, 2000)
JOG_COUNTS_MM_PER_COUNT = _LAYOUT.encoder_mm_per_count
WRAP_START_COUNTS = (100_000, 400_000)   # with encoder_wrap: start this far below 2^bits
VALIDATION_SPREAD_COUNTS = 10_000_000    # held-out sightings spread over this many counts
MAX_TRIES = 100                  # draws before a placement is given up as impossible


@dataclass
class CellConfig:
    """Figures of a simulated cell (mm, deg, px). Defaults follow docs/spec.md §7; the layout
    figures (belt, camera, encoder, gauge blocks) come from :mod:`calib.layout`."""

    seed: int = 0
    # belt
    belt_yaw_deg: float = 1.0            # X_C against robot x, about robot z
    belt_pitch_deg: float = 0.25         # belt running slightly downhill/uphill
    belt_roll_deg: float = 0.2           # belt surface tilted across its width
    belt_z_mm: float = _LAYOUT.belt_z_mm
    belt_center_y_mm: float = _LAYOUT.belt_center_y_mm
    belt_width_mm: float = _LAYOUT.belt_width_mm
    target_margin_mm: float = _LAYOUT.edge_margin_mm   # keep targets this far from the belt edges
    # encoder
    encoder_scale_mm_per_count: float = _LAYOUT.encoder_mm_per_count
    encoder_scale_spread: float = 0.01   # true scale = nominal × (1 ± spread), uniform
    encoder_bits: int = 32
    encoder_wrap: bool = False           # start just below 2^bits so the counter wraps
    # camera
    camera_upstream_mm: float = _LAYOUT.camera_upstream_mm
    camera_height_mm: float = _LAYOUT.camera_height_mm
    camera_position_sigma_mm: float = 5.0
    camera_rotation_sigma_deg: float = 1.0
    camera_roll_deg: float = 0.0         # the camera turned about its view axis (90: v along the belt)
    focal_mm: float = 16.0
    pixel_um: float = 4.8
    image_size: tuple = (2592, 2048)
    dist: tuple = (-0.03, 0.01, 0.0, 0.0, 0.0)
    # robot
    nominal: dict = field(default_factory=lambda: {
        "base_radius": 200.0, "platform_radius": 50.0, "upper_arm": 400.0, "forearm": 950.0,
        "azimuth_deg": [0.0, 120.0, 240.0], "tool": [0.0, 0.0, -50.0]})
    delta_error_scale: float = 1.0       # multiplies every σ below (0 = nominal robot)
    radius_sigma_mm: float = 1.0
    upper_arm_sigma_mm: float = 0.5
    forearm_sigma_mm: float = 1.0
    azimuth_sigma_deg: float = 0.1       # legs 2 and 3; leg 1 defines the robot x axis
    joint_offset_sigma_deg: float = 0.15
    tool_sigma_mm: float = 1.0
    joint_margin_deg: float = 5.0        # touches and validation targets stay inside by this
    # session
    n_targets: int = 25
    n_touches: int = 55                  # each target is touched 1–3 times
    touch_heights_mm: tuple = GAUGE_BLOCKS_MM[:1] + GAUGE_BLOCKS_MM   # drawn uniformly: the belt twice
    sighting: str = "pixel"              # "pixel", "camera_xyz" or "both"
    sightings_per_target: int = 1
    touch_noise_mm: float = 0.25         # σ per axis of where the TCP lands on the target
    pixel_noise_px: float = 0.3
    xyz_noise_lateral_mm: float = 0.1   # a target-board pose at ~0.9 m: lateral is good,
    xyz_noise_depth_mm: float = 0.4     # depth along the ray is several times worse
    joint_resolution_deg: float = 0.001
    noise_seed: int | None = None        # measurement noise from its own stream (fixed truth)
    misplaced_touches: int = 0           # touches placed this far off their target (gross errors)
    misplace_mm: float = 20.0
    # held-out validation
    n_validation: int = 200
    validation_height_mm: tuple = (0.0, 150.0)


def _small_rotation(rng, sigma_deg) -> np.ndarray:
    w = np.radians(rng.normal(0, sigma_deg, 3))
    angle = np.linalg.norm(w)
    if angle < 1e-15:
        return np.eye(3)
    k = w / angle
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


@dataclass
class Cell:
    """A simulated cell: the truth, a session (as a JSON-able dict) and held-out targets."""

    config: CellConfig
    nominal: DeltaGeometry
    true_robot: DeltaGeometry
    belt_to_robot: np.ndarray
    camera_to_belt: np.ndarray
    camera: Camera
    encoder_scale_mm_per_count: float
    encoder_ref: int                      # raw reading at which target belt x are given
    session: dict
    # held-out arrays: id, encoder_seen, encoder_now, height, pixel, camera_xyz, target_robot,
    # belt_seen
    validation: dict
    targets_belt: np.ndarray              # (T,3) calibration targets at encoder_ref
    misplaced: list = field(default_factory=list)   # observation indices of gross touch errors

    def truth_calibration(self) -> Calibration:
        """The true cell as a calibration (what a perfect calibration would give)."""
        return Calibration(method="truth", belt_to_robot=self.belt_to_robot,
                           encoder_scale_mm_per_count=self.encoder_scale_mm_per_count,
                           nominal=self.nominal, encoder_bits=self.config.encoder_bits,
                           calibrated=self.true_robot, camera_to_belt=self.camera_to_belt,
                           camera=self.camera)

    def sightings_rows(self, kind: str | None = None) -> list[dict]:
        """Held-out rows in the ``sortcal predict`` input format (docs/spec.md §5)."""
        kind = kind or ("camera_xyz" if self.config.sighting == "camera_xyz" else "pixel")
        v = self.validation
        rows = []
        for i in range(len(v["id"])):
            row = {"id": v["id"][i], "encoder_seen": int(v["encoder_seen"][i]),
                   "encoder_now": int(v["encoder_now"][i]), "height": float(v["height"][i])}
            if kind == "pixel":
                row["u"], row["v"] = (float(x) for x in v["pixel"][i])
            else:
                row["cam_x"], row["cam_y"], row["cam_z"] = (float(x) for x in v["camera_xyz"][i])
            rows.append(row)
        return rows

    def truth_dict(self) -> dict:
        v = self.validation
        return {
            "format": TRUTH_FORMAT,
            "config": asdict(self.config),
            "belt_to_robot": self.belt_to_robot.tolist(),
            "camera_to_belt": self.camera_to_belt.tolist(),
            "encoder_scale_mm_per_count": self.encoder_scale_mm_per_count,
            "encoder": {"bits": self.config.encoder_bits, "signed": False},
            "encoder_ref": int(self.encoder_ref),
            "camera": self.camera.to_dict(),
            "robot": {"nominal": self.nominal.to_dict(), "true": self.true_robot.to_dict()},
            "targets": [{"id": tid, "belt_at_encoder_ref": p.tolist()} for tid, p in
                        zip(self.session_target_ids(), self.targets_belt, strict=False)],
            "misplaced_observations": list(self.misplaced),
            "validation": [{"id": v["id"][i], "encoder_now": int(v["encoder_now"][i]),
                            "target_robot": v["target_robot"][i].tolist()}
                           for i in range(len(v["id"]))],
        }

    def joint_state(self, problem):
        """The truth as a :class:`calib.joint.State` of ``problem`` (built on this cell's session).

        The joint fit keeps the tool at nominal (a gauge: the platform only translates), so the
        truth is expressed in that gauge: the tool error is moved into the belt plane offset,
        the camera position and the targets. Gauge-invariant quantities (commands, errors)
        are unchanged by this.
        """
        from calib.joint import State
        from calib.params import delta_vector

        H = self.belt_to_robot
        R_b = H[:3, :3].copy()
        tool_error = self.true_robot.tool - self.nominal.tool
        shift = R_b.T @ tool_error                       # the tool error in belt axes
        d = float(H[:3, 3] @ R_b[:, 2]) - shift[2]
        t_c = self.camera_to_belt[:3, 3] - np.r_[shift[0], shift[1], 0.0]
        delta = delta_vector(self.true_robot)
        delta[15:] = self.nominal.tool
        bits = self.config.encoder_bits
        travel = self.encoder_scale_mm_per_count * encoder_delta(
            np.asarray(problem.target_ref, dtype=np.int64), self.encoder_ref, bits)
        targets = self.targets_belt[:, :2] - shift[:2]
        targets = targets + np.column_stack([travel, np.zeros_like(travel)])
        return State(R_b, d, self.camera_to_belt[:3, :3].copy(), t_c,
                     self.encoder_scale_mm_per_count, delta, targets)

    def session_target_ids(self) -> list[str]:
        return [f"T{k:03d}" for k in range(len(self.targets_belt))]


class _Simulator:
    def __init__(self, cfg: CellConfig):
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        # gross errors draw from their own stream: a session with a mis-placed touch is the
        # clean session with that one touch moved, every other draw the same
        self.rng_gross = np.random.default_rng([cfg.seed, 20])
        # measurement noise (touch landing, pixel, camera point): with a noise_seed the truth
        # and layout stay those of `seed` while only the noise is drawn anew
        self.rng_noise = (self.rng if cfg.noise_seed is None
                          else np.random.default_rng([cfg.noise_seed, 0x5EED]))
        rng = self.rng
        self.nominal = DeltaGeometry.from_dict(cfg.nominal)
        self.true_robot = self._true_robot()
        # belt: rotate robot axes by yaw (z), pitch (y) and roll (x)
        R = belt_rotation(cfg.belt_yaw_deg, cfg.belt_pitch_deg, cfg.belt_roll_deg)
        self.belt_to_robot = belt_frame(R[:, 0], R[:, 2], [0.0, cfg.belt_center_y_mm, cfg.belt_z_mm])
        centre_robot = np.array([0.0, cfg.belt_center_y_mm, cfg.belt_z_mm])
        self.center_belt = self._robot_to_belt(centre_robot)
        self.center_belt[2] = 0.0
        # camera: looking down, image u along the belt travel
        f_px = cfg.focal_mm / (cfg.pixel_um * 1e-3)
        w, h = cfg.image_size
        self.camera = Camera([[f_px, 0, w / 2], [0, f_px, h / 2], [0, 0, 1]], list(cfg.dist), (w, h))
        H_vc = np.eye(4)
        H_vc[:3, :3] = (camera_looking_down(cfg.camera_roll_deg)
                        @ _small_rotation(rng, cfg.camera_rotation_sigma_deg))
        H_vc[:3, 3] = (self.center_belt + [-cfg.camera_upstream_mm, 0, cfg.camera_height_mm]
                       + rng.normal(0, cfg.camera_position_sigma_mm, 3))
        self.camera_to_belt = H_vc
        self.belt_to_camera = np.linalg.inv(H_vc)
        # encoder
        self.scale = cfg.encoder_scale_mm_per_count * (
            1 + rng.uniform(-cfg.encoder_scale_spread, cfg.encoder_scale_spread))
        self.modulus = 1 << cfg.encoder_bits
        if cfg.encoder_wrap:
            self.encoder = self.modulus - int(rng.integers(*WRAP_START_COUNTS))
        else:
            self.encoder = int(rng.integers(0, self.modulus // 4))
        self.encoder_ref = self.encoder   # unwrapped int; readings are taken modulo 2^bits
        self.misplaced: list[int] = []     # observation indices of gross touch errors

    def _true_robot(self) -> DeltaGeometry:
        cfg, rng, nom = self.cfg, self.rng, self.nominal
        s = cfg.delta_error_scale
        az = nom.azimuth_deg + np.r_[0.0, rng.normal(0, s * cfg.azimuth_sigma_deg, 2)]
        return nom.replace(
            base_radius=nom.base_radius + rng.normal(0, s * cfg.radius_sigma_mm, 3),
            upper_arm=nom.upper_arm + rng.normal(0, s * cfg.upper_arm_sigma_mm, 3),
            forearm=nom.forearm + rng.normal(0, s * cfg.forearm_sigma_mm, 3),
            azimuth_deg=az,
            joint_offset_deg=rng.normal(0, s * cfg.joint_offset_sigma_deg, 3),
            tool=nom.tool + rng.normal(0, s * cfg.tool_sigma_mm, 3))

    # --- geometry helpers -------------------------------------------------------------
    def _robot_to_belt(self, p):
        H = self.belt_to_robot
        return (np.asarray(p, dtype=float) - H[:3, 3]) @ H[:3, :3]

    def _belt_to_robot(self, p):
        H = self.belt_to_robot
        return np.asarray(p, dtype=float) @ H[:3, :3].T + H[:3, 3]

    def reading(self, unwrapped: int) -> int:
        return int(unwrapped % self.modulus)

    def _reachable(self, p_robot) -> bool:
        return bool(self.true_robot.reachable(p_robot, self.cfg.joint_margin_deg))

    def _belt_y(self, u=None):
        """A belt y inside the margins; ``u`` in [0, 1) picks the place across (else random)."""
        half = self.cfg.belt_width_mm / 2 - self.cfg.target_margin_mm
        u = self.rng.random() if u is None else u
        return self.center_belt[1] - half + 2 * half * u

    def _in_view_x(self, y, h):
        """A belt x (at the current encoder) where a point at (y, h) is well inside the image.

        Near the belt edges a raised target can fall outside the (narrower) view at its
        height; then y is pulled towards the belt centre until the camera sees it.
        Returns (x, y).
        """
        for _ in range(20):
            for _ in range(MAX_TRIES):
                x = self.camera_to_belt[0, 3] + self.rng.uniform(-VIEW_SEARCH_HALF_MM,
                                                                  VIEW_SEARCH_HALF_MM)
                uv = self._project([x, y, h])
                if self.camera.in_image(uv, margin_px=VIEW_MARGIN_PX)[0]:
                    return x, y
            y = self.center_belt[1] + VIEW_PULL_TO_CENTRE * (y - self.center_belt[1])
        raise RuntimeError("camera sees no part of the belt: check the camera figures")

    def _reach_span(self, y, h):
        """(lo, hi) belt x interval where a point at (y, h) is reachable by the true robot."""
        xs = self.center_belt[0] + np.linspace(-REACH_SEARCH_HALF_MM, REACH_SEARCH_HALF_MM,
                                               REACH_SEARCH_SAMPLES)
        pts = np.column_stack([xs, np.full_like(xs, y), np.full_like(xs, h)])
        ok = self.true_robot.reachable(self._belt_to_robot(pts), self.cfg.joint_margin_deg)
        if not np.any(ok):
            raise RuntimeError("the robot reaches no part of the belt: check the cell figures")
        return xs[ok].min(), xs[ok].max()

    def _reachable_xs(self, y, h, n, strata=None):
        """n sorted belt x positions where a point at (y, h) is reachable by the true robot.

        ``strata`` (n fractions in [0, 1)) places each draw in its own slice of the reachable
        span: a careful engineer spreads touches over the whole workspace.
        """
        lo, hi = self._reach_span(y, h)
        xs = []
        for k in range(n):
            for _ in range(10 * MAX_TRIES):
                u = self.rng.random() if strata is None else strata[k]
                x = lo + (hi - lo) * u
                if self._reachable(self._belt_to_robot([x, y, h])):
                    xs.append(x)
                    break
            else:
                raise RuntimeError("the robot reaches no part of the belt: check the cell figures")
        return np.sort(xs)

    def _project(self, p_belt):
        p_cam = self.belt_to_camera[:3, :3] @ np.asarray(p_belt) + self.belt_to_camera[:3, 3]
        return self.camera.project(p_cam)[0]

    def _sight(self, p_belt, kind):
        p_cam = self.belt_to_camera[:3, :3] @ np.asarray(p_belt) + self.belt_to_camera[:3, 3]
        if kind == "pixel":
            uv = self.camera.project(p_cam)[0] + self.rng_noise.normal(0, self.cfg.pixel_noise_px, 2)
            return {"pixel": [round(float(uv[0]), 4), round(float(uv[1]), 4)]}
        ray = p_cam / np.linalg.norm(p_cam)
        lateral = self.rng_noise.normal(0, self.cfg.xyz_noise_lateral_mm, 3)
        lateral -= (lateral @ ray) * ray
        noisy = p_cam + lateral + ray * self.rng_noise.normal(0, self.cfg.xyz_noise_depth_mm)
        return {"camera_xyz": [round(float(v), 4) for v in noisy]}

    def _touch(self, p_belt, misplaced=False):
        target = self._belt_to_robot(p_belt)
        if misplaced:   # a gross error: the engineer touched the wrong spot, in the belt plane
            a = self.rng_gross.uniform(0, 2 * math.pi)
            target = target + self.cfg.misplace_mm * (math.cos(a) * self.belt_to_robot[:3, 0]
                                                      + math.sin(a) * self.belt_to_robot[:3, 1])
        for _ in range(MAX_TRIES):
            landed = target + self.rng_noise.normal(0, self.cfg.touch_noise_mm, 3)
            joints = self.true_robot.ik(landed)
            res = self.cfg.joint_resolution_deg
            if res > 0:
                joints = np.round(joints / res) * res
            if self.nominal.within_limits(joints) and np.all(np.isfinite(self.nominal.fk(joints))):
                tcp = self.nominal.fk(joints)
                return {"joints_deg": [round(float(q), 6) for q in joints],
                        "tcp": [round(float(v), 4) for v in tcp]}
        raise RuntimeError("could not place a touch inside the joint range")

    def _sight_kinds(self):
        return {"pixel": ["pixel"], "camera_xyz": ["camera_xyz"],
                "both": ["pixel", "camera_xyz"]}[self.cfg.sighting]

    # --- the session ------------------------------------------------------------------
    def _touch_counts(self):
        cfg = self.cfg
        n_t, n_touch = cfg.n_targets, cfg.n_touches
        if not n_t <= n_touch <= 3 * n_t:
            raise ValueError(f"n_touches must lie in [n_targets, 3·n_targets], got {n_touch}")
        counts = np.ones(n_t, dtype=int)
        # the first target is touched twice at least (the paper's W1 needs two touches)
        extra = n_touch - n_t
        order = self.rng.permutation(n_t)
        while extra > 0:
            for k in order:
                if extra and counts[k] < 3 and self.rng.random() < P_EXTRA_TOUCH:
                    counts[k] += 1
                    extra -= 1
        if counts[0] < 2:
            k = int(np.argmax(counts))
            counts[k] -= 1
            counts[0] += 1
        return counts

    def session(self):
        cfg = self.cfg
        counts = self._touch_counts()
        # one stratum of the reachable span per touch, shuffled over the session
        total = int(counts.sum())
        strata = (self.rng.permutation(total) + self.rng.random(total)) / total
        used = 0
        misplaced = set(self.rng_gross.choice(total, size=min(cfg.misplaced_touches, total),
                                              replace=False).tolist()) if cfg.misplaced_touches else set()
        # targets spread across the belt width the same way
        across = (self.rng.permutation(len(counts)) + self.rng.random(len(counts))) / len(counts)
        observations, targets_belt = [], []
        for k, n_touch in enumerate(counts):
            tid = f"T{k:03d}"
            h = float(self.rng.choice(cfg.touch_heights_mm))
            y = self._belt_y(across[k])
            x_now, y = self._in_view_x(y, h)
            # belt coordinates at encoder_ref, with the encoder unwrapped
            x_ref = x_now - self.scale * (self.encoder - self.encoder_ref)
            targets_belt.append([x_ref, y, h])
            for _ in range(cfg.sightings_per_target):
                p = [x_ref + self.scale * (self.encoder - self.encoder_ref), y, h]
                if not self.camera.in_image(self._project(p), margin_px=VIEW_MARGIN_PX)[0]:
                    break     # the belt has carried it out of the view: no more sightings
                for kind in self._sight_kinds():
                    observations.append({"type": "sight", "target": tid, "height": h,
                                         "encoder": self.reading(self.encoder), **self._sight(p, kind)})
                jog_mm = int(self.rng.integers(*JOG_COUNTS)) * JOG_COUNTS_MM_PER_COUNT
                self.encoder += max(1, int(round(jog_mm / cfg.encoder_scale_mm_per_count)))
            mine = strata[used:used + int(n_touch)]
            first_touch = used
            used += int(n_touch)
            for j, x_touch in enumerate(self._reachable_xs(y, h, int(n_touch), mine)):
                travel = x_touch - (x_ref + self.scale * (self.encoder - self.encoder_ref))
                if travel > 0:
                    self.encoder += int(round(travel / self.scale))
                p = [x_ref + self.scale * (self.encoder - self.encoder_ref), y, h]
                bad = (first_touch + j) in misplaced
                observations.append({"type": "touch", "target": tid, "height": h,
                                     "encoder": self.reading(self.encoder),
                                     **self._touch(p, misplaced=bad)})
                if bad:
                    self.misplaced.append(len(observations) - 1)
        return observations, np.array(targets_belt)

    def validation(self):
        cfg = self.cfg
        n = cfg.n_validation
        out = {k: [] for k in ("id", "encoder_seen", "encoder_now", "height", "pixel",
                               "camera_xyz", "target_robot", "belt_seen")}
        base = self.encoder
        for i in range(n):
            h = float(self.rng.uniform(*cfg.validation_height_mm))
            y = self._belt_y()
            x_seen, y = self._in_view_x(y, h)
            x_now = self._reachable_xs(y, h, 1)[0]
            e_seen = base + int(self.rng.integers(0, VALIDATION_SPREAD_COUNTS))
            e_now = e_seen + int(round((x_now - x_seen) / self.scale))
            x_now = x_seen + self.scale * (e_now - e_seen)      # exact after rounding counts
            p_seen = np.array([x_seen, y, h])
            out["id"].append(f"V{i:04d}")
            out["encoder_seen"].append(self.reading(e_seen))
            out["encoder_now"].append(self.reading(e_now))
            out["height"].append(h)
            out["pixel"].append(self._sight(p_seen, "pixel")["pixel"])
            out["camera_xyz"].append(self._sight(p_seen, "camera_xyz")["camera_xyz"])
            out["target_robot"].append(self._belt_to_robot([x_now, y, h]))
            out["belt_seen"].append(p_seen)
        return {k: (np.array(v) if k != "id" else v) for k, v in out.items()}


def make_cell(config: CellConfig | None = None, **overrides) -> Cell:
    """Simulate a cell. ``make_cell(seed=3, n_targets=10)`` overrides single figures."""
    cfg = config or CellConfig()
    if overrides:
        cfg = CellConfig(**{**asdict(cfg), **overrides})
    sim = _Simulator(cfg)
    observations, targets_belt = sim.session()
    session = {
        "format": "sortcal-session/1",
        "units": {"length": "mm", "angle": "deg"},
        "robot": {"model": "delta", "nominal": dict(cfg.nominal)},
        "encoder": {"bits": cfg.encoder_bits, "signed": False},
        "camera": sim.camera.to_dict(),
        "observations": observations,
        "simulated": {"seed": cfg.seed, "noise_seed": cfg.noise_seed,
                      "generator": "sortcal studies.cell"},
    }
    validation = sim.validation()
    return Cell(cfg, sim.nominal, sim.true_robot, sim.belt_to_robot, sim.camera_to_belt,
                sim.camera, sim.scale, sim.reading(sim.encoder_ref), session, validation,
                targets_belt, sim.misplaced)

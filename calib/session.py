"""Read and validate a ``sortcal-session/1`` session (docs/spec.md §3): JSON file or CSV directory.

A :class:`Session` holds the observations as arrays, one block per kind:

- ``touches``: the TCP placed on a target by jogging (joints read by the controller, pendant
  TCP from the nominal model);
- ``sightings``: the camera seeing a target, as a pixel or as a camera-frame point.

Every problem with the input raises :class:`calib.errors.InputError` naming the file, the
observation (index in file order, 0-based) and the field.
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.errors import InputError
from calib.number_text import parse_float, parse_int
from kinematics.belt import encoder_delta
from kinematics.camera import Camera, monotone_radius_px
from kinematics.delta import DeltaGeometry
from kinematics.frozen import readonly

log = logging.getLogger(__name__)

SESSION_FORMAT = "sortcal-session/1"
TOUCH_TCP_TOLERANCE_MM = 0.05
MAX_ABS_NUMBER = 1e9            # no length, angle or pixel in a sortcal file is larger
PLAUSIBLE_ARM_MM = (10.0, 10000.0)   # a Delta's arms and radii, in millimetres
MIN_SIGHTING_RANGE_MM = 10.0    # a camera_xyz point nearer the lens than this is not a sighting
SAME_TARGET_TOLERANCE_MM = 60.0   # touches of one id off its belt line by more: not one mark
MAX_REFERENCE_TOUCHES = 50       # candidate reference touches per target id (cost n × 50)
MAX_ENCODER_BITS = 62            # a counter's readings and their differences fit in int64


def max_height_mm(nominal: DeltaGeometry) -> float:
    """The tallest height a target or lump can have: the nominal arms' reach (upper arm +
    forearm). The belt lies within the robot's reach below its base, so a point higher above
    the belt than the arms are long would stand above the base (a typo, or a file in µm)."""
    return float(np.max(np.asarray(nominal.upper_arm) + np.asarray(nominal.forearm)))


def _unreachable_hint(tcp, size: float) -> str:
    """What an unreachable pendant TCP most likely is: a file in metres, or a robot frame with
    z down (a Delta hangs above the belt: its TCP lies below the base, z < 0, docs/spec.md §1)."""
    if np.linalg.norm(tcp) < 0.05 * size:
        return " (is the file in metres? sortcal files use millimetres)"
    if tcp[2] > 0:
        return (" (it lies above the robot's base: is the controller's frame upside down? "
                "sortcal's robot z points up, from the belt to the base)")
    return ""


METRES_HEIGHT_MM = 1.0     # gauge blocks are centimetres tall: all heights under 1 mm is metres


def heights_in_metres(heights, distinct: int = 1) -> int | None:
    """The index of the tallest of ``heights`` (mm, NaN: none given) when they read as a
    column written in metres: at least ``distinct`` different heights above 0 and none reaching
    :data:`METRES_HEIGHT_MM`; else None. (A session's gauge blocks are centimetres tall: one is
    enough. Lumps vary in height, but a flat printed target has one thickness: a CSV of lumps
    or targets is judged on two different heights.)"""
    h = np.asarray(heights, float)
    given = h[np.isfinite(h) & (h > 0)]
    if not len(given) or given.max() >= METRES_HEIGHT_MM or len(np.unique(given)) < distinct:
        return None
    return int(np.nanargmax(np.where(np.isfinite(h), h, -np.inf)))


def metres_height_reason(tallest: float) -> str:
    return (f"every height is below {METRES_HEIGHT_MM:g} mm (the tallest {tallest:g}): is the "
            "file in metres? sortcal files use millimetres")


def _check_heights_not_metres(heights, wheres) -> None:
    """Heights written in metres (a 50 mm gauge block as 0.05) read as sub-millimetre shims:
    every target then sits on the belt, and the fit ended untrusted with 54–135 mm held-out
    errors and words about unidentified directions. Refused when some height is above 0 and
    none reaches :data:`METRES_HEIGHT_MM`, naming the tallest."""
    k = heights_in_metres(heights) if heights else None
    if k is not None:
        raise wheres[k].error("height", metres_height_reason(heights[k]))


def height_reason(height: float, nominal: DeltaGeometry) -> str | None:
    """Why ``height`` (mm) is not a height above a belt this robot works on; None if it is."""
    if height < 0:
        return f"height above the belt must be >= 0 mm, got {height}"
    top = max_height_mm(nominal)
    if height > top:
        return (f"{height:g} mm is taller than the robot's arms reach (upper arm + forearm = "
                f"{top:g} mm): no target or lump stands so high above the belt (a typo, or a "
                "file not in millimetres?)")
    return None


NOMINAL_FIELDS = ("base_radius", "platform_radius", "upper_arm", "forearm", "azimuth_deg", "tool")


def _freeze_arrays(block) -> None:
    """Every array field of a session or observation block replaced by a read-only copy (its dtype
    kept): :class:`Session` keeps data derived from them (:meth:`Session.touches_of`)."""
    for name in block.__dataclass_fields__:
        value = getattr(block, name)
        if isinstance(value, np.ndarray):
            object.__setattr__(block, name, readonly(value, value.dtype))


@dataclass(frozen=True)
class Touches:
    """Touch observations, N rows. Lengths mm, angles deg."""

    obs_index: np.ndarray      # (N,) index of the observation in the session
    target: np.ndarray         # (N,) index into Session.target_ids
    encoder: np.ndarray        # (N,) int64 raw readings
    height_mm: np.ndarray      # (N,)
    joints_deg: np.ndarray     # (N,3) controller readings
    tcp_mm: np.ndarray         # (N,3) pendant TCP (nominal model)
    given: np.ndarray | None = None   # (N,2) bool: joints_deg given, tcp given

    def __post_init__(self):
        _freeze_arrays(self)

    def __len__(self):
        return len(self.obs_index)

    @property
    def with_both(self) -> np.ndarray:
        """True for the touches that carried both joints_deg and tcp in the file."""
        if self.given is None:
            return np.ones(len(self), dtype=bool)
        return self.given[:, 0] & self.given[:, 1]


@dataclass(frozen=True)
class Sightings:
    """Camera sightings, N rows; ``pixel`` or ``camera_xyz`` is NaN where the other is used."""

    obs_index: np.ndarray      # (N,)
    target: np.ndarray         # (N,)
    encoder: np.ndarray        # (N,) int64
    height_mm: np.ndarray      # (N,)
    pixel: np.ndarray          # (N,2) px
    camera_xyz: np.ndarray     # (N,3) mm, camera frame

    def __post_init__(self):
        _freeze_arrays(self)

    def __len__(self):
        return len(self.obs_index)

    @property
    def is_pixel(self) -> np.ndarray:
        return np.isfinite(self.pixel[:, 0])


@dataclass(frozen=True)
class Session:
    """One calibration session, immutable: its arrays are read-only (:func:`_freeze_arrays`),
    so the touch groups it derives once cannot go stale; a changed session is a new one
    (``dataclasses.replace``)."""

    source: str
    nominal: DeltaGeometry
    encoder_bits: int
    encoder_signed: bool
    camera: Camera | None
    target_ids: list[str]
    target_height_mm: np.ndarray   # (T,)
    touches: Touches
    sightings: Sightings
    sha256: str = ""
    raw: dict = field(default_factory=dict, repr=False)
    duplicates: list[str] = field(default_factory=list)   # "observation 7 repeats observation 2"

    def __post_init__(self):
        _freeze_arrays(self)

    @property
    def n_observations(self) -> int:
        return len(self.touches) + len(self.sightings)

    def counts(self) -> dict:
        s = self.sightings
        return {"touch": len(self.touches), "sight_pixel": int(np.sum(s.is_pixel)),
                "sight_camera_xyz": int(np.sum(~s.is_pixel)), "targets": len(self.target_ids),
                "duplicates": len(self.duplicates)}

    @functools.cached_property
    def _touch_groups(self) -> list:
        target = self.touches.target
        order = np.argsort(target, kind="stable")
        bounds = np.searchsorted(target[order], np.arange(len(self.target_ids) + 1))
        return [order[bounds[j]:bounds[j + 1]] for j in range(len(self.target_ids))]

    def touches_of(self, k: int) -> np.ndarray:
        """Indices (file order) of the touches of target k."""
        return self._touch_groups[k]

    def touch_disagreement_mm(self) -> np.ndarray:
        """|FK_nominal(joints) − tcp| (mm) per touch (0 where only one of them was given)."""
        return np.linalg.norm(self.nominal.fk(self.touches.joints_deg) - self.touches.tcp_mm, axis=1)


# --- small validators ---------------------------------------------------------------------
def short_repr(value, limit: int = 60) -> str:
    """A bounded description of a bad value for an error message (never raises)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10 ** 30:
        return f"an integer of about {int(value.bit_length() * 0.30103) + 1} digits"
    try:
        text = repr(value)
    except (ValueError, RecursionError):   # int-str conversion limit, deep nesting
        text = f"a {type(value).__name__}"
    return text if len(text) <= limit else text[:limit] + "…"


_PLAIN_NUMBERS = (int, float)       # exact types: bool is not a number here


class _Where:
    """Carries the file and observation into every error."""

    def __init__(self, source, index=None, row=None):
        self.source, self.index, self.row = source, index, row
        self.no_height = False      # a CSV file without a 'height' column (0 mm assumed)

    def error(self, field_name, message):
        return InputError(message, source=self.source, index=self.index, field=field_name,
                          row=self.row)

    def label(self) -> str:
        if self.row is not None:
            return f"{Path(self.source).name} row {self.row}"
        return f"observation {self.index}"

    def number(self, value, field_name):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(field_name, f"expected a number, got {type(value).__name__} "
                                         f"{short_repr(value)}")
        if isinstance(value, float) and not math.isfinite(value):
            raise self.error(field_name, f"expected a finite number, got {value!r}")
        if abs(value) > MAX_ABS_NUMBER:
            raise self.error(field_name, f"{short_repr(value)} is out of range "
                                         f"(|value| <= {MAX_ABS_NUMBER:g})")
        return float(value)

    def vector(self, value, n, field_name) -> list[float]:
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise self.error(field_name, f"expected a list of {n} numbers, got {short_repr(value)}")
        if all(type(v) in _PLAIN_NUMBERS and -MAX_ABS_NUMBER <= v <= MAX_ABS_NUMBER for v in value):
            return [float(v) for v in value]          # the common case, fast (NaN fails <=)
        return [self.number(v, f"{field_name}[{i}]") for i, v in enumerate(value)]

    def integer(self, value, field_name):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(field_name, f"expected an integer, got {type(value).__name__} "
                                         f"{short_repr(value)}")
        if isinstance(value, float) and not (math.isfinite(value) and value.is_integer()):
            raise self.error(field_name, f"expected an integer, got {value!r}")
        if abs(value) >= 1 << 63:
            raise self.error(field_name, f"{short_repr(value)} does not fit in 64 bits")
        return int(value)


def _check_units(doc, where):
    units = doc.get("units", {"length": "mm", "angle": "deg"})
    if not isinstance(units, dict):
        raise where.error("units", "expected an object {\"length\": \"mm\", \"angle\": \"deg\"}")
    for key, want in (("length", "mm"), ("angle", "deg")):
        got = units.get(key, want)
        if got != want:
            raise where.error(f"units.{key}", f"unsupported unit {short_repr(got)}: sortcal files "
                                              f"use {want!r}")


# plausible range per geometry field (mm or deg); lengths outside say "wrong units"
GEOMETRY_RANGES = {"base_radius": PLAUSIBLE_ARM_MM, "platform_radius": (0.0, PLAUSIBLE_ARM_MM[1]),
                   "upper_arm": PLAUSIBLE_ARM_MM, "forearm": PLAUSIBLE_ARM_MM,
                   "azimuth_deg": (-720.0, 720.0), "joint_offset_deg": (-90.0, 90.0),
                   "tool": (-PLAUSIBLE_ARM_MM[1], PLAUSIBLE_ARM_MM[1])}


def parse_geometry(block, where, prefix, joint_limits_deg=None) -> DeltaGeometry:
    """A ``robot.nominal`` or ``robot.calibrated`` block, every number checked for type,
    length and plausibility (a 0.4 mm upper arm is a file in metres)."""
    if not isinstance(block, dict):
        raise where.error(prefix, "missing or not an object")
    values = {}
    for name in (*NOMINAL_FIELDS, "joint_offset_deg"):
        if name not in block:
            if name in ("joint_offset_deg", "tool") and prefix.endswith("calibrated"):
                continue
            if name == "joint_offset_deg":
                continue
            raise where.error(f"{prefix}.{name}", "missing")
        v, key = block[name], f"{prefix}.{name}"
        per_leg = name in ("azimuth_deg", "tool") or isinstance(v, (list, tuple))
        values[name] = where.vector(v, 3, key) if per_leg else where.number(v, key)
        lo, hi = GEOMETRY_RANGES[name]
        arr = np.atleast_1d(values[name])
        if np.any(arr < lo) or np.any(arr > hi):
            unit = "deg" if name.endswith("_deg") else "mm"
            hint = " (is the file in metres? sortcal files use millimetres)" if (
                unit == "mm" and np.any(np.abs(arr) < lo)) else ""
            raise where.error(key, f"{arr.tolist()} {unit} is not a plausible Delta value "
                                   f"(expected {lo:g}..{hi:g} {unit}){hint}")
    try:
        return DeltaGeometry.from_dict(values, joint_limits_deg=joint_limits_deg)
    except ValueError as exc:
        raise where.error(prefix, str(exc)) from None


def parse_robot(doc, where) -> DeltaGeometry:
    robot = doc.get("robot")
    if not isinstance(robot, dict):
        raise where.error("robot", "missing or not an object")
    if robot.get("model", "delta") != "delta":
        raise where.error("robot.model", f"unsupported robot model {short_repr(robot.get('model'))}")
    limits = robot.get("joint_limits_deg")
    if limits is not None:
        limits = where.vector(limits, 2, "robot.joint_limits_deg")
        if not limits[0] < limits[1]:
            raise where.error("robot.joint_limits_deg", "expected [min, max] with min < max")
        limits = tuple(limits)
    return parse_geometry(robot.get("nominal"), where, "robot.nominal", limits)


def parse_encoder(doc, where) -> tuple[int, bool]:
    enc = doc.get("encoder", {"bits": 32, "signed": False})
    if not isinstance(enc, dict):
        raise where.error("encoder", "expected an object {\"bits\": 32, \"signed\": false}")
    bits = where.integer(enc.get("bits", 32), "encoder.bits")
    if not 1 <= bits <= MAX_ENCODER_BITS:
        raise where.error("encoder.bits", f"expected 1..{MAX_ENCODER_BITS}, got {bits}")
    signed = enc.get("signed", False)
    if not isinstance(signed, bool):
        raise where.error("encoder.signed", f"expected true or false, got {short_repr(signed)}")
    return bits, signed


def encoder_range(bits: int, signed: bool) -> tuple[int, int]:
    """[lo, hi) of the readings a ``bits``-bit counter can give (docs/spec.md §1)."""
    return (-(1 << (bits - 1)), 1 << (bits - 1)) if signed else (0, 1 << bits)


MIN_LENS_REGION = 0.5      # a found valid region reaches at least this share of the farthest corner
ROUND_TRIP_TOL_PX = 1e-3   # pixels of the valid region, undistorted and projected again


def check_camera(camera: Camera | None, where) -> Camera | None:
    """A plausible image size and a lens that inverts monotonically over its valid region
    (docs/spec.md §13): the ``valid_radius_px`` the file gives, else the largest disc around the
    principal point where it does (:func:`kinematics.camera.monotone_radius_px`). Returns the
    camera with that region set (None: the whole image); pixels outside it are refused."""
    if camera is None:
        return None
    w, h = camera.image_size
    if not (w <= 100_000 and h <= 100_000):
        raise where.error("camera.image_size", f"expected 1..100000 pixels, got {[w, h]}")
    fold = monotone_radius_px(camera.K, camera.dist, camera.image_size)
    given = camera.valid_radius_px
    if given is not None and fold is not None and fold < given:
        raise where.error("camera.valid_radius_px", (
            f"the distortion stops inverting monotonically {fold:.1f} px from the principal point, "
            f"inside the valid radius {given:g} px the file gives"))
    radius = given if given is not None else fold
    reach = _corner_reach_px(camera)
    if given is None and fold is not None and fold < MIN_LENS_REGION * reach:
        raise where.error("camera.dist", (
            f"the distortion cannot be inverted monotonically beyond {fold:.1f} px of the "
            f"principal point, less than {MIN_LENS_REGION:.0%} of the way to the farthest image "
            f"corner ({reach:.0f} px): implausible coefficients"))
    if radius is not None and radius >= reach:
        radius = None                            # the whole image
    camera = dataclasses.replace(camera, valid_radius_px=radius)
    _check_round_trip(camera, where)
    if radius is not None and given is None:
        log.info("%s: the camera's distortion inverts monotonically within %.1f px of the principal "
                 "point; pixels beyond are refused", where.source, radius)
    return camera


def _corner_reach_px(camera: Camera) -> float:
    """Distance (px) from the principal point to the farthest image corner."""
    w, h = camera.image_size
    cx, cy = camera.K[0, 2], camera.K[1, 2]
    return float(max(np.hypot(u - cx, v - cy) for u in (0.0, w - 1.0) for v in (0.0, h - 1.0)))


def _check_round_trip(camera: Camera, where) -> None:
    """A 9×9 grid over the image and 64 pixels on the edge of the valid region (those of them in
    it), undistorted and projected again, come back within :data:`ROUND_TRIP_TOL_PX`."""
    w, h = camera.image_size
    u, v = np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 9))
    px = np.column_stack([u.ravel(), v.ravel()])
    if camera.valid_radius_px is not None:
        a = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        edge = camera.K[:2, 2] + 0.999 * camera.valid_radius_px * np.column_stack([np.cos(a), np.sin(a)])
        px = np.concatenate([px, edge])
    px = px[camera.in_valid_region(px)]
    with np.errstate(all="ignore"):
        xy = camera.normalized_rays(px)
        back = camera.project(np.column_stack([xy, np.ones(len(xy))]))
        err = np.linalg.norm(back - px, axis=1)
    bad = ~(err <= ROUND_TRIP_TOL_PX)
    if np.any(bad):
        k = int(np.argmax(np.where(np.isfinite(err), err, np.inf)))
        raise where.error("camera.dist", f"the distortion cannot be inverted at pixel "
                                         f"{px[k].round(1).tolist()} (it comes back {err[k]:.3g} px "
                                         f"away): implausible coefficients")


def lens_region_text(camera: Camera) -> str:
    """Where a camera's pixels may lie, for messages."""
    if camera.valid_radius_px is None:
        return f"the image {list(camera.image_size)}"
    return (f"the lens's valid region (within {camera.valid_radius_px:.1f} px of the principal "
            f"point [{camera.K[0, 2]:.1f}, {camera.K[1, 2]:.1f}]: beyond it the distortion does not "
            f"invert monotonically, or the camera block limits it there) inside the image "
            f"{list(camera.image_size)}")


def parse_camera(doc, where) -> Camera | None:
    cam = doc.get("camera")
    if cam is None:
        return None
    if not isinstance(cam, dict):
        raise where.error("camera", "expected an object with K, dist, image_size")
    if "K" not in cam:
        raise where.error("camera.K", "missing")
    K = cam["K"]
    if not isinstance(K, list) or len(K) != 3:
        raise where.error("camera.K", "expected a 3x3 list of numbers")
    K = np.array([where.vector(row, 3, f"camera.K[{i}]") for i, row in enumerate(K)])
    dist = cam.get("dist", [0, 0, 0, 0, 0])
    if not isinstance(dist, list):
        raise where.error("camera.dist", "expected a list [k1, k2, p1, p2, k3, ...] (OpenCV's order)")
    from kinematics.camera import dist_size_problem
    problem = dist_size_problem(len(dist))
    if problem:
        raise where.error("camera.dist", problem)
    dist = where.vector(dist, len(dist), "camera.dist")
    if "image_size" not in cam:
        raise where.error("camera.image_size", "missing")
    size = cam["image_size"]
    if not isinstance(size, list) or len(size) != 2:
        raise where.error("camera.image_size", "expected [width, height] in pixels")
    size = [where.integer(v, f"camera.image_size[{i}]") for i, v in enumerate(size)]
    covariance = parse_camera_covariance(cam, where)
    radius = cam.get("valid_radius_px")
    if radius is not None:
        radius = where.number(radius, "camera.valid_radius_px")
        if radius <= 0:
            raise where.error("camera.valid_radius_px", f"expected a distance > 0 px, got {radius:g}")
    try:
        return Camera(K, dist, tuple(size), covariance, radius)
    except ValueError as exc:
        raise where.error("camera", str(exc)) from None


def parse_camera_covariance(cam: dict, where) -> dict | None:
    """The optional ``camera.covariance`` block (``sortcal intrinsics`` writes it): names + matrix."""
    cov = cam.get("covariance")
    if cov is None:
        return None
    from kinematics.camera import check_covariance
    try:
        return check_covariance(cov)
    except (ValueError, TypeError) as exc:
        raise where.error("camera.covariance", str(exc)) from None


# --- observations ---------------------------------------------------------------------------
class _Builder:
    """Collects validated observations; targets get indices in order of first appearance.

    Per-observation checks (types, ranges, heights) run as each observation is added; the
    kinematic checks (joint range, nominal FK/IK, joints/TCP agreement, one mark per target id)
    run over all touches at once in :meth:`build`.
    """

    def __init__(self, source, nominal, bits, signed, camera):
        self.source, self.nominal, self.bits, self.signed, self.camera = (
            source, nominal, bits, signed, camera)
        self.encoder_lo, self.encoder_hi = encoder_range(bits, signed)
        self.seq = -1
        self.target_ids: list[str] = []
        self.target_of: dict[str, int] = {}
        self.heights: list[float] = []
        self.height_first: list[str] = []
        self.seen: dict[tuple, str] = {}
        self.duplicates: list[str] = []
        self.t = {k: [] for k in ("where", "obs_index", "target", "encoder", "height", "joints",
                                  "tcp")}
        self.s = {k: [] for k in ("where", "obs_index", "target", "encoder", "height", "pixel",
                                  "xyz")}

    def _common(self, obs, where):
        if "target" not in obs:
            raise where.error("target", "missing")
        target = obs["target"]
        if isinstance(target, bool) or not isinstance(target, (str, int)):
            raise where.error("target", f"expected an id string, got {short_repr(target)}")
        target = target if isinstance(target, str) else str(where.integer(target, "target"))
        if not target.strip():
            raise where.error("target", "empty (a target id names the physical mark)")
        if "encoder" not in obs:
            raise where.error("encoder", "missing")
        encoder = where.integer(obs["encoder"], "encoder")
        if not self.encoder_lo <= encoder < self.encoder_hi:
            raise where.error("encoder", f"reading {encoder} outside the {self.bits}-bit "
                                         f"{'signed' if self.signed else 'unsigned'} range")
        height = where.number(obs.get("height", 0.0), "height")
        reason = height_reason(height, self.nominal)
        if reason:
            raise where.error("height", reason)
        if target not in self.target_of:
            self.target_of[target] = len(self.target_ids)
            self.target_ids.append(target)
            self.heights.append(height)
            self.height_first.append(where.label())
        k = self.target_of[target]
        if abs(self.heights[k] - height) > 1e-6:
            hint = (f" ({Path(where.source).name} has no 'height' column, so 0 mm is assumed)"
                    if where.no_height else "")
            raise where.error("height", f"target {target!r} has height {height} mm here but "
                                        f"{self.heights[k]} mm at {self.height_first[k]}{hint}")
        return k, encoder, height

    def add(self, obs, where):
        if not isinstance(obs, dict):
            raise where.error("type", "observation must be an object")
        kind = obs.get("type")
        if kind not in ("touch", "sight"):
            raise where.error("type", f"expected 'touch' or 'sight', got {short_repr(kind)}")
        k, encoder, height = self._common(obs, where)
        self.seq += 1   # observation number across all the session's files
        values = self._touch(obs, where) if kind == "touch" else self._sight(obs, where)
        key = (kind, k, encoder, height, *(None if v is None else tuple(v) for v in values))
        if key in self.seen:
            self.duplicates.append(f"{where.label()} repeats {self.seen[key]}")
            return
        self.seen[key] = where.label()
        block = self.t if kind == "touch" else self.s
        names, sizes = (("joints", "tcp"), (3, 3)) if kind == "touch" else (("pixel", "xyz"), (2, 3))
        filled = [[math.nan] * n if v is None else v for v, n in zip(values, sizes, strict=True)]
        for name, value in zip(("where", "obs_index", "target", "encoder", "height", *names),
                               (where, self.seq, k, encoder, height, *filled), strict=True):
            block[name].append(value)

    def _touch(self, obs, where):
        joints, tcp = obs.get("joints_deg"), obs.get("tcp")
        if joints is None and tcp is None:
            raise where.error("joints_deg", "a touch needs joints_deg [3] and/or tcp [3]")
        joints = None if joints is None else where.vector(joints, 3, "joints_deg")
        tcp = None if tcp is None else where.vector(tcp, 3, "tcp")
        return joints, tcp

    def _sight(self, obs, where):
        pixel, xyz = obs.get("pixel"), obs.get("camera_xyz")
        if (pixel is None) == (xyz is None):
            raise where.error("pixel", "a sighting needs exactly one of pixel [u, v] or camera_xyz [3]")
        if pixel is not None:
            pixel = where.vector(pixel, 2, "pixel")
            if self.camera is None:
                raise where.error("pixel", "a pixel sighting needs the session's camera "
                                           "intrinsics (top-level 'camera' block)")
            return pixel, None              # inside the image: checked in build()
        xyz = where.vector(xyz, 3, "camera_xyz")
        if xyz[2] <= 0:
            raise where.error("camera_xyz", "the point must lie in front of the camera (z > 0)")
        if math.hypot(*xyz) < MIN_SIGHTING_RANGE_MM:
            raise where.error("camera_xyz", f"{xyz} lies {math.hypot(*xyz):.3g} mm from "
                                            "the camera: not a sighting (is the file in metres? "
                                            "sortcal files use millimetres)")
        return None, xyz

    def build(self, raw, sha) -> Session:
        def arr(values, shape, dtype=float):
            return np.array(values, dtype=dtype).reshape(shape)

        t, s = self.t, self.s
        _check_heights_not_metres(t["height"] + s["height"], t["where"] + s["where"])
        joints, tcp = arr(t["joints"], (-1, 3)), arr(t["tcp"], (-1, 3))
        given = np.column_stack([np.isfinite(joints[:, 0]), np.isfinite(tcp[:, 0])])
        joints, tcp = _TouchCheck(self.nominal, t["where"], joints, tcp, given).run()
        touches = Touches(arr(t["obs_index"], (-1,), int), arr(t["target"], (-1,), int),
                          arr(t["encoder"], (-1,), np.int64), arr(t["height"], (-1,)),
                          joints, tcp, given.reshape(-1, 2))
        _check_one_mark_per_target(touches, t["where"], self.target_ids, self.bits, self.signed)
        sightings = Sightings(arr(s["obs_index"], (-1,), int), arr(s["target"], (-1,), int),
                              arr(s["encoder"], (-1,), np.int64), arr(s["height"], (-1,)),
                              arr(s["pixel"], (-1, 2)), arr(s["xyz"], (-1, 3)))
        self._check_pixels(sightings, s["where"])
        if self.duplicates:
            log.warning("%s: %d exact duplicate observation(s) counted once: %s%s", self.source,
                        len(self.duplicates), "; ".join(self.duplicates[:5]),
                        " …" if len(self.duplicates) > 5 else "")
        return Session(self.source, self.nominal, self.bits, self.signed, self.camera,
                       list(self.target_ids), np.array(self.heights, dtype=float),
                       touches, sightings, sha, raw, list(self.duplicates))


    def _check_pixels(self, sightings, wheres) -> None:
        px = sightings.is_pixel
        if not np.any(px):
            return
        inside = self.camera.in_valid_region(np.where(px[:, None], sightings.pixel, 0.0))
        bad = px & ~inside
        if np.any(bad):
            i = int(np.argmax(bad))
            raise wheres[i].error("pixel", f"{sightings.pixel[i].tolist()} lies outside "
                                           f"{lens_region_text(self.camera)}")


class _TouchCheck:
    """The kinematic checks of all touches at once (numpy FK/IK over the nominal model)."""

    def __init__(self, nominal, wheres, joints, tcp, given):
        self.nominal, self.wheres = nominal, wheres
        self.joints, self.tcp, self.given = joints, tcp, given.reshape(-1, 2)

    def fail(self, bad, field_name, message):
        """Raise for the first True of ``bad`` (file order); ``message(i)`` words it."""
        if np.any(bad):
            i = int(np.argmax(bad))
            raise self.wheres[i].error(field_name, message(i))

    def run(self):
        nom, joints, tcp = self.nominal, self.joints, self.tcp
        has_j, has_p = self.given[:, 0], self.given[:, 1]
        lo, hi = nom.joint_limits_deg
        self.fail(has_j & ~nom.within_limits(joints), "joints_deg",
                  lambda i: f"{joints[i].tolist()} outside the joint range [{lo}, {hi}] deg")
        self._radians(joints, has_j)
        ik = nom.ik(tcp) if len(tcp) else np.zeros((0, 3))
        reach = nom.within_limits(ik)
        size = float(np.max(nom.upper_arm + nom.forearm))
        self.fail(has_p & ~reach, "tcp", lambda i: f"{tcp[i].tolist()} mm is not reachable by the "
                  "nominal robot" + _unreachable_hint(tcp[i], size))
        joints = np.where(has_j[:, None], joints, ik)
        fk = nom.fk(joints) if len(joints) else np.zeros((0, 3))
        self.fail(~np.all(np.isfinite(fk), axis=1), "joints_deg",
                  lambda i: f"{joints[i].tolist()} gives no assembly of the nominal robot")
        tcp = np.where(has_p[:, None], tcp, fk)
        gap = np.linalg.norm(fk - tcp, axis=1)
        self.fail(gap > TOUCH_TCP_TOLERANCE_MM, "tcp",
                  lambda i: f"joints_deg and tcp disagree by {gap[i]:.3f} mm under the nominal "
                            f"model (tolerance {TOUCH_TCP_TOLERANCE_MM} mm)")
        return joints, tcp

    def _radians(self, joints, has_j):
        """Joint readings in radians under a "deg" label: every joint of 3 or more touches
        within ±2π degrees is a session whose robot never moved more than 6°."""
        if np.sum(has_j) >= 3 and np.max(np.abs(joints[has_j])) <= 2 * math.pi + 1e-9:
            self.fail(has_j, "joints_deg", lambda i: (
                f"every joint reading of the {int(np.sum(has_j))} touches lies within ±2π "
                f"(this one {joints[i].tolist()}): these look like radians; sortcal files use "
                "degrees"))


def _pairs_with_references(target, n_targets, limit=MAX_REFERENCE_TOUCHES):
    """(touch, reference) index pairs within each target: every touch against each of the
    first ``limit`` touches (file order) of its target, itself included."""
    order = np.argsort(target, kind="stable")
    counts = np.bincount(target, minlength=n_targets)
    starts = np.cumsum(counts) - counts
    slot = np.arange(min(limit, int(counts.max())))
    ok = slot[None, :] < counts[target][:, None]
    ref = order[np.minimum(starts[target][:, None] + slot[None, :], len(target) - 1)]
    touch = np.broadcast_to(np.arange(len(target))[:, None], ok.shape)
    return touch[ok], ref[ok]


def _best_references(target, ref, agree, n):
    """Per target, the reference touch most other touches agree with (ties: file order)."""
    support = np.full(n, -1.0)
    support[np.unique(ref)] = 0.0
    np.add.at(support, ref, agree)
    best = np.full(int(target.max()) + 1, -1)
    ranked = np.lexsort((np.arange(n), -support, target))   # by target, most support first
    first_of_target = np.r_[True, np.diff(target[ranked]) != 0]
    best[target[ranked[first_of_target]]] = ranked[first_of_target]
    return best


def _check_one_mark_per_target(touches: Touches, wheres, target_ids, bits, signed) -> None:
    """The touches of one target id are one mark carried by the belt: P_i = P_j + Δ_ij·v with
    v (mm/count, robot frame) the same for every target. Per target, the touch most others
    agree with is the reference (not the first: a corrupted reading may be first). One touch
    off it is a gross observation (a corrupted encoder reading, a mis-placed touch) for the
    fit's outlier test to flag; two or more mean several physical marks share the id."""
    n = len(touches)
    if n < 2:
        return
    k = touches.target
    touch, ref = _pairs_with_references(k, len(target_ids))
    dn = np.asarray(encoder_delta(touches.encoder[touch], touches.encoder[ref], bits, signed),
                    dtype=float)
    dp = touches.tcp_mm[touch] - touches.tcp_mm[ref]
    use = (np.linalg.norm(dp, axis=1) > 20.0) & (dn != 0)
    known = len(np.unique(k[touch[use]])) >= 2   # else the belt's motion cannot be learnt:
    v = np.median(dp[use] / dn[use, None], axis=0) if known else np.zeros(3)
    off = np.linalg.norm(dp - dn[:, None] * v, axis=1)
    disagree = off > SAME_TARGET_TOLERANCE_MM + 0.03 * np.abs(dn) * np.linalg.norm(v)
    if not known:
        disagree &= dn == 0                      # only "same reading, another place" is sure
    best = _best_references(k, ref, ~disagree, n)
    mine = ref == best[k[touch]]                 # each touch against its target's reference
    bad = np.zeros(n, bool)
    bad[touch[mine]] = disagree[mine]
    off_best = np.zeros(n)
    off_best[touch[mine]] = off[mine]
    n_bad = np.bincount(k[bad], minlength=len(target_ids))
    bad &= n_bad[k] >= 2
    if np.any(bad):
        i = int(np.argmax(bad))
        raise wheres[i].error("target", (
            f"this touch of target {target_ids[k[i]]!r} lies {off_best[i]:.1f} mm off the belt "
            f"line through {wheres[best[k[i]]].label()} (the touch most of the id's "
            f"{int(np.sum(k == k[i]))} touches agree with), and {n_bad[k[i]] - 1} more touch(es) "
            "of the id do too: one target id must name one physical mark (a single touch off "
            "the line is left to the fit as a gross error)"))


def _header(doc, source) -> _Builder:
    where = _Where(source)
    if not isinstance(doc, dict):
        raise where.error("format", "a session must be a JSON object")
    if doc.get("format") != SESSION_FORMAT:
        raise where.error("format", f"expected {SESSION_FORMAT!r}, got {short_repr(doc.get('format'))}")
    _check_units(doc, where)
    nominal = parse_robot(doc, where)
    bits, signed = parse_encoder(doc, where)
    camera = check_camera(parse_camera(doc, where), where)
    return _Builder(source, nominal, bits, signed, camera)


MAX_INPUT_BYTES = 1 << 30      # 1 GiB: an hour's stream is ~100 MB; /dev/zero never ends


def read_bytes(path: Path) -> bytes:
    """The bytes of an input file (a FIFO such as ``<(…)`` too), at most
    :data:`MAX_INPUT_BYTES` (``/dev/zero`` was read until memory ran out)."""
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_INPUT_BYTES + 1)
        if len(data) > MAX_INPUT_BYTES:
            raise InputError(f"larger than {MAX_INPUT_BYTES >> 30} GiB: not a file sortcal "
                             "reads (a device such as /dev/zero?)", source=str(path))
        return data
    except IsADirectoryError:
        raise InputError("is a directory, expected a file", source=str(path)) from None
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", source=str(path)) from None


def parse_json_bytes(data: bytes, source: str):
    """json.loads with every failure as an InputError: bad syntax or encoding, integers past
    Python's digit limit, nesting deeper than the parser's recursion limit."""
    try:
        return json.loads(data)
    except RecursionError:
        raise InputError("not valid JSON: nested too deeply", source=source) from None
    except ValueError as exc:       # JSONDecodeError, UnicodeDecodeError, int digit limit
        raise InputError(f"not valid JSON: {short_repr(str(exc), 200)}", source=source) from None


def _read_json(path: Path):
    data = read_bytes(path)
    return parse_json_bytes(data, str(path)), hashlib.sha256(data).hexdigest()


def session_from_dict(doc: dict, source: str = "<session>", sha256: str = "") -> Session:
    builder = _header(doc, source)
    observations = doc.get("observations")
    if not isinstance(observations, list):
        raise InputError("missing or not a list", source=source, field="observations")
    for i, obs in enumerate(observations):
        builder.add(obs, _Where(source, index=i))
    return builder.build(doc, sha256)


TOUCH_COLUMNS = ("target", "encoder", "height", "j1", "j2", "j3", "x", "y", "z")
SIGHT_COLUMNS = ("target", "encoder", "height", "u", "v", "cam_x", "cam_y", "cam_z")


def decode_csv(data: bytes, source: str) -> list[list[str]]:
    """Rows of a UTF-8 CSV file (header first); bad bytes, NUL and over-long fields refused
    (:class:`calib.csv_rows.CsvRows`, the decoder of the streaming STREAM reader too)."""
    from calib.csv_rows import CsvRows
    return [fields for _, fields in CsvRows(io.BytesIO(data), source)]


def check_header(header: list, source: str, known) -> None:
    """A column the reader uses must appear once: named twice (robot x and camera x both 'x'),
    which one holds the value is a guess."""
    seen = set()
    for name in header:
        if name in known and name in seen:
            raise InputError("column named twice in the header: which one holds the value?",
                             source=source, field=name)
        seen.add(name)


def _csv_number(text, where, col, integer=False):
    if text == "":
        return None
    try:
        value = parse_float(text)
    except ValueError:
        raise where.error(col, f"expected a number, got {short_repr(text)}") from None
    if not integer:
        return value
    try:
        exact = parse_int(text)
    except OverflowError:
        exact = 1 << 63
    except ValueError:
        raise where.error(col, f"expected an integer, got {short_repr(text)}") from None
    if abs(exact) >= 1 << 63:
        raise where.error(col, f"{short_repr(text)} does not fit in 64 bits")
    return exact


def _csv_observations(path: Path, kind: str, data: bytes):
    """Yield (where, observation dict) from touches.csv or sightings.csv."""
    rows = decode_csv(data, str(path))
    header = [h.strip() for h in rows[0]] if rows else []
    if "target" not in header or "encoder" not in header:
        raise InputError("header must name at least 'target' and 'encoder'", source=str(path))
    check_header(header, str(path), TOUCH_COLUMNS if kind == "touch" else SIGHT_COLUMNS)
    col = {name: i for i, name in reversed(list(enumerate(header)))}
    groups = ((("j1", "j2", "j3"), "joints_deg"), (("x", "y", "z"), "tcp")) if kind == "touch" \
        else ((("u", "v"), "pixel"), (("cam_x", "cam_y", "cam_z"), "camera_xyz"))
    for row_number, fields in enumerate(rows[1:], start=1):
        if not any(f.strip() for f in fields):
            continue                             # blank line
        where = _Where(str(path), row=row_number)
        where.no_height = "height" not in col

        def cell(name, fields=fields):
            i = col.get(name)
            return fields[i].strip() if i is not None and i < len(fields) else ""

        obs = {"type": kind, "target": cell("target"),
               "encoder": _csv_number(cell("encoder"), where, "encoder", integer=True)}
        for name in ("target", "encoder"):
            if obs[name] in ("", None):
                raise where.error(name, "empty")
        h = _csv_number(cell("height"), where, "height")
        if h is not None:
            obs["height"] = h
        for cols, key in groups:
            vals = [_csv_number(cell(c), where, c) for c in cols]
            if all(v is None for v in vals):
                continue
            for c, v in zip(cols, vals, strict=True):
                if v is None:
                    raise where.error(c, "empty while the other columns of the group are set")
            obs[key] = vals
        yield where, obs


def load_session(path) -> Session:
    """Load a session from a JSON file or a directory (``session.json`` + CSV files).

    A directory whose ``session.json`` already holds ``observations`` is read as JSON alone.
    Otherwise ``touches.csv`` (columns target, encoder, height, j1, j2, j3, x, y, z) and
    ``sightings.csv`` (target, encoder, height, u, v, cam_x, cam_y, cam_z) supply them.
    """
    path = Path(path)
    if path.is_dir():
        head = path / "session.json"
        doc, sha = _read_json(head)
        if isinstance(doc, dict) and "observations" in doc:
            return session_from_dict(doc, str(head), sha)
        builder = _header(doc, str(head))
        digest = hashlib.sha256(sha.encode())
        for name, kind in (("touches.csv", "touch"), ("sightings.csv", "sight")):
            csv_path = path / name
            if not csv_path.exists():
                continue
            data = read_bytes(csv_path)
            digest.update(data)
            for where, obs in _csv_observations(csv_path, kind, data):
                builder.add(obs, where)
        return builder.build(doc, digest.hexdigest())
    doc, sha = _read_json(path)
    return session_from_dict(doc, str(path), sha)

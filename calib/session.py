"""Read and validate a ``sortcal-session/1`` session (SPEC §3): JSON file or CSV directory.

A :class:`Session` holds the observations as arrays, one block per kind:

- ``touches``: the TCP placed on a target by jogging (joints read by the controller, pendant
  TCP from the nominal model);
- ``sightings``: the camera seeing a target, as a pixel or as a camera-frame point.

Every problem with the input raises :class:`calib.errors.InputError` naming the file, the
observation (index in file order, 0-based) and the field.
"""
from __future__ import annotations

import csv
import functools
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calib.errors import InputError
from kinematics.camera import Camera
from kinematics.delta import DeltaGeometry

SESSION_FORMAT = "sortcal-session/1"
TOUCH_TCP_TOLERANCE_MM = 0.05
NOMINAL_FIELDS = ("base_radius", "platform_radius", "upper_arm", "forearm", "azimuth_deg", "tool")


@dataclass
class Touches:
    """Touch observations, N rows. Lengths mm, angles deg."""

    obs_index: np.ndarray      # (N,) index of the observation in the session
    target: np.ndarray         # (N,) index into Session.target_ids
    encoder: np.ndarray        # (N,) int64 raw readings
    height_mm: np.ndarray      # (N,)
    joints_deg: np.ndarray     # (N,3) controller readings
    tcp_mm: np.ndarray         # (N,3) pendant TCP (nominal model)

    def __len__(self):
        return len(self.obs_index)


@dataclass
class Sightings:
    """Camera sightings, N rows; ``pixel`` or ``camera_xyz`` is NaN where the other is used."""

    obs_index: np.ndarray      # (N,)
    target: np.ndarray         # (N,)
    encoder: np.ndarray        # (N,) int64
    height_mm: np.ndarray      # (N,)
    pixel: np.ndarray          # (N,2) px
    camera_xyz: np.ndarray     # (N,3) mm, camera frame

    def __len__(self):
        return len(self.obs_index)

    @property
    def is_pixel(self) -> np.ndarray:
        return np.isfinite(self.pixel[:, 0])


@dataclass
class Session:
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

    @property
    def n_observations(self) -> int:
        return len(self.touches) + len(self.sightings)

    def counts(self) -> dict:
        s = self.sightings
        return {"touch": len(self.touches), "sight_pixel": int(np.sum(s.is_pixel)),
                "sight_camera_xyz": int(np.sum(~s.is_pixel)), "targets": len(self.target_ids)}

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
class _Where:
    """Carries the file and observation into every error."""

    def __init__(self, source, index=None, row=None):
        self.source, self.index, self.row = source, index, row

    def error(self, field_name, message):
        return InputError(message, source=self.source, index=self.index, field=field_name,
                          row=self.row)

    def number(self, value, field_name):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(field_name, f"expected a number, got {type(value).__name__} {value!r}")
        if not math.isfinite(value):
            raise self.error(field_name, f"expected a finite number, got {value!r}")
        return float(value)

    def vector(self, value, n, field_name):
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise self.error(field_name, f"expected a list of {n} numbers, got {value!r}")
        return np.array([self.number(v, f"{field_name}[{i}]") for i, v in enumerate(value)])

    def integer(self, value, field_name):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(field_name, f"expected an integer, got {type(value).__name__} {value!r}")
        if isinstance(value, float) and not (math.isfinite(value) and value.is_integer()):
            raise self.error(field_name, f"expected an integer, got {value!r}")
        return int(value)


def _check_units(doc, where):
    units = doc.get("units", {"length": "mm", "angle": "deg"})
    if not isinstance(units, dict):
        raise where.error("units", "expected an object {\"length\": \"mm\", \"angle\": \"deg\"}")
    for key, want in (("length", "mm"), ("angle", "deg")):
        got = units.get(key, want)
        if got != want:
            raise where.error(f"units.{key}", f"unsupported unit {got!r}: sortcal files use {want!r}")


def parse_robot(doc, where) -> DeltaGeometry:
    robot = doc.get("robot")
    if not isinstance(robot, dict):
        raise where.error("robot", "missing or not an object")
    if robot.get("model", "delta") != "delta":
        raise where.error("robot.model", f"unsupported robot model {robot.get('model')!r}")
    nominal = robot.get("nominal")
    if not isinstance(nominal, dict):
        raise where.error("robot.nominal", "missing or not an object")
    values = {}
    for name in NOMINAL_FIELDS:
        if name not in nominal:
            raise where.error(f"robot.nominal.{name}", "missing")
        v = nominal[name]
        n = 3 if name in ("azimuth_deg", "tool") or isinstance(v, (list, tuple)) else None
        values[name] = (where.vector(v, 3, f"robot.nominal.{name}") if n
                        else where.number(v, f"robot.nominal.{name}"))
    for name in ("upper_arm", "forearm"):
        if np.any(np.asarray(values[name]) <= 0):
            raise where.error(f"robot.nominal.{name}", "lengths must be positive")
    limits = robot.get("joint_limits_deg")
    if limits is not None:
        limits = where.vector(limits, 2, "robot.joint_limits_deg")
        if not limits[0] < limits[1]:
            raise where.error("robot.joint_limits_deg", "expected [min, max] with min < max")
    if "joint_offset_deg" in nominal:
        values["joint_offset_deg"] = nominal["joint_offset_deg"]
    return DeltaGeometry.from_dict(values, joint_limits_deg=None if limits is None else tuple(limits))


def parse_encoder(doc, where) -> tuple[int, bool]:
    enc = doc.get("encoder", {"bits": 32, "signed": False})
    if not isinstance(enc, dict):
        raise where.error("encoder", "expected an object {\"bits\": 32, \"signed\": false}")
    bits = where.integer(enc.get("bits", 32), "encoder.bits")
    if not 1 <= bits <= 62:
        raise where.error("encoder.bits", f"expected 1..62, got {bits}")
    signed = enc.get("signed", False)
    if not isinstance(signed, bool):
        raise where.error("encoder.signed", f"expected true or false, got {signed!r}")
    return bits, signed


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
    if not isinstance(dist, list) or len(dist) not in (4, 5):
        raise where.error("camera.dist", "expected [k1, k2, p1, p2, k3]")
    dist = where.vector(dist, len(dist), "camera.dist")
    if "image_size" not in cam:
        raise where.error("camera.image_size", "missing")
    size = cam["image_size"]
    if not isinstance(size, list) or len(size) != 2:
        raise where.error("camera.image_size", "expected [width, height] in pixels")
    size = [where.integer(v, f"camera.image_size[{i}]") for i, v in enumerate(size)]
    covariance = parse_camera_covariance(cam, where)
    try:
        return Camera(K, dist, tuple(size), covariance)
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
    """Collects validated observations; targets get indices in order of first appearance."""

    def __init__(self, source, nominal, bits, signed, camera):
        self.source, self.nominal, self.bits, self.signed, self.camera = (
            source, nominal, bits, signed, camera)
        self.seq = -1
        self.target_ids: list[str] = []
        self.target_of: dict[str, int] = {}
        self.heights: list[float] = []
        self.height_first: list[tuple] = []
        self.t = {k: [] for k in ("obs_index", "target", "encoder", "height", "joints", "tcp")}
        self.s = {k: [] for k in ("obs_index", "target", "encoder", "height", "pixel", "xyz")}

    def _common(self, obs, where):
        if "target" not in obs:
            raise where.error("target", "missing")
        target = obs["target"]
        if isinstance(target, bool) or not isinstance(target, (str, int)):
            raise where.error("target", f"expected an id string, got {target!r}")
        target = str(target)
        if "encoder" not in obs:
            raise where.error("encoder", "missing")
        encoder = where.integer(obs["encoder"], "encoder")
        lo, hi = ((-(1 << (self.bits - 1)), 1 << (self.bits - 1)) if self.signed
                  else (0, 1 << self.bits))
        if not lo <= encoder < hi:
            raise where.error("encoder", f"reading {encoder} outside the {self.bits}-bit "
                                         f"{'signed' if self.signed else 'unsigned'} range")
        height = where.number(obs.get("height", 0.0), "height")
        if height < 0:
            raise where.error("height", f"height above the belt must be >= 0 mm, got {height}")
        if target not in self.target_of:
            self.target_of[target] = len(self.target_ids)
            self.target_ids.append(target)
            self.heights.append(height)
            self.height_first.append((where.index, where.row))
        k = self.target_of[target]
        if abs(self.heights[k] - height) > 1e-6:
            first = self.height_first[k]
            first = f"observation {first[0]}" if first[0] is not None else f"row {first[1]}"
            raise where.error("height", f"target {target!r} has height {height} mm here but "
                                        f"{self.heights[k]} mm at {first}")
        return k, encoder, height

    def add(self, obs, where):
        if not isinstance(obs, dict):
            raise where.error("type", "observation must be an object")
        kind = obs.get("type")
        if kind not in ("touch", "sight"):
            raise where.error("type", f"expected 'touch' or 'sight', got {kind!r}")
        k, encoder, height = self._common(obs, where)
        self.seq += 1   # observation number across all the session's files
        if kind == "touch":
            self._touch(obs, where, k, encoder, height)
        else:
            self._sight(obs, where, k, encoder, height)

    def _touch(self, obs, where, k, encoder, height):
        joints = obs.get("joints_deg")
        tcp = obs.get("tcp")
        if joints is None and tcp is None:
            raise where.error("joints_deg", "a touch needs joints_deg [3] and/or tcp [3]")
        if joints is not None:
            joints = where.vector(joints, 3, "joints_deg")
            if not self.nominal.within_limits(joints):
                lo, hi = self.nominal.joint_limits_deg
                raise where.error("joints_deg", f"{joints.tolist()} outside the joint range "
                                                f"[{lo}, {hi}] deg")
        if tcp is not None:
            tcp = where.vector(tcp, 3, "tcp")
            ik = self.nominal.ik(tcp)
            if not self.nominal.within_limits(ik):
                raise where.error("tcp", f"{tcp.tolist()} mm is not reachable by the nominal robot")
        if joints is None:
            joints = self.nominal.ik(tcp)
        fk = self.nominal.fk(joints)
        if not np.all(np.isfinite(fk)):
            raise where.error("joints_deg", f"{joints.tolist()} gives no assembly of the nominal robot")
        if tcp is None:
            tcp = fk
        gap = float(np.linalg.norm(fk - tcp))
        if gap > TOUCH_TCP_TOLERANCE_MM:
            raise where.error("tcp", f"joints_deg and tcp disagree by {gap:.3f} mm under the "
                                     f"nominal model (tolerance {TOUCH_TCP_TOLERANCE_MM} mm)")
        for key, value in (("obs_index", self.seq), ("target", k), ("encoder", encoder),
                           ("height", height), ("joints", joints), ("tcp", tcp)):
            self.t[key].append(value)

    def _sight(self, obs, where, k, encoder, height):
        pixel, xyz = obs.get("pixel"), obs.get("camera_xyz")
        if (pixel is None) == (xyz is None):
            raise where.error("pixel", "a sighting needs exactly one of pixel [u, v] or camera_xyz [3]")
        if pixel is not None:
            pixel = where.vector(pixel, 2, "pixel")
            if self.camera is None:
                raise where.error("pixel", "a pixel sighting needs the session's camera "
                                           "intrinsics (top-level 'camera' block)")
            if not self.camera.in_image(pixel)[0]:
                raise where.error("pixel", f"{pixel.tolist()} lies outside the image "
                                           f"{list(self.camera.image_size)}")
            xyz = np.full(3, np.nan)
        else:
            xyz = where.vector(xyz, 3, "camera_xyz")
            if xyz[2] <= 0:
                raise where.error("camera_xyz", "the point must lie in front of the camera (z > 0)")
            pixel = np.full(2, np.nan)
        for key, value in (("obs_index", self.seq), ("target", k), ("encoder", encoder),
                           ("height", height), ("pixel", pixel), ("xyz", xyz)):
            self.s[key].append(value)

    def build(self, raw, sha) -> Session:
        def arr(values, shape, dtype=float):
            return np.array(values, dtype=dtype).reshape(shape)

        t, s = self.t, self.s
        touches = Touches(arr(t["obs_index"], (-1,), int), arr(t["target"], (-1,), int),
                          arr(t["encoder"], (-1,), np.int64), arr(t["height"], (-1,)),
                          arr(t["joints"], (-1, 3)), arr(t["tcp"], (-1, 3)))
        sightings = Sightings(arr(s["obs_index"], (-1,), int), arr(s["target"], (-1,), int),
                              arr(s["encoder"], (-1,), np.int64), arr(s["height"], (-1,)),
                              arr(s["pixel"], (-1, 2)), arr(s["xyz"], (-1, 3)))
        return Session(self.source, self.nominal, self.bits, self.signed, self.camera,
                       list(self.target_ids), np.array(self.heights, dtype=float),
                       touches, sightings, sha, raw)


def _header(doc, source) -> _Builder:
    where = _Where(source)
    if not isinstance(doc, dict):
        raise where.error("format", "a session must be a JSON object")
    if doc.get("format") != SESSION_FORMAT:
        raise where.error("format", f"expected {SESSION_FORMAT!r}, got {doc.get('format')!r}")
    _check_units(doc, where)
    nominal = parse_robot(doc, where)
    bits, signed = parse_encoder(doc, where)
    camera = parse_camera(doc, where)
    return _Builder(source, nominal, bits, signed, camera)


def _read_json(path: Path):
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", source=str(path)) from None
    try:
        return json.loads(text), hashlib.sha256(text).hexdigest()
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid JSON: {exc}", source=str(path)) from None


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


def _csv_observations(path: Path, kind: str):
    """Yield (row number, observation dict) from touches.csv or sightings.csv."""
    if not path.exists():
        return
    with path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if not reader.fieldnames or "target" not in reader.fieldnames or "encoder" not in reader.fieldnames:
            raise InputError("header must name at least 'target' and 'encoder'", source=str(path))
        for row_number, row in enumerate(reader, start=1):
            where = _Where(str(path), row=row_number)

            def num(col, cast=float):
                text = (row.get(col) or "").strip()
                if text == "":
                    return None
                try:
                    value = float(text)
                except ValueError:
                    raise where.error(col, f"expected a number, got {text!r}") from None
                if cast is int:
                    if not value.is_integer():
                        raise where.error(col, f"expected an integer, got {text!r}")
                    return int(text) if text.lstrip("+-").isdigit() else int(value)
                return value

            def vec(cols):
                vals = [num(c) for c in cols]
                if all(v is None for v in vals):
                    return None
                for c, v in zip(cols, vals, strict=False):
                    if v is None:
                        raise where.error(c, "empty while the other columns of the group are set")
                return vals

            obs = {"type": kind, "target": (row.get("target") or "").strip(),
                   "encoder": num("encoder", int)}
            if obs["target"] == "":
                raise where.error("target", "empty")
            if obs["encoder"] is None:
                raise where.error("encoder", "empty")
            h = num("height")
            if h is not None:
                obs["height"] = h
            if kind == "touch":
                j, p = vec(("j1", "j2", "j3")), vec(("x", "y", "z"))
                if j is not None:
                    obs["joints_deg"] = j
                if p is not None:
                    obs["tcp"] = p
            else:
                px, xyz = vec(("u", "v")), vec(("cam_x", "cam_y", "cam_z"))
                if px is not None:
                    obs["pixel"] = px
                if xyz is not None:
                    obs["camera_xyz"] = xyz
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
            if csv_path.exists():
                digest.update(csv_path.read_bytes())
            for where, obs in _csv_observations(csv_path, kind):
                builder.add(obs, where)
        return builder.build(doc, digest.hexdigest())
    doc, sha = _read_json(path)
    return session_from_dict(doc, str(path), sha)

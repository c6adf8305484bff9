"""The calibration file ``sortcal-calibration/1`` (docs/spec.md §4) and the transform chain it defines.

Light on purpose (numpy only): the sorter's runtime loads calibrations through this module.

Chain for a sighting (docs/spec.md §1): camera frame V → belt frame C (``camera_to_belt``, onto the
plane at the target's height) → carried by the belt over ``f·Δ(E_now, E_seen)`` along X_C →
robot frame R (``belt_to_robot``) → command for the nominal-model controller (docs/spec.md §2).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from calib import __version__
from calib.atomic import write_json_atomic
from calib.errors import InputError
from calib.session import (_check_units, _Where, check_camera, parse_camera, parse_encoder, parse_geometry,
                           parse_json_bytes, parse_robot, read_bytes, short_repr)
from kinematics.belt import belt_travel_mm
from kinematics.camera import Camera, camera_xyz_to_belt, pixels_to_belt
from kinematics.delta import DeltaGeometry
from kinematics.frozen import readonly

CALIBRATION_FORMAT = "sortcal-calibration/1"
METHODS = ("joint", "joint-rigid", "paper", "paper-lsq", "traditional")
ROTATION_TOLERANCE = 1e-6
FROZEN_TRANSFORMS = ("belt_to_robot", "camera_to_belt")    # Calibration's 4×4 arrays
COMPACT_KEYS = ("per_observation", "outliers")   # long per-observation lists: one line per item
AFFINE_CAMERA_METHODS = ("paper",)     # Eq. 15 gives camera_to_belt as a general affine map
# runtime.dedup.TrackerConfig fields that count frames, hits or tracks (integers >= 1)
RUNTIME_COUNTS = ("min_hits", "tentative_max_misses", "confirmed_max_misses", "weak_hits",
                  "weak_misses", "max_tracks", "n_classes")


@dataclass
class Calibration:
    """Everything needed to turn a sighting into a robot target and command.

    Lengths mm. ``belt_to_robot`` and ``camera_to_belt`` are 4×4 (``P_R = H · P_C``,
    ``P_C = H · P_V``). ``calibrated`` is None when the nominal robot is taken as the real one.
    ``covariance``: {"names": [...], "matrix": [[...]]} over the parameters of
    :mod:`calib.params`, or None. ``noise``: σ of the sighting kinds (px, mm) for ``u95``.
    """

    method: str
    belt_to_robot: np.ndarray
    encoder_scale_mm_per_count: float
    nominal: DeltaGeometry
    encoder_bits: int = 32
    encoder_signed: bool = False
    calibrated: DeltaGeometry | None = None
    camera_to_belt: np.ndarray | None = None
    camera: Camera | None = None
    covariance: dict | None = None
    residuals: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def __setattr__(self, name, value):
        """The transforms are kept as read-only copies (:mod:`kinematics.frozen`): the runtime
        derives scalars from them once (``runtime.safety``, ``runtime.targeting``), so an edit
        in place would leave those stale. A field may be replaced as a whole."""
        if name in FROZEN_TRANSFORMS and value is not None:
            value = readonly(value)
        super().__setattr__(name, value)

    @property
    def robot(self) -> DeltaGeometry:
        """The model of the real robot: calibrated if known, else nominal."""
        return self.calibrated if self.calibrated is not None else self.nominal

    # --- the chain --------------------------------------------------------------------
    def sightings_to_belt(self, height_mm, pixels=None, camera_xyz=None) -> np.ndarray:
        """Belt coordinates (N,3) at the time of the sighting; ``height_mm`` scalar or (N,).

        Pixels are back-projected onto the plane at the height (parallax correction);
        camera-frame points are moved along their camera ray onto it.
        """
        if self.camera_to_belt is None:
            raise InputError("this calibration has no camera_to_belt: it cannot use sightings",
                             field="camera_to_belt")
        if pixels is not None:
            if self.camera is None:
                raise InputError("this calibration has no camera intrinsics: it cannot use "
                                 "pixel sightings", field="camera")
            return pixels_to_belt(self.camera, self.camera_to_belt, pixels, height_mm)
        return camera_xyz_to_belt(self.camera_to_belt, camera_xyz, height_mm)

    def belt_travel_mm(self, encoder_now, encoder_seen):
        return belt_travel_mm(encoder_now, encoder_seen, self.encoder_scale_mm_per_count,
                              self.encoder_bits, self.encoder_signed)

    def belt_to_robot_points(self, p_belt, travel_mm=0.0) -> np.ndarray:
        """Robot-frame points (N,3) of belt points (N,3) after the belt moved ``travel_mm``."""
        p = np.array(np.atleast_2d(p_belt), dtype=float)
        p[:, 0] += travel_mm
        H = self.belt_to_robot
        return p @ H[:3, :3].T + H[:3, 3]

    def command(self, target_mm) -> np.ndarray:
        """Command (N,3) for the nominal-model controller: FK_nominal(IK_calibrated(target))."""
        t = np.atleast_2d(target_mm)
        if self.calibrated is None:
            return t.astype(float).copy()
        return self.nominal.fk(self.calibrated.ik(t))

    def reachable(self, target_mm, margin_deg: float = 0.0) -> np.ndarray:
        return self.robot.reachable(np.atleast_2d(target_mm), margin_deg)

    # --- file -------------------------------------------------------------------------
    def to_dict(self) -> dict:
        robot = {"model": "delta", "nominal": _geometry_dict(self.nominal)}
        if self.calibrated is not None:
            robot["calibrated"] = _geometry_dict(self.calibrated)
        robot["joint_limits_deg"] = list(self.nominal.joint_limits_deg)
        doc = {"format": CALIBRATION_FORMAT, "method": self.method,
               "units": {"length": "mm", "angle": "deg"},
               "belt_to_robot": np.asarray(self.belt_to_robot).tolist(),
               "encoder_scale_mm_per_count": float(self.encoder_scale_mm_per_count),
               "encoder": {"bits": int(self.encoder_bits), "signed": bool(self.encoder_signed)},
               "robot": robot}
        if self.camera_to_belt is not None:
            doc["camera_to_belt"] = np.asarray(self.camera_to_belt).tolist()
        if self.camera is not None:
            doc["camera"] = self.camera.to_dict()
        if self.covariance is not None:
            doc["covariance"] = {"names": list(self.covariance["names"]),
                                 "matrix": np.asarray(self.covariance["matrix"]).tolist()}
        doc["residuals"] = self.residuals
        doc.update({k: v for k, v in self.extra.items() if k not in doc})
        prov = {"software": f"sortcal {__version__}",
                "created": datetime.now(timezone.utc).isoformat(timespec="seconds")}
        prov.update(self.provenance)
        doc["provenance"] = prov
        return doc

    def save(self, path) -> None:
        """Write the file atomically (a reader never sees half of it)."""
        write_json_atomic(path, _jsonable(self.to_dict()), compact_keys=COMPACT_KEYS)


def _geometry_dict(g: DeltaGeometry) -> dict:
    d = g.to_dict()
    d.pop("joint_limits_deg", None)
    return d


def _jsonable(obj):
    kind = type(obj)
    if kind is str or kind is int or kind is bool or obj is None:   # the common case, fast
        return obj
    if kind is float:
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if np.isfinite(v) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _numbers(value, where, key, shape):
    """A nested list of real JSON numbers (not strings, not booleans) of the given shape."""
    if len(shape) == 0:
        return where.number(value, key)
    if not isinstance(value, list) or len(value) != shape[0]:
        raise where.error(key, f"expected a {'x'.join(map(str, shape))} list of numbers")
    return np.array([_numbers(v, where, f"{key}[{i}]", shape[1:]) for i, v in enumerate(value)])


def _matrix(doc, key, where, required=True, rigid_rotation=True):
    """A 4×4 homogeneous transform; its 3×3 part a proper rotation (orthonormal, det +1,
    within 1e-6) unless ``rigid_rotation`` is False (the paper's Eq. 15 camera is affine)."""
    if key not in doc:
        if required:
            raise where.error(key, "missing")
        return None
    H = _numbers(doc[key], where, key, (4, 4))
    if not np.allclose(H[3], [0, 0, 0, 1], atol=1e-9):
        raise where.error(key, "last row must be [0, 0, 0, 1]")
    R = H[:3, :3]
    if abs(np.linalg.det(R)) < 1e-9:
        raise where.error(key, "the 3x3 part is singular")
    if rigid_rotation:
        off = float(np.max(np.abs(R.T @ R - np.eye(3))))
        if off > ROTATION_TOLERANCE or np.linalg.det(R) < 0:
            raise where.error(key, f"the 3x3 part is not a proper rotation (|RᵀR − I| = {off:.2g}, "
                                   f"det {np.linalg.det(R):+.6f}; tolerance {ROTATION_TOLERANCE:g})")
    return H


def _covariance(doc, where):
    """``covariance``: unique names, a finite symmetric positive semi-definite matrix."""
    cov = doc.get("covariance")
    if cov is None:
        return None
    if not isinstance(cov, dict) or not isinstance(cov.get("names"), list):
        raise where.error("covariance", "expected {names: [...], matrix: [[...]]}")
    names = cov["names"]
    for i, n in enumerate(names):
        if not isinstance(n, str):
            raise where.error(f"covariance.names[{i}]", f"expected a parameter name, got {short_repr(n)}")
        if n in names[:i]:
            raise where.error(f"covariance.names[{i}]", f"{n!r} appears twice")
    matrix = _numbers(cov.get("matrix"), where, "covariance.matrix", (len(names), len(names)))
    matrix = matrix.reshape(len(names), len(names))
    scale = max(float(np.max(np.abs(matrix))), 1e-300) if matrix.size else 1.0
    if not np.allclose(matrix, matrix.T, rtol=1e-6, atol=1e-9 * scale):
        raise where.error("covariance.matrix", "not symmetric")
    if matrix.size:
        lowest = float(np.linalg.eigvalsh(matrix).min())
        if lowest < -1e-9 * scale:
            raise where.error("covariance.matrix", f"not positive semi-definite (eigenvalue "
                                                   f"{lowest:.3g})")
    return {"names": list(names), "matrix": matrix}


def _residuals(doc, where) -> dict:
    """``residuals`` is an object; the figures readers use are numbers (or null)."""
    res = doc.get("residuals")
    if res is None:
        return {}
    if not isinstance(res, dict):
        raise where.error("residuals", f"expected an object, got {type(res).__name__}")
    for key in ("sigma2_hat", "touch_rms_mm", "pixel_rms_px", "camera_xyz_rms_mm", "dof"):
        if res.get(key) is not None:
            value = where.number(res[key], f"residuals.{key}")
            if value < 0 or (key == "sigma2_hat" and value == 0):
                raise where.error(f"residuals.{key}", f"must be {'> 0' if key == 'sigma2_hat' else '>= 0'}")
    for key in ("noise_assumed", "noise_estimated"):
        if res.get(key) is not None:
            _positive_numbers(res[key], where, f"residuals.{key}")
    if res.get("outliers") is not None and not isinstance(res["outliers"], list):
        raise where.error("residuals.outliers", "expected a list")
    return res


def _positive_numbers(block, where, key) -> None:
    if not isinstance(block, dict):
        raise where.error(key, f"expected an object, got {type(block).__name__}")
    for k, v in block.items():
        if where.number(v, f"{key}.{k}") <= 0:
            raise where.error(f"{key}.{k}", f"must be > 0, got {v}")


def _runtime_block(doc, where) -> None:
    """``runtime``: tracker settings (runtime.dedup.TrackerConfig keys), real numbers; counts
    are integers >= 1 and sizes > 0."""
    block = doc.get("runtime")
    if block is None:
        return
    if not isinstance(block, dict):
        raise where.error("runtime", f"expected an object, got {type(block).__name__}")
    for k, v in block.items():
        key = f"runtime.{k}"
        value = where.number(v, key)
        if k in RUNTIME_COUNTS:
            if where.integer(v, key) < 1:
                raise where.error(key, f"must be an integer >= 1, got {v}")
        elif value < 0 or (value == 0 and not k.endswith("_penalty")):
            raise where.error(key, f"must be {'>= 0' if k.endswith('_penalty') else '> 0'}, got {v}")


def _calibrated(doc, where, nominal):
    """``robot.calibrated``: a plausible Delta near the nominal one (within 20 % per length)."""
    block = doc["robot"].get("calibrated")
    if block is None:
        return None
    cal = parse_geometry(block, where, "robot.calibrated", nominal.joint_limits_deg)
    for name in ("upper_arm", "forearm"):
        got, want = getattr(cal, name), getattr(nominal, name)
        if np.any(np.abs(got - want) > 0.2 * want):
            raise where.error(f"robot.calibrated.{name}", f"{got.tolist()} mm is more than 20 % "
                                                           f"from the nominal {want.tolist()} mm")
    return cal


def calibration_from_dict(doc: dict, source: str = "<calibration>") -> Calibration:
    """Validate and read a calibration document (files by other tools included)."""
    where = _Where(source)
    if not isinstance(doc, dict):
        raise InputError("a calibration must be a JSON object", source=source)
    if doc.get("format") != CALIBRATION_FORMAT:
        raise where.error("format", f"expected {CALIBRATION_FORMAT!r}, got "
                                    f"{short_repr(doc.get('format'))}")
    _check_units(doc, where)
    method = doc.get("method", "unknown")
    if not isinstance(method, str):
        raise where.error("method", f"expected a name, got {short_repr(method)}")
    H_cr = _matrix(doc, "belt_to_robot", where)
    if "encoder_scale_mm_per_count" not in doc:
        raise where.error("encoder_scale_mm_per_count", "missing")
    f = where.number(doc["encoder_scale_mm_per_count"], "encoder_scale_mm_per_count")
    if not 0 < f <= 1000:
        raise where.error("encoder_scale_mm_per_count",
                          f"must be > 0 (X_C points where the belt moves) and at most 1000 mm "
                          f"per count, got {f}")
    if "encoder" not in doc:
        raise where.error("encoder", "missing")
    bits, signed = parse_encoder(doc, where)
    nominal = parse_robot(doc, where)
    calibrated = _calibrated(doc, where, nominal)
    H_vc = _matrix(doc, "camera_to_belt", where, required=False,
                   rigid_rotation=(method not in AFFINE_CAMERA_METHODS))
    camera = check_camera(parse_camera(doc, where), where)
    covariance = _covariance(doc, where)
    residuals = _residuals(doc, where)
    if doc.get("noise") is not None:
        _positive_numbers(doc["noise"], where, "noise")
    _runtime_block(doc, where)
    provenance = doc.get("provenance") or {}
    if not isinstance(provenance, dict):
        raise where.error("provenance", "expected an object")
    known = {"format", "method", "units", "belt_to_robot", "encoder_scale_mm_per_count",
             "encoder", "robot", "camera_to_belt", "camera", "covariance", "residuals",
             "provenance"}
    return Calibration(
        method=method, belt_to_robot=H_cr,
        encoder_scale_mm_per_count=f, nominal=nominal, encoder_bits=bits, encoder_signed=signed,
        calibrated=calibrated, camera_to_belt=H_vc, camera=camera, covariance=covariance,
        residuals=residuals, provenance=provenance,
        extra={k: v for k, v in doc.items() if k not in known})


def warn_flagged_calibration(cal: Calibration, path) -> int:
    """A calibration made with a camera ``sortcal intrinsics`` flagged (exit 3) says so on
    stderr wherever it is used (``provenance.camera_flagged``): the flag is not lost on the
    way from the camera file to the line. Returns the command's exit status for what it then
    computes through that camera: 3 when flagged (see :func:`flagged_exit`), else 0."""
    import sys
    reasons = cal.provenance.get("camera_flagged")
    if reasons:
        print(f"warning: {path}: calibrated with a camera flagged by sortcal intrinsics (exit 3): "
              f"{flag_text(reasons)} — check the intrinsics before trusting what the camera sees",
              file=sys.stderr)
        from calib.verdict import EXIT_UNTRUSTED
        return EXIT_UNTRUSTED
    return 0


def flag_text(reasons) -> str:
    """A camera's flag reasons (a list, or one string in a file by another tool) as one line."""
    return "; ".join(map(str, reasons)) if isinstance(reasons, list) else str(reasons)


def flagged_exit(status: int, command: str, done: str = "written") -> int:
    """The last word of a command whose output rests on a flagged camera: written, exit 3
    (docs/spec.md §5: a result that cannot be trusted is never an exit 0)."""
    import sys
    if status:
        print(f"sortcal {command}: {done}, but through a camera flagged by sortcal intrinsics: "
              f"not to be trusted until its intrinsics are redone (exit {status})",
              file=sys.stderr)
    return status


def load_calibration(path) -> Calibration:
    path = Path(path)
    return calibration_from_dict(parse_json_bytes(read_bytes(path), str(path)), str(path))

"""The calibration file ``sortcal-calibration/1`` (docs/spec.md §4) and the transform chain it defines.

Light on purpose (numpy only): the sorter's runtime loads calibrations through this module.

Chain for a sighting (docs/spec.md §1): camera frame V → belt frame C (``camera_to_belt``, onto the
plane at the target's height) → carried by the belt over ``f·Δ(E_now, E_seen)`` along X_C →
robot frame R (``belt_to_robot``) → command for the nominal-model controller (docs/spec.md §2).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from calib import __version__
from calib.atomic import write_json_atomic
from calib.errors import InputError
from kinematics.belt import belt_travel_mm
from kinematics.camera import Camera, camera_xyz_to_belt, pixels_to_belt
from kinematics.delta import DeltaGeometry

CALIBRATION_FORMAT = "sortcal-calibration/1"
METHODS = ("joint", "joint-rigid", "paper", "paper-lsq", "traditional")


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
        write_json_atomic(path, _jsonable(self.to_dict()))


def _geometry_dict(g: DeltaGeometry) -> dict:
    d = g.to_dict()
    d.pop("joint_limits_deg", None)
    return d


def _jsonable(obj):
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


def _matrix(doc, key, source, required=True, rigid_rotation=False):
    if key not in doc:
        if required:
            raise InputError("missing", source=source, field=key)
        return None
    try:
        H = np.array(doc[key], dtype=float)
    except (TypeError, ValueError):
        raise InputError("expected a 4x4 list of numbers", source=source, field=key) from None
    if H.shape != (4, 4) or not np.all(np.isfinite(H)):
        raise InputError("expected a finite 4x4 matrix", source=source, field=key)
    if not np.allclose(H[3], [0, 0, 0, 1], atol=1e-9):
        raise InputError("last row must be [0, 0, 0, 1]", source=source, field=key)
    if abs(np.linalg.det(H[:3, :3])) < 1e-9:
        raise InputError("the 3x3 part is singular", source=source, field=key)
    if rigid_rotation:
        R = H[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise InputError("the rotation part is not a proper rotation", source=source, field=key)
    return H


def calibration_from_dict(doc: dict, source: str = "<calibration>") -> Calibration:
    """Validate and read a calibration document (files by other tools included)."""
    from calib.session import _Where, parse_camera, parse_encoder, parse_robot  # no cycle at import

    where = _Where(source)
    if not isinstance(doc, dict):
        raise InputError("a calibration must be a JSON object", source=source)
    if doc.get("format") != CALIBRATION_FORMAT:
        raise InputError(f"expected {CALIBRATION_FORMAT!r}, got {doc.get('format')!r}",
                         source=source, field="format")
    units = doc.get("units", {"length": "mm", "angle": "deg"})
    if not isinstance(units, dict) or units.get("length", "mm") != "mm" or units.get("angle", "deg") != "deg":
        raise InputError(f"unsupported units {units!r}: sortcal files use mm and deg",
                         source=source, field="units")
    H_cr = _matrix(doc, "belt_to_robot", source, rigid_rotation=True)
    if "encoder_scale_mm_per_count" not in doc:
        raise InputError("missing", source=source, field="encoder_scale_mm_per_count")
    f = where.number(doc["encoder_scale_mm_per_count"], "encoder_scale_mm_per_count")
    if f <= 0:
        raise InputError(f"must be > 0 (X_C points where the belt moves), got {f}",
                         source=source, field="encoder_scale_mm_per_count")
    if "encoder" not in doc:
        raise InputError("missing", source=source, field="encoder")
    bits, signed = parse_encoder(doc, where)
    nominal = parse_robot(doc, where)
    calibrated = None
    cal = doc["robot"].get("calibrated")
    if cal is not None:
        if not isinstance(cal, dict):
            raise InputError("expected an object", source=source, field="robot.calibrated")
        try:
            calibrated = DeltaGeometry.from_dict(cal, joint_limits_deg=nominal.joint_limits_deg)
        except (KeyError, ValueError, TypeError) as exc:
            raise InputError(f"malformed: {exc}", source=source, field="robot.calibrated") from None
        if not all(np.all(np.isfinite(getattr(calibrated, n))) for n in
                   ("base_radius", "platform_radius", "upper_arm", "forearm", "azimuth_deg",
                    "joint_offset_deg", "tool")):
            raise InputError("non-finite values", source=source, field="robot.calibrated")
    H_vc = _matrix(doc, "camera_to_belt", source, required=False)
    camera = parse_camera(doc, where)
    covariance = doc.get("covariance")
    if covariance is not None:
        try:
            names = [str(n) for n in covariance["names"]]
            matrix = np.array(covariance["matrix"], dtype=float)
        except (KeyError, TypeError, ValueError):
            raise InputError("expected {names: [...], matrix: [[...]]}", source=source,
                             field="covariance") from None
        if matrix.shape != (len(names), len(names)) or not np.all(np.isfinite(matrix)):
            raise InputError("matrix must be square, finite and match names", source=source,
                             field="covariance")
        covariance = {"names": names, "matrix": matrix}
    known = {"format", "method", "units", "belt_to_robot", "encoder_scale_mm_per_count",
             "encoder", "robot", "camera_to_belt", "camera", "covariance", "residuals",
             "provenance"}
    return Calibration(
        method=str(doc.get("method", "unknown")), belt_to_robot=H_cr,
        encoder_scale_mm_per_count=f, nominal=nominal, encoder_bits=bits, encoder_signed=signed,
        calibrated=calibrated, camera_to_belt=H_vc, camera=camera, covariance=covariance,
        residuals=doc.get("residuals") or {}, provenance=doc.get("provenance") or {},
        extra={k: v for k, v in doc.items() if k not in known})


def load_calibration(path) -> Calibration:
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror}", source=str(path)) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid JSON: {exc}", source=str(path)) from None
    return calibration_from_dict(doc, str(path))

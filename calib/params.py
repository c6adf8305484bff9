"""The joint problem's global parameters: layout, names, priors, and how a perturbation
vector changes a :class:`Calibration`.

All perturbations are local around the current estimate ("right" perturbations):

- ``belt``: ``R_b ← R_b · Exp(w)``, plane offset ``d ← d + δd`` (belt origin = d · Z_C);
  in-plane translations of the belt frame are fixed by the docs/spec.md §1 convention;
- ``camera``: ``R_c ← R_c · Exp(w)``, ``t_c ← t_c + δt`` (camera_to_belt, belt frame mm);
- ``encoder``: ``f ← f · (1 + s)``;
- ``delta``: per-leg effective radius, upper arm, forearm (mm), azimuth, joint zero offset
  (rad), and tool offset (mm), added to the current values.

Units inside: mm and rad. The covariance in a calibration file is over the *solved* names,
in these units, at the stored estimate.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from calib.calfile import Calibration
from kinematics.camera import N_DIST_MAX, padded_dist
from kinematics.delta import DeltaGeometry

log = logging.getLogger(__name__)

LEGS = (1, 2, 3)
BELT = ["belt.rot_x", "belt.rot_y", "belt.rot_z", "belt.offset"]
CAMERA = ["camera.rot_x", "camera.rot_y", "camera.rot_z", "camera.x", "camera.y", "camera.z"]
ENCODER = ["encoder.scale"]
# the 18 Delta entries: five per-leg groups of three, then the tool offset
DELTA_GROUPS = ("radius", "upper_arm", "forearm", "azimuth", "joint_offset", "tool")
DELTA = [f"leg{i}.{g}" for g in DELTA_GROUPS[:5] for i in LEGS] + ["tool.x", "tool.y", "tool.z"]
NAMES = BELT + CAMERA + ENCODER + DELTA
INDEX = {n: i for i, n in enumerate(NAMES)}
N_GLOBAL = len(NAMES)


def _span(names) -> slice:
    return slice(INDEX[names[0]], INDEX[names[-1]] + 1)


# Named slices of a global perturbation vector (N_GLOBAL,): the layout, written once.
BELT_ROTATION = _span(BELT[:3])
BELT_OFFSET = INDEX["belt.offset"]
CAMERA_ROTATION = _span(CAMERA[:3])
CAMERA_TRANSLATION = _span(CAMERA[3:])
ENCODER_SCALE = INDEX["encoder.scale"]
DELTA_SPAN = _span(DELTA)
# ... and of the 18 Delta entries (delta_vector): radius, upper arm, forearm, azimuth (rad),
# joint zero (rad), one entry per leg, and the tool offset (x, y, z)
DELTA_GROUP = {g: slice(3 * k, 3 * k + 3) for k, g in enumerate(DELTA_GROUPS)}

# The linearisation point handed to calib.model ("base"): the estimate as constants, then the
# camera intrinsics. Rotations column-major.
BASE_FIELDS = (("R_b", 9), ("d", 1), ("R_c", 9), ("t_c", 3), ("f", 1), ("delta", 18),
               ("K", 5), ("dist", N_DIST_MAX))
BASE = {}
_at = 0
for _name, _size in BASE_FIELDS:
    BASE[_name] = slice(_at, _at + _size)
    _at += _size
N_BASE = _at

# Gauge: the robot frame's x axis is defined by motor 1, and a tool offset cannot be told from
# a shift of the belt (the platform only translates: NOTES-api), so these stay at nominal.
GAUGE_FIXED = ("leg1.azimuth", "tool.x", "tool.y", "tool.z")

# Words for the identifiability report.
LABELS = {
    "belt.rot_x": "belt roll (about belt x)", "belt.rot_y": "belt pitch (about belt y)",
    "belt.rot_z": "belt yaw (about belt normal)", "belt.offset": "belt height (plane offset)",
    "camera.rot_x": "camera rotation about belt x", "camera.rot_y": "camera rotation about belt y",
    "camera.rot_z": "camera rotation about belt normal", "camera.x": "camera x (along the belt)",
    "camera.y": "camera y (across the belt)", "camera.z": "camera height",
    "encoder.scale": "encoder scale", "tool.x": "tool x", "tool.y": "tool y", "tool.z": "tool z",
}
for _i in LEGS:
    LABELS.update({f"leg{_i}.radius": f"leg {_i} effective radius",
                   f"leg{_i}.upper_arm": f"leg {_i} upper arm",
                   f"leg{_i}.forearm": f"leg {_i} forearm",
                   f"leg{_i}.azimuth": f"leg {_i} azimuth",
                   f"leg{_i}.joint_offset": f"leg {_i} joint zero"})

# Typical sizes, so that directions mixing mm and rad can be compared: 1 mrad for angles,
# 1e-3 for the relative encoder scale, 1 mm for lengths.
_ANGLES = ("rot_x", "rot_y", "rot_z", "azimuth", "joint_offset", "encoder.scale")
TYPICAL = np.array([1e-3 if n.endswith(_ANGLES) else 1.0 for n in NAMES])


@dataclass(frozen=True)
class Priors:
    """Manufacturing tolerances (1σ) of the Delta around its nominal geometry."""

    radius_mm: float = 2.0
    upper_arm_mm: float = 2.0
    forearm_mm: float = 2.0
    azimuth_deg: float = 0.5
    joint_offset_deg: float = 0.5

    def sigma(self) -> dict:
        s = {}
        for i in LEGS:
            s[f"leg{i}.radius"] = self.radius_mm
            s[f"leg{i}.upper_arm"] = self.upper_arm_mm
            s[f"leg{i}.forearm"] = self.forearm_mm
            s[f"leg{i}.azimuth"] = math.radians(self.azimuth_deg)
            s[f"leg{i}.joint_offset"] = math.radians(self.joint_offset_deg)
        return s


def exp_so3(w) -> np.ndarray:
    """Rotation matrix of a rotation vector (rad), pinocchio's exponential map."""
    return pin.exp3(np.asarray(w, dtype=float))


def delta_vector(g: DeltaGeometry) -> np.ndarray:
    """The 18 Delta entries of the layout (effective radius, La, Lb, φ rad, δθ rad, tool)."""
    return np.concatenate([g.base_radius - g.platform_radius, g.upper_arm, g.forearm,
                           np.radians(g.azimuth_deg), np.radians(g.joint_offset_deg), g.tool])


def geometry_from_vector(v, template: DeltaGeometry) -> DeltaGeometry:
    v, G = np.asarray(v, dtype=float), DELTA_GROUP
    return template.replace(base_radius=v[G["radius"]] + template.platform_radius,
                            upper_arm=v[G["upper_arm"]], forearm=v[G["forearm"]],
                            azimuth_deg=np.degrees(v[G["azimuth"]]),
                            joint_offset_deg=np.degrees(v[G["joint_offset"]]), tool=v[G["tool"]])


@dataclass
class State:
    """An estimate in the joint problem's own terms: belt rotation and plane offset, camera
    pose, encoder scale, the 18 Delta entries, and each target's belt (x, y) at its reference
    reading (T,2). The one translation between calibrations and the solver's coordinates."""

    R_b: np.ndarray
    d: float
    R_c: np.ndarray
    t_c: np.ndarray
    f: float
    delta: np.ndarray      # (18,) delta_vector layout
    targets: np.ndarray    # (T,2)

    @classmethod
    def from_calibration(cls, cal: Calibration, targets=None) -> "State":
        """The calibration's globals (camera: identity-down at the origin when it has none)."""
        H = np.asarray(cal.belt_to_robot, dtype=float)
        if cal.camera_to_belt is not None:
            from kinematics.se3 import orthonormalize
            C = np.asarray(cal.camera_to_belt, dtype=float)
            R_c, t_c = orthonormalize(C[:3, :3]), C[:3, 3].copy()
        else:
            R_c, t_c = np.diag([1.0, -1.0, -1.0]), np.zeros(3)
        return cls(H[:3, :3].copy(), float(H[:3, 3] @ H[:3, 2]), R_c, t_c,
                   float(cal.encoder_scale_mm_per_count), delta_vector(cal.robot),
                   np.zeros((0, 2)) if targets is None else np.asarray(targets, dtype=float))

    def to_calibration(self, template: Calibration, with_camera: bool, with_delta: bool,
                       **fields) -> Calibration:
        """``template`` with this state's belt, camera, encoder scale and (``with_delta``)
        calibrated robot; ``fields`` replace any other field."""
        H = np.eye(4)
        H[:3, :3], H[:3, 3] = self.R_b, self.d * self.R_b[:, 2]
        C = None
        if with_camera:
            C = np.eye(4)
            C[:3, :3], C[:3, 3] = self.R_c, self.t_c
        fields.setdefault("calibrated", geometry_from_vector(self.delta, template.robot)
                          if with_delta else None)
        return replace(template, belt_to_robot=H, camera_to_belt=C,
                       encoder_scale_mm_per_count=self.f, **fields)

    def retract(self, g: np.ndarray, dt=None) -> "State":
        """The state moved by a full global perturbation ``g`` (N_GLOBAL,) and targets ``dt``."""
        return State(R_b=self.R_b @ exp_so3(g[BELT_ROTATION]), d=self.d + g[BELT_OFFSET],
                     R_c=self.R_c @ exp_so3(g[CAMERA_ROTATION]),
                     t_c=self.t_c + g[CAMERA_TRANSLATION], f=self.f * (1 + g[ENCODER_SCALE]),
                     delta=self.delta + g[DELTA_SPAN],
                     targets=self.targets if dt is None else self.targets + dt)

    def base(self, camera) -> np.ndarray:
        """The model's linearisation point (N_BASE,), :data:`BASE` layout."""
        K = camera.K if camera is not None else np.eye(3)
        dist = padded_dist(camera.dist) if camera is not None else np.zeros(N_DIST_MAX)
        out = np.empty(N_BASE)
        for name, value in (("R_b", self.R_b.ravel(order="F")), ("d", [self.d]),
                            ("R_c", self.R_c.ravel(order="F")), ("t_c", self.t_c),
                            ("f", [self.f]), ("delta", self.delta),
                            ("K", [K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]),
                            ("dist", dist)):
            out[BASE[name]] = value
        return out


def full_vector(names, values) -> np.ndarray:
    """A global perturbation (N_GLOBAL,) from values along the named parameters."""
    full = np.zeros(N_GLOBAL)
    for n, v in zip(names, values, strict=True):
        full[INDEX[n]] = v
    return full


def perturb(cal: Calibration, names, delta) -> Calibration:
    """The calibration moved by ``delta`` along the named parameters (local perturbation)."""
    full = full_vector(names, delta)
    moved = State.from_calibration(cal).retract(full)
    if not np.any(full[DELTA_SPAN] != 0):     # the robot unchanged: keep it as it is
        return moved.to_calibration(cal, with_camera=cal.camera_to_belt is not None,
                                    with_delta=False, calibrated=cal.calibrated)
    return moved.to_calibration(cal, with_camera=cal.camera_to_belt is not None, with_delta=True)

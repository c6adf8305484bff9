"""An independent model of one Delta leg in pinocchio, to cross-check the closed form.

Leg i as an open chain: a revolute motor joint (about the leg's tangential axis, positive =
arm down), the upper arm, a spherical elbow joint, the forearm, ending at the platform
attachment point. For joint readings θ, our closed-form FK gives the platform centre P; the
chain closes if some elbow orientation puts the forearm's end on ``P + r·u_i``. pinocchio
computes the end point from its own joint algebra; any error in our elbow formula, the
azimuth or the joint sign shows up as a closure gap.
"""
from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from kinematics.delta import DeltaGeometry


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def leg_model(g: DeltaGeometry, i: int):
    """pinocchio Model of leg i and the id of its end frame (the platform attachment)."""
    model = pin.Model()
    phi = math.radians(g.azimuth_deg[i])
    motor = pin.SE3(_rot_z(phi), g.base_radius[i] * np.array([math.cos(phi), math.sin(phi), 0.0]))
    j1 = model.addJoint(0, pin.JointModelRY(), motor, "motor")
    j2 = model.addJoint(j1, pin.JointModelSpherical(),
                        pin.SE3(np.eye(3), np.array([g.upper_arm[i], 0.0, 0.0])), "elbow")
    end = model.addFrame(pin.Frame("attachment", j2, 0,
                                   pin.SE3(np.eye(3), np.array([g.forearm[i], 0.0, 0.0])),
                                   pin.FrameType.OP_FRAME))
    return model, end


def _align_x(direction) -> np.ndarray:
    """A rotation taking +x to the unit vector ``direction``."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    axis = np.cross([1.0, 0, 0], d)
    s, c = np.linalg.norm(axis), d[0]
    if s < 1e-15:
        return np.eye(3) if c > 0 else np.diag([-1.0, -1.0, 1.0])
    return pin.exp3(axis / s * math.atan2(s, c))


def leg_closure_gap_mm(g: DeltaGeometry, joints_deg, i: int,
                       closed_form: DeltaGeometry | None = None) -> float:
    """|end of leg i's pinocchio chain − (P + r_i u_i)| with P from our closed-form FK.

    The elbow orientation points the forearm at the attachment point; the gap is zero
    exactly when the closed-form FK satisfies the leg's closure |P + r u − B| = Lb.
    ``closed_form`` computes P with another geometry (to show that a wrong one is caught).
    """
    q_read = np.asarray(joints_deg, dtype=float)
    fk = closed_form or g
    P = fk.fk(q_read) - fk.tool
    phi = math.radians(g.azimuth_deg[i])
    u = np.array([math.cos(phi), math.sin(phi), 0.0])
    attach = P + g.platform_radius[i] * u
    model, end = leg_model(g, i)
    data = model.createData()
    theta = math.radians(q_read[i] + g.joint_offset_deg[i])
    q = np.zeros(model.nq)
    q[0] = theta
    q[1:5] = [0, 0, 0, 1]
    pin.forwardKinematics(model, data, q)
    elbow = data.oMi[2]
    R_elbow = _align_x(elbow.rotation.T @ (attach - elbow.translation))
    q[1:5] = pin.Quaternion(R_elbow).coeffs()
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    return float(np.linalg.norm(data.oMf[end].translation - attach))

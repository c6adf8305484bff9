"""The paper's calibration (Shang et al. 2020, §3) on a general session — docs/spec.md §6.

``paper``       belt frame from three touches (Eq. 3–12), camera from Eq. 15 literally.
``paper-lsq``   the same ideas fitted by least squares over every touch and sighting
                (belt direction and encoder scale from all repeated touches, belt plane from all
                touches, camera by a rigid fit or ``solvePnP``). Also the joint fit's start.
``traditional`` belt assumed aligned with the robot: X_C = +x, Z_C = +z of R.

None of them models the robot's own geometric errors: the calibrated robot is the nominal one.
Deviations from the printed paper (docs/spec.md §9): touches on gauge blocks are lowered by their
height along the robot z axis before the belt frame is built (the paper touches the belt
surface itself); Eq. 15 is refused when its four points are (nearly) coplanar, where the
printed matrix inverse does not exist.
"""
from __future__ import annotations

import numpy as np

from calib.calfile import Calibration
from calib.errors import InputError
from calib.session import Session
from kinematics.belt import belt_frame, encoder_delta, trans_xc

COPLANAR_THICKNESS_MM = 5.0     # Eq. 15 needs four points that span 3-D space


def _delta(session: Session, e2, e1):
    return encoder_delta(e2, e1, session.encoder_bits, session.encoder_signed)


def _touches_of(session: Session, k: int) -> np.ndarray:
    return session.touches_of(k)


def _first_multi_touch_target(session: Session) -> int:
    for k in range(len(session.target_ids)):
        idx = _touches_of(session, k)
        if len(idx) >= 2 and _delta(session, session.touches.encoder[idx[-1]],
                                    session.touches.encoder[idx[0]]) != 0:
            return k
    raise InputError("the paper's method needs a target touched at two belt positions "
                     "(W1); none found", source=session.source, field="observations")


def _surface_points(session: Session, idx) -> np.ndarray:
    """Pendant TCPs of touches, lowered by the gauge-block height (along robot z)."""
    t = session.touches
    p = t.tcp_mm[idx].copy()
    p[..., 2] -= t.height_mm[idx]
    return p


# --- Eq. 3–12: belt frame and encoder scale -----------------------------------------------
def paper_belt(session: Session, aligned: bool = False):
    """Belt frame (4×4 belt_to_robot, docs/spec.md §1 convention) and Factor_c (mm/count).

    W1 = first target touched at two belt positions: P1 its first touch, P2 its last.
    P3 = first touch of the other target whose first touch lies farthest from line P1P2.
    ``aligned`` gives the traditional method (X_C = +x, Z_C = +z of R).
    """
    t = session.touches
    w1 = _first_multi_touch_target(session)
    idx = _touches_of(session, w1)
    i1, i2 = idx[0], idx[-1]
    P1, P2 = _surface_points(session, i1), _surface_points(session, i2)
    dL_R = np.linalg.norm(t.tcp_mm[i2] - t.tcp_mm[i1])           # Eq. 3
    dL_C = _delta(session, t.encoder[i2], t.encoder[i1])         # Eq. 4
    factor_c = dL_R / dL_C                                       # Eq. 5
    if factor_c <= 0:
        raise InputError("the belt moved backwards between the two touches of W1 "
                         f"({session.target_ids[w1]!r})", source=session.source, field="encoder")
    line = (P2 - P1) / np.linalg.norm(P2 - P1)
    best, best_dist = None, -1.0
    for k in range(len(session.target_ids)):
        others = _touches_of(session, k)
        if k == w1 or len(others) == 0:
            continue
        q = _surface_points(session, others[0])
        dist = np.linalg.norm(np.cross(q - P1, line))
        if dist > best_dist:
            best, best_dist = others[0], dist
    if best is None or best_dist < 1.0:
        raise InputError("the paper's method needs a second touched target away from the "
                         "line of W1 (P3)", source=session.source, field="observations")
    P3 = _surface_points(session, best)
    # Eq. 7–8: O (O_foot) is the foot of the perpendicular from P3 onto line P1P2
    O_foot = P1 + ((P3 - P1) @ line) * line
    if aligned:
        X_C, Z_C = np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    else:
        # Eq. 9: X_C along P1→P2, Y_C along O→P3, Z_C = X_C × Y_C (flipped to point up)
        X_C = line
        Y_C = (P3 - O_foot) - ((P3 - O_foot) @ X_C) * X_C
        Y_C /= np.linalg.norm(Y_C)
        Z_C = np.cross(X_C, Y_C)
        if Z_C[2] < 0:
            Z_C, Y_C = -Z_C, -Y_C
    # Eq. 10–12 put the frame's origin at O and let it move with the belt; docs/spec.md §1 keeps the
    # frame fixed in space with its origin at the plane point nearest R's origin.
    return belt_frame(X_C, Z_C, O_foot), float(factor_c), {
        "W1": session.target_ids[w1], "P3_target": session.target_ids[t.target[best]]}


def lsq_belt(session: Session):
    """Belt frame and encoder scale by least squares over all touches.

    Direction and scale: each target's touches satisfy p = a_target + v·Δcounts, so v (the
    belt velocity per count) is the slope of a pooled regression; with no target touched
    twice, from the targets both sighted and touched (:func:`sighted_belt_velocity`). Plane:
    n·p − height = d for every touch, with n ⟂ v.
    """
    t = session.touches
    dp, de = [], []
    for k in range(len(session.target_ids)):
        idx = _touches_of(session, k)
        if len(idx) < 2:
            continue
        e = np.array([_delta(session, t.encoder[i], t.encoder[idx[0]]) for i in idx], float)
        p = t.tcp_mm[idx]
        dp.append(p - p.mean(axis=0))
        de.append(e - e.mean())
    if dp:
        dp, de = np.concatenate(dp), np.concatenate(de)
        if np.sum(de ** 2) == 0:
            raise InputError("no belt travel between touches of the same target",
                             source=session.source, field="encoder")
        v = dp.T @ de / np.sum(de ** 2)
    else:
        v = sighted_belt_velocity(session)
    scale = float(np.linalg.norm(v))
    X_C = v / scale
    Z0 = np.array([0, 0, 1.0]) - X_C[2] * X_C
    Z0 /= np.linalg.norm(Z0)
    Y0 = np.cross(Z0, X_C)
    # n = Z0 + s·Y0 (a small roll s about the belt direction): height = A + s·B − d
    A, B = t.tcp_mm @ Z0, t.tcp_mm @ Y0
    if len(A) >= 3 and np.ptp(B) > 1.0:
        s, _ = np.linalg.lstsq(np.column_stack([B, -np.ones(len(A))]), t.height_mm - A,
                               rcond=None)[0]
    else:   # all touches on one line across: roll is not observable, keep Z0
        s = 0.0
    n = Z0 + s * Y0
    n /= np.linalg.norm(n)
    d = float(np.mean(t.tcp_mm @ n - t.height_mm))
    return belt_frame(X_C, n, d * n), scale


MIN_SIGHTED_TOUCHED = 8     # targets sighted and touched the linear camera model needs (≥ 7)


def sighted_belt_velocity(session: Session) -> np.ndarray:
    """The belt velocity per count v (robot frame, mm/count) from targets touched once each:
    target k, sighted at reading E_s and touched at E_t, was at p_t − v·Δ(E_t, E_s) when the
    camera saw it, a point that is, for a camera looking down at the belt, linear in the
    sighting's features: camera_xyz (x, y, z, 1) exactly; a pixel's undistorted ray (x', y')
    and the target's height h as (x', y', 1, h, h·x', h·y') to within the camera's tilt
    (p = c + (Z − h)·R·(x', y', 1)). One least-squares fit of that map and v together; v is
    its own unknown because the travel to the touch varies from target to target. A start
    for the joint fit (a few mm), which refines it."""
    s, t = session.sightings, session.touches
    rows, lhs, travel = [], [], []
    pixel_kind = session.camera is not None and bool(np.any(s.is_pixel))
    for k in range(len(session.target_ids)):
        ti = _touches_of(session, k)
        si = np.flatnonzero((s.target == k) & (s.is_pixel == pixel_kind))
        if len(ti) == 0 or len(si) == 0:
            continue
        j, i = si[0], ti[0]
        if pixel_kind:
            x, y = session.camera.normalized_rays(s.pixel[j])[0]
            h = session.target_height_mm[k]
            rows.append([x, y, 1.0, h, h * x, h * y])
        else:
            rows.append([*s.camera_xyz[j], 1.0])
        lhs.append(t.tcp_mm[i])
        travel.append(float(_delta(session, t.encoder[i], s.encoder[j])))
    if len(rows) < MIN_SIGHTED_TOUCHED or not np.all(np.isfinite(rows)):
        raise InputError(f"the starting estimate needs a target touched at two belt positions, "
                         f"or at least {MIN_SIGHTED_TOUCHED} targets both sighted and touched "
                         f"(found {len(rows)})", source=session.source, field="observations")
    features = np.column_stack([np.array(rows), travel])
    solution = np.linalg.lstsq(features, np.array(lhs), rcond=None)[0]
    v = solution[-1]
    if not np.all(np.isfinite(v)) or np.linalg.norm(v) == 0:
        raise InputError("no belt travel between the sightings and the touches of the same "
                         "targets", source=session.source, field="encoder")
    return v


# --- camera ---------------------------------------------------------------------------------
def _target_belt_points(session: Session, H_cr, scale, k, encoder_seen):
    """Belt coordinates of target k at reading ``encoder_seen``, from its touches (pendant)."""
    t = session.touches
    idx = _touches_of(session, k)
    H_rc = np.linalg.inv(H_cr)
    pts = []
    for i in idx:
        p_c = H_rc[:3, :3] @ t.tcp_mm[i] + H_rc[:3, 3]
        p_c[0] -= scale * _delta(session, t.encoder[i], encoder_seen)
        pts.append(p_c)
    return np.mean(pts, axis=0)


def paper_camera(session: Session, H_cr, scale):
    """Eq. 14–15 literally: H_V^C = (H_C^R)⁻¹ P^R (Trans)⁻¹ (P^V)⁻¹ over four targets.

    Each column of P^R is the first touch of a target, each column of P^V its first
    camera_xyz sighting; Trans moves the column by the belt travel between the two.
    """
    s, t = session.sightings, session.touches
    cols_c, cols_v, used = [], [], []
    for k in range(len(session.target_ids)):
        si = np.flatnonzero((s.target == k) & ~s.is_pixel)
        ti = _touches_of(session, k)
        if len(si) == 0 or len(ti) == 0:
            continue
        P_R = np.r_[t.tcp_mm[ti[0]], 1.0]
        dL = scale * _delta(session, t.encoder[ti[0]], s.encoder[si[0]])
        cols_c.append(np.linalg.inv(trans_xc(dL)) @ np.linalg.inv(H_cr) @ P_R)
        cols_v.append(np.r_[s.camera_xyz[si[0]], 1.0])
        used.append(session.target_ids[k])
        if len(used) == 4:
            break
    if len(used) < 4:
        raise InputError(f"the paper's Eq. 15 needs four targets with both a camera_xyz "
                         f"sighting and a touch; found {len(used)}", source=session.source,
                         field="observations")
    P_V = np.column_stack(cols_v)
    centred = P_V[:3] - P_V[:3].mean(axis=1, keepdims=True)
    thickness = np.linalg.svd(centred, compute_uv=False)[-1] / 2.0
    if thickness < COPLANAR_THICKNESS_MM:
        raise InputError(f"Eq. 15 cannot be used: its four points (targets {', '.join(used)}) "
                         f"are coplanar to within {thickness:.2f} mm, so the 4x4 point matrix "
                         "has no inverse; use --method paper-lsq or put targets on gauge "
                         "blocks of different heights", source=session.source,
                         field="observations")
    H_vc = np.column_stack(cols_c) @ np.linalg.inv(P_V)
    H_vc[3] = [0, 0, 0, 1]
    return H_vc, used


def _kabsch(src, dst):
    """Rigid transform (4×4) minimising |R src + t − dst|² (points (N,3))."""
    cs, cd = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = R, cd - R @ cs
    return H


def lsq_camera(session: Session, H_cr, scale):
    """camera_to_belt by least squares: solvePnP on pixel sightings (when there are at least
    four targets with pixels and touches), else a rigid fit on camera_xyz sightings."""
    s = session.sightings
    pix_v, pix_c, xyz_v, xyz_c = [], [], [], []
    touched = set(session.touches.target.tolist())
    for j in range(len(s)):
        k = int(s.target[j])
        if k not in touched:
            continue
        p_c = _target_belt_points(session, H_cr, scale, k, s.encoder[j])
        p_c[2] = session.target_height_mm[k]
        if s.is_pixel[j]:
            pix_v.append(s.pixel[j])
            pix_c.append(p_c)
        else:
            xyz_v.append(s.camera_xyz[j])
            xyz_c.append(p_c)
    if len(pix_v) >= 4 and session.camera is not None:
        import cv2
        obj, img = np.array(pix_c, float), np.array(pix_v, float)
        cam = session.camera
        try:
            ok, rvec, tvec = cv2.solvePnP(obj, img, cam.K, cam.dist, flags=cv2.SOLVEPNP_SQPNP)
            if ok:
                rvec, tvec = cv2.solvePnPRefineLM(obj, img, cam.K, cam.dist, rvec, tvec)
        except cv2.error:           # e.g. a distortion OpenCV cannot undo
            ok = False
        if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            raise InputError("solvePnP found no camera pose for the pixel sightings (check the "
                             "camera block's K and dist)", source=session.source, field="pixel")
        H_cv = np.eye(4)
        H_cv[:3, :3] = cv2.Rodrigues(rvec)[0]
        H_cv[:3, 3] = tvec.ravel()
        return np.linalg.inv(H_cv), "solvePnP"
    if len(xyz_v) >= 3:
        return _kabsch(np.array(xyz_v), np.array(xyz_c)), "rigid fit"
    raise InputError("the camera calibration needs at least 4 targets that were both "
                     "sighted and touched", source=session.source, field="observations")


def calibrate_paper(session: Session, method: str = "paper") -> Calibration:
    """Run ``paper``, ``paper-lsq`` or ``traditional`` on a session."""
    notes = []
    if method in ("paper", "traditional"):
        H_cr, scale, info = paper_belt(session, aligned=(method == "traditional"))
        notes.append(f"belt from W1={info['W1']} and P3 on {info['P3_target']}")
    elif method == "paper-lsq":
        H_cr, scale = lsq_belt(session)
    else:
        raise ValueError(f"unknown method {method!r}")
    H_vc, camera = None, None
    if len(session.sightings):
        has_xyz = bool(np.any(~session.sightings.is_pixel))
        if method == "paper-lsq" or not has_xyz:
            # Eq. 15 needs 3-D camera points; with pixels only, the camera pose is a PnP problem
            H_vc, how = lsq_camera(session, H_cr, scale)
            notes.append(f"camera by {how}" + ("" if method == "paper-lsq" else
                         " (pixel sightings only: Eq. 15 needs camera_xyz)"))
        else:
            H_vc, used = paper_camera(session, H_cr, scale)
            notes.append(f"camera from Eq. 15 on targets {', '.join(used)}; Eq. 15 gives an "
                         "affine, not rigid, camera_to_belt")
        camera = session.camera
    return Calibration(method=method, belt_to_robot=H_cr, encoder_scale_mm_per_count=scale,
                       nominal=session.nominal, encoder_bits=session.encoder_bits,
                       encoder_signed=session.encoder_signed, calibrated=None,
                       camera_to_belt=H_vc, camera=camera,
                       provenance={"session_sha256": session.sha256},
                       extra={"notes": notes})

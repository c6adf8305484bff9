"""Target sightings: what the camera reports about calibration targets, as session observations.

Two kinds of sighting (docs/spec.md §3 ``"type": "sight"``):

* ``camera_xyz`` — a board (ChArUco) pose from one image gives the camera-frame position (mm)
  of any point fixed on the board, e.g. the touch marks the robot is jogged to
  (:func:`estimate_board_pose`, :func:`board_sightings`).
* ``pixel`` — the sub-pixel centroid of a round target (:func:`find_round_targets`,
  :func:`round_target_sightings`). The centroid of a disc's image is not exactly the image
  of its centre under perspective and lens distortion: for 30–40 mm discs seen from 900 mm
  through the demo lens it is a few hundredths of a pixel (measured on rendered images), and
  it grows with tilt, disc size and distortion.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from perception.camera import Camera
from perception.charuco import BoardSpec, CharucoDetection


def sight(target: str, encoder: int, *, pixel=None, camera_xyz=None, height: float = 0.0,
          **extra) -> dict:
    """One docs/spec.md §3 sight observation. Exactly one of ``pixel`` [u, v] (px) and
    ``camera_xyz`` [x, y, z] (mm, camera frame) is given; ``height`` mm above the belt."""
    if (pixel is None) == (camera_xyz is None):
        raise ValueError("give exactly one of pixel and camera_xyz")
    obs = {"type": "sight", "target": str(target), "encoder": int(encoder),
           "height": float(height)}
    if pixel is not None:
        u, v = (float(x) for x in pixel)
        obs["pixel"] = [u, v]
    else:
        obs["camera_xyz"] = [float(x) for x in np.asarray(camera_xyz, float).reshape(3)]
    obs.update(extra)
    return obs


@dataclass
class BoardPose:
    """Board → camera pose: ``P_V = R · P_board + t`` (mm)."""

    rvec: np.ndarray     # (3,) Rodrigues
    tvec: np.ndarray     # (3,) mm
    n_corners: int
    rms_px: float        # reprojection RMS of the corners used

    @property
    def R(self) -> np.ndarray:
        import cv2
        return cv2.Rodrigues(self.rvec)[0]

    def to_camera(self, points_board_mm) -> np.ndarray:
        """Board-frame points (N, 3) mm → camera-frame points (N, 3) mm."""
        p = np.asarray(points_board_mm, float).reshape(-1, 3)
        return p @ self.R.T + self.tvec


def estimate_board_pose(detection: CharucoDetection, board: BoardSpec, camera: Camera,
                        min_corners: int = 6) -> BoardPose:
    """Pose of the board from its detected ChArUco corners and calibrated intrinsics.

    IPPE (planar) for the start, then Levenberg–Marquardt refinement. Raises ValueError with
    fewer than ``min_corners`` corners.
    """
    import cv2
    if len(detection.ids) < min_corners:
        raise ValueError(f"board pose needs ≥ {min_corners} corners, got {len(detection.ids)}")
    obj, img = board.make().matchImagePoints(
        detection.corners_px.reshape(-1, 1, 2).astype(np.float32),
        detection.ids.reshape(-1, 1).astype(np.int32))
    obj = obj.reshape(-1, 3).astype(float)
    img = img.reshape(-1, 2).astype(float)
    ok, rvec, tvec = cv2.solvePnP(obj, img, camera.K, camera.dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise ValueError("solvePnP failed")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, camera.K, camera.dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, camera.K, camera.dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    return BoardPose(rvec.ravel(), tvec.ravel(), len(obj), rms)


def board_sightings(pose: BoardPose, targets: Mapping[str, tuple[float, float, float]],
                    encoder: int, height: float | Mapping[str, float] = 0.0) -> list[dict]:
    """``camera_xyz`` sightings of points fixed on the board.

    ``targets`` maps target id → position in the board frame (mm); ``height`` is each target's
    height above the belt (mm; one value for all or a mapping by id), as the session records it.
    """
    ids = list(targets)
    xyz = pose.to_camera([targets[i] for i in ids])
    heights = height if isinstance(height, Mapping) else {i: height for i in ids}
    return [sight(i, encoder, camera_xyz=p, height=heights[i]) for i, p in zip(ids, xyz, strict=False)]


@dataclass
class RoundTarget:
    u: float              # centroid, px
    v: float
    area_px: float
    circularity: float    # 4π·area / perimeter² of the outline (1 for a disc)


def find_round_targets(image: np.ndarray, *, dark: bool = True, contrast: float = 40.0,
                       min_area_px: float = 200.0, max_area_px: float = 200_000.0,
                       min_circularity: float = 0.8) -> list[RoundTarget]:
    """Round targets in a greyscale image (H, W) uint8, sorted by v then u.

    Blobs at least ``contrast`` grey levels darker (``dark``) or brighter than the median grey
    are candidates; each edge is re-cut at half height between the grey around the blob and
    the blob's own grey, and the centroid is the pixel moment of the filled result (the same
    sub-pixel rule as lumps). Circularity is measured on the first outline.
    """
    import cv2
    from perception.lumps import median_grey
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"expected a greyscale uint8 image, got {image.dtype} {image.shape}")
    background = median_grey(image)
    level = background - contrast if dark else background + contrast
    _, mask = cv2.threshold(image, level, 255, cv2.THRESH_BINARY_INV if dark
                            else cv2.THRESH_BINARY)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    H, W = image.shape
    found = []
    for c in contours:
        area = cv2.contourArea(c)
        if not min_area_px <= area <= max_area_px:
            continue
        perimeter = cv2.arcLength(c, True)
        circularity = 4 * np.pi * area / perimeter ** 2 if perimeter > 0 else 0.0
        if circularity < min_circularity:
            continue
        x, y, w, h = cv2.boundingRect(c)
        pad = 4
        x0, y0, x1, y1 = max(0, x - pad), max(0, y - pad), min(W, x + w + pad), min(H, y + h + pad)
        roi = image[y0:y1, x0:x1]
        local = [(c - [x0, y0]).astype(np.int32)]
        inside = np.zeros(roi.shape, np.uint8)
        cv2.drawContours(inside, local, 0, 255, thickness=-1)
        core = inside.copy()
        cv2.drawContours(core, local, 0, 0, thickness=5)
        grown = inside.copy()
        cv2.drawContours(grown, local, 0, 255, thickness=3)
        ring = cv2.bitwise_not(cv2.bitwise_or(grown, mask[y0:y1, x0:x1]))
        if cv2.countNonZero(core) == 0 or cv2.countNonZero(ring) == 0:
            continue
        cut = 0.5 * (cv2.mean(roi, mask=ring)[0] + cv2.mean(roi, mask=core)[0])
        _, edge = cv2.threshold(roi, cut, 255, cv2.THRESH_BINARY_INV if dark
                                else cv2.THRESH_BINARY)
        region = cv2.bitwise_or(cv2.bitwise_and(edge, grown), core)
        mom = cv2.moments(region, binaryImage=True)
        if mom["m00"] <= 0:
            continue
        found.append(RoundTarget(mom["m10"] / mom["m00"] + x0, mom["m01"] / mom["m00"] + y0,
                                 float(mom["m00"]), float(circularity)))
    found.sort(key=lambda t: (t.v, t.u))
    return found


def round_target_sightings(found: list[RoundTarget], expected: Mapping[str, tuple[float, float]],
                           encoder: int, height: float | Mapping[str, float] = 0.0,
                           max_distance_px: float = 50.0) -> list[dict]:
    """``pixel`` sightings: each expected target id (→ approximate (u, v) px) takes the nearest
    found target within ``max_distance_px``; ids with none are left out. A found target is
    given to one id at most (closest pairs first)."""
    pairs = []
    for tid, (eu, ev) in expected.items():
        for k, t in enumerate(found):
            d = float(np.hypot(t.u - eu, t.v - ev))
            if d <= max_distance_px:
                pairs.append((d, tid, k))
    used_ids, used_found, out = set(), set(), {}
    for d, tid, k in sorted(pairs):
        if tid in used_ids or k in used_found:
            continue
        used_ids.add(tid)
        used_found.add(k)
        out[tid] = found[k]
    heights = height if isinstance(height, Mapping) else {i: height for i in expected}
    return [sight(tid, encoder, pixel=(out[tid].u, out[tid].v), height=heights[tid])
            for tid in expected if tid in out]

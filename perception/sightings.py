"""Target sightings: what the camera reports about calibration targets, as session observations.

Two kinds of sighting (docs/spec.md §3 ``"type": "sight"``):

* ``camera_xyz`` — a board (ChArUco) pose from one image gives the camera-frame position (mm)
  of any point fixed on the board, e.g. the touch marks the robot is jogged to
  (:func:`estimate_board_pose`, :func:`board_sightings`).
* ``pixel`` — the sub-pixel centre of a round target (:func:`find_round_targets`,
  :func:`round_target_sightings`), found against the local background so that gradients and
  vignetting do not matter. The centroid of a disc's image is not exactly the image
  of its centre under perspective and lens distortion: for 30–40 mm discs seen from 900 mm
  through the demo lens it is a few hundredths of a pixel (measured on rendered images), and
  it grows with tilt, disc size and distortion; :func:`perspective_centre` removes it.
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
    u: float              # sub-pixel centre (centroid of the half-depth region), px
    v: float
    area_px: float        # area of that region, px²
    circularity: float    # 4π·area / perimeter² of the outline (1 for a disc)
    axes_px: tuple[float, float] = (0.0, 0.0)   # fitted ellipse, full axes (major, minor)
    contrast: float = 0.0  # darkness of the core relative to the local background (0..1)


def local_background(image: np.ndarray, diameter_px: float, dark: bool = True) -> np.ndarray:
    """Background grey (H, W) float32 with targets up to ``diameter_px`` removed: a grey closing
    (dark targets) or opening (bright) with a disc larger than the targets, at reduced
    resolution, smoothed and brought back to full size. Follows gradients and vignetting."""
    import cv2
    H, W = image.shape
    f = max(1, int(diameter_px // 16))
    small = cv2.resize(image, (max(1, W // f), max(1, H // f)), interpolation=cv2.INTER_AREA)
    k = 2 * int(0.7 * diameter_px / f + 1) + 1
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    bg = cv2.morphologyEx(small, cv2.MORPH_CLOSE if dark else cv2.MORPH_OPEN, disc)
    bg = cv2.GaussianBlur(bg.astype(np.float32), (0, 0), k / 3.0)
    return cv2.resize(bg, (W, H), interpolation=cv2.INTER_LINEAR)


REL_LEVELS = (0.4, 0.55, 0.7, 0.85)   # relative contrasts tried above rel_contrast
SMALL_DEPTH_PERCENTILE = 75.0  # a target too small for a core: its depth from its own pixels


def find_round_targets(image: np.ndarray, *, dark: bool = True, contrast: float = 12.0,
                       rel_contrast: float = 0.25, min_area_px: float = 200.0,
                       max_area_px: float = 200_000.0, min_aspect: float = 0.3,
                       min_solidity: float = 0.9, max_ellipse_misfit: float = 0.08
                       ) -> list[RoundTarget]:
    """Round targets (discs, seen as ellipses) in a greyscale image (H, W) uint8, by v then u.

    Robust to uneven light: each pixel is compared with its *local* background
    (:func:`local_background`); a candidate is at least ``contrast`` grey levels and
    ``rel_contrast`` of the background darker (``dark``) or brighter. Quality tests on each
    outline: area, convexity (``min_solidity``), a fitted ellipse (``min_aspect`` minor/major;
    area within ``max_ellipse_misfit`` of the ellipse's). The centre is the darkness-weighted
    centroid (background-normalised grey, so partly covered edge pixels count partly), i.e. the
    image of the disc's area centroid; :func:`perspective_centre` moves it to the image of the
    disc's centre where perspective makes the two differ.

    Real photos (round 7; ViSP's circle-grid photos and its 501-frame sequence of a plate with
    light dots, tests/data/circles): a target is looked for at several relative contrasts
    (:data:`REL_LEVELS`), since one joined to a larger region of lesser contrast at the lowest
    (a dot touching the shadow below the paper; a dot on a plate a gradient brightens) comes
    apart at a higher one; in every region's outline, also one inside another's hole (light
    dots on a dark plate on a light box); targets too small for a core (under ~6 px across)
    are kept when ``min_area_px`` allows them.
    """
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"expected a greyscale uint8 image, got {image.dtype} {image.shape}")
    tests = (contrast, rel_contrast, min_area_px, max_area_px, min_aspect, min_solidity,
             max_ellipse_misfit)
    bg = local_background(image, 2.0 * np.sqrt(max_area_px / np.pi), dark)
    return _targets_against(image, bg, dark, tests)


def _targets_against(image, bg, dark: bool, tests) -> list[RoundTarget]:
    """The round targets of ``image`` against the background ``bg`` (see find_round_targets),
    at each relative-contrast level of :data:`REL_LEVELS` from ``rel_contrast`` up: a target
    joined at the lowest level to a larger region of lesser contrast (a light dot on a plate
    that a gradient brightens) comes apart at a higher one. A target found at several levels
    is kept from the lowest."""
    contrast, rel_contrast, *quality = tests
    img = image.astype(np.float32)
    diff = bg - img if dark else img - bg
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = diff / np.maximum(bg if dark else 255.0 - bg, 1.0)
    found: list[RoundTarget] = []
    for level in [rel_contrast] + [q for q in REL_LEVELS if q > rel_contrast]:
        mask = ((diff >= contrast) & (rel >= level)).astype(np.uint8) * 255
        found += [t for t in _outline_targets(mask, rel, quality) if not _within_any(t, found)]
    found.sort(key=lambda t: (t.v, t.u))
    return found


def _outline_targets(mask, rel, quality) -> list[RoundTarget]:
    import cv2
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    outer = [c for c, h in zip(contours, hierarchy[0] if hierarchy is not None else [], strict=True)
             if h[3] < 0]                  # every region's outline, also one inside another's hole
    return [t for t in (_round_target(c, rel, mask, *quality) for c in outer) if t is not None]


def _within_any(t: RoundTarget, found: list[RoundTarget]) -> bool:
    """Whether ``t``'s centre lies within half the minor axis of a target already found."""
    return any(np.hypot(t.u - f.u, t.v - f.v) < 0.5 * f.axes_px[1] for f in found)


def _round_target(c, rel, mask, min_area, max_area, min_aspect, min_solidity, max_misfit):
    """A RoundTarget from one outline, or None when it fails a quality test."""
    import cv2
    area = cv2.contourArea(c)
    if not min_area <= area <= max_area or len(c) < 5:
        return None
    hull = cv2.contourArea(cv2.convexHull(c))
    (_, _), (a1, a2), _ = cv2.fitEllipse(c)
    major, minor = max(a1, a2), min(a1, a2)
    if hull <= 0 or area / hull < min_solidity or major <= 0 or minor / major < min_aspect:
        return None
    if abs(area / (np.pi / 4 * major * minor) - 1) > max_misfit:
        return None
    perimeter = cv2.arcLength(c, True)
    H, W = mask.shape
    x, y, w, h = cv2.boundingRect(c)
    pad = 3
    x0, y0, x1, y1 = max(0, x - pad), max(0, y - pad), min(W, x + w + pad), min(H, y + h + pad)
    local = [(c - [x0, y0]).astype(np.int32)]
    inside = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.drawContours(inside, local, 0, 255, thickness=-1)
    core = inside.copy()
    cv2.drawContours(core, local, 0, 0, thickness=5)
    grown = inside.copy()
    cv2.drawContours(grown, local, 0, 255, thickness=3)
    r = rel[y0:y1, x0:x1]
    if core.any():
        depth = float(np.median(r[core > 0]))          # the target's own darkness
    else:                                              # under ~6 px across: no core
        depth = float(np.percentile(r[inside > 0], SMALL_DEPTH_PERCENTILE))
    region = ((core > 0) | ((grown > 0) & (r >= 0.5 * depth))).astype(np.uint8)   # half-depth cut
    mom = cv2.moments(region, binaryImage=True)
    return RoundTarget(mom["m10"] / mom["m00"] + x0, mom["m01"] / mom["m00"] + y0, float(mom["m00"]),
                       float(4 * np.pi * area / perimeter ** 2) if perimeter > 0 else 0.0,
                       (float(major), float(minor)), depth)


def perspective_centre(target: RoundTarget, diameter_mm: float, camera, plane_to_camera,
                       iterations: int = 2) -> tuple[float, float]:
    """Image of the centre of a disc lying in a known plane, from its measured area centroid.

    ``plane_to_camera`` (4, 4): the plane is z = 0 of that frame (for the belt at a height:
    :func:`belt_plane_to_camera`). The disc is placed where the centroid's ray meets the plane,
    projected (with distortion) as a polygon, and the offset of the polygon's area centroid
    from the projected centre is taken off the measurement; ``iterations`` times.
    """
    from kinematics.camera import pixels_to_normalized
    T = np.asarray(plane_to_camera, float)
    R, t = T[:3, :3], T[:3, 3]
    theta = np.linspace(0.0, 2 * np.pi, 360, endpoint=False)
    ring = 0.5 * diameter_mm * np.column_stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)])
    measured = np.array([target.u, target.v])
    centre_px = measured.copy()
    for _ in range(iterations):
        x, y = pixels_to_normalized(centre_px[0], centre_px[1], camera.K, camera.dist)
        ray = np.array([x, y, 1.0])
        point = ray * (R[:, 2] @ t) / (R[:, 2] @ ray)          # the ray meets the plane
        local = R.T @ (point - t)
        uv = camera.project(np.vstack([local, local + ring]) @ R.T + t)
        centre_px = measured - (_area_centroid(uv[1:]) - uv[0])
    return float(centre_px[0]), float(centre_px[1])


def belt_plane_to_camera(camera_to_belt, height_mm: float = 0.0) -> np.ndarray:
    """``plane_to_camera`` of the belt-parallel plane at ``height_mm`` (belt axes, origin raised)."""
    lift = np.eye(4)
    lift[2, 3] = height_mm
    return np.linalg.inv(np.asarray(camera_to_belt, float)) @ lift


def _area_centroid(poly: np.ndarray) -> np.ndarray:
    """Area centroid (2,) of a closed polygon (N,2) (shoelace)."""
    x, y = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    a = 0.5 * cross.sum()
    return np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6.0 * a)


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
    for _, tid, k in sorted(pairs):
        if tid in used_ids or k in used_found:
            continue
        used_ids.add(tid)
        used_found.add(k)
        out[tid] = found[k]
    heights = height if isinstance(height, Mapping) else {i: height for i in expected}
    return [sight(tid, encoder, pixel=(out[tid].u, out[tid].v), height=heights[tid])
            for tid in expected if tid in out]

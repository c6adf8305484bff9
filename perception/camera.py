"""Perception's cameras: the docs/spec.md §7 reference camera and poses; the model is
:class:`kinematics.camera.Camera` (one model for calib, perception and runtime).

Conventions (docs/spec.md §1): OpenCV camera frame V (x right, y down, z along the optical axis),
pixel coordinates with the centre of pixel (0, 0) at (0, 0), distortion ``[k1, k2, p1, p2, k3]``
as in ``cv2.projectPoints``. Lengths in mm.
"""
from __future__ import annotations

import numpy as np

from kinematics.camera import DEFAULT_IMAGE_SIZE, Camera

__all__ = ["Camera", "DEFAULT_IMAGE_SIZE", "default_camera", "demo_camera", "looking_down",
           "belt_to_camera_points"]

DEFAULT_FOCAL_PX = 16.0 / 0.0048          # 3333.33 px
DEFAULT_CAMERA_HEIGHT_MM = 900.0
# a mild barrel distortion typical of a 16 mm C-mount lens, used by the renderer's demos/tests
DEMO_DIST = (-0.06, 0.10, 2e-4, -1e-4, 0.0)


def default_camera(dist=(0.0, 0.0, 0.0, 0.0, 0.0)) -> Camera:
    """docs/spec.md §7 camera: fx = fy = 3333.3 px, principal point at the image centre."""
    w, h = DEFAULT_IMAGE_SIZE
    K = np.array([[DEFAULT_FOCAL_PX, 0.0, w / 2], [0.0, DEFAULT_FOCAL_PX, h / 2], [0, 0, 1.0]])
    return Camera(K, np.asarray(dist, float), DEFAULT_IMAGE_SIZE)


def demo_camera() -> Camera:
    """The docs/spec.md §7 camera with :data:`DEMO_DIST` lens distortion (renderer default)."""
    return default_camera(DEMO_DIST)


def looking_down(height_mm: float = DEFAULT_CAMERA_HEIGHT_MM) -> np.ndarray:
    """``camera_to_belt`` (4, 4) for a camera ``height_mm`` above the belt looking straight down.

    Camera x = belt X (direction of travel, so material moves towards +u), camera z = −belt Z,
    hence camera y = −belt Y.
    """
    from kinematics.belt import camera_looking_down
    H = np.eye(4)
    H[:3, :3] = camera_looking_down()
    H[:3, 3] = [0.0, 0.0, height_mm]
    return H


def belt_to_camera_points(points_belt_mm: np.ndarray, camera_to_belt: np.ndarray) -> np.ndarray:
    """Belt-frame points (N, 3) → camera-frame points (N, 3), mm (``P_V = (H_V^C)^-1 P_C``)."""
    R, t = camera_to_belt[:3, :3], camera_to_belt[:3, 3]
    return (np.asarray(points_belt_mm, float) - t) @ R

"""The pinhole-plus-distortion camera model and its docs/spec.md §3 ``camera`` block.

Conventions (docs/spec.md §1): OpenCV camera frame V (x right, y down, z along the optical axis),
pixel coordinates with the centre of pixel (0, 0) at (0, 0), distortion ``[k1, k2, p1, p2, k3]``
as in ``cv2.projectPoints``. Lengths in mm.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# docs/spec.md §7: 16 mm lens, 4.8 µm pixels, 2592×2048 sensor
DEFAULT_IMAGE_SIZE = (2592, 2048)
DEFAULT_FOCAL_PX = 16.0 / 0.0048          # 3333.33 px
DEFAULT_CAMERA_HEIGHT_MM = 900.0
# a mild barrel distortion typical of a 16 mm C-mount lens, used by the renderer's demos/tests
DEMO_DIST = (-0.06, 0.10, 2e-4, -1e-4, 0.0)


@dataclass(frozen=True)
class Camera:
    """Intrinsics: ``K`` (3, 3) px, ``dist`` (5,) OpenCV coefficients, ``image_size`` (w, h)."""

    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE

    def __post_init__(self):
        object.__setattr__(self, "K", np.asarray(self.K, dtype=float).reshape(3, 3))
        object.__setattr__(self, "dist", np.asarray(self.dist, dtype=float).ravel())
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    def project(self, points_camera_mm: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) mm → distorted pixel coordinates (N, 2) px."""
        import cv2
        pts = np.asarray(points_camera_mm, dtype=float).reshape(-1, 3)
        uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def scaled(self, factor: float) -> "Camera":
        """The same lens on a sensor binned by ``factor`` (e.g. 0.5 → half-size images).

        Pixel-centre convention kept: a pixel centre at u in the full image is at
        (u + 0.5)·factor − 0.5 in the scaled image.
        """
        K = self.K.copy()
        K[0, 0] *= factor
        K[1, 1] *= factor
        K[0, 2] = (K[0, 2] + 0.5) * factor - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * factor - 0.5
        size = (round(self.width * factor), round(self.height * factor))
        return Camera(K, self.dist.copy(), size)

    def to_block(self, **extra) -> dict:
        """The docs/spec.md §3/§4 ``camera`` block; ``extra`` keys (e.g. uncertainties) are added."""
        block = {"K": [[float(x) for x in row] for row in self.K],
                 "dist": [float(x) for x in self.dist],
                 "image_size": [self.width, self.height]}
        block.update(extra)
        return block

    @classmethod
    def from_block(cls, block: dict) -> "Camera":
        return cls(np.asarray(block["K"], float), np.asarray(block.get("dist", [0] * 5), float),
                   tuple(block.get("image_size", DEFAULT_IMAGE_SIZE)))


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
    H = np.eye(4)
    H[:3, :3] = np.diag([1.0, -1.0, -1.0])
    H[:3, 3] = [0.0, 0.0, height_mm]
    return H


def belt_to_camera_points(points_belt_mm: np.ndarray, camera_to_belt: np.ndarray) -> np.ndarray:
    """Belt-frame points (N, 3) → camera-frame points (N, 3), mm (``P_V = (H_V^C)^-1 P_C``)."""
    R, t = camera_to_belt[:3, :3], camera_to_belt[:3, 3]
    return (np.asarray(points_belt_mm, float) - t) @ R

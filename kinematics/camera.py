"""Pinhole camera with OpenCV distortion [k1, k2, p1, p2, k3] (docs/spec.md §1), numpy only.

Camera frame V: x right, y down, z along the optical axis. Pixels (u, v) as in
``cv2.projectPoints``. The projection is written once (:func:`project_generic`) for numpy and
casadi. ``camera_to_belt`` may be any invertible 4×4 (the paper's Eq. 15 gives an affine one):
back-projection only needs the camera centre and a ray direction in belt coordinates.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kinematics.delta import NUMPY_OPS


@dataclass(frozen=True)
class Camera:
    """Intrinsics: K (3,3) px, dist (5,) OpenCV order, image_size (width, height) px."""

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]

    def __post_init__(self):
        K = np.asarray(self.K, dtype=float)
        d = np.zeros(5)
        dist = np.asarray(self.dist, dtype=float).ravel()
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError("K must be a finite 3x3 matrix with positive focal lengths")
        if dist.size not in (4, 5) or not np.all(np.isfinite(dist)):
            raise ValueError("dist must hold 4 or 5 finite numbers [k1, k2, p1, p2, k3]")
        d[:dist.size] = dist
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0:
            raise ValueError("image_size must be two positive integers [width, height]")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "image_size", (w, h))

    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        return cls(d["K"], d.get("dist", [0, 0, 0, 0, 0]), tuple(d["image_size"]))

    def to_dict(self) -> dict:
        return {"K": self.K.tolist(), "dist": self.dist.tolist(),
                "image_size": list(self.image_size)}

    def project(self, points_cam) -> np.ndarray:
        """Pixels (N,2) of camera-frame points (N,3) mm."""
        p = np.atleast_2d(np.asarray(points_cam, dtype=float))
        u, v = project_generic(p.T, self.K, self.dist, NUMPY_OPS)
        return np.stack([u, v], axis=-1)

    def normalized_rays(self, pixels, iterations: int = 20) -> np.ndarray:
        """Undistorted normalised coordinates (N,2) (x/z, y/z) of pixels (N,2).

        Fixed-point inversion of the distortion as in OpenCV's ``undistortPoints``.
        """
        uv = np.atleast_2d(np.asarray(pixels, dtype=float))
        K = self.K
        yd = (uv[:, 1] - K[1, 2]) / K[1, 1]
        xd = (uv[:, 0] - K[0, 2]) / K[0, 0]
        k1, k2, p1, p2, k3 = self.dist
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x = (xd - dx) / radial
            y = (yd - dy) / radial
        return np.stack([x, y], axis=-1)

    def in_image(self, pixels, margin_px: float = 0.0) -> np.ndarray:
        uv = np.atleast_2d(np.asarray(pixels, dtype=float))
        w, h = self.image_size
        with np.errstate(invalid="ignore"):
            return ((uv[:, 0] >= margin_px) & (uv[:, 0] <= w - 1 - margin_px)
                    & (uv[:, 1] >= margin_px) & (uv[:, 1] <= h - 1 - margin_px))


def project_generic(p, K, dist, ops=None):
    """(u, v) of camera-frame point components p = (x, y, z), OpenCV model; numpy or casadi.

    As ``cv2.projectPoints``, only fx, fy, cx, cy of K are used (a skew entry is ignored).
    """
    x, y = p[0] / p[2], p[1] / p[2]
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return K[0][0] * xd + K[0][2], K[1][1] * yd + K[1][2]


def rays_to_height(camera_to_belt, rays_cam, height_mm) -> np.ndarray:
    """Belt points (N,3) where camera rays meet the plane z_C = height.

    rays_cam: (N,3) ray directions in the camera frame (e.g. [x_n, y_n, 1] or a camera_xyz
    point); height_mm: scalar or (N,). Rays parallel to the plane give NaN.
    """
    H = np.asarray(camera_to_belt, dtype=float)
    d = np.atleast_2d(np.asarray(rays_cam, dtype=float)) @ H[:3, :3].T
    centre = H[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (np.asarray(height_mm, dtype=float) - centre[2]) / d[:, 2]
    s = np.where(np.isfinite(s) & (s > 0), s, np.nan)
    return centre + s[:, None] * d


def pixels_to_belt(camera: Camera, camera_to_belt, pixels, height_mm) -> np.ndarray:
    """Belt coordinates (N,3) of pixels (N,2) seen on the plane at ``height_mm`` (parallax)."""
    xy = camera.normalized_rays(pixels)
    rays = np.column_stack([xy, np.ones(len(xy))])
    return rays_to_height(camera_to_belt, rays, height_mm)


def camera_xyz_to_belt(camera_to_belt, points_cam, height_mm=None) -> np.ndarray:
    """Belt coordinates (N,3) of camera-frame points; with a height, moved along the camera
    ray onto the plane at that height (docs/spec.md §5)."""
    p = np.atleast_2d(np.asarray(points_cam, dtype=float))
    if height_mm is None:
        H = np.asarray(camera_to_belt, dtype=float)
        return p @ H[:3, :3].T + H[:3, 3]
    return rays_to_height(camera_to_belt, p, height_mm)

"""Assumed measurement noise of each observation kind (docs/spec.md §7 defaults)."""
from __future__ import annotations

import logging
from dataclasses import asdict, dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NoiseModel:
    """1σ noise: touches per axis (mm), pixels (px), camera_xyz across and along the ray (mm)."""

    touch_mm: float = 0.25          # where the jogged TCP lands on the target, per axis
    pixel_px: float = 0.3
    xyz_lateral_mm: float = 0.1     # camera_xyz across the viewing ray
    xyz_depth_mm: float = 0.4       # camera_xyz along the viewing ray (board pose depth)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> "NoiseModel":
        d = d or {}
        return cls(**{k: float(d[k]) for k in asdict(cls()) if k in d})

    def _ray_projector(self, xyz):
        ray = np.asarray(xyz, dtype=float)
        ray = ray / np.linalg.norm(ray, axis=1, keepdims=True)
        return ray[:, :, None] * ray[:, None, :]

    def camera_xyz_covariance(self, xyz) -> np.ndarray:
        """(N,3,3) covariance of camera-frame points (N,3): depth along the ray is worse."""
        along = self._ray_projector(xyz)
        return self.xyz_lateral_mm ** 2 * (np.eye(3)[None] - along) + self.xyz_depth_mm ** 2 * along

    def camera_xyz_sqrt_information(self, xyz) -> np.ndarray:
        """(N,3,3) whitening matrices W with Wᵀ W = covariance⁻¹."""
        along = self._ray_projector(xyz)
        return (np.eye(3)[None] - along) / self.xyz_lateral_mm + along / self.xyz_depth_mm

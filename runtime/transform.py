"""Detection → belt → robot → command, precomputed for the sorter's loop (docs/spec.md §1, §2).

The chain is the one of :class:`calib.calfile.Calibration` (and must agree with it; the tests
check this), rewritten with the constant parts of the calibration precomputed so that a frame
of detections costs a handful of numpy calls:

* pixel (u, v) → undistorted normalised ray (x_n, y_n, 1) in the camera frame V (the one camera
  model, :mod:`kinematics.camera`);
* ray → belt frame C on the plane z_C = height (parallax correction: the lump's top surface);
* belt point at the frame's encoder reading → carried along X_C by ``f·Δ(E_now, E_seen)``;
* belt → robot frame R (``belt_to_robot``) → nominal-controller command (in :mod:`runtime.safety`).

Units: mm, pixels, encoder counts. Shapes: ``(N,)`` per-detection columns, ``(N,3)`` points.
"""
from __future__ import annotations

import numpy as np

from calib.calfile import Calibration
from kinematics.belt import encoder_delta
from kinematics.camera import UNDISTORT_MAX_ITER, UNDISTORT_TOL, rays_to_plane


class FrameTransform:
    """Precomputed transform chain of one calibration.

    ``camera_to_belt`` may be any invertible 4×4 (the paper's Eq. 15 gives an affine one): only
    the camera centre and ray directions in belt coordinates are used.
    """

    def __init__(self, cal: Calibration, undistort_tol: float = UNDISTORT_TOL,
                 undistort_max_iter: int = UNDISTORT_MAX_ITER):
        self.cal = cal
        self.f_mm_per_count = float(cal.encoder_scale_mm_per_count)
        self.bits = int(cal.encoder_bits)
        self.signed = bool(cal.encoder_signed)
        H_cr = np.asarray(cal.belt_to_robot, dtype=float)
        self.R_cr, self.t_cr = H_cr[:3, :3].copy(), H_cr[:3, 3].copy()
        self.x_belt_in_robot = self.R_cr[:, 0].copy()      # belt travel direction in R
        self.has_camera = cal.camera_to_belt is not None and cal.camera is not None
        if cal.camera_to_belt is not None:
            H_vc = np.asarray(cal.camera_to_belt, dtype=float)
            self.A_vc = H_vc[:3, :3].copy()                  # ray directions V → C
            self.c_vc = H_vc[:3, 3].copy()                   # camera centre in C
            H_cv = np.linalg.inv(H_vc)
            self.A_cv, self.t_cv = H_cv[:3, :3].copy(), H_cv[:3, 3].copy()   # C → V
        self.camera = cal.camera
        if cal.camera is not None:
            self.K = cal.camera.K.copy()
            self.dist = cal.camera.dist.copy()
            self.image_size = cal.camera.image_size
            self.f_mean_px = 0.5 * (self.K[0, 0] + self.K[1, 1])
        self.undistort_tol = undistort_tol
        self.undistort_max_iter = undistort_max_iter

    # --- encoder ------------------------------------------------------------------------
    def travel_mm(self, encoder_now, encoder_seen):
        """Belt travel (mm) along X_C from ``encoder_seen`` to ``encoder_now`` (wrap handled)."""
        return self.f_mm_per_count * np.asarray(
            encoder_delta(encoder_now, encoder_seen, self.bits, self.signed), dtype=float)

    # --- camera → belt ----------------------------------------------------------------
    def normalized(self, u, v):
        """Undistorted normalised coordinates (x_n, y_n), each (N,), of pixels u, v (N,):
        the camera's :meth:`kinematics.camera.Camera.normalized` (skew and distortion inverted,
        compiled where it can be); NaN for pixels outside the lens's valid region
        (:meth:`outside_lens`) or not invertible."""
        return self.camera.normalized(u, v, self.undistort_tol, self.undistort_max_iter)

    @property
    def valid_radius_px(self):
        """The lens's valid radius around the principal point (None: the whole image)."""
        return None if self.camera is None else self.camera.valid_radius_px

    def outside_lens(self, u, v) -> np.ndarray:
        """True for pixels beyond the lens's valid radius around the principal point (all False
        without one): the camera's own rule (:meth:`kinematics.camera.Camera.within_valid_radius`)."""
        return ~self.camera.within_valid_radius(np.asarray(u, dtype=float),
                                                np.asarray(v, dtype=float))

    def rays_to_belt(self, rx, ry, rz, height_mm):
        """Belt points (N,3) where camera rays (rx, ry, rz) meet the plane z_C = height, and the
        ray parameter ``s`` (N,) (the camera-frame depth for a ray with rz = 1).

        Rays parallel to the plane or pointing away from it give NaN rows.
        """
        n = len(rx) if np.ndim(rx) else len(ry)
        rays = np.empty((n, 3))
        rays[:, 0] = rx
        rays[:, 1] = ry
        rays[:, 2] = rz
        return rays_to_plane(self.A_vc, self.c_vc, rays, height_mm)

    def pixels_to_belt(self, u, v, height_mm):
        """Belt points (N,3) of pixels on the plane at ``height_mm`` (scalar or (N,)), and the
        camera depth (N,) mm used to convert pixel radii to mm."""
        x, y = self.normalized(u, v)
        return self.rays_to_belt(x, y, 1.0, height_mm)

    def camera_xyz_to_belt(self, xyz, height_mm=None):
        """Belt points (N,3) of camera-frame points (N,3); with a height, moved along the camera
        ray onto that plane (docs/spec.md §5). Returns (points, depth) with depth = camera z (mm)."""
        p = np.atleast_2d(np.asarray(xyz, dtype=float))
        if height_mm is None:
            return p @ self.A_vc.T + self.c_vc, p[:, 2].copy()
        pts, s = self.rays_to_belt(p[:, 0], p[:, 1], p[:, 2], height_mm)
        return pts, s * p[:, 2]

    def belt_to_pixels(self, p_belt):
        """Pixels (u, v), each (N,), and camera depth (N,) mm of belt points (N,3): the
        inverse of :meth:`pixels_to_belt` (the camera's own projection, distortion included)."""
        p = np.atleast_2d(np.asarray(p_belt, dtype=float)) @ self.A_cv.T + self.t_cv
        uv = self.camera.project(p)      # a few points (the tracker's re-test): a few µs
        return uv[:, 0], uv[:, 1], p[:, 2]

    def radius_px_to_mm(self, radius_px, depth_mm):
        """Lump radius (mm) from its image radius (px) at camera depth ``depth_mm``."""
        return np.asarray(radius_px, dtype=float) * depth_mm / self.f_mean_px

    # --- belt → robot ------------------------------------------------------------------
    def belt_to_robot(self, p_belt, travel_mm=0.0):
        """Robot-frame points (N,3) of belt points (N,3) after the belt moved ``travel_mm``."""
        p = np.array(np.atleast_2d(p_belt), dtype=float)
        p[:, 0] += travel_mm
        return p @ self.R_cr.T + self.t_cr

    def robot_to_belt(self, p_robot):
        """Belt-frame points (N,3) of robot-frame points (N,3) (inverse of ``belt_to_robot``)."""
        p = np.atleast_2d(np.asarray(p_robot, dtype=float))
        return (p - self.t_cr) @ self.R_cr

    def view_downstream_of_robot(self) -> tuple | None:
        """(x_min, x_max) of the camera's footprint on the belt when its centre lies at belt
        x > 0, past the robot (the belt frame's origin is the plane point under the robot's):
        lumps then reach the robot only as the count falls, but the runtime carries them along
        +X_C, the count growing (docs/spec.md §1, §10.2); None for the usual layout."""
        x_lo, x_hi, _, _ = self.image_belt_extent(0.0)
        return (x_lo, x_hi) if 0.5 * (x_lo + x_hi) > 0.0 else None

    def image_belt_extent(self, height_mm: float = 0.0):
        """(x_min, x_max, y_min, y_max) mm of the image's footprint on the plane at a height
        (of the part of the image inside the lens's valid region)."""
        w, h = self.image_size
        u = np.array([0.0, w - 1.0, w - 1.0, 0.0, 0.5 * (w - 1)])
        v = np.array([0.0, 0.0, h - 1.0, h - 1.0, 0.5 * (h - 1)])
        if self.valid_radius_px is not None:  # the border of the image, pulled into the disc
            t = np.linspace(0.0, 1.0, 65)
            u = np.concatenate([t * (w - 1), t * (w - 1), np.zeros(65), np.full(65, w - 1.0), u])
            v = np.concatenate([np.zeros(65), np.full(65, h - 1.0), t * (h - 1), t * (h - 1), v])
            du, dv = u - self.K[0, 2], v - self.K[1, 2]
            shrink = np.minimum(1.0, 0.999 * self.valid_radius_px / np.maximum(np.hypot(du, dv), 1e-9))
            u, v = self.K[0, 2] + du * shrink, self.K[1, 2] + dv * shrink
        p, _ = self.pixels_to_belt(u, v, height_mm)
        return (float(np.nanmin(p[:, 0])), float(np.nanmax(p[:, 0])),
                float(np.nanmin(p[:, 1])), float(np.nanmax(p[:, 1])))

"""Rigid transforms on SE(3) with pinocchio.

Optimisers use the minimal 6-vector ``xi = [v; w]`` (pinocchio order: linear, then angular,
mm and rad) with ``H = exp6(xi)``; files hold 4×4 homogeneous matrices (mm).
Naming: ``a_to_b`` is the 4×4 ``H_a^b`` with ``P_b = H_a^b · P_a``.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin


def to_matrix(xi) -> np.ndarray:
    """4×4 homogeneous matrix from a 6-vector [v (mm); w (rad)]."""
    return pin.exp6(np.asarray(xi, dtype=float)).homogeneous


def to_vector(H) -> np.ndarray:
    """6-vector [v; w] of a 4×4 homogeneous matrix (inverse of :func:`to_matrix`)."""
    return np.array(pin.log6(as_se3(H)).vector)


def as_se3(H) -> "pin.SE3":
    H = np.asarray(H, dtype=float)
    if H.shape != (4, 4):
        raise ValueError(f"expected a 4x4 matrix, got shape {H.shape}")
    return pin.SE3(H[:3, :3].copy(), H[:3, 3].copy())


def inverse(H) -> np.ndarray:
    return as_se3(H).inverse().homogeneous


def compose(*Hs) -> np.ndarray:
    out = pin.SE3.Identity()
    for H in Hs:
        out = out * as_se3(H)
    return out.homogeneous


def transform_points(H, points) -> np.ndarray:
    """Apply a 4×4 transform to points (N,3) or (3,)."""
    H = np.asarray(H, dtype=float)
    p = np.asarray(points, dtype=float)
    return p @ H[:3, :3].T + H[:3, 3]


def rotation_angle_deg(R) -> float:
    """Angle (deg) of a 3×3 rotation."""
    return float(np.degrees(np.linalg.norm(pin.log3(np.asarray(R, dtype=float)))))


def is_rigid(H, tol: float = 1e-6) -> bool:
    """True if H is a proper rigid transform (orthonormal rotation with det +1, last row 0 0 0 1)."""
    H = np.asarray(H, dtype=float)
    if H.shape != (4, 4) or not np.all(np.isfinite(H)):
        return False
    R = H[:3, :3]
    return (np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol
            and np.allclose(H[3], [0, 0, 0, 1], atol=tol))


def orthonormalize(R) -> np.ndarray:
    """Nearest rotation matrix (SVD), for matrices read from files with rounding."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=float))
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt

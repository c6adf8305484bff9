"""Belt motion and encoder arithmetic (docs/spec.md §1).

A point with belt coordinates ``p`` at encoder reading ``E1`` has belt coordinates
``p + f·Δ(E2, E1)·[1, 0, 0]`` at reading ``E2`` — the paper's ``Trans(X_C, ΔL)``.
"""
from __future__ import annotations

import math

import numpy as np


def encoder_delta(e2, e1, bits: int = 32, signed: bool = False):
    """Signed shortest difference ``e2 − e1`` modulo 2**bits (counts), vectorised.

    Readings are raw counter values; ``signed`` says the counter reports two's complement
    values in [−2**(bits−1), 2**(bits−1)), which gives the same differences. Results lie in
    [−2**(bits−1), 2**(bits−1)). Works on Python ints and numpy arrays (int64 or float).
    """
    if not 1 <= int(bits) <= 62:
        raise ValueError(f"encoder bits must be 1..62, got {bits}")
    modulus = 1 << int(bits)
    half = modulus >> 1
    e2a, e1a = np.asarray(e2), np.asarray(e1)
    if e2a.dtype.kind == "f" or e1a.dtype.kind == "f":
        d = np.mod(e2a.astype(float) - e1a.astype(float) + half, float(modulus)) - half
    else:
        d = np.mod(e2a.astype(np.int64) - e1a.astype(np.int64) + half, modulus) - half
    return d.item() if d.ndim == 0 else d


def belt_travel_mm(e2, e1, scale_mm_per_count: float, bits: int = 32, signed: bool = False):
    """Distance (mm) the belt moved along X_C from reading e1 to reading e2."""
    return scale_mm_per_count * np.asarray(encoder_delta(e2, e1, bits, signed), dtype=float)


def trans_xc(delta_l_mm: float) -> np.ndarray:
    """The paper's ``Trans(X_C, ΔL)``: 4×4 translation by ΔL along the belt x axis."""
    H = np.eye(4)
    H[0, 3] = float(delta_l_mm)
    return H


def carry(points_belt, travel_mm) -> np.ndarray:
    """Belt coordinates (N,3) carried by the belt over ``travel_mm`` (scalar or (N,))."""
    p = np.array(points_belt, dtype=float, copy=True)
    p[..., 0] = p[..., 0] + travel_mm
    return p


def axis_rotation(axis: int, angle_deg: float) -> np.ndarray:
    """3×3 rotation by ``angle_deg`` about axis 0 (x), 1 (y) or 2 (z)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def belt_rotation(yaw_deg: float = 0.0, pitch_deg: float = 0.0, roll_deg: float = 0.0):
    """3×3: the belt's axes in the robot frame (columns x along the travel, y across, z up)
    for a belt turned by ``yaw_deg`` about robot z, running ``pitch_deg`` downhill and tilted
    ``roll_deg`` across its width (the layout's and the virtual cell's convention)."""
    return axis_rotation(2, yaw_deg) @ axis_rotation(1, -pitch_deg) @ axis_rotation(0, roll_deg)


def camera_looking_down(roll_deg: float = 0.0) -> np.ndarray:
    """3×3: a camera's axes in the belt frame when it looks straight down at the belt with
    image u along the travel, turned by ``roll_deg`` about its view axis."""
    R = np.column_stack([[1, 0, 0], [0, -1, 0], [0, 0, -1]]).astype(float)
    return R @ axis_rotation(2, roll_deg) if roll_deg else R


def belt_frame(x_dir, z_dir, point_on_plane) -> np.ndarray:
    """``belt_to_robot`` 4×4 in the docs/spec.md §1 convention from robot-frame data.

    x_dir: direction of belt travel; z_dir: approximate belt normal (made orthogonal to x and
    pointing up, +z of R); point_on_plane: any point of the belt surface (mm). The origin is the
    point of the plane closest to the robot origin.
    """
    x = np.asarray(x_dir, dtype=float)
    x = x / np.linalg.norm(x)
    z = np.asarray(z_dir, dtype=float)
    z = z - (z @ x) * x
    z = z / np.linalg.norm(z)
    if z[2] < 0:
        z = -z
    y = np.cross(z, x)
    H = np.eye(4)
    H[:3, 0], H[:3, 1], H[:3, 2] = x, y, z
    H[:3, 3] = (np.asarray(point_on_plane, dtype=float) @ z) * z
    return H

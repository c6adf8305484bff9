"""The one camera model of sortcal (docs/spec.md §1): pinhole with skew and OpenCV distortion.

Camera frame V: x right, y down, z along the optical axis. Pixels (u, v) with the centre of pixel
(0, 0) at (0, 0), as in ``cv2.projectPoints``. Distortion coefficients in OpenCV's order
``[k1, k2, p1, p2, k3]``, optionally ``+ [k4, k5, k6]`` (rational), ``+ [s1, s2, s3, s4]``
(thin prism) and ``+ [τx, τy]`` (tilted sensor), so 4, 5, 8, 12 or 14 numbers.

Projection of a camera-frame point (x, y, z): x' = x/z, y' = y/z, r² = x'² + y'²,

    radial = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)
    x'' = x' radial + 2 p1 x'y' + p2 (r² + 2x'²) + s1 r² + s2 r⁴
    y'' = y' radial + p1 (r² + 2y'²) + 2 p2 x'y' + s3 r² + s4 r⁴
    (x'', y'') ← tilt(x'', y'')   (14 numbers: OpenCV's tilted-sensor projection, τx, τy in rad)
    u = fx x'' + skew y'' + cx,   v = fy y'' + cy

with ``skew = K[0, 1]``. This is OpenCV's model except that OpenCV's ``projectPoints`` ignores
``K[0, 1]``; here the full K is used everywhere (calibration residual, ``predict``, runtime).

Every function below is written once over plain arithmetic, so it runs on numpy arrays (float or
complex, for complex-step derivatives) and on casadi symbols alike — like the Delta model in
:mod:`kinematics.delta`. The few places that need more than arithmetic (the stopping test of
the undistortion, NaN guards) pick their operations from the argument type; casadi is imported
only when a casadi argument is given, so this module needs numpy only.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from kinematics import undistort_native
from kinematics.frozen import readonly

log = logging.getLogger(__name__)

# the docs/spec.md §7 reference camera: 16 mm lens, 4.8 µm pixels, 2592×2048 sensor
DEFAULT_IMAGE_SIZE = (2592, 2048)
DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tau_x", "tau_y")
DIST_SIZES = (4, 5, 8, 12, 14)
N_DIST_MAX = 14             # the longest vector: rational + thin prism + tilted sensor
K_ENTRIES = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2), "skew": (0, 1)}
PARAM_NAMES = tuple(K_ENTRIES) + DIST_NAMES
UNDISTORT_TOL = 1e-13       # Newton step (normalised units) at which the inversion stops (≈ 3e-10 px)
UNDISTORT_MAX_ITER = 50     # Newton needs 3–6; casadi's fixed point runs all of them


def dist_size_problem(n: int) -> str | None:
    """Why ``n`` distortion numbers cannot be used (None when they can): the one length rule of
    the camera block, shared by :class:`Camera` and the file readers."""
    if n in DIST_SIZES:
        return None
    return (f"expected 4, 5, 8, 12 or 14 numbers in OpenCV's order [k1, k2, p1, p2, k3, k4, k5, k6, "
            f"s1, s2, s3, s4, tau_x, tau_y] (k1k2, +k3, rational, + thin prism, + tilted sensor), "
            f"got {n}")


def padded_dist(dist, n: int = N_DIST_MAX) -> list:
    """The coefficients with zeros appended up to ``n`` (the same lens: missing terms are 0)."""
    return [dist[i] for i in range(len(dist))] + [0.0] * (n - len(dist))


def is_symbolic(x) -> bool:
    """True for casadi symbols/matrices (or a list/tuple holding one), False for numbers/numpy."""
    if isinstance(x, (list, tuple)):
        return any(is_symbolic(v) for v in x)
    return type(x).__module__.split(".")[0] == "casadi"


def _coefficients(dist):
    """(k1..k6, p1, p2, s1..s4, τx, τy) from 4, 5, 8, 12 or 14 numbers (missing ones are 0)."""
    return _Coefficients(*padded_dist(dist))


@dataclass(frozen=True)
class _Coefficients:
    k1: object
    k2: object
    p1: object
    p2: object
    k3: object = 0.0
    k4: object = 0.0
    k5: object = 0.0
    k6: object = 0.0
    s1: object = 0.0
    s2: object = 0.0
    s3: object = 0.0
    s4: object = 0.0
    tau_x: object = 0.0
    tau_y: object = 0.0

    @cached_property
    def rational(self) -> bool:
        return not _all_zero(self.k4, self.k5, self.k6)

    @cached_property
    def tilted(self) -> bool:
        return not _all_zero(self.tau_x, self.tau_y)

    @cached_property
    def compiled(self) -> bool:
        """True when :mod:`kinematics.undistort_native` can invert this lens of plain numbers:
        no thin prism, no tilt."""
        return not self.tilted and _all_zero(self.s1, self.s2, self.s3, self.s4)

    @cached_property
    def tilt_rotation(self):
        """R of the tilted sensor (:func:`_tilt_rotation`), computed once per lens."""
        return _tilt_rotation(self)

    @cached_property
    def distorted(self) -> bool:
        """False for a pinhole (every coefficient a plain zero); a symbol is never known to be
        zero."""
        return not _all_zero(*(getattr(self, f) for f in self.__dataclass_fields__))

    @cached_property
    def symbolic(self) -> bool:
        return is_symbolic([getattr(self, f) for f in self.__dataclass_fields__])

    def kernel_block(self, K_rows=None, valid_radius_px=None):
        """This lens's parameter block for :mod:`kinematics.undistort_native` (``K_rows``, the
        first two rows of K, and the valid radius for pixels)."""
        return undistort_native.LensBlock(
            [self.k1, self.k2, self.p1, self.p2, self.k3, self.k4, self.k5, self.k6],
            self.rational, self.distorted, NEWTON_HALVINGS, NEWTON_RESIDUAL, K_rows,
            valid_radius_px)

    @cached_property
    def normalized_block(self):
        """:meth:`kernel_block` for distorted normalised points (built once per lens)."""
        return self.kernel_block()


def _all_zero(*values) -> bool:
    """True when every value is a plain zero number (a symbol is never known to be zero)."""
    return all(isinstance(v, (int, float, np.floating, np.integer)) and v == 0 for v in values)


def _tilt_rotation(c: _Coefficients):
    """R = R_y(τy) · R_x(τx) of OpenCV's tilted-sensor model (computeTiltProjectionMatrix)."""
    if is_symbolic([c.tau_x, c.tau_y]):
        import casadi
        cos, sin = casadi.cos, casadi.sin
    else:
        cos, sin = np.cos, np.sin
    cx, sx, cy, sy = cos(c.tau_x), sin(c.tau_x), cos(c.tau_y), sin(c.tau_y)
    return [[cy, sy * sx, -sy * cx], [0.0, cx, sx], [sy, -cy * sx, cy * cx]]


def _tilt(x, y, c: _Coefficients):
    """The distorted point seen on the tilted sensor: P_z · R · (x, y, 1), then divided by its
    third component (P_z = [[R22, 0, −R02], [0, R22, −R12], [0, 0, 1]])."""
    R = c.tilt_rotation
    w = [R[i][0] * x + R[i][1] * y + R[i][2] for i in range(3)]
    return (R[2][2] * w[0] - R[0][2] * w[2]) / w[2], (R[2][2] * w[1] - R[1][2] * w[2]) / w[2]


def _untilt(x, y, c: _Coefficients):
    """The inverse of :func:`_tilt`: Rᵀ · P_z⁻¹ · (x, y, 1), divided by its third component."""
    R = c.tilt_rotation
    q = [(x + R[0][2]) / R[2][2], (y + R[1][2]) / R[2][2], 1.0]
    w = [R[0][i] * q[0] + R[1][i] * q[1] + R[2][i] * q[2] for i in range(3)]
    return w[0] / w[2], w[1] / w[2]


def _radial_and_shift(x, y, c: _Coefficients):
    """radial factor and the additive (tangential + thin prism) shift at normalised (x, y)."""
    r2 = x * x + y * y
    radial = 1 + r2 * (c.k1 + r2 * (c.k2 + r2 * c.k3))
    if c.rational:
        radial = radial / (1 + r2 * (c.k4 + r2 * (c.k5 + r2 * c.k6)))
    dx = 2 * c.p1 * x * y + c.p2 * (r2 + 2 * x * x) + r2 * (c.s1 + r2 * c.s2)
    dy = c.p1 * (r2 + 2 * y * y) + 2 * c.p2 * x * y + r2 * (c.s3 + r2 * c.s4)
    return radial, dx, dy


def distort(x, y, dist):
    """Distorted normalised coordinates (x'', y'') of undistorted (x', y') (tilt included)."""
    return _distorted(x, y, _coefficients(dist))


def _distorted(x, y, c: _Coefficients):
    """:func:`distort` with the coefficients already gathered."""
    radial, dx, dy = _radial_and_shift(x, y, c)
    xd, yd = x * radial + dx, y * radial + dy
    return _tilt(xd, yd, c) if c.tilted else (xd, yd)


def undistort(xd, yd, dist, tol: float = UNDISTORT_TOL, max_iter: int = UNDISTORT_MAX_ITER):
    """Undistorted normalised (x', y') of distorted (x'', y'').

    numpy: Newton's method on the distortion (:func:`_undistort_newton`), which converges
    wherever the lens is monotone; a point it cannot invert (no preimage on the monotone branch,
    not converged, NaN in) comes back NaN, never as a wrong ray. casadi: OpenCV's fixed-point
    iteration, ``max_iter`` iterations unrolled.
    """
    return _undistorted(xd, yd, _coefficients(dist), tol, max_iter)


def _undistorted(xd, yd, c: _Coefficients, tol: float, max_iter: int):
    """:func:`undistort` with the coefficients already gathered."""
    if c.tilted:                     # the sensor's tilt is undone exactly first, as in OpenCV
        xd, yd = _untilt(xd, yd, c)
    if not (is_symbolic(xd) or is_symbolic(yd) or c.symbolic):
        return _undistort_newton(np.asarray(xd, dtype=float), np.asarray(yd, dtype=float), c,
                                 tol, max_iter)
    x, y = xd, yd
    for _ in range(max_iter):
        radial, dx, dy = _radial_and_shift(x, y, c)
        x, y = (xd - dx) / radial, (yd - dy) / radial
    return x, y


def _distortion_and_jacobian(x, y, c: _Coefficients):
    """The untilted distortion (x'', y'') at (x, y) and its Jacobian (j11, j12, j21, j22)."""
    s = x * x + y * y
    num = 1 + s * (c.k1 + s * (c.k2 + s * c.k3))
    dnum = c.k1 + s * (2 * c.k2 + 3 * c.k3 * s)          # d num / d s
    if c.rational:
        den = 1 + s * (c.k4 + s * (c.k5 + s * c.k6))
        dden = c.k4 + s * (2 * c.k5 + 3 * c.k6 * s)
        radial, drad = num / den, (dnum * den - num * dden) / (den * den)
    else:
        radial, drad = num, dnum
    p1x, p1y, p2x, p2y = 2 * c.p1 * x, 2 * c.p1 * y, 2 * c.p2 * x, 2 * c.p2 * y
    fx = x * (radial + p1y + p2x) + c.p2 * s
    fy = y * (radial + p1y + p2x) + c.p1 * s
    gx, gy = 2 * x * drad, 2 * y * drad                    # d radial / dx, dy
    cross = p1x + p2y + x * gy                             # x·gy = y·gx
    j11, j12 = radial + x * gx + p1y + 3 * p2x, cross
    j21, j22 = cross, radial + y * gy + 3 * p1y + p2x
    if not _all_zero(c.s1, c.s2, c.s3, c.s4):              # thin prism
        qx, qy = c.s1 + 2 * c.s2 * s, c.s3 + 2 * c.s4 * s   # d(prism)/d s
        fx, fy = fx + s * (c.s1 + s * c.s2), fy + s * (c.s3 + s * c.s4)
        j11, j12 = j11 + 2 * x * qx, j12 + 2 * y * qx
        j21, j22 = j21 + 2 * x * qy, j22 + 2 * y * qy
    return fx, fy, (j11, j12, j21, j22)


NEWTON_HALVINGS = 12          # step halvings when a Newton step would raise the residual
NEWTON_RESIDUAL = 1e-9        # normalised residual above which a point counts as not inverted


def _undistort_newton(xd, yd, c: _Coefficients, tol: float, max_iter: int):
    """Damped Newton on F(x, y) = (x'', y''), started at (x'', y''), compiled where it can be
    (:mod:`kinematics.undistort_native`: the same steps point by point); points it leaves
    uninverted start again from the radial part's inverse (:func:`_radial_start`: a start beyond
    a rational pole never comes back). Points still uninverted are NaN."""
    shape = xd.shape
    if yd.shape != shape:
        shape = np.broadcast_shapes(xd.shape, yd.shape)
        xd, yd = np.broadcast_to(xd, shape), np.broadcast_to(yd, shape)
    xd, yd = xd.reshape(-1), yd.reshape(-1)
    kernel = undistort_native.load() if c.compiled and xd.size else None
    if kernel is not None:
        x, y, bad, _, _ = kernel(xd, yd, c.normalized_block, tol, max_iter)
    else:
        x, y, bad = _newton(xd, yd, xd.copy(), yd.copy(), c, tol, max_iter)
        bad = bad if bad.any() else None
    if bad is not None:
        x, y = _restart(xd, yd, x, y, bad, c, tol, max_iter)
    return x.reshape(shape)[()], y.reshape(shape)[()]


def _restart(xd, yd, x, y, bad, c: _Coefficients, tol: float, max_iter: int):
    """(x, y) with the points marked ``bad`` inverted again by Newton from the radial part's
    inverse (:func:`_radial_start`); NaN where that fails too."""
    x0, y0 = _radial_start(xd[bad], yd[bad], c)
    xb, yb, still = _newton(xd[bad], yd[bad], x0, y0, c, tol, max_iter)
    x, y = np.array(x), np.array(y)
    x[bad], y[bad] = np.where(still, np.nan, xb), np.where(still, np.nan, yb)
    return x, y


def _newton(xd, yd, x, y, c: _Coefficients, tol: float, max_iter: int):
    """(x, y, not inverted): Newton steps from (x, y), a step that would raise the residual
    halved; not inverted = a residual above :data:`NEWTON_RESIDUAL`, or a root off the monotone
    branch: a Jacobian whose determinant is not positive, a root on the far side of the axis,
    or one where |x''| falls outward."""
    fx, fy, J = _distortion_and_jacobian(x, y, c)
    ex, ey = fx - xd, fy - yd
    e2 = ex * ex + ey * ey
    with np.errstate(all="ignore"):
        for _ in range(max_iter):
            j11, j12, j21, j22 = J
            det = j11 * j22 - j12 * j21
            sx, sy = (j22 * ex - j12 * ey) / det, (j11 * ey - j21 * ex) / det
            if not np.any(np.abs(sx) + np.abs(sy) > tol):       # NaN rows do not hold it up
                break
            t = 1.0
            for _ in range(NEWTON_HALVINGS):
                xn, yn = x - t * sx, y - t * sy
                fx, fy, Jn = _distortion_and_jacobian(xn, yn, c)
                exn, eyn = fx - xd, fy - yd
                e2n = exn * exn + eyn * eyn
                worse = ~(e2n <= e2) & (e2 == e2)
                if not np.any(worse):
                    break
                t = np.where(worse, 0.5 * t, t)
            x, y, J, ex, ey, e2 = xn, yn, Jn, exn, eyn, e2n
        j11, j12, j21, j22 = J
        bad = (~(e2 <= NEWTON_RESIDUAL ** 2) | ~(j11 * j22 - j12 * j21 > 0)
               | ~(x * xd + y * yd >= 0)                                  # flipped through the axis
               | ~((j11 * x + j12 * y) * xd + (j21 * x + j22 * y) * yd >= 0))   # |x''| falling
    return x, y, bad


def _radial_start(xd, yd, c: _Coefficients, n: int = 4097):
    """(x, y) on the ray of (x'', y'') at the radius where r·radial(r) first reaches |(x'', y'')|
    (tabulated up to 4 × the largest |(x'', y'')|, along its increasing part); NaN beyond."""
    rd = np.hypot(xd, yd)
    r = np.linspace(0.0, 4.0 * float(np.nanmax(rd, initial=0.0)), n)
    with np.errstate(all="ignore"):
        table = r * _radial_and_shift(r, np.zeros(n), _Coefficients(
            c.k1, c.k2, 0.0, 0.0, c.k3, c.k4, c.k5, c.k6))[0]
        rising = np.diff(table) > 0
        m = n if rising.all() else int(np.argmin(rising)) + 1
        rr = np.interp(rd, table[:m], r[:m], right=np.nan)
        scale = np.where(rd > 0, rr / rd, 1.0)
    return xd * scale, yd * scale


def project_generic(p, K, dist, ops=None):
    """(u, v) of camera-frame point components ``p = (x, y, z)``; numpy, complex or casadi.

    ``K`` is indexable as ``K[row][col]`` (a 3×3 array, or the first two rows as lists);
    ``K[0][1]`` is the skew. ``ops`` is accepted for symmetry with :mod:`kinematics.delta` and
    not needed (projection is plain arithmetic).
    """
    return _project(p, K, _coefficients(dist))


def _project(p, K, c: _Coefficients):
    """:func:`project_generic` with the coefficients already gathered."""
    xd, yd = _distorted(p[0] / p[2], p[1] / p[2], c)
    return K[0][0] * xd + K[0][1] * yd + K[0][2], K[1][1] * yd + K[1][2]


SCALAR_PROJECT_MAX = 12     # up to this many points, Camera.project runs on Python floats


def pixels_to_normalized(u, v, K, dist, tol: float = UNDISTORT_TOL,
                         max_iter: int = UNDISTORT_MAX_ITER):
    """Undistorted normalised coordinates (x', y') of pixels (u, v): the inverse of the
    projection up to depth (K with skew inverted exactly, then :func:`undistort`)."""
    return _pixels_to_normalized(u, v, K, _coefficients(dist), tol, max_iter)


def _pixels_to_normalized(u, v, K, c: _Coefficients, tol: float, max_iter: int):
    """:func:`pixels_to_normalized` with the coefficients already gathered (the operations of
    ``undistort_kernel.c``'s pixel input, in the same order)."""
    yd = (v - K[1][2]) / K[1][1]
    xd = (u - K[0][2] - K[0][1] * yd) / K[0][0]
    if not c.distorted:
        return xd, yd
    return _undistorted(xd, yd, c, tol, max_iter)


LENS_SCALE_RANGE = (0.1, 10.0)   # local scale of the distortion (its Jacobian's singular values)
REGION_RAYS = 180                # directions from the principal point searched for a fold
REGION_SAMPLES = 600             # samples per direction (400 within twice the corner radius)


def monotone_radius_px(K, dist, image_size) -> float | None:
    """Distance (px) from the principal point to the nearest pixel where the lens stops inverting
    monotonically; None when it inverts over the whole image.

    Along each of :data:`REGION_RAYS` rays from the optical axis (undistorted plane), the lens
    inverts monotonically while the distorted point moves outward (d|x''|/dr > 0), the Jacobian's
    determinant is positive and its singular values stay within :data:`LENS_SCALE_RANGE` (a
    fold's approach, or a scale no lens has, ends it). The region is the disc around the
    principal point up to the nearest such end whose pixel is within reach of the image.
    """
    K = np.asarray(K, dtype=float)
    c = _coefficients(np.asarray(dist, dtype=float))
    w, h = image_size
    corners = np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])
    reach = float(np.max(np.hypot(corners[:, 0] - K[0, 2], corners[:, 1] - K[1, 2])))
    r_c = reach / min(K[0, 0], K[1, 1])                   # the corner's pinhole radius
    r = np.concatenate([np.linspace(0.0, 2 * r_c, 400, endpoint=False),
                        np.linspace(2 * r_c, 10 * r_c, REGION_SAMPLES - 400)])[1:]
    theta = np.linspace(0.0, 2 * np.pi, REGION_RAYS, endpoint=False)[:, None]
    ct, st = np.cos(theta), np.sin(theta)
    with np.errstate(all="ignore"):
        fx, fy, (j11, j12, j21, j22) = _distortion_and_jacobian(r * ct, r * st, c)
        outward = fx * (j11 * ct + j12 * st) + fy * (j21 * ct + j22 * st)
        det = j11 * j22 - j12 * j21
        frob = j11 ** 2 + j12 ** 2 + j21 ** 2 + j22 ** 2       # σ1² + σ2²
        gap = np.sqrt(np.maximum(frob ** 2 - 4 * det ** 2, 0.0))
        s_lo, s_hi = np.sqrt(0.5 * (frob - gap)), np.sqrt(0.5 * (frob + gap))
        ok = (outward > 0) & (det > 0) & (s_lo >= LENS_SCALE_RANGE[0]) & (s_hi <= LENS_SCALE_RANGE[1])
        if c.tilted:
            fx, fy = _tilt(fx, fy, c)
        dist_px = np.hypot(K[0, 0] * fx + K[0, 1] * fy, K[1, 1] * fy)
    ok &= np.isfinite(dist_px)
    inside = np.cumprod(~(dist_px > reach), axis=1, dtype=bool)   # until the ray leaves the image
    bad = ~ok & inside
    if not np.any(bad):
        return None
    first = np.argmax(bad, axis=1)
    last_good = np.where(first > 0, dist_px[np.arange(len(first)), np.maximum(first - 1, 0)], 0.0)
    return float(np.min(np.where(bad.any(axis=1), last_good, np.inf)))


def rays_to_plane(A, centre, rays, height_mm):
    """Points (N,3) where rays meet the plane z = height, and the ray parameter s (N,).

    ``A`` (3,3) turns camera-frame ray directions ``rays`` (N,3) into the target frame, whose
    origin the camera centre is at ``centre`` (3,). ``height_mm`` scalar or (N,). numpy only:
    a ray parallel to the plane, pointing away from it, or NaN gives a NaN row and s.
    """
    d = np.atleast_2d(np.asarray(rays, dtype=float)) @ np.asarray(A, dtype=float).T
    centre = np.asarray(centre, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (np.asarray(height_mm, dtype=float) - centre[2]) / d[:, 2]
    s = np.where(s > 0, s, np.nan)        # NaN compares False
    return centre + s[:, None] * d, s


def rays_to_height(camera_to_belt, rays_cam, height_mm) -> np.ndarray:
    """Belt points (N,3) where camera rays (N,3) meet the plane z_C = height (NaN if none)."""
    H = np.asarray(camera_to_belt, dtype=float)
    return rays_to_plane(H[:3, :3], H[:3, 3], rays_cam, height_mm)[0]


@dataclass(frozen=True)
class Camera:
    """Intrinsics: K (3,3) px (K[0,1] = skew), dist (5, 8, 12 or 14) OpenCV order, image_size (w, h).

    Eight numbers are the rational model (k1..k3, p1, p2, k4..k6), twelve add the thin prism
    (s1..s4), fourteen the tilted sensor (τx, τy, rad), as ``cv2.calibrateCamera`` returns them
    with CALIB_RATIONAL_MODEL / CALIB_THIN_PRISM_MODEL / CALIB_TILTED_MODEL.

    Four distortion numbers are read as ``[k1, k2, p1, p2]`` and stored with k3 = 0.
    ``covariance`` (optional): ``{"names": [...], "matrix": n×n}`` over :data:`PARAM_NAMES`
    entries, the intrinsics' uncertainty (``sortcal intrinsics`` writes it).
    ``valid_radius_px`` (optional): the lens is used only within this distance of the principal
    point (docs/spec.md §13): :meth:`normalized_rays` gives NaN beyond it. None: the whole image.

    Immutable: K, dist and the covariance matrix are read-only copies (:mod:`kinematics.frozen`),
    so the lens data gathered once per camera cannot go stale; a changed lens is a new camera
    (:meth:`moved`, :meth:`scaled`).
    """

    K: np.ndarray
    dist: np.ndarray = (0.0, 0.0, 0.0, 0.0, 0.0)
    image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE
    covariance: dict | None = field(default=None, compare=False)
    valid_radius_px: float | None = field(default=None, compare=False)

    def __post_init__(self):
        K = np.asarray(self.K, dtype=float)
        dist = np.asarray(self.dist, dtype=float).ravel()
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError("K must be a finite 3x3 matrix with positive focal lengths")
        problem = dist_size_problem(dist.size)
        if problem:
            raise ValueError(f"dist: {problem}")
        if not np.all(np.isfinite(dist)):
            raise ValueError("dist must hold finite numbers")
        if dist.size == 4:
            dist = np.append(dist, 0.0)
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0:
            raise ValueError("image_size must be two positive integers [width, height]")
        # read-only copies: the lens data gathered below must never go stale (kinematics.frozen)
        object.__setattr__(self, "K", readonly(K))
        object.__setattr__(self, "dist", readonly(dist))
        object.__setattr__(self, "image_size", (w, h))
        if self.covariance is not None:
            object.__setattr__(self, "covariance", check_covariance(self.covariance))
        if self.valid_radius_px is not None:
            radius = float(self.valid_radius_px)
            if not radius > 0 or not np.isfinite(radius):
                raise ValueError("valid_radius_px must be a positive number of pixels")
            object.__setattr__(self, "valid_radius_px", radius)
        # the lens as Python floats for :meth:`project` and :meth:`normalized` (gathered once)
        object.__setattr__(self, "_lens", _coefficients(dist.tolist()))
        object.__setattr__(self, "_K_rows", K[:2].tolist())

    @cached_property
    def _pixel_block(self):
        """The lens kernel's parameter block for pixels of this camera (None for a lens with
        thin prism or tilt: the numpy path), built on first use and kept."""
        return self._lens.kernel_block(self._K_rows, self.valid_radius_px) if self._lens.compiled else None

    # --- files --------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: dict) -> "Camera":
        """From a ``camera`` block (K, dist, image_size; other keys ignored)."""
        return cls(d["K"], d.get("dist", [0, 0, 0, 0, 0]), tuple(d.get("image_size", DEFAULT_IMAGE_SIZE)),
                   d.get("covariance"), d.get("valid_radius_px"))

    from_block = from_dict

    def to_dict(self, **extra) -> dict:
        """The ``camera`` block; ``extra`` keys (e.g. uncertainties) are added."""
        block = {"K": self.K.tolist(), "dist": self.dist.tolist(), "image_size": list(self.image_size)}
        if self.covariance is not None:
            block["covariance"] = {"names": list(self.covariance["names"]),
                                   "matrix": np.asarray(self.covariance["matrix"]).tolist()}
        if self.valid_radius_px is not None:
            block["valid_radius_px"] = self.valid_radius_px
        block.update(extra)
        return block

    to_block = to_dict

    # --- properties ---------------------------------------------------------------------
    @property
    def width(self) -> int:
        return self.image_size[0]

    @property
    def height(self) -> int:
        return self.image_size[1]

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    # --- the model ----------------------------------------------------------------------
    def project(self, points_cam) -> np.ndarray:
        """Pixels (N,2) of camera-frame points (N,3) mm.

        Up to :data:`SCALAR_PROJECT_MAX` real points (the sorter's re-test of a few lumps) go
        point by point through the same formula (:func:`_project`) on Python floats, which
        costs a few µs where numpy's per-call overhead costs tens; the figures are the same
        (IEEE arithmetic, operation for operation). A point on the camera's plane (z = 0) or a
        pole of the rational model sends the call to the array path (inf/NaN, as always).
        """
        p = np.atleast_2d(np.asarray(points_cam))
        if len(p) <= SCALAR_PROJECT_MAX and p.dtype == np.float64 and p.ndim == 2:
            try:
                return np.array([_project(q, self._K_rows, self._lens) for q in p.tolist()],
                                dtype=float).reshape(len(p), 2)
            except ZeroDivisionError:
                pass
        u, v = _project(p.T, self.K, self._lens)
        return np.stack([u, v], axis=-1)

    def normalized_rays(self, pixels, tol: float = UNDISTORT_TOL,
                        max_iter: int = UNDISTORT_MAX_ITER) -> np.ndarray:
        """Undistorted normalised coordinates (N,2) (x/z, y/z) of pixels (N,2); NaN rows for
        pixels outside the lens's valid region (:meth:`in_lens_region`) or not invertible."""
        uv = np.atleast_2d(np.asarray(pixels, dtype=float))
        return np.stack(self.normalized(uv[:, 0], uv[:, 1], tol, max_iter), axis=-1)

    def normalized(self, u, v, tol: float = UNDISTORT_TOL, max_iter: int = UNDISTORT_MAX_ITER):
        """Undistorted normalised coordinates (x, y) of pixels u, v: :func:`pixels_to_normalized`
        of this camera, NaN beyond the lens's valid region (:meth:`within_valid_radius`).

        Columns (N,) of a lens without thin prism or tilt go through the compiled kernel in one
        call (:mod:`kinematics.undistort_native`: K's inverse, the valid radius and Newton, the
        same operations as the numpy path, so the same numbers; the lens's parameters gathered
        once per camera); other shapes and lenses, and no compiler, the numpy path.
        """
        u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
        kernel = (undistort_native.load() if self._pixel_block is not None and u.ndim == 1
                  and u.shape == v.shape and u.size else None)
        if kernel is not None:
            x, y, bad, xd, yd = kernel(u, v, self._pixel_block, tol, max_iter)
            return (x, y) if bad is None else _restart(xd, yd, x, y, bad, self._lens, tol, max_iter)
        x, y = _pixels_to_normalized(u, v, self.K, self._lens, tol, max_iter)
        if self.valid_radius_px is not None:
            out = ~self.within_valid_radius(u, v)
            if np.any(out):
                x, y = np.where(out, np.nan, x), np.where(out, np.nan, y)
        return x, y

    def within_valid_radius(self, u, v) -> np.ndarray:
        """True for pixels u, v (arrays of one shape) within ``valid_radius_px`` of the
        principal point, all True without one; NaN is not within."""
        if self.valid_radius_px is None:
            return np.ones(np.shape(u), dtype=bool)
        with np.errstate(invalid="ignore"):
            return np.hypot(u - self.K[0, 2], v - self.K[1, 2]) <= self.valid_radius_px

    def in_lens_region(self, pixels) -> np.ndarray:
        """True for pixels (N,2) within ``valid_radius_px`` of the principal point (all without
        one): :meth:`within_valid_radius`."""
        uv = np.atleast_2d(np.asarray(pixels, dtype=float))
        return self.within_valid_radius(uv[:, 0], uv[:, 1])

    def in_valid_region(self, pixels, margin_px: float = 0.0) -> np.ndarray:
        """True for pixels inside the image and the lens's valid region."""
        return self.in_image(pixels, margin_px) & self.in_lens_region(pixels)

    def in_image(self, pixels, margin_px: float = 0.0) -> np.ndarray:
        uv = np.atleast_2d(np.asarray(pixels, dtype=float))
        w, h = self.image_size
        with np.errstate(invalid="ignore"):
            return ((uv[:, 0] >= margin_px) & (uv[:, 0] <= w - 1 - margin_px)
                    & (uv[:, 1] >= margin_px) & (uv[:, 1] <= h - 1 - margin_px))

    def scaled(self, factor: float) -> "Camera":
        """The same lens on a sensor binned by ``factor`` (e.g. 0.5 → half-size images).

        Pixel-centre convention kept: a pixel centre at u in the full image is at
        (u + 0.5)·factor − 0.5 in the scaled image.
        """
        K = self.K.copy()
        K[0, :2] *= factor
        K[1, 1] *= factor
        K[0, 2] = (K[0, 2] + 0.5) * factor - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * factor - 0.5
        radius = None if self.valid_radius_px is None else self.valid_radius_px * factor
        return Camera(K, self.dist.copy(), (round(self.width * factor), round(self.height * factor)),
                      valid_radius_px=radius)

    def moved(self, names, delta) -> "Camera":
        """The camera with named parameters (:data:`PARAM_NAMES`) changed by ``delta``."""
        K, dist = self.K.copy(), self.dist.copy()
        for name, d in zip(names, delta, strict=True):
            if name in K_ENTRIES:
                K[K_ENTRIES[name]] += d
            else:
                i = DIST_NAMES.index(name)
                if i >= dist.size:
                    dist = np.append(dist, np.zeros(min(s for s in DIST_SIZES if s > i) - dist.size))
                dist[i] += d
        return Camera(K, dist, self.image_size, self.covariance, self.valid_radius_px)


def check_covariance(cov) -> dict:
    """``{"names", "matrix"}`` validated: known distinct names, a symmetric PSD n×n matrix."""
    if not isinstance(cov, dict) or "names" not in cov or "matrix" not in cov:
        raise ValueError("covariance must be an object with 'names' and 'matrix'")
    names = list(cov["names"])
    if len(set(names)) != len(names) or any(n not in PARAM_NAMES for n in names):
        raise ValueError(f"covariance names must be distinct entries of {', '.join(PARAM_NAMES)}")
    M = np.asarray(cov["matrix"], dtype=float)
    n = len(names)
    if M.shape != (n, n) or not np.all(np.isfinite(M)):
        raise ValueError(f"covariance matrix must be a finite {n}x{n} matrix")
    if not np.allclose(M, M.T, rtol=1e-6, atol=1e-12 * max(1.0, np.abs(M).max())):
        raise ValueError("covariance matrix must be symmetric")
    if n and np.linalg.eigvalsh(0.5 * (M + M.T)).min() < -1e-9 * max(1e-300, np.abs(M).max()):
        raise ValueError("covariance matrix must be positive semi-definite")
    return {"names": names, "matrix": readonly(0.5 * (M + M.T))}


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

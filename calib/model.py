"""The joint problem's measurement model, written once in casadi; exact Jacobians from it.

One residual function per observation kind (the "cost" classes):

- :func:`touch_residual`: TCP from the joint readings through the calibrated Delta minus the
  target carried by the belt, in the robot frame (mm);
- :func:`pixel_residual`: reprojection error through K and distortion (px);
- :func:`camera_xyz_residual`: 3-D error in the camera frame (mm); whitening (depth worse than
  lateral) is applied by the caller.

Every function takes ``(base, g, t, data)``: ``base`` the current estimate (constants of this
linearisation), ``g`` the global perturbation (:mod:`calib.params` layout), ``t`` the target's
belt (x, y) at its reference reading, ``data`` one observation. Rotations are perturbed as
``R·(I + [w]×)``: exact at ``g = 0``, where the solver always evaluates, and the solver folds
each step into ``base`` with the exact exponential.

Functions are built once per process, mapped over observations, and JIT-compiled with the
system C compiler when one is available (NOTES-api); otherwise casadi's virtual machine runs.
"""
from __future__ import annotations

import logging
import functools
import os
import shutil
import tempfile
from types import SimpleNamespace

import casadi as ca
import numpy as np

from kinematics.camera import N_DIST_MAX, project_generic
from kinematics.delta import tcp_from_joints_generic
from calib.native import build_shared, jit_disabled
from calib.params import (BASE, BELT_OFFSET, BELT_ROTATION, CAMERA_ROTATION,
                          CAMERA_TRANSLATION, DELTA_GROUP, DELTA_GROUPS, DELTA_SPAN, ENCODER_SCALE,
                          N_BASE, N_GLOBAL)

log = logging.getLogger(__name__)

CASADI_OPS = SimpleNamespace(cos=ca.cos, sin=ca.sin, sqrt=ca.sqrt, atan2=ca.atan2,
                             arccos=ca.acos, sign=ca.sign)

# base layout (calib.params.BASE): R_b (9, column-major), d, R_c (9), t_c (3), f, delta (18),
# K (fx, fy, cx, cy, skew), dist (12: OpenCV's order, a shorter camera vector padded with zeros)
DATA_SIZE = {"touch": 5, "pixel": 4, "camera_xyz": 5}   # see the functions below


def _skew_apply(R, w):
    """R · (I + [w]×) for a 3×3 casadi matrix R and 3-vector w."""
    W = ca.vertcat(ca.horzcat(0, -w[2], w[1]), ca.horzcat(w[2], 0, -w[0]),
                   ca.horzcat(-w[1], w[0], 0))
    return R @ (ca.SX.eye(3) + W)


def _unpack(base, g):
    """The estimate ``base`` moved by the perturbation ``g`` (calib.params layouts)."""
    B = BASE
    R_b = _skew_apply(ca.reshape(base[B["R_b"]], 3, 3), g[BELT_ROTATION])
    d = base[B["d"].start] + g[BELT_OFFSET]
    R_c = _skew_apply(ca.reshape(base[B["R_c"]], 3, 3), g[CAMERA_ROTATION])
    t_c = base[B["t_c"]] + g[CAMERA_TRANSLATION]
    f = base[B["f"].start] * (1 + g[ENCODER_SCALE])
    dv = base[B["delta"]] + g[DELTA_SPAN]
    return SimpleNamespace(R_b=R_b, d=d, R_c=R_c, t_c=t_c, f=f, delta=dv, K=base[B["K"]],
                           dist=base[B["dist"]])


def delta_legs(dv):
    """(rho, La, Lb, phi, dtheta) and tool from the 18 Delta entries (per-leg groups)."""
    groups = [DELTA_GROUP[g] for g in DELTA_GROUPS]
    legs = tuple([dv[s.start + i] for i in range(3)] for s in groups[:5])
    return legs, [dv[groups[5].start + i] for i in range(3)]


def _belt_point(p, t, travel_counts, height):
    return ca.vertcat(t[0] + p.f * travel_counts, t[1], height)


def touch_residual(base, g, t, data):
    """data = [θ1, θ2, θ3 (rad), counts since the target's reference, height (mm)]."""
    p = _unpack(base, g)
    legs, tool = delta_legs(p.delta)
    x, y, z = tcp_from_joints_generic([data[0], data[1], data[2]], legs, tool, CASADI_OPS)
    belt = _belt_point(p, t, data[3], data[4])
    target_robot = p.R_b @ belt + p.d * p.R_b[:, 2]
    return ca.vertcat(x, y, z) - target_robot


def _belt_to_camera(p, belt):
    return p.R_c.T @ (belt - p.t_c)


def pixel_residual(base, g, t, data):
    """data = [u, v (px), counts since the target's reference, height (mm)]."""
    p = _unpack(base, g)
    pc = _belt_to_camera(p, _belt_point(p, t, data[2], data[3]))
    K = [[p.K[0], p.K[4], p.K[2]], [0, p.K[1], p.K[3]]]
    u, v = project_generic([pc[0], pc[1], pc[2]], K, [p.dist[i] for i in range(N_DIST_MAX)],
                           CASADI_OPS)
    return ca.vertcat(u - data[0], v - data[1])


def camera_xyz_residual(base, g, t, data):
    """data = [x, y, z (mm, camera frame), counts since the target's reference, height]."""
    p = _unpack(base, g)
    pc = _belt_to_camera(p, _belt_point(p, t, data[3], data[4]))
    return pc - data[0:3]


RESIDUALS = {"touch": touch_residual, "pixel": pixel_residual, "camera_xyz": camera_xyz_residual}


CHUNK = 2048   # observations per call of a compiled map; the last chunk is padded


class CompiledMap:
    """A casadi-generated C function called through ctypes on numpy memory (no copies).

    casadi's Python call converts every output through Python lists, which costs more than
    the evaluation itself; calling the generated C entry point with pointers into numpy
    arrays avoids that (NOTES-api: "read results into numpy buffers").
    """

    def __init__(self, lib_path: str, name: str, n_in: int, n_out: int):
        import ctypes

        self._ct = ctypes
        self.lib = ctypes.CDLL(lib_path)
        self.fn = getattr(self.lib, name)
        work = getattr(self.lib, f"{name}_work")
        sz = [ctypes.c_longlong() for _ in range(4)]
        work.argtypes = [ctypes.POINTER(ctypes.c_longlong)] * 4
        if work(*[ctypes.byref(v) for v in sz]) != 0:
            raise RuntimeError("casadi work query failed")
        sz_arg, sz_res, sz_iw, sz_w = (v.value for v in sz)
        self.arg = (ctypes.c_void_p * max(sz_arg, n_in))()
        self.res = (ctypes.c_void_p * max(sz_res, n_out))()
        self.iw = np.zeros(max(sz_iw, 1), dtype=np.int64)
        self.w = np.zeros(max(sz_w, 1), dtype=np.float64)
        self.fn.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                            ctypes.c_void_p, ctypes.c_int]
        self.fn.restype = ctypes.c_int

    def __call__(self, in_ptrs, out_ptrs) -> None:
        for i, p in enumerate(in_ptrs):
            self.arg[i] = p
        for i, p in enumerate(out_ptrs):
            self.res[i] = p
        if self.fn(self.arg, self.res, self.iw.ctypes.data, self.w.ctypes.data, 0) != 0:
            raise RuntimeError("casadi generated function failed")


def _compiled_map(fn: ca.Function, n: int):
    """``fn`` mapped over ``n`` observations (globals and base shared).

    Returns a :class:`CompiledMap` when gcc can build casadi's generated C code (the shared
    library is cached under a hash of the code, so gcc runs once per machine, ≈0.2 s), else
    the casadi Function itself (its virtual machine, several times slower). ``SORTCAL_NO_JIT``
    forces the fallback.
    """
    mapped = fn.map(f"{fn.name()}_map{n}", "serial", n, [0, 1], [])
    if jit_disabled():
        return mapped
    try:
        tmp = tempfile.mkdtemp(prefix="sortcal-cg-")
        cg = ca.CodeGenerator(f"{mapped.name()}.c", {"with_header": False})
        cg.add(mapped)
        cg.generate(tmp + os.sep)
        with open(os.path.join(tmp, f"{mapped.name()}.c")) as fh:
            source = fh.read()
        shutil.rmtree(tmp, ignore_errors=True)
        lib = build_shared(source, mapped.name())
        return mapped if lib is None else CompiledMap(lib, mapped.name(), mapped.n_in(), mapped.n_out())
    except Exception as exc:   # a broken toolchain must not stop a calibration
        log.warning("compiling %s failed (%s): casadi's virtual machine runs it instead",
                    mapped.name(), exc)
        return mapped


@functools.lru_cache(maxsize=None)
def residual_and_jacobians(kind: str) -> ca.Function:
    """casadi Function (base, g, t, data) → (r, dr/dg, dr/dt) for one observation of ``kind``."""
    base = ca.SX.sym("base", N_BASE)
    g = ca.SX.sym("g", N_GLOBAL)
    t = ca.SX.sym("t", 2)
    data = ca.SX.sym("data", DATA_SIZE[kind])
    r = RESIDUALS[kind](base, g, t, data)
    return ca.Function(f"sortcal_{kind}", [base, g, t, data],
                       [r, ca.densify(ca.jacobian(r, g)), ca.densify(ca.jacobian(r, t))],
                       ["base", "g", "t", "data"], ["r", "Jg", "Jt"])


@functools.lru_cache(maxsize=None)
def _mapped(kind: str) -> ca.Function:
    return _compiled_map(residual_and_jacobians(kind), CHUNK)


RESIDUAL_SIZE = {"touch": 3, "pixel": 2, "camera_xyz": 3}


def evaluate(kind: str, base: np.ndarray, targets_xy: np.ndarray, data: np.ndarray):
    """Residuals (N,m), Jacobians wrt globals (N,m,N_GLOBAL) and target (N,m,2) at g = 0.

    targets_xy: (N,2) the observation's target; data: (N, DATA_SIZE[kind]).
    """
    n, m = len(data), RESIDUAL_SIZE[kind]
    if n == 0:
        return np.zeros((0, m)), np.zeros((0, m, N_GLOBAL)), np.zeros((0, m, 2))
    fn = _mapped(kind)
    n_pad = -(-n // CHUNK) * CHUNK
    # column-major casadi matrices of one observation per column = row-major (N, k) arrays
    d = np.empty((n_pad, data.shape[1]))
    d[:n], d[n:] = data, data[-1]
    t = np.empty((n_pad, 2))
    t[:n], t[n:] = targets_xy, targets_xy[-1]
    base = np.ascontiguousarray(base, dtype=float)
    zeros = np.zeros(N_GLOBAL)
    if isinstance(fn, CompiledMap):
        r = np.empty((n_pad, m))
        Jg = np.empty((n_pad, N_GLOBAL, m))   # column-major (m, N_GLOBAL) blocks
        Jt = np.empty((n_pad, 2, m))
        for lo in range(0, n_pad, CHUNK):
            fn([base.ctypes.data, zeros.ctypes.data, t[lo].ctypes.data, d[lo].ctypes.data],
               [r[lo].ctypes.data, Jg[lo].ctypes.data, Jt[lo].ctypes.data])
        return r[:n], Jg[:n].transpose(0, 2, 1), Jt[:n].transpose(0, 2, 1)
    r, Jg, Jt = [], [], []
    for lo in range(0, n_pad, CHUNK):
        out = fn(base, zeros, t[lo:lo + CHUNK].T, d[lo:lo + CHUNK].T)
        r.append(out[0].full().T)
        Jg.append(_split(out[1].full(), m, N_GLOBAL, CHUNK))
        Jt.append(_split(out[2].full(), m, 2, CHUNK))
    return np.vstack(r)[:n], np.vstack(Jg)[:n], np.vstack(Jt)[:n]


def _split(M, m, k, n):
    """(m, k·N) horizontally stacked blocks → (N, m, k)."""
    return M.reshape(m, -1, k).transpose(1, 0, 2)[:n]

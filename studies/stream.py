"""A simulated detection stream from a virtual sorting cell, with ground truth.

The cell (docs/spec.md §7 defaults): belt yaw ≈ 1° to robot x, tilt 0.25°, surface at z ≈ −890 mm,
centre line y ≈ 200 mm, width 500 mm; camera ≈ 900 mm above the belt, 1500 mm upstream of the
robot, looking down, K fx = fy = 3333.3 px, (cx, cy) = (1296, 1024), image 2592×2048 (u along
the belt, ≈ 0.7 m field); encoder 0.05 mm/count, 32 bits, starting near the wrap. The robot is
the nominal Delta with mm-level deviations (``calibrated``), so commands differ from targets.

Lumps: radius 30–100 mm (60–200 mm lumps), top height 0.6–1.2 × radius, class gangue (40 %) or
coal, placed upstream one after another without overlap, side by side where they fit, touching
with probability ``p_touch``, else separated by an exponential gap. Belt 0.5 m/s, 7 fps.

A detection is the blob of a lump's silhouette: its centroid is the top-face centre pulled
towards the camera's nadir by ``kappa`` × the side-face parallax (a lump is a solid, the camera
sees a side face off-axis), plus pixel noise; ``radius_px`` is the blob's extent radius (largest
distance from the centroid to the blob); lumps cut by the image edge give the visible segment's
centroid and extent (which the bounding-box sieve must drop). The height column is the estimated
top height: truth + a per-lump bias + per-frame noise. Missed detections, spurious blobs, class
flips and encoder latch jitter are added. Optional belt stops and short reversals.

Belt profiles (:func:`target_speed`): steady, ramps (a triangle wave between two speeds), stops
and reversals of any length, each followed within an acceleration limit when one is set
(:func:`belt_motion_truth`); encoder glitches (a frame's latch replaced by a random reading).
Frames are taken at ``t_s = k / fps``.

Files (:func:`write_stream`): ``stream.csv`` (the STREAM format of ``sortcal replay`` with
``t_s``, plus a ``truth_id`` column, ignored by replay, −1 for spurious blobs), ``truth.csv``
(``lump, encoder, x_belt, y_belt, radius_mm, height_mm, class``: the lump's true top centre at
that reading), ``belt.csv`` (``t_s, travel_mm, encoder``: the true belt at each frame time) and
``calibration.json`` (the truth calibration).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calib.calfile import Calibration
from kinematics.belt import belt_frame
from kinematics.camera import Camera
from kinematics.delta import DeltaGeometry

CLASS_NAMES = ("coal", "gangue")


@dataclass
class StreamConfig:
    lumps: int = 1000
    seed: int = 0
    belt_speed_mm_s: float = 500.0
    fps: float = 7.0
    r_min_mm: float = 30.0
    r_max_mm: float = 100.0
    p_gangue: float = 0.4
    p_touch: float = 0.25
    gap_mean_mm: float = 60.0
    belt_width_mm: float = 500.0
    pixel_sigma_px: float = 1.0
    kappa: float = 0.4
    height_bias_sigma_mm: float = 3.0
    height_sigma_mm: float = 1.0
    radius_rel_sigma: float = 0.02
    p_miss: float = 0.03
    spurious_per_frame: float = 0.1
    p_class_flip: float = 0.02
    jitter_counts: float = 10.0
    encoder_start: int = 2**32 - 5_000_000
    stop_every_s: float = 0.0
    stop_s: float = 2.0
    reverse_every_s: float = 0.0
    reverse_mm: float = 100.0
    k1: float = 0.0
    accel_mm_s2: float = 0.0           # belt acceleration limit (0: speed changes at once)
    ramp_to_mm_s: float = 0.0          # > 0: the speed ramps between belt_speed and this …
    ramp_period_s: float = 20.0        # … and back, over this period (a triangle wave)
    p_glitch: float = 0.0              # probability a frame's encoder latch is garbage
    slip_at_s: float = 0.0             # > 0: the encoder's wheel slips from this instant …
    slip_for_s: float = 8.0            # … for this long, …
    slip_under: float = 0.3            # … its count running this share short of the belt


def truth_calibration(seed: int = 0, k1: float = 0.0) -> Calibration:
    """The virtual cell's true calibration (docs/spec.md §7 layout)."""
    rng = np.random.default_rng(seed + 7919)
    yaw, tilt = math.radians(1.0), math.radians(0.25)
    H_cr = belt_frame([math.cos(yaw), math.sin(yaw), 0.0], [0.0, math.sin(tilt), math.cos(tilt)],
                      [0.0, 200.0, -890.0])
    nominal = DeltaGeometry.nominal()
    real = nominal.replace(base_radius=nominal.base_radius + rng.normal(0, 1.0, 3),
                           upper_arm=nominal.upper_arm + rng.normal(0, 0.8, 3),
                           forearm=nominal.forearm + rng.normal(0, 1.0, 3),
                           azimuth_deg=nominal.azimuth_deg + rng.normal(0, 0.2, 3),
                           joint_offset_deg=rng.normal(0, 0.3, 3))
    # belt coordinates of the robot origin's foot and of the centre line
    Rcr, tcr = H_cr[:3, :3], H_cr[:3, 3]
    centre = Rcr.T @ (np.array([0.0, 200.0, -890.0]) - tcr)
    H_vc = np.eye(4)
    H_vc[:3, :3] = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])   # columns: x_V, y_V, z_V in C
    H_vc[:3, 3] = [-1500.0, centre[1], 900.0]
    camera = Camera(np.array([[3333.3, 0, 1296.0], [0, 3333.3, 1024.0], [0, 0, 1]]),
                    np.array([k1, 0, 0, 0, 0]), (2592, 2048))
    return Calibration(method="truth", belt_to_robot=H_cr, encoder_scale_mm_per_count=0.05,
                       nominal=nominal, calibrated=real, camera_to_belt=H_vc, camera=camera,
                       provenance={"source": "studies.stream virtual cell"})


def place_lumps(cfg: StreamConfig, y_centre_mm: float, x_start_mm: float, rng):
    """Material x (belt x at travel 0), y, radius (mm) of lumps placed upstream of x_start."""
    n = cfg.lumps
    r = rng.uniform(cfg.r_min_mm, cfg.r_max_mm, n)
    half = 0.5 * cfg.belt_width_mm
    y = y_centre_mm + rng.uniform(-1, 1, n) * (half - r)
    touch = rng.random(n) < cfg.p_touch
    gaps = np.where(touch, 0.0, rng.exponential(cfg.gap_mean_mm, n))
    x = np.empty(n)
    for i in range(n):
        lim = x[i - 1] if i else x_start_mm     # centres in order along the belt
        for j in range(max(0, i - 40), i):
            dy = y[i] - y[j]
            rr = r[i] + r[j]
            if abs(dy) < rr:
                lim = min(lim, x[j] - math.sqrt(rr * rr - dy * dy))
        x[i] = lim - gaps[i]
    return x, y, r


def _segment(c, R, edge_lo, edge_hi):
    """Visible part of discs (centre c, radius R) between two image edges along one axis:
    (new centre, new extent radius, visible area fraction)."""
    c2, R2, frac = c.copy(), R.copy(), np.ones_like(c)
    for side in (-1.0, 1.0):
        # distance from the centre to the edge, positive inside
        d = (c - edge_lo) if side < 0 else (edge_hi - c)
        cut = d < R
        if not cut.any():
            continue
        h = np.clip(-d[cut] / R[cut], -1.0, 1.0)      # segment {x' ≥ h R} in the inward direction
        Rc = R[cut]
        area = Rc ** 2 * (np.arccos(h) - h * np.sqrt(1 - h * h))
        full = math.pi * Rc ** 2
        with np.errstate(invalid="ignore", divide="ignore"):
            xbar = (2.0 / 3.0) * (Rc ** 2 * (1 - h * h)) ** 1.5 / area   # centroid along inward axis
        xbar = np.nan_to_num(xbar)
        inward = -side
        c2[cut] = c[cut] + inward * xbar
        R2[cut] = np.sqrt(Rc ** 2 + xbar ** 2 - 2 * xbar * h * Rc)
        frac[cut] = area / full
    return c2, R2, frac


def target_speed(cfg: StreamConfig, t):
    """The belt's commanded speed (mm/s) at times ``t`` (s): steady, ramps, stops, reversals."""
    t = np.asarray(t, dtype=float)
    v = np.full(t.shape, cfg.belt_speed_mm_s)
    if cfg.ramp_to_mm_s > 0:
        phase = np.mod(t, cfg.ramp_period_s) / cfg.ramp_period_s      # 0 … 1
        tri = 1.0 - np.abs(2.0 * phase - 1.0)                          # 0 → 1 → 0
        v = cfg.belt_speed_mm_s + (cfg.ramp_to_mm_s - cfg.belt_speed_mm_s) * tri
    if cfg.stop_every_s > 0:
        phase = np.mod(t, cfg.stop_every_s)
        v = np.where(phase > cfg.stop_every_s - cfg.stop_s, 0.0, v)
    if cfg.reverse_every_s > 0:
        rev_s = cfg.reverse_mm / cfg.belt_speed_mm_s
        phase = np.mod(t + 0.5 * cfg.reverse_every_s, cfg.reverse_every_s)
        v = np.where(phase < rev_s, -cfg.belt_speed_mm_s, v)
    return v


def belt_motion_truth(cfg: StreamConfig, t_end_s: float):
    """(t, travel mm) of the true belt on a fine grid up to ``t_end_s``: the commanded speed,
    followed within the acceleration limit ``accel_mm_s2`` (0: at once)."""
    dt = min(0.005, 0.05 / cfg.fps)
    t = np.arange(0.0, t_end_s + dt, dt)
    v = target_speed(cfg, t)
    if cfg.accel_mm_s2 > 0:
        dv = cfg.accel_mm_s2 * dt
        out = np.empty_like(v)
        cur = float(v[0])
        for i, vt in enumerate(v.tolist()):
            cur += min(dv, max(-dv, vt - cur))
            out[i] = cur
        v = out
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    return t, s


def belt_travel_profile(cfg: StreamConfig, n_frames: int, fine: bool = False):
    """True belt travel (mm) at each frame time k/fps, with optional ramps, stops and
    reversals. Without an acceleration limit or ramp the speed is taken per frame (as it always
    was: travel is then linear between frames). ``fine``: also return the (t, travel) grid the
    frames were sampled from."""
    t = np.arange(n_frames) / cfg.fps
    if cfg.accel_mm_s2 <= 0 and cfg.ramp_to_mm_s <= 0:
        v = target_speed(cfg, t)
        s = np.concatenate([[0.0], np.cumsum(v[:-1] / cfg.fps)])
        return (s, t, s) if fine else s
    t_fine, s_fine = belt_motion_truth(cfg, (n_frames - 1) / cfg.fps)
    s = np.interp(t, t_fine, s_fine)
    return (s, t_fine, s_fine) if fine else s


def _frame_travel(cfg: StreamConfig, length_mm: float):
    """(travel at each frame until the belt carried ``length_mm``, fine (t, travel) grid of the
    true belt going on 5 s after the last frame)."""
    v_mean = cfg.belt_speed_mm_s if cfg.ramp_to_mm_s <= 0 else 0.5 * (cfg.belt_speed_mm_s + cfg.ramp_to_mm_s)
    n_frames = int(math.ceil(length_mm / v_mean * cfg.fps * 1.02)) + 2
    s = belt_travel_profile(cfg, n_frames)
    while s[-1] < length_mm:              # stops/reversals: extend until the belt got there
        n_frames = int(n_frames * 1.3) + 10
        s = belt_travel_profile(cfg, n_frames)
    n_frames = min(n_frames, int(np.argmax(s >= length_mm)) + 2)
    # the true belt goes on a few seconds after the last frame (picks still under way)
    _, t_fine, s_fine = belt_travel_profile(cfg, n_frames + int(math.ceil(5 * cfg.fps)), fine=True)
    return s[:n_frames], t_fine, s_fine


def slip_lost_mm(cfg: StreamConfig, t, t_fine, s_fine):
    """The travel (mm) a slipping encoder wheel's count has lost by times ``t``: it runs
    ``slip_under`` short of the belt from ``slip_at_s`` for ``slip_for_s`` and keeps the loss
    (0 without a slip)."""
    t = np.asarray(t, float)
    if cfg.slip_at_s <= 0:
        return np.zeros(t.shape)
    a, b = cfg.slip_at_s, cfg.slip_at_s + cfg.slip_for_s
    s_a = np.interp(a, t_fine, s_fine)
    return cfg.slip_under * (np.interp(np.clip(t, a, b), t_fine, s_fine) - s_a)


def _latches(cfg: StreamConfig, s, f, modulus, rng, lost_mm=0.0):
    """Raw encoder latches at the frames (jitter; garbage where a glitch is drawn; the counts
    a slipping wheel lost, ``lost_mm``, left out)."""
    n_frames = len(s)
    jitter = rng.normal(0, cfg.jitter_counts, n_frames)
    enc = np.mod(np.round((s - lost_mm) / f + jitter).astype(np.int64) + cfg.encoder_start, modulus)
    glitch = np.zeros(n_frames, dtype=bool)
    if cfg.p_glitch > 0:                  # (drawn only then: other streams stay as they were)
        glitch = rng.random(n_frames) < cfg.p_glitch
    if glitch.any():                      # a garbage latch: a random reading of the counter
        enc[glitch] = rng.integers(0, modulus, int(glitch.sum()))
    return enc, glitch


def _pairs_in_view(x, s, x_lo, x_hi, margin):
    """(frame, lump) pairs whose disc may touch the image: lumps sorted by x descending."""
    order = np.argsort(-x)
    xs = -x[order]
    pair_f, pair_l = [], []
    for k in range(len(s)):
        # lump belt x = x + s_k inside [x_lo − R, x_hi + R]
        a = np.searchsorted(xs, -(x_hi + margin - s[k]))
        b = np.searchsorted(xs, -(x_lo - margin - s[k]))
        if b > a:
            pair_f.append(np.full(b - a, k))
            pair_l.append(order[a:b])
    pf = np.concatenate(pair_f) if pair_f else np.empty(0, dtype=np.int64)
    pl = np.concatenate(pair_l) if pair_l else np.empty(0, dtype=np.int64)
    return pf, pl


def _blobs(cfg, cal, lumps, pf, pl, s, rng):
    """Detections of the (frame, lump) pairs: silhouette centroid, extent, noise, cuts, misses."""
    x, y, r, h_true, cls, bias = lumps
    cam, H_vc = cal.camera, cal.camera_to_belt
    H_cv = np.linalg.inv(H_vc)
    nadir = H_vc[:3, 3]
    W, Hh = cam.image_size
    # silhouette centroid on the top plane
    cx_true = x[pl] + s[pf]
    cy_true = y[pl]
    hh = h_true[pl]
    Hc = nadir[2]
    full_shift_x = -(cx_true - nadir[0]) * hh / Hc
    full_shift_y = -(cy_true - nadir[1]) * hh / Hc
    cxs = cx_true + cfg.kappa * full_shift_x
    cys = cy_true + cfg.kappa * full_shift_y
    P = np.stack([cxs, cys, hh, np.ones_like(hh)], -1) @ H_cv.T
    uv = cam.project(P[:, :3])
    depth = P[:, 2]
    s_full = np.hypot(full_shift_x, full_shift_y)
    ext_mm = np.maximum(r[pl] + cfg.kappa * s_full,
                        (1 - cfg.kappa) * s_full + r[pl] * (Hc - hh) / Hc)
    R_px = ext_mm * cam.K[0, 0] / depth * (1 + rng.normal(0, cfg.radius_rel_sigma, len(pl)))
    u = uv[:, 0] + rng.normal(0, cfg.pixel_sigma_px, len(pl))
    v = uv[:, 1] + rng.normal(0, cfg.pixel_sigma_px, len(pl))
    u, R1, fu = _segment(u, R_px, 0.0, W - 1.0)
    v, R2, fv = _segment(v, R1, 0.0, Hh - 1.0)
    visible = (fu * fv > 0.05) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= Hh - 1)
    detected = visible & (rng.random(len(pl)) >= cfg.p_miss)
    h_est = np.maximum(0.0, hh + bias[pl] + rng.normal(0, cfg.height_sigma_mm, len(pl)))
    c_det = np.where(rng.random(len(pl)) < cfg.p_class_flip, 1 - cls[pl], cls[pl])
    return {"frame": pf[detected], "u": u[detected], "v": v[detected], "radius_px": R2[detected],
            "height": h_est[detected], "cls": c_det[detected], "truth_id": pl[detected]}


def _spurious(cfg, n_frames, image_size, rng):
    W, Hh = image_size
    n_sp = rng.poisson(cfg.spurious_per_frame, n_frames)
    sf = np.repeat(np.arange(n_frames), n_sp)
    m = len(sf)
    return {"frame": sf, "u": rng.uniform(0, W - 1, m), "v": rng.uniform(0, Hh - 1, m),
            "radius_px": rng.uniform(20, 150, m), "height": rng.uniform(10, 100, m),
            "cls": rng.integers(0, 2, m), "truth_id": np.full(m, -1)}


def simulate_stream(cfg: StreamConfig, cal: Calibration | None = None):
    """Simulate. Returns dict with ``cal``, ``frames`` (frame, encoder, t_s, glitch), ``det``
    (columns frame, u, v, radius_px, height, cls, truth_id), ``truth`` (columns) and ``belt``
    (the true travel against time)."""
    rng = np.random.default_rng(cfg.seed)
    cal = cal or truth_calibration(cfg.seed, cfg.k1)
    f = cal.encoder_scale_mm_per_count
    # field footprint on the belt (height 0)
    from runtime.transform import FrameTransform
    x_lo, x_hi, _, _ = FrameTransform(cal).image_belt_extent(0.0)
    nadir = cal.camera_to_belt[:3, 3]
    x, y, r = place_lumps(cfg, nadir[1], x_lo - cfg.r_max_mm - 50.0, rng)
    h_true = r * rng.uniform(0.6, 1.2, len(r))
    cls = (rng.random(len(r)) < cfg.p_gangue).astype(np.int64)
    bias = rng.normal(0, cfg.height_bias_sigma_mm, len(r))
    # frames until the last lump has left the field
    s, t_fine, s_fine = _frame_travel(cfg, (x_hi + cfg.r_max_mm) - (x.min() - cfg.r_max_mm))
    n_frames = len(s)
    modulus = 1 << cal.encoder_bits
    t_frames = np.arange(n_frames) / cfg.fps
    enc, glitch = _latches(cfg, s, f, modulus, rng, slip_lost_mm(cfg, t_frames, t_fine, s_fine))
    pf, pl = _pairs_in_view(x, s, x_lo, x_hi, cfg.r_max_mm * 1.6)
    det = _blobs(cfg, cal, (x, y, r, h_true, cls, bias), pf, pl, s, rng)
    seen = np.unique(det["truth_id"])
    sp = _spurious(cfg, n_frames, cal.camera.image_size, rng)
    det = {k: np.concatenate([det[k], sp[k]]) for k in det}
    o = np.lexsort((det["u"], det["frame"]))
    det = {k: val[o] for k, val in det.items()}
    # truth: top centre at the reading when the lump passes the nadir (of an encoder that
    # does not slip: belt travel / f from the same start)
    ref_counts = np.round((nadir[0] - x) / f)
    ref_enc = np.mod(ref_counts.astype(np.int64) + cfg.encoder_start, modulus)
    truth = {"lump": np.arange(len(x)), "encoder": ref_enc, "x_belt": x + ref_counts * f,
             "y_belt": y, "radius_mm": r, "height_mm": h_true, "class": cls}
    return {"cal": cal, "frames": {"frame": np.arange(n_frames), "encoder": enc, "t_s": t_frames,
                                   "glitch": glitch},
            "det": det, "truth": truth, "config": cfg, "seen": seen,
            "belt": {"t_s": t_fine, "travel_mm": s_fine, "encoder_start": cfg.encoder_start,
                     "lost_mm": slip_lost_mm(cfg, t_fine, t_fine, s_fine)}}


def frame_inputs(sim):
    """Per frame of a simulated stream: the positional arguments of
    :meth:`runtime.pipeline.Sorter.frame` — ``(encoder, u, v, radius_px, height, cls)``, views
    into ``sim["det"]`` — and the frame's detection rows (a slice, e.g. for ``keys``)."""
    d, enc = sim["det"], sim["frames"]["encoder"]
    starts = np.searchsorted(d["frame"], np.arange(len(enc) + 1))
    out = []
    for k in range(len(enc)):
        rows = slice(int(starts[k]), int(starts[k + 1]))
        out.append(((int(enc[k]), d["u"][rows], d["v"][rows], d["radius_px"][rows],
                     d["height"][rows], d["cls"][rows]), rows))
    return out


def stream_rows(sim):
    """STREAM CSV text (header + rows; frames without detections get one row with empty u, v)."""
    enc = sim["frames"]["encoder"]
    d = sim["det"]
    t_s = sim["frames"]["t_s"]
    lines = ["frame,t_s,encoder,u,v,radius_px,height,class,truth_id"]
    nf = len(enc)
    starts = np.searchsorted(d["frame"], np.arange(nf + 1))
    for k in range(nf):
        a, b = starts[k], starts[k + 1]
        head = f"{k},{t_s[k]:.6f},{enc[k]}"
        if a == b:
            lines.append(f"{head},,,,,,")
            continue
        for j in range(a, b):
            lines.append(f"{head},{d['u'][j]:.3f},{d['v'][j]:.3f},{d['radius_px'][j]:.3f},"
                         f"{d['height'][j]:.2f},{CLASS_NAMES[d['cls'][j]]},{d['truth_id'][j]}")
    return "\n".join(lines) + "\n"


def truth_rows(sim):
    t = sim["truth"]
    lines = ["lump,encoder,x_belt,y_belt,radius_mm,height_mm,class"]
    for i in range(len(t["lump"])):
        lines.append(f"{t['lump'][i]},{t['encoder'][i]},{t['x_belt'][i]:.4f},{t['y_belt'][i]:.4f},"
                     f"{t['radius_mm'][i]:.3f},{t['height_mm'][i]:.3f},{CLASS_NAMES[t['class'][i]]}")
    return "\n".join(lines) + "\n"


def belt_rows(sim):
    """belt.csv: the true belt — ``t_s, travel_mm, encoder`` (the raw reading without latch
    jitter or glitches: the count of the encoder, short of the belt's travel by what a
    slipping wheel lost) at every frame time, or on a finer grid when the belt accelerates."""
    b, cal = sim["belt"], sim["cal"]
    modulus = 1 << cal.encoder_bits
    travel = b["travel_mm"] - b.get("lost_mm", 0.0)      # the count (a slipping wheel's short)
    counts = np.round(travel / cal.encoder_scale_mm_per_count).astype(np.int64)
    enc = np.mod(counts + b["encoder_start"], modulus)
    lines = ["t_s,travel_mm,encoder"]
    lines += [f"{t:.6f},{x:.4f},{e}" for t, x, e in zip(b["t_s"].tolist(), b["travel_mm"].tolist(),
                                                        enc.tolist(), strict=True)]
    return "\n".join(lines) + "\n"


def write_stream(sim, out_dir) -> dict:
    """Write stream.csv, truth.csv and calibration.json atomically into ``out_dir``."""
    from pathlib import Path
    from calib.atomic import write_text_atomic
    out = Path(out_dir)
    write_text_atomic(out / "stream.csv", stream_rows(sim))
    write_text_atomic(out / "truth.csv", truth_rows(sim))
    write_text_atomic(out / "belt.csv", belt_rows(sim))
    sim["cal"].save(out / "calibration.json")
    return {"stream": str(out / "stream.csv"), "truth": str(out / "truth.csv"),
            "belt": str(out / "belt.csv"),
            "calibration": str(out / "calibration.json"), "frames": int(len(sim["frames"]["frame"])),
            "detections": int(len(sim["det"]["frame"])), "lumps": int(len(sim["truth"]["lump"]))}


# ------------------------------------------------------------------------------------------
# evaluation against truth
# ------------------------------------------------------------------------------------------
def evaluate_members(members, n_lumps: int, seen=None):
    """Duplicate / merge / miss / spurious counts from target memberships.

    members: dict target → list of truth ids of the detections attributed to it (−1 spurious).
    A target belongs to the lump most of its detections came from. duplicates = targets beyond
    the first per lump; merges = targets holding detections of ≥ 2 different lumps; misses =
    lumps (of ``seen``, default all) with no target; spurious = targets of spurious blobs only.
    """
    owner_count = np.zeros(n_lumps, dtype=np.int64)
    merges = spurious = 0
    for _tid, ids in members.items():
        ids = np.asarray(ids)
        real = ids[ids >= 0]
        if not len(real):
            spurious += 1
            continue
        vals, cnt = np.unique(real, return_counts=True)
        owner_count[vals[np.argmax(cnt)]] += 1
        if len(vals) > 1:
            merges += 1
    pool = np.arange(n_lumps) if seen is None else np.asarray(seen)
    dup = int(np.maximum(owner_count - 1, 0).sum())
    miss = int((owner_count[pool] == 0).sum())
    return {"lumps": int(len(pool)), "targets": int(len(members)), "duplicates": dup,
            "merges": int(merges), "misses": miss, "spurious_targets": int(spurious),
            "duplicate_rate": dup / max(1, len(pool)), "merge_rate": merges / max(1, len(pool)),
            "miss_rate": miss / max(1, len(pool))}


def truth_at(sim, lump_ids, encoder, f, bits=32):
    """True (x, y) belt positions (mm) of lumps at raw readings ``encoder`` (arrays)."""
    from kinematics.belt import encoder_delta
    t = sim["truth"]
    d = encoder_delta(np.asarray(encoder, dtype=np.int64), t["encoder"][lump_ids], bits)
    return t["x_belt"][lump_ids] + f * d, t["y_belt"][lump_ids]

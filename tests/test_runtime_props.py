"""Property tests (hypothesis) for the runtime's safety guarantees and belt-motion handling."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from calib.calfile import Calibration
from kinematics.belt import belt_frame
from kinematics.delta import DeltaGeometry
from runtime.pipeline import DROP_REASONS, Sorter
from runtime.safety import SafetyGate, SafetyLimits
from runtime.sieve import sieve_bbox
from studies.stream import truth_calibration

CAL = truth_calibration(0)

anything = st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5),
                     st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=4),
                     st.binary(max_size=3), st.dictionaries(st.text(max_size=2), st.integers(), max_size=2))
coord = st.floats(min_value=-3000, max_value=3000, allow_nan=False)


@st.composite
def calibrations(draw):
    """Random but valid calibrations: belt frames, perturbed robots, joint limits."""
    yaw = draw(st.floats(-30, 30))
    tilt = draw(st.floats(-3, 3))
    z = draw(st.floats(-1100, -600))
    H = belt_frame([math.cos(math.radians(yaw)), math.sin(math.radians(yaw)), 0.0],
                   [0.0, math.sin(math.radians(tilt)), math.cos(math.radians(tilt))],
                   [0.0, draw(st.floats(-300, 300)), z])
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    nominal = DeltaGeometry.nominal(joint_limits_deg=(draw(st.floats(-80, -20)), draw(st.floats(60, 110))))
    dev = draw(st.floats(0, 5))
    real = nominal.replace(base_radius=nominal.base_radius + rng.normal(0, dev, 3),
                           upper_arm=nominal.upper_arm + rng.normal(0, dev, 3),
                           forearm=nominal.forearm + rng.normal(0, dev, 3),
                           azimuth_deg=nominal.azimuth_deg + rng.normal(0, dev / 5, 3),
                           joint_offset_deg=rng.normal(0, dev / 3, 3))
    calibrated = real if draw(st.booleans()) else None
    return Calibration("test", H, 0.05, nominal, calibrated=calibrated,
                       camera_to_belt=CAL.camera_to_belt, camera=CAL.camera)


@st.composite
def limits(draw):
    lo = [draw(st.floats(-1200, 0)) for _ in range(3)]
    hi = [lo[i] + draw(st.floats(0, 2000)) for i in range(3)]
    return SafetyLimits(box_min_mm=tuple(lo), box_max_mm=tuple(hi),
                        belt_clearance_mm=draw(st.floats(0, 50)),
                        max_height_mm=draw(st.floats(50, 500)),
                        joint_margin_deg=draw(st.floats(0, 10)))


def independently_safe(cal, lim, cmd):
    """Check a command with the numpy kinematics (not the gate's own scalar code)."""
    p = np.array(cmd.target_mm)
    c = np.array(cmd.cmd_mm)
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(c))
    lo, hi = np.array(lim.box_min_mm), np.array(lim.box_max_mm)
    assert np.all(p >= lo) and np.all(p <= hi) and np.all(c >= lo) and np.all(c <= hi)
    H = cal.belt_to_robot
    height = H[:3, 2] @ (p - H[:3, 3])
    assert lim.belt_clearance_mm <= height <= lim.max_height_mm
    q = cal.robot.ik(p)
    assert cal.robot.within_limits(q, lim.joint_margin_deg)
    # the controller runs the nominal model: nominal IK of the command → the real TCP
    q_ctrl = cal.nominal.ik(c)
    assert np.allclose(cal.robot.fk(q_ctrl), p, atol=0.06)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cal=calibrations(), lim=limits(), targets=st.lists(
    st.one_of(st.tuples(coord, coord, coord), anything), min_size=1, max_size=6))
def test_gate_never_passes_an_unsafe_command(cal, lim, targets):
    gate = SafetyGate(cal, lim)
    for t in targets:
        cmd, reason = gate.command(t)
        if cmd is not None:
            assert reason == "ok"
            independently_safe(cal, lim, cmd)
        else:
            assert reason != "ok"


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cal=calibrations(), xyz=st.lists(st.tuples(st.floats(-800, 800), st.floats(-800, 800),
                                                  st.floats(-100, 300)), min_size=1, max_size=20))
def test_gate_accepts_exactly_the_safe_points(cal, xyz):
    """Not vacuous: a point that is independently safe gets a command, and only those do."""
    lim = SafetyLimits()
    gate = SafetyGate(cal, lim)
    pts = cal.belt_to_robot_points(np.array(xyz))
    lo, hi = np.array(lim.box_min_mm), np.array(lim.box_max_mm)
    for p, (_, _, h) in zip(pts, xyz, strict=False):
        cmd, _ = gate.command(p)
        q = cal.robot.ik(p)
        safe = (np.all(p >= lo) and np.all(p <= hi) and lim.belt_clearance_mm <= h <= lim.max_height_mm
                and bool(cal.robot.within_limits(q, lim.joint_margin_deg)))
        if safe and cal.calibrated is not None:
            c = cal.nominal.fk(q)
            safe = bool(np.all(np.isfinite(c)) and np.all(c >= lo) and np.all(c <= hi))
        if cmd is not None:
            independently_safe(cal, lim, cmd)
        # near the joint-limit and box boundaries the two codes may round differently
        edge = (abs(h - lim.belt_clearance_mm) < 1e-6 or np.any(np.abs(p - lo) < 1e-6)
                or np.any(np.abs(p - hi) < 1e-6))
        if not edge:
            assert (cmd is not None) == safe


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(encoder=anything, cols=st.lists(st.one_of(anything, st.lists(anything, max_size=5),
                                                 st.lists(st.floats(allow_nan=True, allow_infinity=True),
                                                          min_size=3, max_size=3)),
                                       min_size=5, max_size=5))
def test_garbage_detections_never_raise(encoder, cols):
    s = Sorter(CAL, pick_classes=[1])
    res = s.frame(encoder, *cols)
    assert res is not None
    assert s.dropped["internal"] == 0          # handled as bad input, not by the safety net
    assert s.plan([0.0, 0.0, 0.0]) is None      # nothing valid was ever queued


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(1, 40), seed=st.integers(0, 2**31), enc=st.integers(0, 2**32 - 1))
def test_numeric_garbage_is_counted_by_reason(n, seed, enc):
    rng = np.random.default_rng(seed)
    pool = np.array([np.nan, np.inf, -np.inf, -5.0, 1e9, 0.0, 50.0, 1000.0, 3000.0])
    u, v, r, h = (rng.choice(pool, n) for _ in range(4))
    c = rng.integers(-3, 5, n)
    s = Sorter(CAL)
    res = s.frame(enc, u, v, r, h, c)
    assert len(res.det_track) == n
    kept = int((res.det_track >= 0).sum())
    dropped = sum(s.dropped[k] for k in DROP_REASONS)
    assert kept + dropped + s.tracker.stats["suppressed"] == n


# --- belt motion -------------------------------------------------------------------------------
def detections_for(cal, belt_xyz, rng, sigma_px=0.3):
    """Pixels of belt points (top centres) with small noise, radius in px and heights."""
    P = np.c_[belt_xyz, np.ones(len(belt_xyz))] @ np.linalg.inv(cal.camera_to_belt).T
    uv = cal.camera.project(P[:, :3]) + rng.normal(0, sigma_px, (len(belt_xyz), 2))
    return uv, 40.0 * cal.camera.K[0, 0] / P[:, 2]


# four lumps (belt x at counts 0, y, height mm) for the belt-profile streams
PROFILE_X0 = np.array([-2000.0, -2150.0, -2300.0, -2500.0])
PROFILE_Y0 = np.array([150.0, 300.0, 80.0, 220.0])
PROFILE_H0 = np.array([40.0, 60.0, 30.0, 80.0])
# found by hypothesis: a short reversal brings lump 3 (80 mm tall, y 220) back under the image's
# upstream edge for three frames after one whole sighting, inside the footprint's outer extent
# at height 0; those frames were counted as misses and the track died before its second sighting
TALL_LUMP_CUT_BY_A_REVERSAL = [1428] * 9 + [-1] * 6 + [500] * 4 + [-418, 0, 0, 1428]


def profile_frames(start, seed, steps, cal=CAL):
    """Frames of the four PROFILE lumps on a belt moved by ``steps`` (counts per frame, after a
    first frame at ``start``; the 32-bit counter wraps): (frame, reading, u, v, radius_px,
    height, lump index, wholly in the image) per frame."""
    rng = np.random.default_rng(seed)
    f = cal.encoder_scale_mm_per_count
    counts, raw = 0, start
    for k, step in enumerate([0] + list(steps)):
        counts += step
        raw = (raw + step) % 2**32
        x = PROFILE_X0 + counts * f
        idx = np.nonzero((x > -2000) & (x < -1000))[0]
        pts = np.c_[x[idx], PROFILE_Y0[idx], PROFILE_H0[idx]]
        uv, rp = detections_for(cal, pts, rng) if len(idx) else (np.empty((0, 2)), np.empty(0))
        # "seen" = wholly inside the image (what the sieve keeps)
        whole = sieve_bbox(uv[:, 0], uv[:, 1], rp, cal.camera.image_size, 1.0, sides=True)
        yield k, raw, uv[:, 0], uv[:, 1], rp, PROFILE_H0[idx], idx, whole


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(start=st.integers(2**32 - 60_000, 2**32 - 1), seed=st.integers(0, 2**31),
       steps=st.lists(st.one_of(st.just(1428), st.just(0), st.integers(-1500, -1), st.integers(500, 2500)),
                      min_size=20, max_size=90))
@example(start=4294907296, seed=0, steps=TALL_LUMP_CUT_BY_A_REVERSAL)
@example(start=4294907296, seed=1, steps=TALL_LUMP_CUT_BY_A_REVERSAL)
@example(start=4294907296, seed=4, steps=TALL_LUMP_CUT_BY_A_REVERSAL)
def test_wrap_stop_and_reversal_keep_one_target_per_lump(start, seed, steps):
    """Lumps on a belt driven by a random profile (forward, stops, short reversals) with the
    counter wrapping: every lump seen twice becomes exactly one target at its true position."""
    cal = CAL
    f = cal.encoder_scale_mm_per_count
    # no reversal longer than the tracker's downstream margin (300 mm = 6000 counts)
    run, worst = 0, 0
    for s_ in steps:
        run = run + s_ if s_ < 0 else 0
        worst = min(worst, run)
    assume(worst > -5000)
    x0, y0 = PROFILE_X0, PROFILE_Y0
    sorter = Sorter(cal, with_queue=False, record=True)
    seen_frames = np.zeros(len(x0), dtype=int)
    retired = []
    owner = {}
    for k, raw, u, v, rp, h, idx, whole in profile_frames(start, seed, steps, cal):
        seen_frames[idx[whole]] += 1
        res = sorter.frame(raw, u, v, rp, h, np.ones(len(idx), dtype=int), frame=k, keys=list(idx))
        assert (res.det_track[whole] >= 0).all()     # every whole lump is tracked
        retired += list(res.retired)
    retired += sorter.finish()
    # a lump that a reversal brings back is retired again under its id: the last one counts
    retired = list({t.id: t for t in retired}.values())
    for t in retired:
        lumps = set(sorter.tracker.members[t.id])
        assert len(lumps) == 1                    # never two lumps in one target
        owner.setdefault(lumps.pop(), []).append(t)
    for i in range(len(x0)):
        if seen_frames[i] >= 2:
            assert len(owner.get(i, [])) == 1, (i, seen_frames[i])
            t = owner[i][0]
            # fused position against truth at the target's reading (wrap-aware)
            d = ((t.encoder - start + 2**31) % 2**32) - 2**31
            assert abs(t.x_belt_mm - (x0[i] + d * f)) < 1.0
            assert abs(t.y_belt_mm - y0[i]) < 1.0
        else:
            assert i not in owner or len(owner[i]) == 1


def test_stopped_belt_with_spurious_blobs_stays_bounded():
    """Belt stopped for 3000 frames under spurious blobs: the tables do not grow."""
    rng = np.random.default_rng(3)
    s = Sorter(CAL, pick_classes=[1])
    sizes = []
    for _k in range(3000):
        m = rng.poisson(2.0)
        u, v = rng.uniform(100, 2400, m), rng.uniform(100, 1900, m)
        s.frame(12345, u, v, rng.uniform(20, 90, m), rng.uniform(0, 100, m), rng.integers(0, 2, m))
        sizes.append(s.tracker.size)
    assert max(sizes[1000:]) <= max(sizes[:1000]) + 5
    assert max(sizes) < 60
    assert s.tracker.tracks.capacity <= 256


@pytest.mark.slow
def test_soak_memory_bounded():
    """Four hours of stream (stops, reversals, spurious blobs): traced memory does not grow."""
    from studies.bench.runtime import soak_bench
    out = soak_bench(hours=4.0)
    assert out["traced_bytes_second_half_max"] <= 1.2 * out["traced_bytes_first_half_max"] + 200_000
    assert out["tracks_max"] < 200 and out["queue_max"] < 200


@pytest.mark.parametrize("signed", [False, True])
def test_readings_outside_the_counter_are_dropped(signed):
    """A reading a 32-bit counter cannot give drops the frame (reason "encoder")."""
    import dataclasses
    cal = dataclasses.replace(CAL, encoder_signed=signed)
    lo, hi = (-2**31, 2**31) if signed else (0, 2**32)
    s = Sorter(cal, pick_classes=[1])
    u, v, r = np.array([1000.0]), np.array([900.0]), np.array([40.0])
    for e in (lo - 1, hi, 2**63, -2**70):
        assert (s.frame(e, u, v, r, [20.0], [1]).det_track == -1).all()
    assert s.dropped["encoder"] == 4 and s.dropped["internal"] == 0
    for e in (lo, hi - 1):
        assert (s.frame(e, u, v, r, [20.0], [1]).det_track >= 0).all()
    assert s.dropped["encoder"] == 4


def test_frame_survives_numpy_raise_mode():
    """A sorter that sets np.seterr(all='raise') still gets garbage dropped, not an exception."""
    s = Sorter(CAL)
    old = np.seterr(all="raise")
    try:
        res = s.frame(5, [np.inf, 100.0], [np.inf, 100.0], [np.inf, 30.0], [1.0, 20.0], [0, 1])
    finally:
        np.seterr(**old)
    assert s.dropped["internal"] == 0 and s.dropped["nonfinite"] == 1
    assert len(res.det_track) == 2

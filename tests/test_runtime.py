"""Tests for ``runtime``: transform chain, sieve, frame-rate planning, de-duplication, motion,
targeting, CLI. Safety and belt-motion properties are in ``test_runtime_props.py``."""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from calib.cli import main as sortcal_main
from runtime import framerate
from studies.bench.runtime import run_arrays
from runtime.paper_rule import PaperDedup
from runtime.tracker import BeltTracker
from runtime.tracker_config import TrackerConfig
from runtime.motion import MotionLimits, ScalarIK, move_time_s, solve_intercept
from runtime.pipeline import Sorter
from runtime.replay import read_stream
from runtime.safety import ScalarFK, SafetyGate
from runtime.sieve import sieve_bbox, sieve_paper
from runtime.targeting import TargetQueue
from runtime.transform import FrameTransform
from studies.stream import (StreamConfig, _segment, evaluate_members, frame_inputs,
                            simulate_stream, truth_at, truth_calibration)


@pytest.fixture(scope="module")
def cal():
    return truth_calibration(0)


@pytest.fixture(scope="module")
def sim():
    return simulate_stream(StreamConfig(lumps=600, seed=11))


# --- imports ------------------------------------------------------------------------------
def test_runtime_import_is_light():
    """Importing the runtime needs numpy only; building a tracker imports scipy's assignment
    (once, there, not inside the first ambiguous frame) and nothing else heavy."""
    code = ("import sys, runtime, runtime.tracker, runtime.pipeline, runtime.cli, runtime.replay, "
            "runtime.framerate, runtime.picks, runtime.belt_motion, runtime.scheduler\n"
            "heavy = ('casadi', 'pinocchio', 'cv2', 'matplotlib', 'scipy', 'pandas', 'dask')\n"
            "print(','.join(m for m in heavy if m in sys.modules))\n"
            "runtime.tracker.BeltTracker(0.05, (0.0, 1.0))   # loads (or builds) the C kernel\n"
            "print(','.join(m for m in heavy if m in sys.modules and m != 'scipy'), "
            "'scipy.optimize' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["", " True"]


# --- transform -------------------------------------------------------------------------
@pytest.mark.parametrize("k1", [0.0, -0.08])
def test_transform_agrees_with_calibration(k1):
    c = truth_calibration(1, k1=k1)
    tf = FrameTransform(c)
    rng = np.random.default_rng(0)
    u, v = rng.uniform(0, 2591, 200), rng.uniform(0, 2047, 200)
    h = rng.uniform(0, 150, 200)
    ours, _ = tf.pixels_to_belt(u, v, h)
    ref = c.sightings_to_belt(h, pixels=np.column_stack([u, v]))
    assert np.allclose(ours, ref, atol=1e-6)
    assert np.allclose(ours[:, 2], h)
    # robot frame at a later reading, with the counter wrapping in between
    e_seen, e_now = 2**32 - 1000, 3000
    travel = tf.travel_mm(e_now, e_seen)
    assert travel == pytest.approx(4000 * c.encoder_scale_mm_per_count)
    assert np.allclose(tf.belt_to_robot(ours, travel), c.belt_to_robot_points(ref, travel))


def test_parallax_projection_round_trip(cal):
    """A belt point at a height, projected to a pixel, comes back on the plane at that height."""
    tf = FrameTransform(cal)
    p = np.array([[-1500.0, 250.0, 120.0], [-1300.0, 50.0, 30.0]])
    P = np.c_[p, np.ones(2)] @ np.linalg.inv(cal.camera_to_belt).T
    uv = cal.camera.project(P[:, :3])
    back, depth = tf.pixels_to_belt(uv[:, 0], uv[:, 1], p[:, 2])
    assert np.allclose(back, p, atol=1e-6)
    assert np.allclose(depth, P[:, 2])
    # the wrong height moves the point along the ray: parallax matters
    wrong, _ = tf.pixels_to_belt(uv[:, 0], uv[:, 1], 0.0)
    assert np.linalg.norm(wrong[1, :2] - p[1, :2]) > 5.0


def _tilted(cal, deg, dist=None):
    """The calibration with its camera turned ``deg`` about the belt's y axis (through the
    camera centre): a trapezoid footprint, its upstream edge at a y-dependent x; with ``dist``
    that lens distortion."""
    import dataclasses
    a = math.radians(deg)
    R = np.eye(4)
    R[[0, 0, 2, 2], [0, 2, 0, 2]] = math.cos(a), math.sin(a), -math.sin(a), math.cos(a)
    H = np.array(cal.camera_to_belt, dtype=float)
    H[:3, :3] = R[:3, :3] @ H[:3, :3]
    camera = cal.camera if dist is None else dataclasses.replace(cal.camera, dist=np.array(dist))
    return dataclasses.replace(cal, camera_to_belt=H, camera=camera)


@pytest.mark.parametrize("sieve,tilt,dist", [("bbox", 0.0, None), ("bbox", 12.0, None),
                                             ("paper", 12.0, None),
                                             ("bbox", 12.0, [-0.1, 0.02, 0.001, 0.001, 0.0])])
def test_wholly_in_view_is_the_sorters_own_sieve(cal, sieve, tilt, dist):
    """``Sorter.wholly_in_view`` of a lump's belt position and size is exactly whether its
    detection passes the sorter (validation, lens, sieve); lumps inside the footprint's outer
    extent at height 0 are among those it refuses (tall ones, or a tilted camera's)."""
    c = _tilted(cal, tilt, dist)
    assert bool(np.any(c.camera.dist)) == (dist is not None)
    rng = np.random.default_rng(7)
    s = Sorter(c, sieve=sieve, with_queue=False)
    tf, tr = s.tf, s.tracker
    n = 300
    lo, hi, ylo, yhi = tf.image_belt_extent(0.0)
    x, y = rng.uniform(lo - 100, hi + 100, n), rng.uniform(ylo - 50, yhi + 50, n)
    h, r = rng.uniform(0, 250, n), rng.uniform(25, 100, n)
    u, v, depth = tf.belt_to_pixels(np.c_[x, y, h])
    back, d = tf.pixels_to_belt(u, v, h)
    inside = np.isfinite(d)
    assert np.allclose(back[inside], np.c_[x, y, h][inside], atol=1e-6)
    assert np.allclose(d[inside], depth[inside])
    r_px = r * tf.f_mean_px / depth
    kept = np.array([(s.frame(777, u[i:i + 1], v[i:i + 1], r_px[i:i + 1], h[i:i + 1], [1])
                      .det_track >= 0)[0] for i in range(n)])
    assert s.dropped["internal"] == 0
    assert (s.wholly_in_view(x, y, h, r) == kept).all()
    few = [s.wholly_in_view(x[i:i + 3], y[i:i + 3], h[i:i + 3], r[i:i + 3]) for i in range(0, n, 3)]
    assert (np.concatenate(few) == kept).all()     # the camera's few-point projection path
    coarse = np.abs(x - 0.5 * (tr.x_lo + tr.x_hi)) + r <= 0.5 * (tr.x_hi - tr.x_lo)
    assert 10 < kept.sum() and (coarse & ~kept).sum() > 10


def test_scalar_kinematics_match_numpy(cal):
    g = cal.robot
    rng = np.random.default_rng(1)
    q = rng.uniform(-20, 60, (50, 3))
    P = g.fk(q)
    fk, ik = ScalarFK(g), ScalarIK(g)
    for i in range(50):
        assert np.allclose(fk(q[i]), P[i], atol=1e-9)
        assert np.allclose(ik(*P[i]), g.ik(P[i]), atol=1e-9)
    assert ik(0.0, 0.0, -3000.0) is None


# --- sieve -------------------------------------------------------------------------------
def test_cut_blob_is_sieved_and_paper_rule_window(cal):
    tf = FrameTransform(cal)
    W, H = tf.image_size
    # a disc cut by the left edge: visible segment's centroid and extent radius
    c, R, frac = _segment(np.array([50.0]), np.array([200.0]), 0.0, W - 1.0)
    assert 0 < frac[0] < 1 and c[0] > 50.0
    assert not sieve_bbox(c, np.array([1000.0]), R, (W, H))[0]
    assert sieve_bbox(np.array([1296.0]), np.array([1024.0]), np.array([200.0]), (W, H))[0]
    # paper rule keeps centroids in [r, L - r] only
    keep = sieve_paper(np.array([100.0, 400.0, 2500.0]), np.array([1000.0] * 3), 370.0, (W, H))
    assert keep.tolist() == [False, True, False]


# --- frame rate ---------------------------------------------------------------------------
def test_paper_eq17_inconsistency():
    assert framerate.paper_fps(500, 700, 100) == pytest.approx(2.0)
    r = framerate.paper_r_for_printed_value()
    assert r == pytest.approx(207.1, abs=0.1)
    assert framerate.paper_fps(500, 700, r) == pytest.approx(3.5)
    assert "2.00 fps" in framerate.paper_inconsistency_note()


def test_frame_rate_planner():
    plan = framerate.plan_frame_rate(500, 700, 100, sightings=2)
    assert plan["fps"] == 2 and plan["sightings_at_fps"] >= 2
    # blur and margins shrink the window and raise the rate; 7 fps gives 6+ sightings
    plan = framerate.plan_frame_rate(500, 700, 100, sightings=6, exposure_s=0.002, margin_mm=10,
                                     mm_per_px=0.27, processing_s=0.02)
    assert plan["window_mm"] == pytest.approx(700 - 200 - 1 - 20)
    assert plan["fps"] == 7 and plan["feasible"]
    assert any("blur" in n for n in plan["notes"])
    # brute force: no phase of a lump gets fewer sightings than promised
    fps, v, w = plan["fps"], 500.0, plan["window_mm"]
    for phase in np.linspace(0, v / fps, 50, endpoint=False):
        x = phase + np.arange(0, 40) * v / fps
        assert ((x >= 0) & (x <= w)).sum() >= plan["sightings_at_fps"]
    assert not framerate.plan_frame_rate(500, 700, 100, sightings=7, processing_s=0.5)["feasible"]


# --- de-duplication ------------------------------------------------------------------------
def test_tracker_one_target_per_lump(sim):
    s, retired, members = run_arrays(sim)
    ev = evaluate_members(members, len(sim["truth"]["lump"]), sim["seen"])
    assert ev["duplicates"] == 0 and ev["misses"] == 0 and ev["merges"] == 0
    assert ev["spurious_targets"] == 0
    assert s.dropped["edge"] > 0


def test_paper_rule_merges_and_duplicates(sim):
    _, _, members = run_arrays(sim, dedup="paper")
    ev = evaluate_members(members, len(sim["truth"]["lump"]), sim["seen"])
    assert ev["duplicates"] > 0 and ev["merges"] > 0


def test_paper_rule_compares_distances_only():
    d = PaperDedup(f_mm_per_count=0.05, delta_mm=5.0)
    d.update(np.array([[0.0, 0.0, 50.0]]), 0)
    # belt moved 70 mm; a *different* lump 70 mm away sideways passes as the same
    labels, new = d.update(np.array([[0.0, 70.0, 50.0]]), 1400)
    assert not new[0] and labels[0] == 0


def test_fused_positions_beat_single_sightings(sim):
    s, retired, members = run_arrays(sim)
    f = sim["cal"].encoder_scale_mm_per_count
    d = sim["det"]
    tf = FrameTransform(sim["cal"])
    fused_err, single_err = [], []
    enc_of_frame = sim["frames"]["encoder"]
    for t in retired:
        ids = np.asarray(members[t.id])
        lump = np.bincount(ids[ids >= 0]).argmax()
        tx, ty = truth_at(sim, np.array([lump]), np.array([t.encoder]), f)
        fused_err.append(math.hypot(t.x_belt_mm - tx[0], t.y_belt_mm - ty[0]))
        j = s.tracker.members[t.id][0]        # the first sighting, carried to the same reading
        p, _ = tf.pixels_to_belt(d["u"][j:j + 1], d["v"][j:j + 1], d["height"][j:j + 1])
        p = p[0, 0] + float(tf.travel_mm(t.encoder, enc_of_frame[d["frame"][j]])), p[0, 1]
        single_err.append(math.hypot(p[0] - tx[0], p[1] - ty[0]))
    ratio = np.sqrt(np.mean(np.square(fused_err)) / np.mean(np.square(single_err)))
    assert ratio < 0.8


def test_tracker_handles_ambiguity_with_assignment():
    """Two lumps close together (touching 60 mm lumps) swap nothing and stay two targets."""
    tr = BeltTracker(0.05, (-1000.0, 1000.0), TrackerConfig())
    for k in range(6):
        e = k * 1400
        xy = np.array([[-300.0 + 70 * k, 0.0], [-300.0 + 70 * k + 60.0, 1.0]])
        det, conf, _ = tr.update(xy, np.array([20.0, 20.0]), np.array([30.0, 30.0]),
                                 np.array([1, 0]), e, k)
        assert len(set(det.tolist())) == 2
    assert tr.size == 2


# --- motion and targeting ------------------------------------------------------------------
def test_intercept_is_a_fixed_point(cal):
    ik, lim = ScalarIK(cal.robot), MotionLimits()
    q0 = ik(0.0, 0.0, -800.0)
    p = cal.belt_to_robot_points([[-300.0, 150.0, 60.0]])[0]
    bd = cal.belt_to_robot[:3, 0]
    sol = solve_intercept(ik, q0, tuple(p), tuple(bd), 500.0, lim)
    assert sol is not None
    t_check = move_time_s(q0, ik(*sol.point_mm), lim) + lim.latency_s
    assert t_check == pytest.approx(sol.t_s, abs=2e-4)
    assert np.allclose(sol.point_mm, p + 500.0 * sol.t_s * bd)
    # trapezoid: a long move is limited by v_max, a short one by a_max
    assert move_time_s([0, 0, 0], [90, 0, 0], lim) == pytest.approx(90 / 300 + 300 / 3000 + lim.settle_s)
    assert move_time_s([0, 0, 0], [3, 0, 0], lim) == pytest.approx(2 * math.sqrt(3 / 3000) + lim.settle_s)


def test_queue_picks_expires_and_removes(cal):
    tf = FrameTransform(cal)
    gate = SafetyGate(cal)
    q = TargetQueue(tf, gate, pick_classes=[1])
    q.add([0, 1, 2], [-400.0, -200.0, 0.0], [150.0, 200.0, 250.0], [50.0, 60.0, 40.0], [1, 1, 0])
    assert q.size == 2 and q.stats["not_a_pick_class"] == 1
    q0 = ScalarIK(cal.robot)(0.0, 200.0, -800.0)
    pick = q.plan(q0, 0.0, 500.0)
    assert pick is not None and pick.target == 1   # the most downstream lump is the most urgent
    assert gate.command(pick.command.target_mm)[0] is not None
    q.done(pick.target, success=True)
    assert q.ids().tolist() == [0]
    # the belt carries the rest out of the workspace: it expires
    assert q.expire(5000.0, 500.0) == [0] and q.size == 0


def test_sorter_plans_safe_picks_on_a_stream(sim):
    """A simulated pick loop: every planned command passes the gate and is reachable."""
    s = Sorter(sim["cal"], pick_classes=[1])
    q = ScalarIK(sim["cal"].robot)(0.0, 200.0, -750.0)
    busy_until, picks = 0.0, 0
    for k, (args, _) in enumerate(frame_inputs(sim)):
        s.frame(*args, frame=k, t_s=k / 7.0)
        if k / 7.0 >= busy_until:
            p = s.plan(q)
            if p is not None:
                assert sim["cal"].robot.reachable(np.array(p.command.target_mm), 2.0)
                s.queue.done(p.target, True)
                q = list(p.command.joints_deg)
                busy_until = k / 7.0 + p.t_s + 0.3
                picks += 1
    assert picks > 50
    assert s.queue.stats["picked"] == picks


# --- CLI ------------------------------------------------------------------------------------
def test_cli_end_to_end(tmp_path):
    out = tmp_path / "sim"
    assert sortcal_main(["simulate-stream", "-o", str(out), "--lumps", "150", "--seed", "4"]) == 0
    for name in ("stream.csv", "truth.csv", "calibration.json"):
        assert (out / name).exists()
    tgt = tmp_path / "targets.csv"
    assert sortcal_main(["replay", str(out / "calibration.json"), str(out / "stream.csv"),
                         "-o", str(tgt)]) == 0
    lines = tgt.read_text().splitlines()
    assert lines[0] == "target,frame,encoder,x_belt,y_belt,height,sightings,class"
    assert len(lines) - 1 == 150
    assert sortcal_main(["replay", str(out / "calibration.json"), str(out / "stream.csv"),
                         "-o", str(tmp_path / "p.csv"), "--dedup", "paper"]) == 0
    stream = read_stream(out / "stream.csv")
    assert stream["n_detections"] == len(stream["truth_id"])


def test_cli_bad_input_names_row_and_field(tmp_path, capsys):
    sim_dir = tmp_path / "sim"
    sortcal_main(["simulate-stream", "-o", str(sim_dir), "--lumps", "5"])
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,encoder,u,v,radius_px,height,class\n0,100,10,10,5,20,coal\n1,abc,,,,,\n")
    assert sortcal_main(["replay", str(sim_dir / "calibration.json"), str(bad), "-o",
                         str(tmp_path / "o.csv")]) == 2
    err = capsys.readouterr().err
    assert "row 2" in err and "encoder" in err
    bad.write_text("frame,encoder,u,v,radius_px,class\n")
    assert sortcal_main(["replay", str(sim_dir / "calibration.json"), str(bad), "-o",
                         str(tmp_path / "o.csv")]) == 2
    assert "height" in capsys.readouterr().err
    # readings a 32-bit unsigned counter cannot give: named, nothing written
    for reading in (2**32, -1, 2**70):
        bad.write_text("frame,encoder,u,v,radius_px,height,class\n0,100,10,10,5,20,coal\n"
                       f"1,{reading},,,,,\n")
        assert sortcal_main(["replay", str(sim_dir / "calibration.json"), str(bad), "-o",
                             str(tmp_path / "o.csv")]) == 2
        err = capsys.readouterr().err
        assert "row 2" in err and "encoder" in err and str(reading) in err
        assert not (tmp_path / "o.csv").exists()
    # unusable numbers are dropped and counted, not fatal (not exit 2); since round 10 a replay
    # whose every detection was dropped says its empty targets file is no result (exit 3)
    bad.write_text("frame,encoder,u,v,radius_px,height,class\n0,100,nan,10,5,20,coal\n"
                   "1,200,99999,10,5,20,\n")
    assert sortcal_main(["replay", str(sim_dir / "calibration.json"), str(bad), "-o",
                         str(tmp_path / "o.csv")]) == 3
    err = capsys.readouterr().err
    assert "nonfinite" in err and "out_of_image" in err
    assert "no target from 2 detections" in err
    # an empty belt (frames without detections) is a usable replay: exit 0, an empty file
    bad.write_text("frame,encoder,u,v,radius_px,height,class\n0,100,,,,,\n1,200,,,,,\n")
    assert sortcal_main(["replay", str(sim_dir / "calibration.json"), str(bad), "-o",
                         str(tmp_path / "o.csv")]) == 0
    assert "no target" not in capsys.readouterr().err
    assert not (tmp_path / "o.csv").read_text().splitlines()[1:]


def test_camera_xyz_detections_match_pixels(cal):
    """A camera-frame detection lands where its pixel does (same ray, same height plane);
    belt stopped (same reading) so the same lumps are seen three times."""
    p_belt = np.array([[-1500.0, 200.0, 60.0], [-1300.0, 90.0, 40.0]])
    P = np.c_[p_belt, np.ones(2)] @ np.linalg.inv(cal.camera_to_belt).T
    xyz = P[:, :3] * np.array([[1.1], [0.9]])          # anywhere along the ray
    s1, s2 = Sorter(cal, with_queue=False), Sorter(cal, with_queue=False)
    uv = cal.camera.project(P[:, :3])
    rp = 50.0 * cal.camera.K[0, 0] / P[:, 2]
    for k in range(3):
        s1.frame(77, uv[:, 0], uv[:, 1], rp, p_belt[:, 2], [1, 0], frame=k)
        s2.frame_xyz(77, xyz, np.full(2, 50.0) * np.array([1.1, 0.9]), p_belt[:, 2], [1, 0], frame=k)
    a, b = s1.finish(), s2.finish()
    assert len(a) == len(b) == 2
    for ta, tb in zip(a, b, strict=False):
        assert ta.x_belt_mm == pytest.approx(tb.x_belt_mm, abs=1e-6)
        assert ta.y_belt_mm == pytest.approx(tb.y_belt_mm, abs=1e-6)


def test_tracker_config_reads_calibration_uncertainty(cal):
    from runtime.tracker_config import tracker_config_from_calibration
    import copy
    c = copy.copy(cal)
    c.covariance = {"names": ["encoder.scale", "tool.x"], "matrix": np.diag([0.01 ** 2, 1.0])}
    c.extra = {"runtime": {"gate_min_mm": 12.0}}
    cfg = tracker_config_from_calibration(c)
    assert cfg.scale_rel_sigma == pytest.approx(0.01) and cfg.gate_min_mm == 12.0


def test_sorter_sieve_matches_sieve_bbox(cal):
    """The pipeline's fused validation + sieve keeps exactly what sieve_bbox keeps."""
    rng = np.random.default_rng(5)
    u, v = rng.uniform(-50, 2650, 500), rng.uniform(-50, 2100, 500)
    r, h = rng.uniform(-5, 500, 500), rng.uniform(-5, 450, 500)
    s = Sorter(cal, with_queue=False)
    res = s.frame(0, u, v, r, h, np.zeros(500, dtype=int))
    valid = (u >= 0) & (u <= 2591) & (v >= 0) & (v <= 2047) & (r > 0) & (h >= 0) & (h <= 400)
    expect = valid & sieve_bbox(u, v, r, cal.camera.image_size)
    kept = res.det_track >= 0
    assert (kept | (s.tracker.stats["suppressed"] > 0)).sum() >= 0
    assert not (kept & ~expect).any()
    assert kept.sum() + s.tracker.stats["suppressed"] == expect.sum()
    assert s.dropped["edge"] == (valid & ~expect).sum()


@pytest.mark.parametrize("min_hits", [1, 2, 3])
def test_queue_gets_every_confirmed_pick_class_lump(sim, min_hits):
    s = Sorter(sim["cal"], pick_classes=[1], tracker_config=TrackerConfig(min_hits=min_hits))
    n_conf = 0
    for k, (args, _) in enumerate(frame_inputs(sim)[:400]):
        res = s.frame(*args, frame=k)
        n_conf += len(res.confirmed)
    qs = s.queue.stats
    assert n_conf > 50
    assert qs["queued"] + qs["not_a_pick_class"] == n_conf


def test_queue_positions_track_the_fused_estimate(sim):
    """Queued targets end with the tracker's final fused position (deferred refresh included)."""
    s = Sorter(sim["cal"], pick_classes=[1])
    final = {}
    checked = 0
    for k, (args, _) in enumerate(frame_inputs(sim)[:600]):
        res = s.frame(*args, frame=k)
        for t in res.retired:
            final[t.id] = t.x_belt_mm - t.travel_mm
        if k % 10 == 0:
            s._apply_pending()
            q = s.queue
            for row in q.Q[:q.size]:
                tid = int(row[0])
                if tid in final:
                    assert row[1] == pytest.approx(final[tid], abs=1e-9)
                    checked += 1
    assert checked > 5


def test_simulate_stream_from_the_calibration_cell(tmp_path):
    pytest.importorskip("studies.cell")
    out = tmp_path / "cellsim"
    assert sortcal_main(["simulate-stream", "-o", str(out), "--lumps", "80", "--seed", "2",
                         "--from-cell"]) == 0
    assert sortcal_main(["replay", str(out / "calibration.json"), str(out / "stream.csv"),
                         "-o", str(tmp_path / "t.csv")]) == 0
    assert len((tmp_path / "t.csv").read_text().splitlines()) - 1 == 80


def test_copies_marks_every_later_pixel_sent_again():
    """pipeline._copies against the pairwise rule: a detection at exactly the pixel of an
    earlier one (in the frame's order after sorting) is a copy; equal u alone is not."""
    from runtime.pipeline import _copies
    rng = np.random.default_rng(7)
    for trial in range(300):
        n = int(rng.integers(2, 40))
        u, v = rng.uniform(0, 2591, n), rng.uniform(0, 2047, n)
        if trial % 3 == 0:                      # integer centroids: many equal u, a few pairs
            u, v = np.round(u / 400.0), np.round(v / 900.0)
        if trial % 5 == 0:
            j = rng.integers(0, n, 2)
            u[j[1]], v[j[1]] = u[j[0]], v[j[0]]  # a row sent twice (or the same row)
        if trial % 7 == 0:
            u[0], u[-1] = 0.0, -0.0              # equal as numbers
            v[-1] = v[0]
        pairs = {}
        for i in range(n):
            pairs.setdefault((u[i] + 0.0, v[i] + 0.0), []).append(i)
        expected = sum(len(g) - 1 for g in pairs.values())
        mask = _copies(u, v)
        assert (0 if mask is None else int(mask.sum())) == expected
        if mask is not None:                    # exactly one of each group of copies kept
            kept = {(u[i] + 0.0, v[i] + 0.0) for i in np.nonzero(~mask)[0]}
            assert kept == set(pairs) and int((~mask).sum()) == len(pairs)

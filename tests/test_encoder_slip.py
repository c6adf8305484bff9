"""A slipping encoder wheel (round 12, slip16): the camera measures the belt's travel against
the count (runtime/slip.py), one correction for tracker, belt motion and picks; picks in flight
amended; exit status honest. Streams from studies.stream with a slipping wheel, judged against
the truth's belt travel (studies.line)."""
import numpy as np
import pytest

from studies.stream import StreamConfig

SLIP = {"slip_at_s": 10.0, "slip_for_s": 8.57, "slip_under": 0.3}   # frames 70–130


def line_run(lumps=120, blind=None, **settings):
    from studies.bench.runtime_line import stream_of
    from studies.line import LineConfig, run_line, summary, truth_of
    from studies.stream import simulate_stream
    sim = simulate_stream(StreamConfig(lumps=lumps, **settings))
    if blind is not None:
        keep = (sim["det"]["frame"] < blind[0]) | (sim["det"]["frame"] >= blind[1])
        sim["det"] = {k: v[keep] for k, v in sim["det"].items()}
    stream, truth = stream_of(sim), truth_of(sim)
    res = run_line(sim["cal"], stream, truth, LineConfig())
    return res, summary(res, truth, stream)


def test_travel_error_is_the_shift_most_lumps_agree_on_net_of_their_parallax():
    from runtime import slip
    rng = np.random.default_rng(3)
    pred = np.column_stack([rng.uniform(-800, -100, 6), rng.uniform(0, 400, 6)])
    hr = np.column_stack([rng.uniform(20, 100, 6), rng.uniform(30, 90, 6)])
    k = 4.4e-4                                        # parallax per mm of height (κ/H)
    moved = np.full(6, 50.0)                          # the count's travel since each sighting
    true_step = 71.4                                  # the belt's: 21.4 mm lost
    det = pred.copy()
    det[:, 0] += true_step * (1 - k * hr[:, 0]) - moved
    det = np.vstack([det, [[-450.0, 200.0]]])         # a spurious blob
    det_hr = np.vstack([hr, [[50.0, 60.0]]])
    tol = (np.array([15.0, 15.0]), np.array([0.3, 0.3]))
    err, rows, samples = slip.travel_error(pred, moved, hr, det, det_hr, 90.0, *tol, k)
    assert err == pytest.approx(21.4, abs=1e-6) and len(rows) == 6
    err0, _, _ = slip.travel_error(pred, moved, hr, det, det_hr, 90.0, *tol, 0.0)
    assert err0 < 20.0                                # without the parallax: short of it
    # lumps that do not agree on one shift (a scrambled frame): no measurement
    scrambled = det[:6] + np.array([[0, 0], [15, 0], [30, 0], [45, 0], [60, 0], [-15, 0]])
    assert slip.travel_error(pred, moved, hr, scrambled, hr, 90.0, *tol, k)[0] is None


def test_a_watch_carries_a_slip_over_a_gap_and_says_when_none_bridged_it():
    from runtime import slip
    w = slip.SlipWatch()
    assert w.frame(1.5, 0, 71.0, 10) == 0.0 and not w.slipping      # jitter: no slip
    # one frame whose count moved but fell short: a slip at once, at that frame's rate
    assert w.frame(21.0, 10, 50.0, 11) == 21.0 and w.rate == pytest.approx(50 / 71)
    assert not w.unconfirmed
    assert w.frame(21.0, 10, 50.0, 12) == 21.0 and w.rate == pytest.approx(50 / 71)
    guess = w.frame(None, None, 50.0, 13, belt_step_mm=71.0)        # unmeasured: the belt's step
    assert guess == pytest.approx(21.0) and w.extrapolated == 1
    w.frame(21.0, 11, 50.0, 14)                                     # a lump seen before the gap
    assert w.unbridged == 0
    w.frame(None, None, 50.0, 15, belt_step_mm=71.0)
    w.frame(21.0, 15, 50.0, 16)                                     # only lumps seen since
    assert w.unbridged == 1 and w.unbridged_mm == pytest.approx(21.0)
    assert w.frame(0.3, 16, 71.0, 17) == 0.0 and not w.slipping and w.rate == 1.0
    assert w.episodes == [[11, 16, pytest.approx(126.0)]]
    # a latch that repeated the last count once, then caught up: no rate but 1
    assert w.frame(71.0, 17, 0.0, 30) == 71.0 and w.rate == 1.0 and w.unconfirmed
    assert w.frame(-71.0, 17, 142.0, 31) == -71.0 and w.rate == pytest.approx(1.0)


@pytest.mark.parametrize("settings", [SLIP, {**SLIP, "slip_for_s": 3.0, "slip_under": 0.6}],
                         ids=["30%-8.6s", "60%-3s"])
def test_a_slipping_wheel_loses_no_lump_and_aims_every_pick_at_its_lump(settings):
    """Before (main): a 30 % slip over 60 frames lost 13 of 300 lumps and put one in two
    targets (exit 3); the picks made during and after it were aimed where the count put the
    lumps (studies.bench.encoder_slip: pick error max 67 mm, 4 of 85 missed)."""
    res, s = line_run(**settings)
    assert s["lost_lumps"] == 0 and s["duplicate_targets"] == 0 and s["already_picked"] == 0
    # a grasp between the slip's onset and the first frame after it cannot be amended (no frame
    # has seen the slip yet): off by up to the share lost of a frame's travel (21 mm here)
    err = np.asarray(res.errors_mm)
    assert s["dispatched"] >= 25 and (err > 15.0).sum() <= 1 and err.max() < 30.0
    sl = res.sorter.slip
    lost_mm = settings["slip_under"] * settings["slip_for_s"] * 500.0
    assert sl.correction_mm == pytest.approx(lost_mm, rel=0.01) and sl.unbridged == 0


def test_a_steady_belt_is_never_corrected():
    res, s = line_run()
    assert res.sorter.slip.frames == 0 and res.sorter.slip.extrapolated == 0
    assert res.amended == res.withdrawn == 0 and s["miss"] == 0


def test_a_slip_no_lump_in_view_could_measure_is_flagged(capsys):
    """The camera sees nothing for 3 s in the middle of the slip: the travel over that gap is
    guessed from the slip's rate, and no lump seen before it comes back to tell: exit 3."""
    from runtime.cli import encoder_slip
    res, _ = line_run(blind=(90, 111), **SLIP)
    assert res.sorter.slip.unbridged >= 15
    assert encoder_slip(res.sorter, "replay") == 3
    assert "slipped with no lump in view" in capsys.readouterr().err


def test_sortcal_run_cancels_and_resends_amended_targets():
    """An amended pick goes to the controller as a cancel of the target sent and a new target
    (a new id: the controller de-duplicates by id) for the same lump and grasp instant; a
    withdrawn one is only cancelled, its lump back in the queue; none within 50 ms of its grasp
    (the controller may be grasping it)."""
    from dataclasses import replace
    from types import SimpleNamespace

    from runtime.picks import Pick
    from runtime.run import JsonLog, LineProcess
    from runtime.safety import SafeCommand

    class Link:
        def __init__(self):
            self.wire = []

        def cancel(self, i):
            self.wire.append(("cancel", i))

        def send_target(self, msg, now):
            self.wire.append(("target", msg["id"], msg["lump"], msg["encoder_grasp"]))

    def pick(target, t_grasp):
        return Pick(target, 0, 1.0, t_grasp, 1000, (10.0, 20.0, 30.0),
                    SafeCommand((1.0, 2.0, 3.0), (1.0, 2.0, 3.0), ()))

    a, b, c = pick(5, 2.0), pick(6, 2.0), pick(7, 1.53)
    proc = LineProcess.__new__(LineProcess)
    proc.link, proc.log, proc.t, proc.enc, proc._next_id = Link(), JsonLog(None), 1.5, 900, 100
    proc.counts = {"amended": 0, "withdrawn": 0}
    proc.sent = {i: {"type": "target", "id": i, "lump": p.target, "encoder_grasp": 1000,
                     "t_grasp_s": p.t_grasp_s} for i, p in ((51, a), (52, b), (53, c))}
    proc.picks = {51: a, 52: b, 53: c}
    proc._msg_of_lump = {5: 51, 6: 52, 7: 53}
    reported = []
    proc.sorter = SimpleNamespace(
        amendments=lambda: [(a, replace(a, encoder_grasp=1234)), (b, None), (c, replace(c, encoder_grasp=9))],
        report=lambda p, ok, encoder_now=None: reported.append((p.target, ok)))
    proc._amend()
    assert proc.link.wire == [("cancel", 51), ("target", 101, 5, 1234), ("cancel", 52)]
    assert proc._msg_of_lump[5] == 101 and 51 not in proc.picks and proc.picks[101].encoder_grasp == 1234
    assert reported == [(6, False)] and proc.counts == {"amended": 1, "withdrawn": 1}
    assert 53 in proc.picks                      # 30 ms before its grasp: left as sent


STAND = {"slip_for_s": 1.0, "slip_under": 1.0}          # the wheel stands for 1 s


@pytest.mark.parametrize("slip_at_s", [72 / 7, 88 / 7], ids=["at-frame-72", "at-frame-88"])
def test_a_wheel_that_stops_is_seen_on_its_first_frame(slip_at_s):
    """Before: stopping at frame 72, the robots' readings a few mm short (fed to the belt
    motion as agreeing) bent it, the frame that measured 64 mm lost was refused as a glitch,
    the slip went unseen and every later pick was 500 mm off (6 misses of 31); stopping at
    frame 88, its first frame's count (the latch jitter) waited a frame to be believed and the
    pick in flight grasped before the next missed by 134 mm."""
    res, s = line_run(slip_at_s=slip_at_s, **STAND)
    assert res.sorter.slip.correction_mm == pytest.approx(500.0, abs=5.0)
    err = np.asarray(res.errors_mm)
    assert s["miss"] == 0 and err.max() < 12.0 and s["dispatched"] >= 28


def test_a_grasp_the_slips_end_could_make_wrong_unamended_is_postponed():
    """The wheel stands for 0.7 s: a pick planned while it stood, grasped 0.05–0.1 s after
    the last frame before the slip ended, missed by 49 mm (the controller's count ran on at
    the belt's speed, the sorter's amendment came a frame late). Now, while the wheel slips,
    a grasp whose count may be more than POSTPONE_MM off before any amendment reaches it is
    moved to just after a frame."""
    res, s = line_run(slip_at_s=12.0, slip_for_s=0.7, slip_under=1.0)
    err = np.asarray(res.errors_mm)
    assert s["miss"] == 0 and err.max() < 12.0 and s["dispatched"] >= 28
    assert res.sorter.plan_stats["postponed"] >= 1

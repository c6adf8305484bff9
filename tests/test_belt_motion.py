"""Issue 15: the belt-motion estimator against the true belt (runtime/belt_motion.py) and the
prediction benchmark's helper (studies/bench/belt_prediction.py)."""
from __future__ import annotations

import math

import numpy as np

from runtime.belt_motion import BeltMotion, BeltMotionLimits
from studies.bench.belt_prediction import prediction_errors, readings, scenarios, summarise

SIGMA_MM = 0.5                      # the stream's latch jitter: 10 counts at 0.05 mm/count


def _belt(v_of_t, seconds, seed=0, fps=7.0):
    """Frame and plan-call readings of a belt whose speed is ``v_of_t`` (mm/s), with jitter."""
    rng = np.random.default_rng(seed)
    frames = np.arange(0.0, seconds, 1.0 / fps)
    t = np.sort(np.concatenate([frames, frames + rng.uniform(0.1, 0.9, len(frames)) / fps]))
    fine = np.arange(0.0, seconds + 1.0, 1e-3)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v_of_t(fine[1:]) + v_of_t(fine[:-1])) * 1e-3)])
    x = np.interp(t, fine, s) + rng.normal(0.0, SIGMA_MM, len(t))
    return t, x, (lambda tq: np.interp(tq, fine, s))


def test_steady_belt_speed_noise_is_that_of_the_long_history():
    """A 500 mm/s belt with 0.5 mm of latch jitter: the speed's noise is bounded by the
    least-squares slope over the 3 s history (σ/√Σ(t−t̄)²), not by the 0.45 s fit (4.6 mm/s)."""
    t, x, truth = _belt(lambda tt: np.full_like(tt, 500.0), 120.0)
    e = prediction_errors(BeltMotion(), t, x, truth, warmup_s=4.0)
    hist = t[(t >= 10.0) & (t < 13.0)]                     # the readings of one full history
    sigma_v = SIGMA_MM / math.sqrt(np.sum((hist - hist.mean()) ** 2))
    rms_v = math.sqrt(np.mean(e["speed"] ** 2))
    assert rms_v < 2.0 * sigma_v, (rms_v, sigma_v)          # ≈ 0.09 mm/s; the old fit: 4.6
    # travel 0.5 s ahead: within a millimetre (the old fit: p99 14 mm, 200 counts at worst)
    assert np.percentile(np.abs(e["h=0.5"]), 99) < 0.5 and np.abs(e["h=0.5"]).max() < 1.0
    assert e["unknown"] == 0


def test_steady_belt_rarely_takes_a_change_and_never_an_acceleration():
    t, x, _ = _belt(lambda tt: np.full_like(tt, 500.0), 120.0, seed=3)
    m = BeltMotion()
    accel = []
    for ti, xi in zip(t, x, strict=True):
        m.observe(ti, xi)
        if ti > 4.0:
            accel.append(abs(m.a))
    assert m.stats["changes"] <= 0.01 * len(t)              # 3σ tests: a few false alarms
    assert np.percentile(accel, 99) < 5.0                   # the old fit: up to ±94 mm/s²


def test_ramp_is_followed_without_lag():
    """Steady 500 mm/s, then +300 mm/s² for 3 s, then steady. From 0.5 s after each change the
    estimate is the short-window one (speed within 15 mm/s, 0.25 s travel within 5 mm); from 1 s
    on the whole ramp or the new steady speed is fitted: within 5 mm/s and 1.5 mm (the old
    0.45 s fit: up to 15 mm/s and 6 mm), the acceleration within 10 % in the ramp's middle."""
    def v(tt):
        return (500.0 + 300.0 * np.clip(tt - 5.0, 0.0, 3.0))
    for seed in (1, 2, 3):
        t, x, truth = _belt(v, 12.0, seed=seed)
        m = BeltMotion()
        for ti, xi in zip(t, x, strict=True):
            m.observe(ti, xi)
            base = m.predict_travel(ti)
            err_v = abs(m.speed_mm_s() - v(np.array([ti]))[0]) if ti > 1.0 else 0.0
            err_x = abs(m.predict_travel(ti + 0.25) - base - (truth(ti + 0.25) - truth(ti)))
            if 5.5 <= ti < 6.0 or 8.5 <= ti < 9.0:
                assert err_v < 15.0 and err_x < 5.0, (seed, ti, err_v, err_x)
            if 6.0 <= ti <= 7.75 or 9.0 <= ti:
                assert err_v < 5.0 and err_x < 1.5, (seed, ti, err_v, err_x)
            if 6.5 <= ti <= 7.5:
                assert abs(m.a - 300.0) < 30.0, (seed, ti, m.a)
        assert m.stats["changes"] >= 2                       # the ramp's start and end


def test_stop_and_start_are_followed_and_a_stopped_belt_reads_zero():
    def v(tt):
        return (np.where((tt > 5.0) & (tt < 8.0), 0.0, 500.0))
    t, x, _ = _belt(v, 12.0, seed=2)
    m = BeltMotion()
    for ti, xi in zip(t, x, strict=True):
        m.observe(ti, xi)
        if 5.8 <= ti < 8.0:
            assert m.stopped and m.speed_mm_s() == 0.0
        if ti >= 8.8:
            assert abs(m.speed_mm_s() - 500.0) < 10.0
    assert m.stats["stops"] == 1 and m.stats["starts"] == 1


def test_larger_jitter_than_assumed_falls_back_to_the_short_window():
    """When the readings are noisier than ``jitter_sigma_mm`` says, the long fits fail their
    tests and the estimate is the short-window one: it still follows the belt."""
    t, x, truth = _belt(lambda tt: np.full_like(tt, 500.0), 30.0, seed=4)
    x = x + np.random.default_rng(9).normal(0.0, 1.0, len(x))      # 1.1 mm σ in all
    lim = BeltMotionLimits()
    e = prediction_errors(BeltMotion(lim), t, x, truth, warmup_s=2.0)
    assert np.sqrt(np.mean(e["speed"] ** 2)) < 20.0


def test_prediction_errors_measures_against_the_truth():
    """The helper: an estimator that is off by 10 mm/s shows 10·h mm at each horizon."""
    class Off:
        def __init__(self):
            self.t = self.x = None

        def observe(self, t, x):
            self.t, self.x = t, x
            return True

        def speed_mm_s(self):
            return 510.0

        def predict_travel(self, t):
            return self.x + 510.0 * (t - self.t)

    t = np.arange(0.0, 10.0, 1 / 7)
    errs = prediction_errors(Off(), t, 500.0 * t, lambda tq: 500.0 * np.asarray(tq))
    assert np.allclose(errs["h=0.1"], 1.0) and np.allclose(errs["h=0.5"], 5.0)
    assert np.allclose(errs["speed"], 10.0, atol=1e-6) and errs["steady"].all()
    row = summarise(errs)
    assert abs(row["h=0.25"]["rms"] - 2.5) < 1e-9 and row["predictions"] == len(errs["speed"])


def test_bench_scenarios_cover_issue_14_and_slip():
    names = set(scenarios())
    assert {"steady_0.5", "ramps_0.2-1.5", "stops", "reversals_2000", "glitches_1%", "slip"} <= names
    t, x, truth = readings("slip", scenarios()["slip"], 25.0)
    assert abs((truth(10.5) - truth(9.5)) - (500.0 - 10.0)) < 1e-6     # 10 mm lost at 10 s


def test_encoder_grasp_error_against_the_true_belt(tmp_path):
    """The hour's helper: predicted encoder_grasp minus the true reading at t_grasp, across the
    counter's wrap."""
    import json

    from studies.bench.line_processes import encoder_grasp_error
    start = 2**32 - 50
    (tmp_path / "belt.csv").write_text("t_s,travel_mm,encoder\n0.0,0.0,%d\n1.0,500.0,%d\n"
                                       % (start, (start + 10000) % 2**32))
    events = [{"event": "target", "t_grasp_s": 0.5, "encoder_grasp": (start + 5000 + 12) % 2**32},
              {"event": "outcome", "t_grasp_s": 0.5, "encoder_grasp": 0},
              {"event": "target", "t_grasp_s": 1.0, "encoder_grasp": (start + 10000 - 4) % 2**32}]
    (tmp_path / "run.jsonl").write_text("".join(json.dumps(e) + "\n" for e in events))
    err = encoder_grasp_error(tmp_path / "run.jsonl", tmp_path / "belt.csv", 0.05)
    assert err["targets"] == 2 and err["max"] == 12.0 and abs(err["mean"] - 4.0) < 1e-9
    assert abs(err["rms"] - ((144 + 16) / 2) ** 0.5) < 1e-9

"""Per-target comparison of the line simulator and the link (studies.line_compare): on a belt
sparse enough that the robot is never saturated, the link must pick exactly the lumps the line
simulator picks, target by target; the reasons for a difference are read from the sorter's log."""
import json

import pytest

from studies.line_compare import compare, read_run_log


@pytest.fixture(scope="module")
def sparse(tmp_path_factory):
    from calib.calfile import load_calibration
    from runtime.replay import read_stream
    from studies.line import LineConfig, read_truth, run_line
    from studies.line_compare import line_sim_picks
    from studies.stream import StreamConfig, simulate_stream, write_stream
    d = tmp_path_factory.mktemp("sparse")
    # ≈ 150 s of belt at 0.5 m/s with a 400 mm mean gap: ≈ 70 gangue lumps, a robot that
    # could pick several times as many
    paths = write_stream(simulate_stream(StreamConfig(lumps=200, seed=21, gap_mean_mm=400.0)), d)
    cal = load_calibration(paths["calibration"])
    stream = read_stream(paths["stream"])
    truth = read_truth(paths["truth"], paths["belt"], cal)
    sim = line_sim_picks(run_line(cal, stream, truth, LineConfig()))
    import numpy as np
    tab = np.genfromtxt(paths["belt"], delimiter=",", names=True)
    return cal, stream, (tab["t_s"], tab["encoder"].astype(np.int64)), sim, d


@pytest.mark.parametrize("encoder", ["pushed", "stream", pytest.param("controller", marks=pytest.mark.slow)])
def test_unsaturated_link_picks_what_the_line_simulator_picks(sparse, encoder):
    from studies.bench.line import run_line
    cal, stream, belt, sim, d = sparse
    log, picks = d / f"run-{encoder}.jsonl", []
    out = run_line(cal, stream, "tcp", belt=belt, encoder=encoder, log_path=str(log), picks_out=picks)
    link = sorted(({"target": p["target"], "t_dispatch_s": p["t_dispatch_s"], "t_grasp_s": p["t_grasp_s"],
                    "outcome": p["outcome"]} for p in picks), key=lambda p: p["t_grasp_s"])
    cmp = compare(sim, link, read_run_log(log), t_end_s=float(stream["t_s"][-1]))
    assert cmp["line_simulator_picked"] > 50
    # the robot is never busy when a lump comes: no lump waits until it has gone
    assert out["expired_in_queue"] == 0 and out["expired"] == 0
    assert cmp["line_simulator_only"] == 0 and cmp["link_only"] == 0, json.dumps(cmp)[:2000]
    assert cmp["both"] == cmp["line_simulator_picked"]


def test_reasons_are_read_from_the_log(tmp_path):
    """Each kind of difference is told apart: missed, expired at the controller (with its
    reason), no outcome, passed out of reach in the sorter's queue while the robot was busy
    with another lump or with one both picked; the first divergence is the first pick that
    differs."""
    events = [{"event": "target", "id": 1, "lump": 10}, {"event": "outcome", "id": 1, "result": "miss"},
              {"event": "target", "id": 2, "lump": 11},
              {"event": "outcome", "id": 2, "result": "expired",
               "reason": "cannot reach it before its deadline"},
              {"event": "target", "id": 3, "lump": 12},
              {"event": "expired_in_queue", "t_s": 5.0, "lumps": [13, 14]}]
    log = tmp_path / "run.jsonl"
    log.write_text("".join(json.dumps(e) + "\n" for e in events))
    ok = "success"
    sim = [{"target": t, "t_grasp_s": g, "outcome": ok} for t, g in
           [(1, 0.5), (10, 1.0), (11, 2.0), (12, 3.0), (13, 4.0), (14, 5.0), (2, 6.0)]]
    link = [{"target": 1, "t_dispatch_s": 0.2, "t_grasp_s": 0.5, "outcome": ok},
            {"target": 10, "t_dispatch_s": 0.8, "t_grasp_s": 1.0, "outcome": "miss"},
            {"target": 20, "t_dispatch_s": 3.6, "t_grasp_s": 3.8, "outcome": ok},   # instead of 13
            {"target": 2, "t_dispatch_s": 4.9, "t_grasp_s": 5.2, "outcome": ok},    # 14's slot
            {"target": 30, "t_dispatch_s": 9.0, "t_grasp_s": 9.5, "outcome": ok}]   # after the end
    cmp = compare(sim, link, read_run_log(log), t_end_s=8.0)
    why = {r["target"]: r["why"] for r in cmp["line_simulator_only_targets"]}
    assert why == {10: "sent, missed",
                   11: "sent, expired at the controller (cannot reach it before its deadline)",
                   12: "sent, no outcome",
                   13: "never sent: passed out of reach in the sorter's queue (robot busy with another lump)",
                   14: "never sent: passed out of reach in the sorter's queue (robot busy with a lump both "
                       "picked)"}
    assert cmp["link_only"] == 1 and cmp["link_after_end"] == 1 and cmp["both"] == 2
    # same lumps in the same order until the third pick (the link's miss of 10 is an attempt)
    assert cmp["first_divergence"] == {"pick": 2, "t_s": 2.0, "line_simulator": 11, "link": 20,
                                       "t_grasp_line_simulator": 2.0, "t_grasp_link": 3.8}


@pytest.fixture(scope="module")
def saturated(tmp_path_factory):
    """≈ 30 s of the goal's belt (a lump per ≈ 121 mm): more gangue than the robot can pick,
    so every pick starts when the last one ends, and a difference in one pick's timing carries
    into all the later ones."""
    import numpy as np

    from calib.calfile import load_calibration
    from runtime.replay import read_stream
    from studies.line import LineConfig, read_truth, run_line
    from studies.line_compare import line_sim_picks
    from studies.stream import StreamConfig, simulate_stream, write_stream
    d = tmp_path_factory.mktemp("saturated")
    paths = write_stream(simulate_stream(StreamConfig(lumps=120, seed=99)), d)
    cal = load_calibration(paths["calibration"])
    stream = read_stream(paths["stream"])
    truth = read_truth(paths["truth"], paths["belt"], cal)
    # the reference reads the robot's encoder as controller-sim does: its own, without jitter
    sim = line_sim_picks(run_line(cal, stream, truth, LineConfig(jitter_counts=0.0)))
    tab = np.genfromtxt(paths["belt"], delimiter=",", names=True)
    return cal, stream, (tab["t_s"], tab["encoder"].astype(np.int64)), sim


FIRST_PICKS = 8
BOUND_S = 0.5e-3


@pytest.mark.parametrize("encoder", ["pushed", pytest.param("controller", marks=pytest.mark.slow)])
def test_saturated_link_grasps_when_the_line_simulator_does(saturated, encoder):
    """The reference models the controller the link drives (the bin joints it commands, its
    conveyor tracking) and the sorter plans from when the controller says its robot is free:
    the first picks are the same lumps, started and grasped at the same instants within
    0.5 ms. (Before, the link fell behind by 1–2 ms a pick and compounded: 9.6 ms at the
    eighth pick on this belt.) Later the two schedules part: a difference of a count in a
    reading compounds too (studies/line_compare.py)."""
    from studies.bench.line import run_line
    cal, stream, belt, sim = saturated
    picks = []
    run_line(cal, stream, "tcp", belt=belt, encoder=encoder, picks_out=picks)
    link = sorted(picks, key=lambda p: p["t_grasp_s"])
    assert len(sim) > FIRST_PICKS and len(link) > FIRST_PICKS
    got = [(a["target"], b["target"], round((b["t_dispatch_s"] - a["t_dispatch_s"]) * 1e3, 3),
            round((b["t_grasp_s"] - a["t_grasp_s"]) * 1e3, 3)) for a, b in zip(sim, link, strict=False)]
    first = got[:FIRST_PICKS]
    assert all(a == b for a, b, _, _ in first), first
    assert all(o == "success" for o in (p["outcome"] for p in link[:FIRST_PICKS])), first
    worst = max(max(abs(ds), abs(dg)) for _, _, ds, dg in first)
    assert worst <= BOUND_S * 1e3, first

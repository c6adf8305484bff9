"""Tests for the Cramér–Rao bound of the joint method (studies.crb)."""
from __future__ import annotations

import numpy as np
import pytest

from calib.joint import NoiseModel
from studies import crb
from studies.cell import make_cell


def _obs_without_noise(cell):
    return [{k: v for k, v in o.items() if k not in ("pixel", "tcp", "joints_deg", "camera_xyz")}
            for o in cell.session["observations"]]


def test_noise_cell_fixes_truth_and_layout_and_redraws_noise():
    a, b = crb.make_noise_cell(None, 0), crb.make_noise_cell(None, 1)
    ref = make_cell(seed=0)
    for c in (a, b):    # the truth is make_cell's truth for the same seed
        np.testing.assert_allclose(c.belt_to_robot, ref.belt_to_robot)
        np.testing.assert_allclose(c.camera_to_belt, ref.camera_to_belt)
        assert c.encoder_scale_mm_per_count == ref.encoder_scale_mm_per_count
        np.testing.assert_allclose(c.true_robot.forearm, ref.true_robot.forearm)
        np.testing.assert_allclose(c.true_robot.joint_offset_deg, ref.true_robot.joint_offset_deg)
    # same targets, same readings, same held-out targets; different measurements
    np.testing.assert_allclose(a.targets_belt, b.targets_belt)
    assert _obs_without_noise(a) == _obs_without_noise(b)
    np.testing.assert_allclose(a.validation["target_robot"], b.validation["target_robot"])
    pa = [o["pixel"] for o in a.session["observations"] if "pixel" in o]
    pb = [o["pixel"] for o in b.session["observations"] if "pixel" in o]
    assert len(pa) == len(pb) and not np.allclose(pa, pb)
    ta = [o["joints_deg"] for o in a.session["observations"] if o["type"] == "touch"]
    tb = [o["joints_deg"] for o in b.session["observations"] if o["type"] == "touch"]
    assert not np.allclose(ta, tb)
    # reproducible
    c = crb.make_noise_cell(None, 1)
    assert c.session["observations"] == b.session["observations"]


def test_true_state_reproduces_noise_free_observations():
    """With no measurement noise the joint model at the constructed true state fits exactly:
    this checks the state (belt, camera, scale, Delta vector, target reference readings)."""
    cell = crb.make_noise_cell(None, 0, touch_noise_mm=0.0, pixel_noise_px=0.0,
                               joint_resolution_deg=0.0)
    pred = crb.crb_prediction(cell, noise=NoiseModel())
    # whitened by 0.25 mm and 0.3 px; residuals are rounding of the session file (1e-4)
    assert pred["whitened_ms"] < 1e-6
    # ... and with noise, the whitened residuals at the truth are unit-variance noise
    noisy = crb.make_noise_cell(None, 5)
    ms = crb.crb_prediction(noisy)["whitened_ms"]
    assert 0.7 < ms < 1.3


def test_bound_grows_with_noise_and_sits_above_the_sighting_floor():
    base = crb.crb_prediction(make_cell(seed=2))
    noisy = crb.crb_prediction(make_cell(seed=2, touch_noise_mm=0.5))
    assert noisy["rms_mm"] > 1.3 * base["rms_mm"]
    assert base["rms_mm"] > base["sighting_rms_mm"] > 0
    assert np.all(base["mse_mm2"] >= base["sighting_mse_mm2"])
    cov = base["cov"]
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) > 0)


def test_joint_method_is_efficient_on_the_default_cell():
    """Goal: the joint method's RMS error within 1.2× of the bound (fixed truth, 30 draws)."""
    r = crb.run_crb_study(n_draws=30)
    assert r["n_ok"] == 30
    assert r["ratio"] <= 1.2
    assert r["ratio"] > 0.85          # far below the bound would mean a wrong bound
    assert r["calibration_part_ratio"] <= 1.3
    assert r["empirical_floor_rms_mm"] == pytest.approx(r["predicted_sighting_rms_mm"], rel=0.1)


@pytest.mark.slow
def test_joint_efficiency_60_draws_on_a_2_worker_cluster():
    from studies.montecarlo import start_client
    client, cluster = start_client(2)
    try:
        r = crb.run_crb_study(n_draws=60, client=client)
    finally:
        client.close()
        cluster.close()
    assert r["n_ok"] == 60
    assert 0.85 < r["ratio"] <= 1.2


def test_cli_crb_and_figures_with_it(tmp_path, capsys):
    import json

    from calib.cli import main
    from studies import montecarlo as mc

    out = tmp_path / "crb.json"
    assert main(["study", "crb", "-o", str(out), "--draws", "4", "--workers", "0",
                 "--no-progress"]) == 0
    r = json.loads(out.read_text())
    assert r["n_ok"] == 4 and r["condition"] == "default" and len(r["per_draw_rms_mm"]) == 4
    assert r["predicted_rms_mm"] > 0 and 0.5 < r["ratio"] < 2.0
    # figures from a results file written without a cluster, plus the bound study
    results = tmp_path / "r.csv"
    store = mc.ResultStore(results)
    store.append(mc.run_cell("default", 0, ["joint", "traditional"]))
    store.close()
    fig_dir = tmp_path / "figs"
    assert main(["study", "figures", str(results), "-o", str(fig_dir), "--crb", str(out)]) == 0
    assert (fig_dir / "joint_vs_cramer_rao.png").stat().st_size > 10_000
    assert "Fixed-truth" in (fig_dir / "tables.md").read_text()

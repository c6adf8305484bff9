"""The virtual cell produces sessions as a commissioning engineer would collect them."""
import numpy as np

from calib.session import session_from_dict
from kinematics.belt import encoder_delta
from studies.cell import make_cell


def test_seeded_and_configurable():
    a, b = make_cell(seed=5, n_validation=10), make_cell(seed=5, n_validation=10)
    assert a.session == b.session
    c = make_cell(seed=6, n_validation=10)
    assert c.session != a.session
    d = make_cell(seed=5, n_targets=8, n_touches=20, n_validation=10, belt_yaw_deg=3.0)
    s = session_from_dict(d.session)
    assert s.counts()["targets"] == 8 and s.counts()["touch"] == 20
    assert abs(np.degrees(np.arctan2(d.belt_to_robot[1, 0], d.belt_to_robot[0, 0])) - 3.0) < 0.01


def test_touches_follow_the_truth_and_the_pendant_shows_the_nominal_model():
    cell = make_cell(seed=2, n_validation=10)
    s = session_from_dict(cell.session)
    t = s.touches
    # where the real robot was: FK_true(joints) is within touch noise of the carried target
    real = cell.true_robot.fk(t.joints_deg)
    ref = cell.targets_belt[t.target]
    travel = cell.encoder_scale_mm_per_count * encoder_delta(t.encoder, cell.encoder_ref)
    belt = ref + np.column_stack([travel, np.zeros((len(t), 2))])
    target = belt @ cell.belt_to_robot[:3, :3].T + cell.belt_to_robot[:3, 3]
    err = np.linalg.norm(real - target, axis=1)
    assert 0.15 < np.sqrt(np.mean(err ** 2) / 3) < 0.4          # σ ≈ 0.25 mm per axis
    assert np.allclose(cell.nominal.fk(t.joints_deg), t.tcp_mm, atol=1e-3)
    # pendant TCPs are off by the robot's own errors: mm-level
    assert 0.3 < np.median(np.linalg.norm(t.tcp_mm - real, axis=1)) < 10
    counts = np.bincount(t.target)
    assert counts.min() >= 1 and counts.max() <= 3 and counts[0] >= 2
    assert set(np.unique(s.target_height_mm)) <= {0.0, 50.0, 100.0, 150.0}


def test_wrapping_encoder():
    cell = make_cell(seed=1, encoder_wrap=True, n_validation=10)
    enc = np.array([o["encoder"] for o in cell.session["observations"]])
    assert enc.max() > 2 ** 32 - 10 ** 6 and enc.min() < 10 ** 6
    assert (enc >= 0).all() and (enc < 2 ** 32).all()


def test_held_out_targets_are_reachable_and_in_view():
    cell = make_cell(seed=3, n_validation=50)
    v = cell.validation
    assert cell.true_robot.reachable(v["target_robot"]).all()
    assert cell.camera.in_image(v["pixel"]).all()
    assert v["height"].min() >= 0 and v["height"].max() <= 150


def test_noise_seed_redraws_only_the_noise():
    a = make_cell(seed=3, noise_seed=1, n_validation=5)
    b = make_cell(seed=3, noise_seed=2, n_validation=5)
    assert np.allclose(a.targets_belt, b.targets_belt)
    assert np.allclose(a.validation["target_robot"], b.validation["target_robot"])
    assert np.allclose(a.belt_to_robot, b.belt_to_robot)
    assert a.session["observations"] != b.session["observations"]
    assert [o["encoder"] for o in a.session["observations"]] == \
        [o["encoder"] for o in b.session["observations"]]

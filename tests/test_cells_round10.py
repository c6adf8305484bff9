"""Round 10 field sweep over cells unlike the default (cells12): bunched touches, a noisy
pendant, a noisy camera, a strongly distorted lens, ...

Each test failed before its fix; the figures are in docs/bench-trust.md ("round 10, cells12")."""
import numpy as np

from calib.session import session_from_dict
from studies.cell import make_cell


def test_the_uncertainty_context_profiles_targets_through_a_strongly_distorted_lens():
    """k1 −0.35: the context's Gauss–Newton profile of the targets started from (0, 0), where
    the lens folds the far targets' pixels; it ran off by 2.2 m and the grasp-error map of
    `sortcal uncertainty` (and of `commission next`) said 1–8 m where the held-out errors are
    0.35 mm. It starts from the targets the observations give through the stored chain."""
    from calib.joint import solve_joint
    from calib.uncertainty.context import build_context
    cell = make_cell(seed=0, dist=(-0.35, 0.15, 0.0, 0.0, -0.03), n_validation=1)
    s = session_from_dict(cell.session)
    res = solve_joint(s)
    ctx = build_context(s, res.calibration)
    assert np.abs(ctx.state.targets - res.state.targets).max() < 1e-3
    stored = np.sqrt(np.diag(np.asarray(res.calibration.covariance["matrix"])))
    assert np.allclose(np.sqrt(np.diag(ctx.cov_laplace)), stored, rtol=0.02)
    assert not ctx.notes


def test_a_camera_twice_as_noisy_as_assumed_is_found_with_one_sighting_per_target():
    """0.6 px pixels (the fit assumes 0.3), one sighting per target: the rise test took the
    pixels' residual sum as χ² on their redundancy, but their rows fix their targets (the
    eigenvalues of I − H there are well below 1) and the sum grew by 1.2–1.5 where the σ²
    grew 4×: on these seeds the pixels kept 0.3 px and u95 covered 73 / 76 % (exit 0). The
    test and the estimate now weigh the sum by those eigenvalues (calib.lsq.hat_block)."""
    from calib.joint import solve_joint
    for seed in (1, 7):
        cell = make_cell(seed=seed, pixel_noise_px=0.6, n_validation=100)
        cal = solve_joint(session_from_dict(cell.session)).calibration
        assert 0.45 < cal.residuals["noise_estimated"]["pixel_px"] < 0.8
        assert _coverage(cal, cell) > 0.9


def _coverage(cal, cell):
    from studies.evaluate import physical_errors_mm
    e = physical_errors_mm(cal, cell)
    return float(np.mean(e["error_mm"] <= e["u95_mm"]))


def test_hat_block_diagonal_is_the_leverages():
    from calib import lsq
    from calib.joint import JointProblem
    s = session_from_dict(make_cell(seed=3, n_validation=1).session)
    p = JointProblem.from_session(s)
    lin = p.linearize(p.initial_state)
    rows = np.arange(0, len(lin.r), 7)
    H = lsq.hat_block(lin, p.n_targets, rows)
    assert np.allclose(np.diag(H), lsq.leverages(lin, p.n_targets)[rows], atol=1e-10)
    assert np.allclose(H, H.T, atol=1e-10)

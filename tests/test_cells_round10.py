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

"""``calibrate``'s workspace check takes the fit's own uncertainty context
(calib.uncertainty.context.context_from_fit) instead of rebuilding it from the stored
calibration (build_context: re-linearised, targets profiled): the same context, the same bound."""
import numpy as np
import pytest

from calib.joint import solve_joint
from calib.precision import workspace_bound
from calib.session import session_from_dict
from calib.uncertainty.context import build_context, context_from_fit
from studies.cell import make_cell


@pytest.mark.parametrize("overrides", [{"seed": 3, "misplaced_touches": 2},   # outliers excluded
                                       {"seed": 1, "touch_noise_mm": 2.0}])   # noise re-estimated
def test_the_fits_context_is_the_rebuilt_one(overrides):
    s = session_from_dict(make_cell(n_validation=1, n_targets=15, n_touches=35, **overrides).session)
    result = solve_joint(s)
    cal = result.calibration
    fitted, rebuilt = context_from_fit(result), build_context(s, cal)
    if "misplaced_touches" in overrides:
        assert cal.residuals["outliers"], "the cell should have flagged outliers"
    assert fitted.names == rebuilt.names and fitted.dof == rebuilt.dof
    assert fitted.sigma2_hat == pytest.approx(rebuilt.sigma2_hat, rel=1e-9)
    np.testing.assert_allclose(fitted.cov_laplace, rebuilt.cov_laplace, rtol=1e-5,
                               atol=1e-9 * np.abs(rebuilt.cov_laplace).max())
    np.testing.assert_allclose(fitted.state.targets[:, 1], rebuilt.state.targets[:, 1], atol=1e-6)
    np.testing.assert_array_equal(fitted.problem.keep, rebuilt.problem.keep)
    assert fitted.problem.noise == rebuilt.problem.noise and fitted.problem.loss.kind == "linear"
    assert result.problem.loss.kind == "huber"          # the fit's problem is left as it was
    a, b = workspace_bound(s, cal, ctx=fitted), workspace_bound(s, cal, ctx=rebuilt)
    assert a.to_dict() == b.to_dict()

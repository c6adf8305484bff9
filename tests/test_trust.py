"""Trust in the joint fit: gross encoder errors, non-convergence, impossible geometry,
unidentified directions, duplicated sightings (issue 11)."""
import copy

import numpy as np
import pytest

from calib.joint import solve_joint
from calib.session import session_from_dict
from studies.cell import make_cell
from studies.evaluate import physical_errors_mm

CORRUPTIONS = {"small int": lambda e: 1000, "large int": lambda e: 2 ** 32 - 5,
               "sign flip": lambda e: 2 ** 32 - e}


def _mean_error(result, cell):
    return float(np.nanmean(physical_errors_mm(result.calibration, cell)["error_mm"]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_corrupted_encoder_reading_is_flagged_and_harmless(seed):
    cell = make_cell(seed=seed, n_validation=80)
    clean = _mean_error(solve_joint(session_from_dict(cell.session)), cell)
    obs = cell.session["observations"]
    for kind in ("touch", "sight"):
        i = [k for k, o in enumerate(obs) if o["type"] == kind][3]
        oracle_doc = copy.deepcopy(cell.session)       # the reading simply left out
        del oracle_doc["observations"][i]
        oracle = _mean_error(solve_joint(session_from_dict(oracle_doc)), cell)
        for name, corrupt in CORRUPTIONS.items():
            doc = copy.deepcopy(cell.session)
            doc["observations"][i]["encoder"] = corrupt(obs[i]["encoder"])
            r = solve_joint(session_from_dict(doc))
            flagged = {o["observation"] for o in r.residuals["outliers"]}
            assert i in flagged and len(flagged) <= 3, (kind, name, flagged)
            assert i in {o["observation"] for o in r.residuals["encoder_screen"]}
            err = _mean_error(r, cell)
            # within 10 % of the clean fit, or as good as the session without that reading
            # (leaving one observation out can cost more than 10 % on a small cell)
            assert err <= 1.10 * clean or err <= 1.02 * oracle, (kind, name, err, clean, oracle)


def test_clean_sessions_are_not_screened():
    for seed in range(3):
        cell = make_cell(seed=seed, n_validation=10)
        r = solve_joint(session_from_dict(cell.session))
        assert "encoder_screen" not in r.residuals

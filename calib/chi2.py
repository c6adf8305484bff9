"""χ² quantiles and tail probabilities without importing scipy.stats.

``scipy.stats`` takes 0.7–1.9 s to import, more than a whole calibration of 10,000
observations; ``scipy.special`` (already loaded by scipy.sparse) takes about 0.1 s. These are
the expressions ``scipy.stats.chi2`` itself evaluates, so the results are bit-identical
(tests/test_trust.py checks it).
"""
from __future__ import annotations

import logging

import numpy as np

log = logging.getLogger(__name__)


def ppf(q, dof):
    """The q-quantile of χ² with ``dof`` degrees of freedom (scipy.stats.chi2.ppf)."""
    from scipy.special import gammaincinv
    return 2 * gammaincinv(np.asarray(dof, dtype=float) / 2, q)


def sf(x, dof):
    """P(χ²_dof > x) (scipy.stats.chi2.sf)."""
    from scipy.special import chdtrc
    return chdtrc(dof, x)

"""Identifiability at the solution: which parameter directions the data cannot pin down.

The whitened Jacobian of all global parameters (gauge-fixed ones included) is reduced by the
Schur complement over the targets; its eigen-decomposition, in "typical" units (1 mm, 1 mrad,
1e-3 of the encoder scale), shows the directions the data leave loose. Each loose direction is
named by its largest components, e.g. "tool z and belt height (plane offset) move together".
"""
from __future__ import annotations

import logging

import numpy as np

from calib import lsq
from calib.params import GAUGE_FIXED, LABELS, NAMES, TYPICAL

log = logging.getLogger(__name__)

UNIDENTIFIABLE_STD = 100.0  # posterior std (typical units: 100 mm or 100 mrad) = free
WEAK_STD = 1.0             # ... beyond which it is weakly identified (> 1 mm or 1 mrad)


def describe(vector, names) -> str:
    v = np.asarray(vector) / np.max(np.abs(vector))
    big = [i for i in np.argsort(-np.abs(v)) if abs(v[i]) >= 0.3][:4]
    words = [LABELS.get(names[i], names[i]) for i in big]
    if len(big) == 1:
        return f"{words[0]} alone"
    lead = np.sign(v[big[0]])
    together = [w for i, w in zip(big, words, strict=False) if np.sign(v[i]) == lead]
    against = [w for i, w in zip(big, words, strict=False) if np.sign(v[i]) != lead]
    text = " and ".join(together) + (" move together" if len(together) > 1 else "")
    if against:
        text += ("; " if len(together) > 1 else " ") + "against " + " and ".join(against)
    return text


def unidentified(information, names, scale) -> list:
    """Directions of the *solved* parameters (gauge held fixed) that ``information`` (data
    alone, or data and priors) does not pin down: std beyond :data:`UNIDENTIFIABLE_STD`
    typical units. Each is {"words", "std_typical_units" (None: no information at all),
    "components"}."""
    return [{"words": describe(vec, names),
             "std_typical_units": None if not np.isfinite(std) else float(std),
             "components": {names[i]: round(float(vec[i]), 3)
                            for i in np.argsort(-np.abs(vec))[:4]}}
            for std, vec in free_directions(information, scale)]


def free_directions(information, scale) -> list:
    """(std, unit vector in typical units) of each direction :func:`unidentified` reports, in
    its order: the eigenvectors of ``information`` in typical units (``scale`` per parameter)
    with std beyond :data:`UNIDENTIFIABLE_STD` (inf: no information at all)."""
    S_typ = information * scale[:, None] * scale[None, :]
    evals, evecs = np.linalg.eigh(S_typ)
    top = max(evals[-1], 1e-300) if len(evals) else 1.0
    out = []
    for lam, vec in zip(evals, evecs.T, strict=True):
        std = 1 / np.sqrt(lam) if lam > 1e-12 * top else np.inf
        if std > UNIDENTIFIABLE_STD:
            out.append((std, vec))
    return out


def analyse(problem, state, blocks=None, keep=None) -> dict:
    """Summary dict: condition number, free and weak directions in words (gauge included),
    the ``unidentified`` directions of the solved parameters, gauge and priors. ``blocks`` and
    ``keep``: the fit's (re-estimated noise, outliers excluded), default the problem's."""
    active = [i for i, n in enumerate(NAMES) if n in problem.solved or n in GAUGE_FIXED]
    if not problem.with_delta:
        active = [i for i in active if NAMES[i] in problem.solved]
    cols = np.array(active)
    lin = problem.linearize(state, columns=cols, blocks=blocks, keep=keep)
    T = len(problem.session.target_ids)
    A, _, B, D, _ = lsq.normal_equations(lin, np.ones(len(lin.r)), T)
    S, _ = lsq.schur(A, B, D)
    scale = TYPICAL[cols]
    S_typ = S * scale[:, None] * scale[None, :]
    evals, evecs = np.linalg.eigh(S_typ)
    names = [NAMES[i] for i in cols]
    top = max(evals[-1], 1e-300)
    directions = []
    for lam, vec in zip(evals, evecs.T, strict=False):
        std = 1 / np.sqrt(lam) if lam > 1e-12 * top else np.inf
        if std < WEAK_STD:
            continue
        kind = "unidentifiable" if std > UNIDENTIFIABLE_STD else "weak"
        directions.append({"kind": kind, "std_typical_units": None if not np.isfinite(std) else float(std),
                           "words": describe(vec, names),
                           "components": {names[i]: round(float(vec[i]), 3)
                                          for i in np.argsort(-np.abs(vec))[:4]}})
    solved = [i for i, n in enumerate(names) if n in problem.solved]
    S_solved = S[np.ix_(solved, solved)]
    sv = np.sqrt(np.clip(np.linalg.eigvalsh(S_solved * np.outer(scale[solved], scale[solved])), 0, None))
    prior_dominated = []
    if len(problem.prior_names):
        cov_data = np.linalg.pinv(S_solved, hermitian=True)
        for name, sigma in zip(problem.prior_names, problem.prior_sigma, strict=False):
            j = [names[i] for i in solved].index(name)
            data_std = float(np.sqrt(max(cov_data[j, j], 0)))
            if data_std > 0.5 * sigma:
                prior_dominated.append({"name": name, "data_std": data_std, "prior_std": float(sigma)})
    return {
        "unidentified": unidentified(S_solved + lin.prior_J[:, solved].T @ lin.prior_J[:, solved],
                                     [names[i] for i in solved], scale[solved]),
        "unidentified_by_data": unidentified(S_solved, [names[i] for i in solved],
                                             scale[solved]),
        "solved": len(problem.solved),
        "condition_number": float(sv[-1] / sv[0]) if sv[0] > 0 else float("inf"),
        "gauge_fixed": {n: ("leg 1 defines the robot x axis" if n == "leg1.azimuth" else
                            "the platform only translates: a tool offset is a shift of the belt "
                            "frame, so it stays at nominal (commands are unaffected)")
                        for n in GAUGE_FIXED if problem.with_delta},
        "directions": directions,
        "prior_dominated": prior_dominated,
    }

"""Shared builders for tests: a tiny valid session to break in one place at a time."""
import copy
import functools

from studies.cell import make_cell


@functools.lru_cache(maxsize=None)
def _cell(seed=0, sighting="pixel", n_targets=10, n_touches=22, n_validation=40):
    return make_cell(seed=seed, sighting=sighting, n_targets=n_targets, n_touches=n_touches,
                     n_validation=n_validation)


def small_cell(**kw):
    return _cell(**kw)


def session_doc(**kw) -> dict:
    """A fresh deep copy of a small simulated session (safe to mutate)."""
    return copy.deepcopy(_cell(**kw).session)

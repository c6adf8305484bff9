"""The guided loop's faults round 11 left (docs/benchmarks.md, commission16): a 2 mm pendant read
as outliers, a `done` that holds only with a lucky noise re-estimate, cells that cannot reach
the tolerance, a camera block whose sightings disagree with the touches."""
from __future__ import annotations

from calib.noise import NoiseModel
from calib.session import session_from_dict


def _session(**cell):
    from studies.cell import make_cell
    return session_from_dict(make_cell(**cell).session)


def test_a_2mm_pendant_is_not_read_as_outliers_before_its_noise_is_estimated():
    """The robust scale is each kind's own: the old pooled median (the sightings' scale) flagged
    15 of these 20 honest touches and kept the touches at the assumed 0.25 mm."""
    from calib.joint import solve_joint
    res = solve_joint(_session(seed=1, touch_noise_mm=2.0, n_targets=10, n_touches=20,
                               sightings_per_target=3)).calibration.residuals
    assert sum(o["type"] == "touch" for o in res["outliers"]) <= 1
    assert 1.4 <= res["noise_estimated"]["touch_mm"] <= 2.8


def test_done_is_not_said_on_noise_re_estimated_below_the_assumed():
    """Told a pendant and a camera twice as coarse as they are, the fit re-estimates them
    finer; a bound within the tolerance only thanks to that is not `done` (the large Delta said
    done with 0.215 mm / 0.269 px against the true 0.25 / 0.3, held-out max 0.731 mm)."""
    from calib.commission.advice import advise
    session = _session(seed=0, n_targets=12, n_touches=24, sightings_per_target=3)
    told = NoiseModel(touch_mm=0.5, pixel_px=0.6)
    a = advise(session, tolerance_mm=3.0, noise=told)
    est = a.basis.calibration.residuals["noise_estimated"]
    assert est["touch_mm"] < 0.4 and est["pixel_px"] < 0.45      # the premise: re-estimated finer
    assert a.worst_u95_mm <= 3.0                                  # … and within the tolerance
    assert a.status == "continue"
    assert "below the assumed" in a.why and "--touch-noise" in a.why


def test_a_camera_too_coarse_for_the_tolerance_says_it_cannot_reach_it():
    """A 2 px camera (told): the lumps' own sightings leave more than T even with the
    calibration exact; the advice says so with the figure (it looped at 1.45 mm before)."""
    from calib.commission.advice import advise
    session = _session(seed=0, pixel_noise_px=2.0, n_targets=10, n_touches=16,
                       sightings_per_target=3)
    a = advise(session, tolerance_mm=0.6, noise=NoiseModel(pixel_px=2.0))
    doc = a.document()
    assert doc["status"] == "cannot_reach" and doc["reachable_u95_mm"] > 0.6
    assert "cannot be reached" in doc["why"] and doc["place"]       # a step is still given


def test_a_2mm_pendant_at_its_pace_says_it_cannot_reach_the_tolerance():
    """A 2 mm pendant (told) after 24 touches: 200 touches like these would still leave the
    bound above 0.6 mm."""
    from calib.commission.advice import advise
    session = _session(seed=1, touch_noise_mm=2.0, n_targets=12, n_touches=24,
                       sightings_per_target=3)
    a = advise(session, tolerance_mm=0.6, noise=NoiseModel(touch_mm=2.0))
    assert a.status == "cannot_reach" and a.reachable_u95_mm > 0.6
    assert "out of reach at this pace" in a.why


def _f5_off_guided():
    """A guided session (35 touches) on the field cell whose camera block is 5 % off in f, as
    the old advice collected it; its joint fit then blamed the touches (6.83 mm, 27× their σ)."""
    import json
    from pathlib import Path
    path = Path(__file__).parent / "data" / "commission" / "f5_off_guided_35_touches.json"
    return session_from_dict(json.loads(path.read_text()), str(path))


def test_why_says_the_cameras_sightings_disagree_with_the_touches():
    """A camera block 5 % off in f: `why` named the touches (or a noisy camera, "measure
    finer") and never the camera block."""
    from calib.commission.advice import _noisy_words, fit_basis
    words = _noisy_words(fit_basis(_f5_off_guided()), None)
    assert words.startswith("the camera's sightings disagree with the touches")
    assert "camera block (K, dist)" in words


def test_the_touches_alone_tell_a_wrong_camera_block_from_a_coarse_pendant():
    """Fitted without the sightings, the touches of the 5 %-off camera scatter as assumed
    (0.23 mm), a 2 mm pendant's do not."""
    from calib.commission.advice import NOISY_RATIO_ALONE, _touches_alone_sigma, fit_basis
    sigma, assumed = _touches_alone_sigma(fit_basis(_f5_off_guided()))
    assert sigma <= NOISY_RATIO_ALONE * assumed
    pendant = _session(seed=1, touch_noise_mm=2.0, n_targets=10, n_touches=20,
                       sightings_per_target=3)
    sigma, assumed = _touches_alone_sigma(fit_basis(pendant))
    assert sigma > NOISY_RATIO_ALONE * assumed

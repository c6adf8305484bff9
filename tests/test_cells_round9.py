"""Round 9 field sweep over cells unlike the default (cells10): a short counter, a noisy camera, ...

Each test failed before its fix; the figures are in docs/benchmarks.md ("round 9, cells10")."""
import numpy as np
import pytest

from calib.session import session_from_dict
from studies.cell import make_cell


@pytest.mark.parametrize("bits, mm_per_count", [(16, 0.5), (20, 0.05)])
def test_the_screen_takes_each_pair_of_readings_modulo_a_short_counter(bits, mm_per_count):
    """A 16-bit counter at 0.5 mm/count spans ±16 m: plenty for a target carried 2.3 m, but the
    session's 25 targets wrap it many times. Before, the screen measured every reading from the
    session's first and flagged good observations 1e8 mm 'apart' (1–3 per session, excluded)."""
    from calib.screen import screen_encoder
    for seed in range(3):
        cell = make_cell(seed=seed, encoder_bits=bits, encoder_scale_mm_per_count=mm_per_count,
                         n_validation=1)
        assert not screen_encoder(session_from_dict(cell.session)).flagged


def _coverage(cal, cell):
    from studies.evaluate import physical_errors_mm
    e = physical_errors_mm(cal, cell)
    return float(np.mean(e["error_mm"] <= e["u95_mm"]))


def test_pixels_noisier_than_assumed_are_found_with_one_sighting_per_target():
    """A camera of 1.5 px noise (the fit assumes 0.3): one sighting per target leaves the pixels
    too little redundancy at 0.3 px for the variance components, so their σ was held there and
    u95 covered 19–37 % of the held-out errors (exit 0). Now a scarce kind may rise above its
    assumed σ when its residuals show it (never fall below it)."""
    from calib.joint import solve_joint
    for seed in (0, 1):
        cell = make_cell(seed=seed, pixel_noise_px=1.5, n_validation=100)
        cal = solve_joint(session_from_dict(cell.session)).calibration
        assert 1.0 < cal.residuals["noise_estimated"]["pixel_px"] < 2.0
        assert _coverage(cal, cell) > 0.8
    # the default camera's pixels stay at the assumed σ: nothing shows them larger
    cell = make_cell(seed=2, n_validation=1)
    cal = solve_joint(session_from_dict(cell.session)).calibration
    assert cal.residuals["noise_estimated"]["pixel_px"] == 0.3


def test_a_pendant_finer_than_assumed_is_estimated_not_floored():
    """A 0.1 mm touch probe (the fit assumes 0.25 mm): the floor at half the assumed σ held the
    touches at 0.125 mm, the pixels' σ fell to 0.18–0.19 px against the true 0.3 to make up for
    it (σ̂² 0.6–0.77), and u95 covered 65–74 % on these cells (84 % over 30 cells). The floor
    now sits at a quarter, for residuals that vanish, and a re-estimate below it is not believed."""
    from calib.joint import solve_joint
    coverage = []
    for seed in (1, 2, 5):
        cell = make_cell(seed=seed, touch_noise_mm=0.1, n_validation=100)
        cal = solve_joint(session_from_dict(cell.session)).calibration
        assert 0.07 < cal.residuals["noise_estimated"]["touch_mm"] < 0.12
        assert cal.residuals["noise_estimated"]["pixel_px"] > 0.22
        assert "noise_floor" not in cal.residuals
        coverage.append(_coverage(cal, cell))
    assert np.mean(coverage) > 0.85


def test_a_high_camera_keeps_its_assumed_pixel_noise():
    """A camera 2 m above the belt (0.6 mm per pixel): its pixels have 10–20 rows of
    redundancy, enough for the old threshold (10) to re-estimate their σ, too few to do it
    well: 0.20 / 0.19 px against the true 0.3 on these seeds, u95 covering 62 / 83 %."""
    from calib.joint import solve_joint
    for seed in (5, 9):
        cell = make_cell(seed=seed, camera_height_mm=2000.0, n_validation=100)
        cal = solve_joint(session_from_dict(cell.session)).calibration
        assert cal.residuals["noise_estimated"]["pixel_px"] == pytest.approx(0.3)
        assert _coverage(cal, cell) > 0.78


def test_a_coarse_encoder_cell_touches_where_the_default_one_does():
    """The virtual cell jogged the belt 200–2000 *counts* between sightings: 10–100 mm at
    0.05 mm/count, 200–2000 mm at 1 mm/count, past the camera and into the workspace, so the
    touches of a coarse-encoder cell bunched downstream (median robot x +236 mm, against +12 mm)
    and its held-out p95 was 0.42 mm for 0.34. Now the jog is in mm; the default cell's draws are
    unchanged."""
    def touch_x(**figures):
        cell = make_cell(seed=2, n_validation=1, **figures)
        return np.array([o["tcp"][0] for o in cell.session["observations"] if o["type"] == "touch"])
    fine, coarse = touch_x(), touch_x(encoder_scale_mm_per_count=1.0)
    assert abs(np.median(coarse) - np.median(fine)) < 20.0
    assert np.median(fine) == pytest.approx(12.0, abs=1.0)     # the default cell as it was

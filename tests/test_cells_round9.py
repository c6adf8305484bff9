"""Round 9 field sweep over cells unlike the default (cells10): a short counter, ...

Each test failed before its fix; the figures are in docs/benchmarks.md ("round 9, cells10")."""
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

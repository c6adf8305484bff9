"""The pushed readings' clock offset under a transit delay (spec §12.6): in real time a push
was latched after the controller had heartbeat ``hb``, whose line time the link remembers, so
each push bounds the offset from above as its arrival bounds it from below; the estimate is
the middle. Before, the lower bound alone: a run whose first pushes all took ≈ 20 ms (a
loaded machine) planned its first pick ≈ 20 ms of belt short, refused as a −9.6 mm glitch."""
import pytest

from runtime.link import messages
from runtime.link.readings import PushedEncoder

OFFSET = 100.0            # controller clock − line clock (s)
COUNTS_S = 10000.0        # 0.5 m/s at 0.05 mm/count
BOOT = "b1"


class HeartbeatLink:
    """A link that remembers the clock each heartbeat carried (as ``SorterEnd`` does)."""
    connected = True
    on_push = None

    def __init__(self):
        self.clocks = {}

    def heartbeat_clock(self, seq):
        return self.clocks.get(seq)


def run(hb_transit_s, push_transit_s, sync=None, period_s=0.02, n=5):
    """Heartbeat 1 carries line time 0; a controller on its own clock receives it after
    ``hb_transit_s``, pushes at once and then every ``period_s``, each push arriving after
    ``push_transit_s``. Returns (the reading at the plan, the true count then, the encoder)."""
    clock = [0.0]
    link = HeartbeatLink()
    link.clocks[1] = 0.0
    enc = PushedEncoder(link, lambda: clock[0], 0.05, lambda r: r, sync=sync, timeout_s=0.01)
    enc._settled = True
    for k in range(n):
        t_latch = hb_transit_s + k * period_s
        clock[0] = t_latch + push_transit_s
        link.on_push(messages.reading(messages.PUSHED, int(round(t_latch * COUNTS_S)),
                                      t_latch + OFFSET, BOOT, hb=1))
    t_plan = clock[0]
    return enc.at(t_plan, COUNTS_S * 0.05), t_plan * COUNTS_S, enc


def test_symmetric_transit_is_cancelled_by_the_heartbeat_bound():
    """10 ms each way: the one-way estimate alone put every reading 20 ms late (10 mm short
    at 0.5 m/s: a glitch); the middle of the bounds is exact."""
    raw, truth, enc = run(0.010, 0.010)
    assert enc.offset_s() == pytest.approx(OFFSET, abs=1e-9)
    assert enc.offset_bound_s() == pytest.approx(0.010)
    assert abs(raw - truth) <= 1


@pytest.mark.parametrize("hb_s, push_s", [(0.0, 0.020), (0.020, 0.0), (0.003, 0.025)])
def test_any_split_of_the_round_trip_is_off_by_at_most_half_of_it(hb_s, push_s):
    """However the round trip's 20–28 ms is split, the reading is off by no more than half of
    it, as :meth:`offset_bound_s` says (the lower bound alone: by all of the push's transit)."""
    raw, truth, enc = run(hb_s, push_s)
    bound = enc.offset_bound_s()
    assert bound == pytest.approx(0.5 * (hb_s + push_s))
    assert abs(raw - truth) <= bound * COUNTS_S + 1
    assert abs(enc.offset_s() - OFFSET) <= bound + 1e-9


def test_a_controller_breaking_the_hb_promise_falls_back_to_the_lower_bound():
    """A push whose ``hb`` names a heartbeat with a later clock than its latch (upper bound
    below the lower one): the lower bound alone, as before."""
    clock = [0.0]
    link = HeartbeatLink()
    link.clocks[1] = 5.0
    enc = PushedEncoder(link, lambda: clock[0], 0.05, lambda r: r)
    clock[0] = 0.002
    link.on_push(messages.reading(messages.PUSHED, 0, OFFSET, BOOT, hb=1))
    assert enc.offset_s() == pytest.approx(OFFSET - 0.002) and enc.offset_bound_s() is None


def test_the_simulated_clock_keeps_the_one_way_estimate():
    """On the simulated clock the line clock stands while a message travels: no upper bound
    is taken (the heartbeats' clocks are the instants being planned, not when they left)."""
    _, _, enc = run(0.0, 0.020, sync=lambda: 0)
    assert enc.offset_bound_s() is None
    assert enc.offset_s() == pytest.approx(OFFSET - 0.020)


def test_the_link_remembers_each_heartbeats_clock():
    from runtime.link.client import HB_CLOCKS_KEPT, SorterEnd
    link = SorterEnd.__new__(SorterEnd)
    SorterEnd.__init__(link)
    link._transmit = lambda msg: True
    seqs = [link.heartbeat(0.1 * k, k) for k in range(HB_CLOCKS_KEPT + 5)]
    assert link.heartbeat_clock(seqs[-1]) == pytest.approx(0.1 * (HB_CLOCKS_KEPT + 4))
    assert link.heartbeat_clock(seqs[0]) is None           # only the last ones are kept
    link.heartbeat(0.05, 0)                                  # the clock does not run back
    assert link.heartbeat_clock(seqs[-1] + 1) == pytest.approx(0.1 * (HB_CLOCKS_KEPT + 4))

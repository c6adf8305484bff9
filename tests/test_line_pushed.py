"""Readings pushed by the controller (spec §12.6): the messages, the sorter's one-way clock
offset, stale and missing pushes (a dead peer, a link down), a stopped belt, a restarted
controller, the simulated clock's sync, and the controller-sim pushing over TCP at its period
on its own clock (OPC UA's subscription: test_line_run's pushed cases)."""
import heapq
import logging
import threading
import time

import pytest

from runtime.link import messages
from runtime.link.readings import PushedEncoder
from studies.controller_sim import Controller

BOOT = "b1"


def push(encoder, t_ctl, hb=0, boot=BOOT, **extra):
    return messages.reading(messages.PUSHED, encoder, t_ctl, boot, hb=hb, **extra)


def test_pushed_reading_and_subscription_are_checked():
    r = push(100, 1.5, hb=3, free_at=1.2, queued=0)
    assert messages.decode(messages.encode(r)) == r
    h = messages.hello("sorter", readings={"period_s": 0.01}, clock="wall")
    assert messages.decode(messages.encode(h))["readings"] == {"period_s": 0.01}
    for bad in ({**r, "hb": None}, {**r, "hb": 1.5}, {**h, "readings": {"period_s": 0}},
                {**h, "readings": {"period_s": "10ms"}}, {**h, "readings": 5}):
        with pytest.raises(messages.MessageError):
            messages.decode(messages.encode(bad))


class FakeLink:
    connected = True
    on_push = None


def make(clock, **kw):
    link = FakeLink()
    enc = PushedEncoder(link, lambda: clock[0], mm_per_count=0.05, wrap=lambda r: r, **kw)
    return link, enc


def test_a_reading_delivered_twice_is_one_push():
    """asyncua re-delivers a subscription's last value when it rebuilds a stale subscription:
    the same reading again is a repeat, not a push (the sorter must never count more pushes
    than the controller sent)."""
    clock = [10.0]
    link, enc = make(clock)
    r = push(100, 110.0, hb=1)
    link.on_push(r)
    clock[0] = 10.4
    link.on_push(dict(r))
    assert enc.counts["pushes"] == 1 and enc.counts["repeats"] == 1
    assert enc.offset_s() == pytest.approx(100.0)      # the late copy is no clock pair
    link.on_push(push(110, 110.5, hb=2))
    assert enc.counts["pushes"] == 2

def test_the_reading_variable_delivered_again_is_a_repeat_after_an_answer(pki):
    """On OPC UA a subscription starts with the ``Reading`` variable's value: asyncua re-creates
    one that published nothing for 1 s (on the simulated clock the readings come in the
    heartbeats' answers, so the variable stands) and a reconnect subscribes afresh. That value
    is then older than the answers since: not the sorter's latest, it was counted as one more
    push than the controller sent (``test_line_run``'s restart-opcua-pushed case, under load)."""
    import asyncio
    import json
    from types import SimpleNamespace

    from runtime.link.opcua import OpcuaLink

    handlers = []

    class Subscription:
        parameters = SimpleNamespace(RequestedPublishingInterval=0.0)

        async def subscribe_data_change(self, node, **kw):
            pass

    class Client:
        async def create_subscription(self, period, handler):
            handlers.append(handler)
            return Subscription()

    class Controller:
        async def get_child(self, name):
            return name

    link = OpcuaLink("opc.tcp://127.0.0.1:9", pki_dir=pki)        # nothing listens there
    try:
        link._idx = 2
        asyncio.run(link._subscribe(Client(), Controller()))
        clock = [10.0]
        enc = PushedEncoder(link, lambda: clock[0], 0.05, lambda r: r)
        pushed = json.dumps(push(100, 110.0, hb=1))
        handlers[0].datachange_notification(None, pushed, None)
        clock[0] = 10.5
        link._on_message({**messages.heartbeat(3), "ack": 2, "reading": push(110, 110.5, hb=2)})
        asyncio.run(link._subscribe(Client(), Controller()))     # re-created: the value again
        handlers[1].datachange_notification(None, pushed, None)
    finally:
        link.close()
    assert link.health["reading_replies"] == 1 and link.health["repeated_readings"] == 1
    assert enc.counts["pushes"] == 2 and enc.last is None
    assert enc.at(10.5, 0.0) == 110


def test_offset_extrapolation_dead_peer_and_restart(caplog):
    clock = [10.0]
    offset, speed = 100.0, 500.0            # controller clock − line clock; mm/s
    link, enc = make(clock)
    assert enc.at(10.0, speed) is None and enc.counts["missing"] == 1      # nothing pushed yet
    # pushes every 10 ms, each arriving after its own transit; the fastest one sets the offset
    for k, transit in enumerate([0.003, 0.001, 0.002, 0.004]):
        t_latch = 10.0 + 0.01 * k
        clock[0] = t_latch + transit
        link.on_push(push(int(round(t_latch * speed / 0.05)), t_latch + offset))
    assert enc.offset_s() == pytest.approx(offset - 0.001)
    t_plan = clock[0] + 0.02
    raw = enc.at(t_plan, speed)
    # the latest push carried to the planning instant; off by the fastest transit's travel
    assert abs(raw - t_plan * speed / 0.05) <= 0.001 * speed / 0.05 + 1
    # an older push overtaken by a newer one is not taken
    link.on_push(push(0, 10.0 + offset))
    assert enc.at(t_plan, speed) == raw
    # a dead peer: no push for 0.2 s → stale, counted, logged once, nothing planned
    caplog.set_level(logging.WARNING, logger="runtime.link.readings")
    clock[0] += 0.2
    assert [enc.at(clock[0], speed) for _ in range(3)] == [None] * 3
    assert enc.counts["stale"] == 3
    assert sum("pushed reading is" in r.getMessage() for r in caplog.records) == 1
    # a restarted controller: its clock starts again; the offset is estimated afresh
    link.on_push(push(777, 0.5, boot="b2"))
    assert enc.counts["clock_resets"] == 1 and enc.offset_s() == pytest.approx(0.5 - clock[0])
    assert enc.at(clock[0], speed) == 777


def test_a_stopped_belt_is_not_stale():
    """The controller keeps pushing the same count with new time stamps: readings stay fresh
    and the extrapolation at speed 0 gives the count itself."""
    clock = [0.0]
    link, enc = make(clock)
    for k in range(50):
        clock[0] = 0.01 * k + 0.0005
        link.on_push(push(4242, 0.01 * k + 7.0))
        assert enc.at(clock[0], 0.0) == 4242
    assert enc.counts["stale"] == enc.counts["missing"] == 0


def test_free_at_and_queued():
    clock = [1.0]
    link, enc = make(clock)
    link.on_push(push(1, 1.0, free_at=1.3, queued=0))
    assert enc.at(1.0, 0.0) == 1 and enc.free_at() == pytest.approx(1.3)
    link.on_push(push(1, 1.001, free_at=1.3, queued=2))       # targets still queued: unknown
    assert enc.at(1.0, 0.0) == 1 and enc.free_at() is None


def test_simulated_clock_waits_for_a_push_after_the_heartbeat():
    """On a simulated clock the sorter sends its clock (heartbeat seq 7) and takes a reading
    only once a push latched after the controller had it arrives (hb ≥ 7); none → stale."""
    clock = [5.0]
    sent = []
    link = FakeLink()
    enc = PushedEncoder(link, lambda: clock[0], 0.05, lambda r: r, sync=lambda: sent.append(7) or 7,
                        timeout_s=1.0)
    link.on_push(push(10, 4.9 + 3600.0, hb=6))       # the previous frame's (arrived at 5.0)
    threading.Timer(0.05, lambda: link.on_push(push(20, 5.0 + 3600.0, hb=7))).start()
    t0 = time.monotonic()
    assert enc.at(5.0, 0.0) == 20 and sent == [7]
    assert 0.03 < time.monotonic() - t0 < 0.9
    enc.timeout_s = 0.05
    clock[0] = 5.2                                     # the controller never catches up
    assert enc.at(5.2, 0.0) is None and enc.counts["stale"] == 1



def test_a_heartbeat_seq_never_carries_an_earlier_clock():
    """``hb`` ≥ k must mean "latched after the controller had heartbeat k's clock": a later
    seq never carries an earlier clock. On OPC UA a queued heartbeat only moves the clock the
    next Heartbeat call carries; the call once took a new seq, and a heartbeat the runtime's
    thread numbered meanwhile (a later clock, still queued) got a smaller one — its wait then
    ended on the answer to the earlier clock (a reading ~300 ms old: stale)."""
    import asyncio

    from runtime.link.client import SorterEnd
    from runtime.link.opcua import OpcuaLink

    link = OpcuaLink.__new__(OpcuaLink)         # no connection: the pump with a fake call
    SorterEnd.__init__(link)
    link._wire_clock = link._clock_sent = (None, None)
    link._wire_seq, link._wire_ask, link._hb_call_wall = 0, False, 0.0
    sent, calls = {}, []
    make = link._heartbeat_msg

    def heartbeat_msg(*args, **kw):
        if not calls and len(sent) == 1:        # the runtime's thread, between pop and call
            sent["next"] = None
            sent["next"] = link.heartbeat(2.0, 200, ask_reading=True)
        return make(*args, **kw)

    async def call(obj, name, msg):
        calls.append(msg)
        if len(calls) == 2:
            link._closed.set()
        return {"type": "heartbeat", "seq": 0, "taken": []}

    async def main():
        link._q = asyncio.Queue()
        link._transmit = lambda m: (sent.setdefault(m["seq"], m.get("t_s")), link._q.put_nowait(m))
        link._heartbeat_msg, link._call = heartbeat_msg, call
        link.heartbeat(1.0, 100, ask_reading=True)
        await link._pump(None)
    asyncio.run(main())
    assert [(c["t_s"], c.get("ask_reading")) for c in calls] == [(1.0, True), (2.0, True)]
    for c in calls:
        assert all(t <= c["t_s"] for k, t in sent.items() if k != "next" and k <= c["seq"]), (c, sent)
    assert calls[1]["seq"] == sent["next"]
    # the runtime's own clock does not run back either: an earlier instant keeps the clock
    k = link.heartbeat(1.5, 150)
    assert k > sent["next"] and link._clock == (2.0, 200)


def belt_of(speed_counts_s=10000.0, start=4_294_960_000):
    import numpy as np
    t = np.arange(0.0, 30.0, 1.0 / 7.0)
    return t, (np.round(t * speed_counts_s).astype(np.int64) + start) % (1 << 32)


class _Wire:
    """A controller-sim's connection: what it sends, kept."""

    def __init__(self):
        self.sent = []

    def send(self, msg):
        self.sent.append(msg)


def test_controller_sim_pushes_at_its_period_on_its_own_clock():
    """A sorter on the wall clock asks for pushes every 10 ms: the controller-sim's clock runs
    between heartbeats, and it pushes its own encoder on the true belt, stamped with its
    clock, acknowledging the sorter's heartbeats in ``hb``. Driven step by step on a wall
    clock of its own (0.2 ms steps), so that what is judged is the controller's timing, not how
    often a loaded machine lets its thread run (at load 20 the threaded run had 20–24 pushes
    in 0.6 s and a median gap of 16 ms: the loop's lateness)."""
    from studies.bench.line import hour_stream
    cal, _ = hour_stream(0.05)
    ctl = Controller(cal, belt=belt_of())
    wire, w0, t_line0 = _Wire(), 1000.0, 2.0
    ctl._handle(wire, messages.hello("sorter", conveyor={"mm_per_count": 0.05,
                                                         "belt_dir": [1.0, 0.0, 0.0]},
                                     clock="wall", readings={"period_s": 0.01}), w0)
    ctl._handle(wire, messages.heartbeat(1, t_s=t_line0, encoder=0, outcome_seq=0), w0)
    for k in range(1, 3001):                       # 0.6 s of 0.2 ms steps
        wall = w0 + 0.0002 * k
        if k == 2500:                              # a second heartbeat, 0.5 s on
            ctl._handle(wire, messages.heartbeat(2, t_s=t_line0 + 0.5, encoder=0,
                                                 outcome_seq=0), wall)
        ctl._advance(wall)
    got = [m for m in wire.sent if m["type"] == "reading"]
    assert 58 <= len(got) <= 61, len(got)              # every 10 ms of 0.6 s, and at the heartbeat
    t = [r["t_ctl"] for r in got]
    assert all(b > a for a, b in zip(t, t[1:], strict=False))
    gaps = sorted(b - a for a, b in zip(t, t[1:], strict=False))
    assert gaps[len(gaps) // 2] == pytest.approx(0.01, abs=0.0003)      # the period, on its clock
    assert t[-1] - t[0] > 0.58           # its clock ran between the two heartbeats (0.5 s apart)
    # its own encoder at its clock's line time (first boot 3,600 s before line time 0)
    r = got[-1]
    line_t = r["t_ctl"] - 3600.0
    assert r["encoder"] == pytest.approx((10000.0 * line_t + 4_294_960_000) % (1 << 32), abs=200)
    assert got[0]["hb"] == 1 and got[-1]["hb"] == 2


def test_controller_sim_pushes_over_tcp_on_a_running_clock():
    """The same over TCP with the controller-sim in its thread, judged on what does not depend
    on how often a loaded machine runs it: pushes stamped on a clock that runs with the wall
    clock between heartbeats (not standing at the first one), never sooner than the period
    but after a new heartbeat, each one its encoder at its clock's line time."""
    from runtime.link import connect
    from studies.bench.line import hour_stream, start_controller
    cal, _ = hour_stream(0.05)
    ctl, url, stop, th = start_controller(cal, "tcp", belt=belt_of())
    got = []
    link = connect(url, conveyor={"mm_per_count": 0.05, "belt_dir": [1.0, 0.0, 0.0]},
                   push_period_s=0.01, wall_clock=True)
    link.on_push = lambda r: got.append((time.monotonic(), r))
    try:
        assert link.wait_connected(30)
        t_line0, w0 = 2.0, time.monotonic()
        seq = link.heartbeat(t_line0, 0)
        time.sleep(0.5)
        last_hb = link.heartbeat(t_line0 + time.monotonic() - w0, 0)
        time.sleep(0.1)
    finally:
        link.close()
        stop.set()
        th.join(5)
    assert len(got) >= 3, len(got)
    rx, t = [w for w, _ in got], [r["t_ctl"] for _, r in got]
    assert all(b > a for a, b in zip(t, t[1:], strict=False))
    assert all(b - a >= 0.01 - 1e-6 for (_, ra), (_, rb), a, b in
               zip(got, got[1:], t, t[1:], strict=False) if ra["hb"] == rb["hb"])
    assert t[-1] - t[0] > 0.5 * (rx[-1] - rx[0]) > 0     # the clock ran as the wall did
    for _, r in got:
        line_t = r["t_ctl"] - 3600.0
        assert r["encoder"] == pytest.approx((10000.0 * line_t + 4_294_960_000) % (1 << 32),
                                             abs=200)
    assert got[0][1]["hb"] >= seq and max(r["hb"] for _, r in got) <= last_hb


# --- the reading in the heartbeat's reply (spec §12.6) -------------------------------------
PUSH_DELAY_S = 0.1


class OldController(Controller):
    """A controller of before the replies: it ignores ``ask_reading`` and only pushes."""
    answers_heartbeats = False


class SlowPushes(Controller):
    """Its pushes reach the sorter 0.1 s late (a server that publishes its subscription slowly,
    or a busy network); it answers heartbeats at once, and publishes each answer's reading too,
    as a push (late, as they all are): the push the sorter would have waited for."""

    def _send_push(self, conn, msg):
        heapq.heappush(self.delayed, (time.monotonic() + PUSH_DELAY_S, id(msg), conn, msg))

    def _answer_heartbeat(self, now_t):
        asked = self._asked
        super()._answer_heartbeat(now_t)
        if asked is not None and asked[0] is self.conn and asked[0] in self.live:
            enc = self.encoder.raw_of(self.encoder.counts_at(now_t))
            self._send_push(asked[0], self._reading(messages.PUSHED, enc, now_t, hb=self.hb_rx))


class OldSlowPushes(SlowPushes):
    answers_heartbeats = False


@pytest.fixture(scope="module")
def short_line():
    from studies.bench.line import hour_stream
    return hour_stream(0.35, seed=5, with_belt=True)          # ≈ 20 s of production


def pushed_run(short_line, transport, pki, controller_class):
    from studies.bench.line import run_line
    cal, s, belt = short_line
    out = run_line(cal, s, transport, pki_dir=pki if transport == "opcua" else None, belt=belt,
                   encoder="pushed", controller_class=controller_class)
    assert out["targets_sent"] > 15 and out["success"] == out["targets_sent"]
    assert out["duplicate_picks"] == 0 and out["lost_reachable"] == 0
    r = out["encoder_readings"]
    assert r["stale"] == r["missing"] == 0 and r["used"] >= out["targets_sent"], (
        controller_class.__name__, transport, r)
    return out


async def old_heartbeat(self, sess, msg, loop):
    """OPC UA's Heartbeat method as it was: no reading, no replies in the result (only their
    number: the sorter takes them with TakeReplies)."""
    self.handler.on_message(sess, msg)
    hb = self.heartbeat_msg() if self.heartbeat_msg else messages.heartbeat(0)
    return {**hb, "replies": len(sess.replies)}


@pytest.mark.parametrize("transport", ["tcp", "opcua"])
def test_a_controller_without_the_reading_in_its_reply_still_works(short_line, pki, transport, monkeypatch):
    """A controller that does not answer ``ask_reading`` (an older one, or a real controller
    that only pushes; on OPC UA one whose Heartbeat also ignores ``take_replies``): the sorter
    on the simulated clock waits for its pushes instead, and takes the replies by TakeReplies."""
    if transport == "opcua":
        from runtime.link.opcua import OpcuaServer
        monkeypatch.setattr(OpcuaServer, "_heartbeat", old_heartbeat)
    out = pushed_run(short_line, transport, pki, OldController)
    assert out["link"]["reading_replies"] == out["controller"]["reading_replies"] == 0
    assert out["encoder_readings"]["pushes"] > out["targets_sent"]


def timed_waits(monkeypatch):
    """The wall time each of the sorter's waits for a reading latched after its heartbeat
    (:meth:`PushedEncoder._wait_synced`) took, appended to the list returned as (seconds, when
    it ended, the ``hb`` of the reading it ended with)."""
    waits, wait = [], PushedEncoder._wait_synced

    def timed(self):
        t0 = time.monotonic()
        wait(self)
        t1 = time.monotonic()
        waits.append((t1 - t0, t1, (self._latest or {}).get("hb", -1)))
    monkeypatch.setattr(PushedEncoder, "_wait_synced", timed)
    return waits


def pushes_arriving(monkeypatch):
    """(when it arrived, its ``hb``) of every pushed reading (not an answer) the link takes."""
    from runtime.link.client import SorterEnd
    arrived, on_message = [], SorterEnd._on_message

    def recorded(self, msg):
        if msg.get("type") == "reading" and msg.get("req") == messages.PUSHED:
            arrived.append((time.monotonic(), msg["hb"]))
        return on_message(self, msg)
    monkeypatch.setattr(SorterEnd, "_on_message", recorded)
    return arrived


def spared_s(waits, arrived):
    """Each answered wait's saving: from its end to the arrival of the first push latched as
    late (``hb`` at least the answer's), what the wait would have lasted without the answer."""
    out = []
    for _, t_end, hb in waits:
        later = [t for t, h in arrived if h >= hb and t >= t_end]
        if hb >= 0 and later:
            out.append(min(later) - t_end)
    return out


@pytest.mark.parametrize("transport", ["tcp", "opcua"])
def test_the_reply_spares_the_wait_for_a_slow_push(short_line, pki, transport, monkeypatch):
    """Pushes 0.1 s late: a controller that answers the heartbeat with the reading runs the
    line unpaced by them (each planned pick waited for a push before: ≥ 0.1 s each); one that
    does not still makes every pick, paced by its pushes. The saving is measured within the
    answered run — from each wait's end to the push latched as late, which the wait would
    have waited for — not against the other run: a loaded machine lengthens every round trip
    (at load 25 on OPC UA the answered waits averaged 79 ms against the pushed run's 121 ms, a
    saving of 42 ms on that comparison, though each push still came 0.1 s after its answer)."""
    waits = timed_waits(monkeypatch)
    arrived = pushes_arriving(monkeypatch)
    new = pushed_run(short_line, transport, pki, SlowPushes)
    new_waits, new_arrived = waits[:], arrived[:]
    waits.clear()
    old = pushed_run(short_line, transport, pki, OldSlowPushes)
    # every planned pick's wait ended with a reply (a wait that ran out would leave a stale one)
    assert new["link"]["reading_replies"] >= new["targets_sent"]
    assert old["link"]["reading_replies"] == 0
    assert min(len(new_waits), len(waits)) >= new["targets_sent"]
    assert old["wall_s"] >= old["targets_sent"] * PUSH_DELAY_S          # paced by the pushes
    # the answer spares each wait most of the push's delay
    saved = spared_s(new_waits, new_arrived)
    assert len(saved) >= new["targets_sent"] - 2, (len(saved), new["targets_sent"])
    assert sum(saved) / len(saved) > 0.5 * PUSH_DELAY_S, sorted(saved)


def test_heartbeat_answers_are_checked_and_the_spec_example_holds():
    from pathlib import Path
    spec = (Path(__file__).resolve().parent.parent / "docs" / "spec.md").read_text(encoding="utf-8")
    part = spec[spec.index("**The reading in the heartbeat's answer.**"):]
    block = part[part.index("```json") + 7:part.index("```", part.index("```json") + 7)]
    ask, answer = [messages.decode(line) for line in block.strip().splitlines()]
    assert ask["ask_reading"] is True and answer["ack"] == ask["seq"]
    assert answer["reading"]["hb"] >= ask["seq"] and answer["reading"]["req"] == messages.PUSHED
    r = answer["reading"]
    for bad in ({**ask, "ask_reading": "yes"}, {k: v for k, v in answer.items() if k != "ack"},
                {**answer, "reading": {**r, "hb": ask["seq"] - 1}}, {**answer, "reading": {**r, "req": 5}},
                {**answer, "reading": {**r, "encoder": None}}, {**answer, "reading": [1, 2]}):
        with pytest.raises(messages.MessageError):
            messages.decode(messages.encode(bad))


def test_a_real_time_pushed_run_uses_its_first_reading():
    """Real time, readings pushed by a controller-sim whose encoder is the sorter's heartbeats:
    the first plan took a push latched after one heartbeat (no rate yet: the first frame's
    count at a later instant), refused as a glitch of −5 … −70 mm (main too, round 11). Now
    the controller pushes once it knows the count, the frame's heartbeat goes out before the
    frame is worked on, and the first plan of a boot waits for a push that followed it."""
    from itertools import islice

    from runtime.link import connect
    from runtime.run import LineProcess, StreamSource
    from studies.bench.line import hour_stream, start_controller
    cal, s = hour_stream(0.08, seed=5)
    ctl, url, stop, th = start_controller(cal, "tcp")
    conveyor = {"mm_per_count": 0.05, "bits": int(cal.encoder_bits), "signed": False,
                "belt_dir": [float(x) for x in cal.belt_to_robot[:3, 0]]}
    link = connect(url, conveyor=conveyor, wall_clock=True, push_period_s=0.02)
    try:
        link.wait_connected(10.0)
        proc = LineProcess(cal, link, s["class_names"], pick_class="none", realtime=True,
                           status_every_s=1e9, encoder="pushed")
        proc.run(islice(StreamSource(s), 4), drain_timeout_s=0.5)
    finally:
        link.close()
        stop.set()
        th.join(10)
    r = proc.reader.counts
    assert proc.sorter.plan_stats["glitch"] == 0, r
    assert r["used"] >= 2 and r["stale"] == r["missing"] == 0

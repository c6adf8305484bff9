"""Readings from the controller over the link (spec §12.5): the ``read``/``reading`` messages,
the sorter's clock offset and stale/missing readings, the controller-sim's own encoder, its
robot pose and the simulated pendant's jog, over TCP (OPC UA: slow; its Read is in the default
run through test_line_under_faults[restart-opcua-controller])."""
import logging
import time

import numpy as np
import pytest

from runtime.link import connect, messages
from runtime.link.readings import ControllerEncoder

BOOT = "b1"


def test_read_and_reading_messages_are_checked():
    r = messages.reading(3, 1234, 10.5, BOOT, joints=[1.0, 2.0, 3.0], tcp=[0.0, 0.0, -800.0])
    assert messages.decode(messages.encode(r)) == r
    assert messages.decode(messages.encode(messages.read(4, 2.0)))["req"] == 4
    for bad in ({**r, "encoder": 1.5}, {**r, "joints": [1.0, 2.0]}, {**r, "tcp": [0, 0, float("inf")]},
                {"type": "read", "req": 1}, {"type": "jog", "joints": ["a", 1, 2]}):
        with pytest.raises((messages.MessageError, ValueError)):
            messages.decode(messages.encode(bad))


class FakeLink:
    """A controller whose clock runs ``offset`` ahead of the sorter's; answers after ``rtt``."""

    def __init__(self, clock, offset=100.0, rtt=0.004, speed=10000.0):
        self.clock, self.offset, self.rtt, self.speed = clock, offset, rtt, speed
        self.boot, self.frozen, self.down = BOOT, None, False

    def read(self, t_s, timeout_s):
        if self.down:
            return None
        t = self.clock[0]
        self.clock[0] += self.rtt                      # the round trip
        t_latch = self.frozen if self.frozen is not None else t + self.rtt / 2
        return messages.reading(1, int(round(t_latch * self.speed)), t_latch + self.offset, self.boot)


def test_clock_offset_staleness_and_missing_readings(caplog):
    clock = [5.0]
    link = FakeLink(clock)
    enc = ControllerEncoder(link, lambda: clock[0], mm_per_count=0.05, wrap=lambda r: r)
    for _ in range(5):
        t = clock[0]
        raw = enc.at(t, 500.0)
        # the reading (latched half a round trip later, on the controller's clock) brought to
        # the planning instant on the sorter's
        assert abs(raw - t * 10000.0) <= 1
    assert enc.offset_s() == pytest.approx(100.0, abs=1e-9)
    # a restarted controller: its clock starts again, the offset is estimated afresh
    link.boot, link.offset = "b2", -3.0
    assert enc.at(clock[0], 500.0) is not None and enc.offset_s() == pytest.approx(-3.0)
    assert enc.counts["clock_resets"] == 1
    # a controller whose readings stop moving: stale, counted, logged once, no reading used
    link.frozen = clock[0]
    caplog.set_level(logging.WARNING, logger="runtime.link.readings")
    clock[0] += 0.2
    assert [enc.at(clock[0], 500.0) for _ in range(3)] == [None] * 3
    assert enc.counts["stale"] == 3
    assert sum("ms old when it arrives" in r.getMessage() for r in caplog.records) == 1
    # no answer at all: missing, counted, logged once
    link.down = True
    assert enc.at(clock[0], 500.0) is None and enc.at(clock[0], 500.0) is None
    assert enc.counts["missing"] == 2
    assert sum("no encoder reading" in r.getMessage() for r in caplog.records) == 1


def belt_of(speed_counts_s=10000.0, start=4_294_960_000):
    t = np.arange(0.0, 30.0, 1.0 / 7.0)
    return t, (np.round(t * speed_counts_s).astype(np.int64) + start) % (1 << 32)


@pytest.mark.parametrize("transport", ["tcp", pytest.param("opcua", marks=pytest.mark.slow)])
def test_controller_sim_answers_with_its_own_encoder_and_robot_pose(transport, pki):  # noqa: F811
    from studies.bench.line import start_controller
    from studies.stream import truth_calibration
    from studies.controller_sim import POWER_ON_S
    cal = truth_calibration(0)
    t_belt, raw = belt_of()
    ctl, url, stop, th = start_controller(cal, transport, pki_dir=pki if transport == "opcua" else None,
                                          belt=(t_belt, raw))
    link = connect(url, **({"pki_dir": pki} if transport == "opcua" else {}))
    try:
        assert link.wait_connected(10.0)
        # the line clock reaches the controller with the sorter's heartbeats; the encoder the
        # sorter reports is ignored (wrong on purpose): the controller reads its own
        link.heartbeat(1.0, 12345)
        r = link.read(2.5, 2.0)
        assert r is not None and r["boot"] == ctl.boot
        assert r["encoder"] == (4_294_960_000 + 25000) % (1 << 32)       # the belt's at 2.5 s, wrapped
        assert r["t_ctl"] == pytest.approx(2.5 + POWER_ON_S)
        assert r["joints"] == pytest.approx(ctl.robot.q, abs=1e-3)
        # the simulated pendant jogs the robot; its reading follows (TCP: the nominal model's)
        assert link.send({"type": "jog", "tcp": [20.0, -30.0, -850.0]})
        t_end = time.monotonic() + 5
        while time.monotonic() < t_end:
            r2 = link.read(2.6, 2.0)
            if r2 is not None and r2["tcp"] == pytest.approx([20.0, -30.0, -850.0], abs=1e-3):
                break
            time.sleep(0.02)
        assert r2["tcp"] == pytest.approx([20.0, -30.0, -850.0], abs=1e-3)
        assert r2["joints"] == pytest.approx(ctl.robot.ik_nominal(20.0, -30.0, -850.0), abs=1e-3)
        assert ctl.reads >= 2
    finally:
        link.close()
        stop.set()
        th.join(10)

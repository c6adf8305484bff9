"""An idle OPC UA readings subscription is left alone (spec §12.6): asyncua's server grants the
publishing interval 0 the sorter asks for, publishes only on a change and sends no keep-alive;
asyncua's client took 1 s without a publish for a stale subscription and re-created it, a
WARNING every ~1.5 s on the simulated clock (where the readings come in the heartbeats' answers
and the ``Reading`` variable stands), each new one delivering the standing value again."""
import logging
import time

import pytest

STALE_WAIT_S = 1.8       # > the client's 1 s staleness + its 0.5 s check interval


def test_a_subscription_granted_interval_0_is_not_judged_stale(pki):
    """asyncua's own staleness rule on a subscription as the server granted it (interval 0, no
    publish for 2 s): stale, before (its watchdog re-created it); left out of that watch after
    the link subscribed."""
    import asyncio

    from asyncua import ua
    from asyncua.common.subscription import Subscription

    from runtime.link.opcua import OpcuaLink

    params = ua.CreateSubscriptionParameters(RequestedPublishingInterval=0.0,
                                             RequestedMaxKeepAliveCount=5000)

    class Granted(Subscription):
        """As created on asyncua's server 2 s ago, silent since."""

        def __init__(self, handler=None):
            super().__init__(None, params, handler)
            self.subscription_id, self.last_publish_at = 1, time.monotonic() - 2.0

        async def subscribe_data_change(self, node, **kw):
            pass

    made = []

    class Client:
        async def create_subscription(self, period, handler):
            made.append(Granted(handler))
            return made[-1]

    class Controller:
        async def get_child(self, name):
            return name

    assert Granted().is_stale(1.5)                  # what asyncua's watchdog re-created
    link = OpcuaLink("opc.tcp://127.0.0.1:9", pki_dir=pki)        # nothing listens there
    try:
        link._idx = 2
        asyncio.run(link._subscribe(Client(), Controller()))
    finally:
        link.close()
    assert link.publishing_interval_ms == 0.0 and not made[0].is_stale(1.5)


@pytest.mark.slow
def test_an_idle_readings_subscription_is_not_re_created(pki, caplog):
    from runtime.link import connect
    from studies.bench.line import hour_stream, start_controller
    cal, _ = hour_stream(0.01, seed=5)
    ctl, url, stop, th = start_controller(cal, "opcua", pki_dir=pki)
    caplog.set_level(logging.WARNING, logger="asyncua")
    link = connect(url, conveyor={"mm_per_count": 0.05, "belt_dir": [1.0, 0.0, 0.0]},
                   push_period_s=0.02, pki_dir=pki)          # the simulated clock: no clock yet
    try:
        assert link.wait_connected(20.0)
        t_end = time.monotonic() + 20.0                        # the subscription made
        while link.publishing_interval_ms is None and time.monotonic() < t_end:
            time.sleep(0.02)
        assert link.publishing_interval_ms == 0.0            # asyncua's server grants 0
        time.sleep(STALE_WAIT_S)
        assert link.connected
    finally:
        link.close()
        stop.set()
        th.join(10)
    stale = [r.getMessage() for r in caplog.records if "is stale" in r.getMessage()]
    assert stale == [], stale
    assert link.health.get("repeated_readings", 0) == 0

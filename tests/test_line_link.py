"""runtime.link: messages, delivery bookkeeping, the TCP and OPC UA transports, dead peers,
and that importing the light packages does not import asyncua."""
import socket
import subprocess
import sys
import threading
import time

import pytest

from runtime.link import connect, messages, parse_url
from runtime.link.delivery import Outbox, SeenIds


def target(tid, t_dead=10.0, **kw):
    msg = {"type": "target", "id": tid, "encoder_latch": 100, "x_belt": -500.0, "y_belt": 200.0,
           "height": 50.0, "class": "gangue", "encoder_grasp": 20100, "t_grasp_s": 1.0,
           "cmd": [10.0, 200.0, -840.0], "encoder_deadline": 40100, "t_deadline_s": t_dead}
    msg.update(kw)
    return msg


def test_messages_round_trip_and_refusals():
    m = target(3)
    assert messages.decode(messages.encode(m)) == m
    assert messages.encode(m).endswith(b"\n") and messages.encode(m).count(b"\n") == 1
    for bad in (b"not json", b"[1]", b'{"type": "nope"}', messages.encode(target(1, cmd=[1.0, 2.0])),
                messages.encode({**target(1), "id": "7"}), messages.encode({**target(1), "id": True}),
                b'{"type":"outcome","id":1,"seq":1,"result":"maybe"}'):
        with pytest.raises(messages.MessageError):
            messages.decode(bad)
    with pytest.raises(ValueError):
        messages.encode({**target(1), "x_belt": float("nan")})
    with pytest.raises(ValueError):
        parse_url("http://127.0.0.1:80")


def test_outbox_ids_resend_and_bounds():
    ob = Outbox(limit=3)
    ob.add(target(1, t_dead=5.0), 0.0)
    with pytest.raises(ValueError):
        ob.add(target(1), 0.0)                      # ids are unique
    ob.add(target(2, t_dead=1.0), 0.0)
    ob.mark_sent(1, 1)
    ob.mark_sent(2, 1)
    ob.on_ack(1)
    assert [m["id"] for m in ob.resend_list(new_boot=False)] == [2]      # unacknowledged only
    assert [m["id"] for m in ob.resend_list(new_boot=True)] == [1, 2]    # controller restarted
    ob.add(target(3, t_dead=9.0), 0.0)
    ob.add(target(4, t_dead=9.0), 2.0)              # full: target 2 (deadline 1.0) expired → dropped
    assert ob.counts["dropped_expired"] == 1 and sorted(ob.open_ids()) == [1, 3, 4]
    ob.add(target(5, t_dead=9.0), 2.0)              # full, none expired: the most urgent goes
    assert ob.counts["dropped_overflow"] == 1 and ob.lost_ids == [1]
    assert ob.on_outcome({"type": "outcome", "id": 3, "seq": 1, "result": "success"})
    assert not ob.on_outcome({"type": "outcome", "id": 3, "seq": 1, "result": "success"})
    assert ob.counts["duplicate_outcomes"] == 1
    assert ob.expire_unsent(100.0) == [4, 5]        # never sent, past their deadline
    s = SeenIds(limit=2)
    assert s.add(1) and not s.add(1) and s.add(2) and s.add(3) and 1 not in s and 3 in s


def test_import_runtime_and_link_stay_light():
    code = ("import sys, runtime, runtime.link, runtime.link.tcp, runtime.link.delivery, runtime.run, "
            "runtime.cli, runtime.pipeline; "
            "bad = [m for m in ('asyncua', 'cryptography', 'cv2', 'casadi', 'pinocchio', 'emcee', "
            "'dask', 'matplotlib', 'flask') if m in sys.modules]; print(bad)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


class Recorder:
    """A controller-side handler that records messages and answers hellos and targets."""

    def __init__(self):
        self.msgs, self.seen = [], SeenIds()
        self.queued = []

    def on_message(self, conn, msg):
        self.msgs.append(msg)
        if msg["type"] == "hello":
            conn.send(messages.hello("controller", boot="b1"))
        elif msg["type"] == "target":
            new = self.seen.add(msg["id"])
            if new:
                self.queued.append(msg["id"])
            conn.send(messages.ack(msg["id"], duplicate=not new))

    def on_disconnect(self, conn):
        self.msgs.append(None)


def wait_for(cond, timeout=5.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if cond():
            return True
        time.sleep(0.01)
    return False


def test_tcp_resend_after_reconnect_and_dedup_by_id():
    from runtime.link.tcp import TcpServer
    rec = Recorder()
    srv = TcpServer("127.0.0.1", 0, rec)
    link = connect(f"tcp://127.0.0.1:{srv.port}")
    try:
        assert link.wait_connected(5)
        srv.refusing = True
        srv.drop_all()
        assert wait_for(lambda: not link.connected)
        link.send_target(target(7), 0.0)            # link down: kept in the outbox
        link.heartbeat(0.1, 200)
        assert link.status()["outbox"] == 1 and 7 not in rec.queued
        srv.refusing = False
        assert wait_for(lambda: link.status()["acked"] == 1)
        assert rec.queued == [7]
        # the same target twice on the wire (a resend whose first copy did arrive): queued once
        link._transmit(target(7))
        assert wait_for(lambda: sum(1 for m in rec.msgs if m and m["type"] == "target") == 2)
        assert rec.queued == [7]
    finally:
        link.close()
        srv.close()


def test_tcp_dead_peer_found_within_a_second():
    """A controller that accepts, says hello and then falls silent; and a sorter that does."""
    lsock = socket.create_server(("127.0.0.1", 0))
    port = lsock.getsockname()[1]
    got = {}

    def silent_controller():
        s, _ = lsock.accept()
        s.recv(65536)
        s.sendall(messages.encode(messages.hello("controller", boot="x")))
        got["sock"] = s

    th = threading.Thread(target=silent_controller, daemon=True)
    th.start()
    link = connect(f"tcp://127.0.0.1:{port}", retry_s=5.0)
    try:
        assert link.wait_connected(5)
        t0 = time.monotonic()
        assert wait_for(lambda: link.status()["dead_peer"] == 1, 3.0)
        assert time.monotonic() - t0 <= 1.3
    finally:
        link.close()
        lsock.close()
    from runtime.link.tcp import TcpServer
    rec = Recorder()
    srv = TcpServer("127.0.0.1", 0, rec)
    try:
        c = socket.create_connection(("127.0.0.1", srv.port))
        c.sendall(messages.encode(messages.hello("sorter")))
        t0 = time.monotonic()
        assert wait_for(lambda: None in rec.msgs, 3.0)            # the server closed it
        assert time.monotonic() - t0 <= 1.3
        c.close()
    finally:
        srv.close()


def _unsecured_probe(port):
    """(security modes the server offers, the error of a client without any security)."""
    import asyncio

    from asyncua import Client

    async def probe():
        c = Client(f"opc.tcp://127.0.0.1:{port}/sortcal/", timeout=3)
        eps = await c.connect_and_get_server_endpoints()
        modes = {e.SecurityMode.name for e in eps}
        try:
            await asyncio.wait_for(c.connect(), 5)       # no security at all
        except Exception as exc:
            return modes, type(exc).__name__
        await c.disconnect()
        return modes, None
    return asyncio.run(probe())


def test_opcua_refuses_an_unsecured_or_untrusted_client_and_serves_a_trusted_one(pki):
    import os

    from runtime.link.opcua import OpcuaServer
    rec = Recorder()
    srv = OpcuaServer("127.0.0.1", 0, rec, pki_dir=pki)
    url = f"opc.tcp://127.0.0.1:{srv.port}"
    try:
        modes, err = _unsecured_probe(srv.port)
    except BaseException:
        srv.close()
        raise
    assert modes == {"SignAndEncrypt"}               # no unsecured endpoint offered
    assert err is not None                           # and a client without security is refused
    stranger = connect(url, certificate=os.path.join(pki, "stranger.pem"),
                       private_key=os.path.join(pki, "stranger-key.pem"),
                       server_certificate=os.path.join(pki, "server.pem"))
    try:
        assert not stranger.wait_connected(3.0)
        assert stranger.status()["refused_connects"] >= 1 and rec.msgs == []
        assert "Untrusted" in (stranger.last_error or "") or "Bad" in (stranger.last_error or "")
    finally:
        stranger.close()
    link = connect(url, pki_dir=pki)
    try:
        assert link.wait_connected(10.0)
        link.send_target(target(11), 0.0)
        assert wait_for(lambda: link.status()["acked"] == 1, 5.0)
        assert rec.queued == [11] and rec.msgs[0]["type"] == "hello"
    finally:
        link.close()
        srv.close()


def test_opcua_dead_peer_found_within_a_second(pki):
    """A controller that freezes (its event loop blocked: the connection stays open, nothing
    answers) is a dead peer within ~1 s; the link comes back when it answers again; a controller
    that stops is noticed too."""
    from runtime.link.opcua import OpcuaServer
    rec = Recorder()
    srv = OpcuaServer("127.0.0.1", 0, rec, pki_dir=pki)
    link = connect(f"opc.tcp://127.0.0.1:{srv.port}", pki_dir=pki)
    try:
        assert link.wait_connected(10.0)
        time.sleep(0.3)                                   # a heartbeat or two answered
        assert link.status()["dead_peer"] == 0
        t0 = time.monotonic()
        srv._loop.call_soon_threadsafe(time.sleep, 2.5)   # the controller hangs for 2.5 s
        assert wait_for(lambda: link.status()["dead_peer"] == 1, 3.0)
        found_s = time.monotonic() - t0
        assert not link.connected
        assert found_s <= 1.4, found_s                    # 1 s call timeout + ≤ 0.2 s heartbeat wait
        assert wait_for(lambda: link.status()["connects"] == 2, 10.0)   # back after the hang
        link.send_target(target(21), 0.0)
        assert wait_for(lambda: link.status()["acked"] == 1, 5.0) and rec.queued == [21]
        srv.close()
        t0 = time.monotonic()
        assert wait_for(lambda: not link.connected, 3.0)
        assert time.monotonic() - t0 <= 1.4
    finally:
        link.close()
        srv.close()

"""Controllers unlike ours (studies.bench.controller_sweep, round 11): what the sweep found,
pinned fast — outcomes of targets never sent, a hello of another protocol or none at all, a
connection that drops mid-resend, the run's exit naming a controller's fault, OPC UA servers
without our nodes. The whole sweep is slow."""
import json
import socket
import threading
import time

import pytest

from runtime.link import connect, messages
from runtime.link.delivery import Outbox
from tests.test_line_link import Recorder, target, wait_for


def test_outcomes_of_targets_never_sent_are_not_the_runs():
    """A controller that reported an ack and a success for an id the sorter never sent had its
    phantom pick counted as the run's (success 40 of 20 targets, exit 0)."""
    ob = Outbox(limit=2)
    ob.add(target(1000, t_dead=5.0), 0.0)
    assert not ob.on_ack(5000) and ob.counts["unknown_acks"] == 1
    assert not ob.on_outcome({"id": 5000, "seq": 1, "result": "success"})
    assert ob.counts["unknown_outcomes"] == 1 and ob.unknown_ids == [5000]
    # an id older than the run's first: a previous run's, resent by a controller that stayed up
    assert not ob.on_outcome({"id": 999, "seq": 2, "result": "success"})
    assert ob.counts["stale_outcomes"] == 1 and ob.counts["outcomes"] == 0
    # a target dropped here (overflow) still gets its outcome: it did go out
    ob.add(target(1001, t_dead=6.0), 0.0)
    ob.add(target(1002, t_dead=7.0), 0.0)            # full: 1000, the most urgent, dropped
    assert ob.counts["dropped_overflow"] == 1
    assert ob.on_outcome({"id": 1000, "seq": 3, "result": "success"})
    assert ob.counts["late_outcomes"] == 1 and ob.counts["unknown_outcomes"] == 1
    assert ob.on_outcome({"id": 1001, "seq": 4, "result": "success"}) and len(ob) == 1


def test_a_restart_under_the_same_boot_id_is_seen_from_the_outcome_numbers():
    """A controller that restarts with a configured boot id lost the targets it had queued;
    the sorter waited for their outcomes to the end (exit 0 before, one pick lost)."""
    from runtime.link.client import SorterEnd

    class Wire(SorterEnd):
        def _transmit(self, msg):
            self.wire.append(msg)
            return True

    link = Wire()
    link.wire = []
    for k in (1, 2, 3):
        link.send_target(target(k), 0.0)
        link.outbox.on_ack(k)
    link._on_message({"type": "outcome", "id": 1, "seq": 7, "result": "success"})
    link._on_message({"type": "outcome", "id": 1, "seq": 7, "result": "success"})   # again: no sign
    assert link.health["controller_restarts"] == 0 and len(link.wire) == 3
    link._on_message({"type": "outcome", "id": 2, "seq": 1, "result": "success"})   # numbers anew
    assert link.health["controller_restarts"] == 1 == link.health["unannounced_restarts"]
    assert [m["id"] for m in link.wire[3:]] == [3]             # the one still without outcome
    link._on_message({"type": "outcome", "id": 3, "seq": 2, "result": "success"})   # after it: fine
    assert link.health["controller_restarts"] == 1 and len(link.outbox) == 0


class ScriptedController:
    """A TCP server on 127.0.0.1 that answers each connection with ``lines`` (bytes), then
    reads until the peer closes (``close_after``: closes at once instead)."""

    def __init__(self, lines: bytes, close_after: bool = False):
        self.lines, self.close_after = lines, close_after
        self.lsock = socket.create_server(("127.0.0.1", 0))
        self.lsock.settimeout(0.1)
        self.port = self.lsock.getsockname()[1]
        self.accepted = 0
        self.closed = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        socks = []
        while not self.closed.is_set():
            try:
                s, _ = self.lsock.accept()
            except (socket.timeout, OSError):
                continue
            self.accepted += 1
            try:
                s.sendall(self.lines)
            except OSError:
                pass
            if self.close_after:
                s.close()
            else:
                socks.append(s)
        for s in socks:
            s.close()

    def close(self):
        self.closed.set()
        self.lsock.close()


@pytest.mark.parametrize("lines, why", [
    (messages.encode({**messages.hello("controller", boot="b1"), "proto": "sortcal-link/2"}),
     "it speaks 'sortcal-link/2', the sorter 'sortcal-link/1'"),
    (b"", "accepted the connection but sent no hello within 1.0 s"),
], ids=["another-protocol", "never-speaks"])
def test_a_controller_that_is_no_link_is_refused_and_named(lines, why):
    """A hello of another protocol version was taken as ours (its messages may mean other
    things); a controller that never speaks was refused without a reason anyone could read."""
    srv = ScriptedController(lines)
    link = connect(f"tcp://127.0.0.1:{srv.port}")
    try:
        assert not link.wait_connected(1.6)
        st = link.status()
        assert st["connects"] == 0 and st["refused_connects"] >= 1
        assert st["refusal"] == why
    finally:
        link.close()
        srv.close()


def test_a_controller_that_closes_at_once_does_not_kill_the_link_thread():
    """A controller that says hello and closes at once, while the runtime's thread sends: the
    link's thread read from the socket a failed send had just dropped (None) and died with a
    traceback — after which the link never reconnected."""
    srv = ScriptedController(messages.encode(messages.hello("controller", boot="b1")),
                             close_after=True)
    died = []
    previous = threading.excepthook
    threading.excepthook = lambda args: died.append(args.exc_type)
    link = connect(f"tcp://127.0.0.1:{srv.port}", retry_s=0.005)
    try:        # a target and a heartbeat every ms (a sorter sends at its frame rate: a loop
        t_end, k = time.monotonic() + 4.0, 0       # without a pause starved the server's
        while time.monotonic() < t_end and not died and srv.accepted < 5:  # thread of the GIL)
            k += 1
            link.send_target(target(k), 0.0)
            link.heartbeat(0.001 * k, k)
            time.sleep(0.001)
        assert died == [] and link._thread.is_alive()
        assert srv.accepted >= 3 and link.status()["connects"] >= 1
    finally:
        threading.excepthook = previous
        link.close()
        srv.close()


def test_a_write_on_a_connection_dropped_by_the_same_batch_fails_quietly():
    from runtime.link.tcp import TcpLink
    link = TcpLink("127.0.0.1", 9, retry_s=10.0)       # (port 9: nothing listens)
    try:
        with link._wlock:
            assert link._write(target(1)) is False      # before: AttributeError on None
    finally:
        link.close()


def _run_exit(summary, capsys):
    from runtime.cli import controller_faults
    code = controller_faults(summary, "tcp://127.0.0.1:7600")
    return code, capsys.readouterr().err


CLEAN = {"targets": 20, "success": 20, "refused": 0, "expired_in_queue": 0,
         "link": {"outbox": 0, "unknown_outcomes": 0, "disconnects": 0, "expired_unsent": 0}}


@pytest.mark.parametrize("change, said", [
    ({"refused": 10, "refusals": {"robot in manual mode": 10}},
     "refused 10 of 20 picks (10 × robot in manual mode)"),
    ({"link": {**CLEAN["link"], "unknown_outcomes": 20}},
     "reported 20 outcomes of targets this run never sent"),
    ({"link": {**CLEAN["link"], "outbox": 2, "disconnects": 48}},
     "gave no outcome for 2 targets sent to it"),
    ({"encoder_readings": {"failing": "stale"}, "expired_in_queue": 20},
     "had stopped giving usable encoder readings when the run ended (stale; 20 lumps"),
], ids=["refused", "phantom", "no-outcome", "readings-stopped"])
def test_run_exits_3_naming_the_controllers_fault(change, said, capsys):
    """Each was exit 0 before (a controller refusing every pick: 0 picked, exit 0)."""
    code, err = _run_exit({**CLEAN, **change}, capsys)
    assert code == 3 and said in err and "(exit 3)" in err


def test_run_exits_0_for_a_clean_controller_and_warns_of_undelivered_targets(capsys):
    assert _run_exit(CLEAN, capsys) == (0, "")
    code, err = _run_exit({**CLEAN, "link": {**CLEAN["link"], "expired_unsent": 3,
                                             "disconnects": 1}}, capsys)
    assert code == 0 and "WARNING: 3 targets never reached the controller" in err
    assert "the link dropped 1 times" in err


def test_refusals_are_counted_with_their_reasons():
    from runtime.link.client import SorterEnd
    from runtime.run import JsonLog, LineProcess

    link = SorterEnd()
    proc = LineProcess.__new__(LineProcess)            # (the sorter itself is not needed here)
    proc.link, proc.log, proc.drift, proc.sent, proc.picks = link, JsonLog(None), None, {}, {}
    proc.counts, proc.refusals, proc._before_last = {"refused": 0}, {}, None
    link._in.extend([{"type": "outcome", "id": 1, "seq": 1, "result": "refused",
                      "reason": "robot in manual mode"},
                     {"type": "outcome", "id": 2, "seq": 2, "result": "refused"}])
    proc._collect()
    assert proc.counts["refused"] == 2
    assert proc.refusals == {"robot in manual mode": 1, "no reason given": 1}


class _Objects:
    """An OPC UA client's ``nodes.objects`` of a server with ``children`` (browse names)."""

    def __init__(self, children):
        self.children, self.nodeid = children, "a node id"

    async def get_child(self, path):
        from asyncua import ua
        if path not in self.children:
            raise ua.UaStatusCodeError(ua.StatusCodes.BadNoMatch)
        return self


class _Client:
    def __init__(self, namespaces, children):
        self.namespaces, self.nodes = namespaces, type("N", (), {"objects": _Objects(children)})()

    async def get_namespace_index(self, uri):
        return self.namespaces.index(uri)           # ValueError when it is not there


@pytest.mark.parametrize("namespaces, children", [
    (["http://opcfoundation.org/UA/", "urn:acme:robotics:controller"], {"1:Controller"}),
    (["http://opcfoundation.org/UA/", "urn:sortcal:controller"], {"1:Cell"}),
    (["http://opcfoundation.org/UA/", "urn:sortcal:controller"], {"1:Controller", "1:Hello"}),
], ids=["another-namespace", "no-controller-object", "methods-missing"])
def test_an_opcua_server_without_our_nodes_is_refused_by_name(namespaces, children):
    """Another program's server, or ours under another namespace: before, the refusal read
    'BadNoMatch: …' or 'ValueError: … not in list'; now it names what is missing."""
    import asyncio
    pytest.importorskip("asyncua")
    from runtime.link.opcua import OpcuaLink
    link = OpcuaLink.__new__(OpcuaLink)
    with pytest.raises(ConnectionError, match="no Objects/Controller with our methods in "
                                              "namespace 'urn:sortcal:controller'"):
        asyncio.run(link._controller_node(_Client(namespaces, children)))


@pytest.mark.slow
def test_an_opcua_server_without_our_nodes_is_refused_live(pki):
    """The same against a live server (another program's: same security, no Controller)."""
    from runtime.link.opcua import OpcuaServer

    class Cell(OpcuaServer):
        object_name = "Cell"

    srv = Cell("127.0.0.1", 0, Recorder(), pki_dir=pki)
    link = connect(f"opc.tcp://127.0.0.1:{srv.port}", pki_dir=pki)
    try:
        assert wait_for(lambda: link.status()["refused_connects"] >= 1, 10.0)
        assert link.status()["connects"] == 0
        assert "no Objects/Controller" in link.status()["refusal"]
    finally:
        link.close()
        srv.close()


@pytest.mark.slow
def test_the_controller_sweep_finds_no_fault(tmp_path):
    """Every case of studies.bench.controller_sweep judged right (≈ 8 min)."""
    from studies.bench.controller_sweep import main
    out = tmp_path / "sweep.json"
    assert main(["-o", str(tmp_path), "--json", str(out)]) == 0
    assert not [n for n, r in json.loads(out.read_text()).items() if r["faults"]]


def test_a_refusal_to_retry_later_is_retried_on_the_line():
    """A controller that cannot take a pick yet says so (``retry_after_s``, spec §12.1): the
    lump goes back to the sorter's queue after the wait and is planned again under a new id.
    Before, every refusal was final: a controller refusing each lump's first target "not
    reachable yet" had none picked (9 of 9 gangue lumps without refusals; one refused for
    0.3 s may pass meanwhile)."""
    from studies.bench.controller_sweep import RefusesFirstTry
    from studies.bench.line import hour_stream, run_line

    cal, s = hour_stream(0.1, seed=5)
    picks = []
    out = run_line(cal, s, controller_class=RefusesFirstTry, picks_out=picks)
    assert out["controller"]["picked"] == out["success"] >= 2 and out["duplicate_picks"] == 0
    assert out["lost_reachable"] == 0 and out["expired"] == 0
    assert len({p["target"] for p in picks}) == out["success"]      # lumps, each picked once


def test_which_refusals_are_retried():
    """``retry_after_s`` (a finite number 0 … 60) makes a refusal one to act on: the lump back
    in the queue after the wait, at most three times; without it, or with anything else, the
    refusal is final (counted by reason: exit 3) and the modelled robot is free again."""
    from types import SimpleNamespace

    from runtime.link.client import SorterEnd
    from runtime.run import MAX_REFUSAL_RETRIES, JsonLog, LineProcess

    reported = []
    link = SorterEnd()
    proc = LineProcess.__new__(LineProcess)
    proc.link, proc.log, proc.drift, proc.sent = link, JsonLog(None), None, {}
    proc.counts, proc.refusals, proc.refusals_retried, proc.retries = {"refused": 0}, {}, {}, {}
    proc._retry_due, proc.t, proc.enc = [], 10.0, 123
    proc.sorter = SimpleNamespace(report=lambda pick, ok, encoder_now=None: reported.append(
        (pick.target, ok)))
    proc.t_free, proc.q_free, proc._t_grasp_sent = 11.5, [1.0, 2.0, 3.0], 11.0
    proc._before_last = (6, 10.2, [0.0, 0.0, 0.0], 9.9)
    ids = range(1, 2 + MAX_REFUSAL_RETRIES + 1)
    proc.picks = {i: SimpleNamespace(target=7) for i in ids}
    proc.picks[1].target = 8
    link._in.append({"type": "outcome", "id": 1, "seq": 1, "result": "refused",
                     "reason": "robot in manual mode"})
    link._in.extend({"type": "outcome", "id": i, "seq": i, "result": "refused",
                     "reason": "not reachable yet", "retry_after_s": 0.3} for i in ids[1:])
    link._in.append({"type": "outcome", "id": 6, "seq": 9, "result": "refused", "retry_after_s": "soon"})
    proc._collect()
    assert proc.counts["refused_retry"] == MAX_REFUSAL_RETRIES
    assert proc.refusals == {"robot in manual mode": 1, "not reachable yet": 1, "no reason given": 1}
    assert proc.t_free == 10.2 and proc._t_grasp_sent == 9.9       # the last pick was not made
    proc._restore_refused()
    assert reported == []                                          # not before the wait
    proc.t = 10.31
    proc._restore_refused()
    assert reported == [(7, False)] * MAX_REFUSAL_RETRIES and proc._retry_due == []
    assert messages.retry_after_s({"result": "refused", "retry_after_s": 0.3}) == 0.3
    for bad in ("0.3", -1.0, 1e9, None, True):
        assert messages.retry_after_s({"result": "refused", "retry_after_s": bad}) is None

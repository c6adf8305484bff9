"""OPC UA transport (asyncua; extra ``link``). The controller is the server, as KEBA, Beckhoff
and B&R controllers are; the sorter is a client. Security: SignAndEncrypt with
Basic256Sha256 only (no unsecured endpoint); the server accepts only clients whose certificate
is in its trust list, the client pins the server's certificate (:mod:`runtime.link.certs`).

Node layout (namespace ``urn:sortcal:controller``), under ``Objects/Controller``:

==================  ==========================================================================
``Hello(String) → String``         the sorter's hello (JSON) → the controller's, with ``boot``
                                   and the ``session`` number the other calls carry
``AddTarget(String) → String``     a target message → ``"queued"`` (its ack follows as a reply)
``Cancel(String) → String``        a cancel message → ``"queued"``
``Heartbeat(String) → String``     a heartbeat (line clock, outcome_seq) → the controller's,
                                   with ``replies`` = replies waiting; for a heartbeat with
                                   ``ask_reading`` also ``ack`` and ``reading``: a reading
                                   latched after that heartbeat (spec §12.6); for one
                                   with ``take_replies`` also ``taken``: the replies
                                   waiting (as TakeReplies), then ``replies`` = 0
``Read(String) → String``          a ``read`` message → the ``reading`` (the controller's
                                   encoder count with its own time stamp, the robot's
                                   joints and TCP), answered in the call
``Jog(String) → String``           a ``jog`` message (controller-sim only: the simulated
                                   pendant) → ``"queued"``
``TakeReplies(String) → String``   → JSON list of the replies waiting: acks and outcomes (the
                                   outcome queue; an outcome is acknowledged by the
                                   ``outcome_seq`` of later heartbeats, and sent again after a
                                   reconnect until then)
``Reading`` (String)               the pushed reading (spec §12.6): the JSON of a ``reading``
                                   with ``req`` 0, written every push period while a sorter
                                   that asked for pushes (its hello's ``readings``) is
                                   connected, with the latch instant as SourceTimestamp; the
                                   sorter subscribes to its data changes
``Boot`` (String)                  the controller's boot id (changes on restart)
``Status`` (String)                JSON counters of the controller, updated every 0.2 s
``Picked``, ``Missed``, ``Queue``  Int64 counters
==================  ==========================================================================

The message contents are those of :mod:`runtime.link.messages`, as JSON strings, so that both
transports share one delivery logic. Calls have a timeout of ``dead_after_s`` (1 s): a
controller that does not answer is a dead peer; the controller closes a session silent for 1 s.
"""
from __future__ import annotations

import asyncio
import json
import logging
import os
import threading
import time

from runtime.link import messages
from runtime.link.certs import CLIENT_URI, SERVER_URI
from runtime.link.client import SorterEnd

log = logging.getLogger(__name__)
NAMESPACE = SERVER_URI
METHODS = ("Hello", "AddTarget", "Cancel", "Heartbeat", "TakeReplies", "Read", "Jog")
CALL_OF = {"target": "AddTarget", "cancel": "Cancel", "jog": "Jog"}   # queued message → method
START_WAIT_S = 60.0     # the most the server's constructor waits for it to listen
REPLY_WAIT_S = 0.25     # the most a Heartbeat call waits for the reading it asked for


class _Session:
    """One logical sorter session on the controller: replies wait on futures."""

    def __init__(self, number, loop, on_push=None):
        self.number, self.loop, self.on_push = number, loop, on_push
        self.open = True
        self.waiting: dict = {}        # (type, id) → future
        self.replies: list = []
        self.last_rx = time.monotonic()

    def send(self, msg) -> bool:        # called from the controller's thread
        if not self.open:
            return False
        self.loop.call_soon_threadsafe(self._deliver, msg)
        return True

    def _deliver(self, msg):
        kind = msg["type"]
        if kind in ("outcome", "ack"):
            self.replies.append(msg)
            return
        if kind == "reading" and msg["req"] == messages.PUSHED:
            self._push(msg)
            return
        key = {"reading": "req", "heartbeat": "ack"}.get(kind, "id")
        fut = self.waiting.pop((kind, msg.get(key)), None)
        if fut is not None and not fut.done():
            fut.set_result(msg)
        elif kind == "heartbeat" and msg.get("reading") is not None:
            self._push(msg["reading"])      # its Heartbeat call gave up waiting: a push instead

    def _push(self, reading):
        if self.on_push is not None:
            self.on_push(reading)

    def close(self):
        self.open = False


class OpcuaServer:
    """The controller's OPC UA server in its own thread. ``handler``: ``on_message(conn, msg)``,
    ``on_disconnect(conn)``, as for :class:`runtime.link.tcp.TcpServer`."""

    # where its nodes are (other servers', in studies.bench.controller_sweep, differ)
    namespace, object_name = NAMESPACE, "Controller"

    def __init__(self, host, port, handler, pki_dir, dead_after_s: float = 1.0):
        if pki_dir is None:
            raise ValueError("an OPC UA controller needs --pki DIR (server.pem, server-key.pem, trusted/)")
        self.host, self.port, self.handler, self.pki = host, int(port), handler, pki_dir
        self.dead_after_s = float(dead_after_s)
        self.refusing = False
        self.heartbeat_msg = None
        self.session = None
        self._n = 0
        self._ready, self._stop = threading.Event(), None
        self._error = None
        self._thread = threading.Thread(target=self._thread_main, name="controller-opcua", daemon=True)
        self._thread.start()
        # ≈ 2 s of CPU (asyncua's standard address space): > 20 s on a machine at load 15–20
        started = self._ready.wait(START_WAIT_S)
        if self._error is not None:
            raise self._error
        if not started:
            raise TimeoutError(f"the OPC UA server did not start within {START_WAIT_S:.0f} s")

    def _thread_main(self):
        try:
            asyncio.run(self._main())
        except Exception as exc:      # reported to the constructor, or logged once
            self._error = exc
            log.error("OPC UA server stopped: %s", exc)
            self._ready.set()

    async def _setup(self):
        from asyncua import Server, ua
        from asyncua.crypto.truststore import TrustStore
        from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions as O
        from pathlib import Path

        server = Server()
        await server.init()
        server.set_endpoint(f"opc.tcp://{self.host}:{self.port}/sortcal/")
        server.set_server_name("sortcal controller")
        await server.set_application_uri(SERVER_URI)
        server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
        await server.load_certificate(os.path.join(self.pki, "server.pem"))
        await server.load_private_key(os.path.join(self.pki, "server-key.pem"))
        trust = TrustStore([Path(self.pki) / "trusted"], [])
        await trust.load()
        server.set_certificate_validator(CertificateValidator(O.TRUSTED_VALIDATION | O.PEER_CLIENT, trust))
        idx = await server.register_namespace(self.namespace)
        obj = await server.nodes.objects.add_object(idx, self.object_name)
        S = ua.VariantType.String
        for name in METHODS:
            await obj.add_method(idx, name, self._method(name), [S], [S])
        self.vars = {}
        for name, value, vt in (("Reading", "{}", S), ("Boot", "", S), ("Status", "{}", S),
                                ("Picked", 0, ua.VariantType.Int64),
                                ("Missed", 0, ua.VariantType.Int64), ("Queue", 0, ua.VariantType.Int64)):
            self.vars[name] = await obj.add_variable(idx, name, ua.Variant(value, vt))
        return server

    def _method(self, name):
        from asyncua import uamethod

        @uamethod
        async def call(parent, text):
            return await self._call(name, text)
        return call

    async def _call(self, name, text):
        from asyncua import ua
        if self.refusing:
            raise ua.UaStatusCodeError(ua.StatusCodes.BadServerHalted)
        try:
            msg = messages.check(json.loads(text))
        except (ValueError, messages.MessageError) as exc:
            raise ua.UaStatusCodeError(ua.StatusCodes.BadInvalidArgument) from exc
        loop = asyncio.get_running_loop()
        if name == "Hello":
            return json.dumps(await self._hello(msg, loop))
        sess = self.session
        if sess is None or not sess.open or msg.get("session") != sess.number:
            raise ua.UaStatusCodeError(ua.StatusCodes.BadSessionClosed)
        sess.last_rx = time.monotonic()
        if name == "TakeReplies":
            out, sess.replies = sess.replies, []
            return json.dumps(out)
        if name == "Read":
            fut = loop.create_future()
            sess.waiting[("reading", msg["req"])] = fut
            self.handler.on_message(sess, msg)
            try:
                return json.dumps(await asyncio.wait_for(fut, self.dead_after_s))
            finally:
                sess.waiting.pop(("reading", msg["req"]), None)
        if name == "Heartbeat":
            return json.dumps(await self._heartbeat(sess, msg, loop))
        self.handler.on_message(sess, msg)
        return json.dumps("queued")

    async def _heartbeat(self, sess, msg, loop):
        """The controller's heartbeat with ``replies`` waiting. A heartbeat that asks for a
        reading (``ask_reading``, spec §12.6) to a handler that answers it
        (``handler.answers_heartbeats``) waits ≤ ``REPLY_WAIT_S`` for the handler's reply (a
        heartbeat with ``ack`` and ``reading``, latched after this heartbeat); without one in
        time the plain heartbeat goes back and the reading follows as a push."""
        key, fut = ("heartbeat", msg["seq"]), None
        if msg.get("ask_reading") and getattr(self.handler, "answers_heartbeats", False):
            fut = sess.waiting[key] = loop.create_future()
        self.handler.on_message(sess, msg)
        hb = None
        if fut is not None:
            try:
                hb = await asyncio.wait_for(fut, REPLY_WAIT_S)
            except asyncio.TimeoutError:
                log.info("no reading for heartbeat %d within %.2f s: it follows as a push", msg["seq"],
                         REPLY_WAIT_S)
            finally:
                sess.waiting.pop(key, None)
        if hb is None:
            hb = self.heartbeat_msg() if self.heartbeat_msg else messages.heartbeat(0)
        if msg.get("take_replies"):         # the replies in the result: no TakeReplies call
            taken, sess.replies = sess.replies, []
            return {**hb, "replies": 0, "taken": taken}
        return {**hb, "replies": len(sess.replies)}

    async def _hello(self, msg, loop):
        if self.session is not None:
            self._end_session()
        self._n += 1
        sess = _Session(self._n, loop, self._push)
        self.session = sess
        fut = loop.create_future()
        sess.waiting[("hello", None)] = fut
        self.handler.on_message(sess, msg)
        reply = await asyncio.wait_for(fut, 5.0)
        return {**reply, "session": sess.number}

    def _push(self, msg):
        """A pushed reading (on the server's loop): the ``Reading`` variable's new value, with
        the latch instant (the wall clock now: controller-sim latches as it pushes) as its
        SourceTimestamp; the subscriptions publish it."""
        from datetime import datetime, timezone

        from asyncua import ua
        dv = ua.DataValue(ua.Variant(json.dumps(msg), ua.VariantType.String),
                          SourceTimestamp=datetime.now(timezone.utc))
        asyncio.get_running_loop().create_task(self.vars["Reading"].write_value(dv))

    def _end_session(self):
        sess, self.session = self.session, None
        if sess is not None and sess.open:
            sess.close()
            self.handler.on_disconnect(sess)

    async def _watch(self, server):
        """Dead sessions, refusals and the status variables, every 20 ms."""
        from asyncua import ua
        n = 0
        while not self._stop.is_set():
            await asyncio.sleep(0.02)
            sess = self.session
            if sess is not None and time.monotonic() - sess.last_rx > self.dead_after_s:
                log.warning("sorter session silent for %.1f s: closed", self.dead_after_s)
                self._end_session()
            if self.refusing:
                for tr in list(server.iserver.asyncio_transports):
                    tr.close()
            n += 1
            if n % 10 == 0 and hasattr(self.handler, "summary"):
                try:
                    s = self.handler.summary()
                except RuntimeError:        # the controller changed a dict meanwhile: next time
                    continue
                await self.vars["Boot"].write_value(ua.Variant(s["boot"], ua.VariantType.String))
                await self.vars["Status"].write_value(ua.Variant(json.dumps(s), ua.VariantType.String))
                for name, key in (("Picked", "picked"), ("Missed", "missed")):
                    await self.vars[name].write_value(ua.Variant(int(s[key]), ua.VariantType.Int64))
                await self.vars["Queue"].write_value(ua.Variant(len(getattr(self.handler, "db", ())),
                                                                ua.VariantType.Int64))

    async def _main(self):
        self._stop = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        server = await self._setup()
        async with server:
            self.port = server.bserver.port
            self._ready.set()
            await self._watch(server)

    def drop_all(self):
        """Drop the session and every connection now (fault injection)."""
        loop = getattr(self, "_loop", None)
        if loop is not None:
            loop.call_soon_threadsafe(self._drop_now)

    def _drop_now(self):
        self._end_session()

    def close(self):
        loop = getattr(self, "_loop", None)
        if loop is not None and self._stop is not None and not loop.is_closed():   # idempotent
            loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)


class OpcuaLink(SorterEnd):
    """The sorter as an OPC UA client (asyncio in a background thread)."""

    def __init__(self, url, pki_dir=None, retry_s: float = 0.1, certificate=None, private_key=None,
                 server_certificate=None, **options):
        import asyncua  # noqa: F401 — fail here, in the caller's thread, without the extra
        super().__init__(**options)
        if pki_dir is None and certificate is None:
            raise ValueError("an OPC UA link needs --pki DIR (client.pem, client-key.pem, server.pem)")
        self.url = url.rstrip("/") + ("" if url.rstrip("/").endswith("/sortcal") else "/sortcal/")
        self.cert = certificate or os.path.join(pki_dir, "client.pem")
        self.key = private_key or os.path.join(pki_dir, "client-key.pem")
        self.server_cert = server_certificate or os.path.join(pki_dir, "server.pem")
        self.retry_s = float(retry_s)
        self._q = None
        self._wire_clock = self._clock_sent = (None, None)
        self._wire_seq = 0              # seq of the queued heartbeat whose clock that is
        self._wire_ask = False          # a queued heartbeat asked for a reading in the reply
        self._hb_call_wall = 0.0
        self._session = None
        self.publishing_interval_ms = None
        self._reading_value = None      # the Reading variable's value last passed on
        self.health["repeated_readings"] = 0
        self.last_error = None
        self._loop_ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), name="sortcal-link-opcua",
                                        daemon=True)
        self._thread.start()
        self._loop_ready.wait(10)

    def _transmit(self, msg):
        if not self._connected.is_set():
            return False
        self._loop.call_soon_threadsafe(self._q.put_nowait, msg)
        return True

    async def _main(self):
        self._loop = asyncio.get_running_loop()
        self._q = asyncio.Queue()
        self._loop_ready.set()
        while not self._closed.is_set():
            try:
                await self._session_once()
            except Exception as exc:          # any failure of the session: reconnect
                self.last_error = f"{type(exc).__name__}: {exc}"
                if self._connected.is_set():
                    log.warning("controller link lost: %s", self.last_error)
                    self.health["disconnects"] += 1
                else:
                    self._refusal(self.last_error)
            self._connected.clear()
            await asyncio.sleep(self.retry_s)

    async def _open(self):
        from asyncua import Client
        from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
        from asyncua import ua
        client = Client(self.url, timeout=max(self.dead_after_s, 1.0))
        client.application_uri = CLIENT_URI
        await client.set_security(SecurityPolicyBasic256Sha256, self.cert, self.key,
                                  server_certificate=self.server_cert,
                                  mode=ua.MessageSecurityMode.SignAndEncrypt)
        try:
            await asyncio.wait_for(client.connect(), 5.0)
        except Exception as exc:
            raise ConnectionError(f"no secure session (SignAndEncrypt, Basic256Sha256, the server's "
                                  f"certificate pinned to server.pem): {type(exc).__name__}: {exc}") from None
        return client

    async def _controller_node(self, client):
        """``Objects/Controller`` in our namespace, its methods looked up; ConnectionError naming
        what a server without them (another program's, another namespace) lacks."""
        from asyncua import ua
        try:
            obj = await client.nodes.objects.get_child(f"{await self._ns(client)}:Controller")
            self._methods = {n: (await obj.get_child(f"{self._idx}:{n}")).nodeid for n in METHODS}
        except (ValueError, ua.UaError) as exc:
            raise ConnectionError(f"the server has no Objects/Controller with our methods in namespace "
                                  f"{NAMESPACE!r} ({type(exc).__name__}: {exc})") from None
        return obj

    async def _call(self, node, name, msg):
        arg = json.dumps({**msg, "session": self._session})
        try:
            res = await asyncio.wait_for(node.call_method(self._methods[name], arg), self.dead_after_s)
        except asyncio.TimeoutError:
            if self._connected.is_set():        # a controller that stopped answering
                self.health["dead_peer"] += 1
                self._connected.clear()
                log.warning("controller silent for %.1f s (%s): dead peer", self.dead_after_s, name)
            raise
        return json.loads(res)

    async def _session_once(self):
        client = await self._open()
        try:
            obj = await self._controller_node(client)
            self._session = None
            reply = await self._call(obj, "Hello", self._hello_msg())
            if not self._hello_understood(reply):
                return
            self._session = reply["session"]
            resend = self._on_controller_hello(reply)
            while not self._q.empty():          # what was queued before: in the resend list
                self._q.get_nowait()
            self.health["connects"] += 1
            self._connected.set()
            self.last_rx_wall = time.monotonic()
            for msg in resend:
                self.outbox.mark_sent(msg["id"], self.health["connects"])
                self._q.put_nowait(msg)
            if self.push_period_s is not None:
                await self._subscribe(client, obj)
            await self._pump(obj)
        finally:
            self._connected.clear()
            try:
                await asyncio.wait_for(client.disconnect(), 1.0)
            except Exception:                   # the connection is gone anyway
                pass

    async def _subscribe(self, client, obj):
        """Pushed readings: a subscription to the ``Reading`` variable's data changes. Publishing
        interval 0 asks for each change as it comes (asyncua's server grants it; a controller's
        server revises it up to its minimum, logged here, and readings are then up to that old).
        A subscription starts with the variable's value, so a value equal to the last one passed
        on is that reading delivered again (asyncua re-creates a subscription that published
        nothing for 1 s; a reconnect subscribes afresh), counted in ``repeated_readings``: every
        push changes the value (its ``t_ctl``), and in between readings may come in heartbeat
        answers, so the value again is not the sorter's latest reading and would count as a
        push the controller never sent."""
        link = self

        class Handler:
            def datachange_notification(self, node, val, data):
                try:
                    msg = messages.check(json.loads(val))
                except (ValueError, TypeError, messages.MessageError):
                    return                          # the initial "{}" or a bad value
                if msg["type"] != "reading":
                    return
                if val == link._reading_value:
                    link.health["repeated_readings"] += 1
                    return
                link._reading_value = val
                link._on_message(msg)

        sub = await client.create_subscription(0, Handler())
        self.publishing_interval_ms = float(sub.parameters.RequestedPublishingInterval)   # as revised
        if self.publishing_interval_ms:
            log.info("controller revised the readings' publishing interval to %.1f ms",
                     self.publishing_interval_ms)
        else:
            _publishes_only_on_change(sub)
        node = await obj.get_child(f"{self._idx}:Reading")
        await sub.subscribe_data_change(node, queuesize=1, sampling_interval=0)

    async def _ns(self, client):
        self._idx = await client.get_namespace_index(NAMESPACE)
        return self._idx

    async def _pump(self, obj):
        """Send queued messages in their order: targets and cancels as calls; a queued heartbeat
        only moves the clock that the next Heartbeat call carries, so the controller's clock
        never passes a target still waiting here. A Heartbeat call (and TakeReplies when replies
        wait) after at most 16 messages, and at least every ``heartbeat_every_s`` — but not right
        after a batch of reads only (within half that period of the last one): the target planned
        from the reading follows at once."""
        while not self._closed.is_set():
            try:
                msg = await asyncio.wait_for(self._q.get(), self.heartbeat_every_s)
            except asyncio.TimeoutError:
                msg = None
            n, only_reads = 0, msg is not None
            while msg is not None:
                only_reads = only_reads and msg["type"] == "read"
                if msg["type"] == "heartbeat":
                    self._wire_clock = (msg.get("t_s"), msg.get("encoder"))
                    self._wire_seq = msg["seq"]
                    self._wire_ask = self._wire_ask or bool(msg.get("ask_reading"))
                elif msg["type"] == "read":
                    if self._clock_sent[0] is None and self._wire_clock[0] is not None:
                        await self._heartbeat_call(obj)      # the line clock reaches it first
                        # (later reads carry their own t_s, which moves the controller's clock)
                    self._on_message(messages.check(await self._call(obj, "Read", msg)))
                else:
                    name = CALL_OF[msg["type"]]
                    task = asyncio.create_task(self._call(obj, name, msg))
                    await asyncio.sleep(0)          # the request is encrypted and written
                    self._on_wire(msg)
                    await task
                n += 1
                msg = self._q.get_nowait() if n < 16 and not self._q.empty() else None
            if only_reads and time.monotonic() - self._hb_call_wall < 0.5 * self.heartbeat_every_s:
                continue        # the target planned from this reading comes next: no call in between
            await self._heartbeat_call(obj)

    async def _heartbeat_call(self, obj):
        """The Heartbeat call with the line clock queued so far (asking for a reading in the
        reply if a queued heartbeat did: spec §12.6), taking the replies waiting with it; a
        TakeReplies call if the controller left them waiting (one that ignores
        ``take_replies``)."""
        self._hb_call_wall = time.monotonic()
        t, _ = self._clock_sent = self._wire_clock
        # the seq of the queued heartbeat whose clock the call carries, not a new one: a new
        # seq taken here could pass that of a heartbeat still queued with a later clock (the
        # runtime's thread numbers them meanwhile), and the controller's readings answering
        # this call (hb ≥ it) would count as latched after that later clock (spec §12.6)
        hb = self._heartbeat_msg(self._wire_ask and t is not None, seq=self._wire_seq,
                                 clock=self._wire_clock)
        self._wire_ask = False
        reply = await self._call(obj, "Heartbeat", {**hb, "take_replies": True})
        self.last_rx_wall = time.monotonic()
        taken = reply.get("taken")
        if taken is None and reply.get("replies"):
            taken = await self._call(obj, "TakeReplies", {"type": "heartbeat", "seq": 0})
        for out in taken or ():
            self._on_message(messages.check(out))
        if reply.get("reading") is not None:
            self._on_message(messages.check(reply))

    def backlog(self) -> int:
        """Messages queued here, not yet sent."""
        q = self._q
        return q.qsize() if q is not None else 0

    def close(self):
        self._closed.set()
        self._thread.join(5)


def _publishes_only_on_change(sub) -> None:
    """A subscription granted publishing interval 0 (asyncua's server: the controller-sim's)
    publishes when the value changes and never sends a keep-alive: its server runs no publishing
    cycle, so there is no keep-alive count to send one by. asyncua's client takes a subscription
    that published nothing for max(interval × keep-alive count × 1.5, 1 s) = 1 s as stale and
    re-creates it (a WARNING every ~1.5 s on the simulated clock, where the readings come in the
    heartbeats' answers and the variable stands; each new one delivered the standing value
    again). Silence is no staleness here: the link watches its peer itself (every heartbeat is
    answered; dead after ``dead_after_s``), so this subscription is left out of that watch. A
    server that revises the interval up (a PLC's: 1–10 ms) sends keep-alives and keeps it."""
    sub.is_stale = lambda margin: False

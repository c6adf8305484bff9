"""Controllers unlike ours against ``sortcal run`` (round 11, line15): each case is a small
variant of the controller simulator (:class:`studies.controller_sim.Controller`), a proxy that
mangles the bytes between it and the sorter, or a scripted fake server, on 127.0.0.1 (ephemeral
ports), and ``sortcal run`` is run against it as a subprocess on one short simulated stream.

    python -m studies.bench.controller_sweep -o DIR [--only NAME ...] [--json FILE] [--tree DIR]

Each case is judged on what is right whatever the controller does: no traceback; no lump picked
twice; no target whose command lies outside the robot's workspace; no pick reported picked
(the sorter's ``success``) beyond the successful grasps the controller really made for targets
the sorter sent, nor, with exit 0, fewer; bounded time (a run past :data:`CASE_TIMEOUT_S` is
killed: a hang); and an honest exit status — the case's expected one (0 where the picks are
usable, else 3 naming the controller's fault, 2 for a refused option). A case passes when every judge does.

``--tree DIR`` runs the sorter from another checkout (``PYTHONPATH=DIR``: main, for a before
column); the controllers are this tree's.
"""
from __future__ import annotations

import json
import random
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from runtime.link import messages
from studies.controller_sim import POWER_ON_S, Controller, Faults, load_cell, serve

CASE_TIMEOUT_S = 60.0          # a sortcal run past this is killed and counted as a hang
LUMPS = 60                     # ≈ 25 s of belt at 0.5 m/s, ≈ 25 targets
M32 = 1 << 32


# ------------------------------------------------------------------------------------------
# the stream
# ------------------------------------------------------------------------------------------
def make_stream(out: Path, name: str = "base", **kw) -> Path:
    from studies.stream import StreamConfig, simulate_stream, write_stream
    d = out / name
    if not (d / "stream.csv").exists():
        d.mkdir(parents=True, exist_ok=True)
        write_stream(simulate_stream(StreamConfig(**{"lumps": LUMPS, "seed": 3, **kw})), d)
    return d


def _belt(d: Path):
    import numpy as np
    tab = np.genfromtxt(d / "belt.csv", delimiter=",", names=True)
    return tab["t_s"], tab["encoder"].astype(np.int64)


# ------------------------------------------------------------------------------------------
# controller variants (the simulator changed in one respect)
# ------------------------------------------------------------------------------------------
class Recorded(Controller):
    """The simulator, recording every target it received (the judge's record)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.received: list[dict] = []
        self.sent_success: set[int] = set()

    def _on_target(self, conn, msg, wall):
        self.received.append(msg)
        super()._on_target(conn, msg, wall)

    def _outcome(self, tid, result, **extra):
        if result == "success":
            self.sent_success.add(int(tid))
        super()._outcome(tid, result, **extra)

class OutOfOrderAcks(Recorded):
    """Acks held and sent in pairs, the later target's first."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.held: list = []

    def _ack(self, conn, tid, wall, duplicate=False):
        self.held.append(messages.ack(tid, duplicate))
        if len(self.held) >= 2:
            for m in reversed(self.held):
                self._send(conn, m)
            self.held = []

class RefusesEveryOther(Recorded):
    """Acknowledges every target, then refuses every other one (outcome ``refused``)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.n = 0

    def _on_target(self, conn, msg, wall):
        self.n += 1
        if self.n % 2 or not self.seen.add(msg["id"]):
            return super()._on_target(conn, msg, wall)
        self.received.append(msg)
        self.counts["targets"] += 1
        self._ack(conn, msg["id"], wall)
        self._outcome(msg["id"], "refused", reason="robot in manual mode")

class RefusesAll(Recorded):
    def _on_target(self, conn, msg, wall):
        self.received.append(msg)
        if self.seen.add(msg["id"]):
            self.counts["targets"] += 1
            self._outcome(msg["id"], "refused", reason="robot in manual mode")
        self._ack(conn, msg["id"], wall)

class RefusesFirstTry(Recorded):
    """Refuses each lump's first target "not reachable yet", to be retried after 0.3 s (spec
    §12.1 ``retry_after_s``); takes the next one."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.tried: set = set()

    def _on_target(self, conn, msg, wall):
        if msg["lump"] in self.tried or not self.seen.add(msg["id"]):
            return super()._on_target(conn, msg, wall)
        self.received.append(msg)
        self.tried.add(msg["lump"])
        self.counts["targets"] += 1
        self._ack(conn, msg["id"], wall)
        self._outcome(msg["id"], "refused", reason="not reachable yet", retry_after_s=0.3)

class PhantomPicks(Recorded):
    """With each target, an ack and a success for an id the sorter never sent."""

    def _on_target(self, conn, msg, wall):
        super()._on_target(conn, msg, wall)
        self._send(conn, messages.ack(msg["id"] + 10**9))
        Controller._outcome(self, msg["id"] + 10**9, "success", t_grasp_s=0.0)

class ClosesAfterEachMessage(Recorded):
    """Closes the connection after each ack or outcome it sends."""

    def _send(self, conn, msg):
        super()._send(conn, msg)
        if conn is not None:
            conn.close()

class RefusesConnectionsFirst5s(Recorded):
    t0 = None

    def step(self, timeout_s=0.01):
        if self.server is not None:
            if self.t0 is None:
                self.t0 = time.monotonic()
            self.server.refusing = time.monotonic() - self.t0 < 5.0
        super().step(timeout_s)

class RestartWithQueue(Recorded):
    """Restarts (state lost) 8 s after the first target, once targets are queued."""

    def _faults(self, now_t, wall):
        if (self.faults.restart_at_s is None and self.t_first is not None and self.db
                and now_t - self.t_first >= 8.0):
            self.faults.restart_at_s = now_t - self.t_first
        super()._faults(now_t, wall)

class RestartSameBoot(RestartWithQueue):
    """A restart that loses the queue but keeps its boot id (a fixed configured name)."""

    def _boot_state(self):
        boot = getattr(self, "boot", None)
        super()._boot_state()
        if boot is not None:
            self.boot = boot

class ReadingJitter(Recorded):
    """Its readings' time stamps jitter (σ 2 ms: a clock read by a busy task)."""
    rng = random.Random(7)

    def _reading(self, req, enc, t_latch, **extra):
        return super()._reading(req, enc, t_latch + self.rng.gauss(0.0, 0.002), **extra)

class ReadingsStop(Recorded):
    """Stops pushing (and answering for) readings 5 s after the first target; the link
    (heartbeats, acks, outcomes) stays up."""

    def _stopped(self, now_t):
        return self.t_first is not None and now_t - self.t_first > 5.0

    def _push(self, now_t):
        if not self._stopped(now_t):
            super()._push(now_t)

    def _answer_heartbeat(self, now_t):
        if self._stopped(now_t):
            self._asked = None
            return
        super()._answer_heartbeat(now_t)

def clock_at(offset_s):
    class ClockOffset(Recorded):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.t_boot_line = -POWER_ON_S - offset_s
    return ClockOffset


VARIANTS = {c.__name__: c for c in (
    Recorded, OutOfOrderAcks, RefusesEveryOther, RefusesAll, RefusesFirstTry, PhantomPicks,
    ClosesAfterEachMessage,
    RefusesConnectionsFirst5s, RestartWithQueue, RestartSameBoot, ReadingJitter, ReadingsStop)}
VARIANTS.update(ClockPlus5h=clock_at(5 * 3600.0), ClockMinus5h=clock_at(-5 * 3600.0 - 2 * POWER_ON_S),
                ClockUnixEpoch=clock_at(1.798e9))


# ------------------------------------------------------------------------------------------
# the wire: a proxy that changes the controller's bytes on their way to the sorter
# ------------------------------------------------------------------------------------------
class Proxy:
    """Listens on 127.0.0.1 (a free port), connects each sorter to ``upstream``; the sorter's
    bytes pass unchanged, the controller's go through ``mangle(line) → [(bytes, delay_s)]``
    line by line (``coalesce_s``: lines gathered over that long and sent as one segment)."""

    def __init__(self, upstream, mangle=None, coalesce_s: float = 0.0):
        self.upstream, self.mangle, self.coalesce_s = upstream, mangle, coalesce_s
        self.lsock = socket.create_server(("127.0.0.1", 0))
        self.lsock.settimeout(0.1)
        self.port = self.lsock.getsockname()[1]
        self.closed = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while not self.closed.is_set():
            try:
                down, _ = self.lsock.accept()
            except (socket.timeout, OSError):
                continue
            try:
                up = socket.create_connection(self.upstream, timeout=1.0)
            except OSError:
                down.close()
                continue
            for s in (up, down):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                s.settimeout(0.05)
            threading.Thread(target=self._pump, args=(down, up, None), daemon=True).start()
            threading.Thread(target=self._pump, args=(up, down, self.mangle), daemon=True).start()

    def _pump(self, src, dst, mangle):
        buf, batch, t_batch = b"", b"", None
        while not self.closed.is_set():
            try:
                data = src.recv(65536)
                if not data:
                    break
            except socket.timeout:
                data = b""
            except OSError:
                break
            try:
                if mangle is None:
                    if data:
                        dst.sendall(data)
                    continue
                buf += data
                *lines, buf = buf.split(b"\n")
                for ln in lines:
                    for chunk, delay in mangle(ln + b"\n"):
                        if self.coalesce_s:
                            batch += chunk
                            t_batch = t_batch or time.monotonic()
                            continue
                        dst.sendall(chunk)
                        if delay:
                            time.sleep(delay)
                if batch and time.monotonic() - t_batch >= self.coalesce_s:
                    dst.sendall(batch)
                    batch, t_batch = b"", None
            except OSError:
                break
        for s in (src, dst):
            try:
                s.close()
            except OSError:
                pass

    def close(self):
        self.closed.set()
        self.lsock.close()


def split_bytes(line, rng=random.Random(3)):                    # noqa: B008 (a running stream)
    """A line cut into pieces of 1–9 bytes, 0.2 ms apart (each its own segment)."""
    out, k = [], 0
    while k < len(line):
        n = rng.randint(1, 9)
        out.append((line[k:k + n], 0.0002))
        k += n
    return out


def crlf(line):
    return [(line[:-1] + b"\r\n", 0.0)]


def garbage(line, n=[0]):                                        # noqa: B006 (a running count)
    """Every 5th line preceded by a garbage line, a message of an unknown type, a line of
    binary noise and an empty JSON object."""
    n[0] += 1
    if n[0] % 5:
        return [(line, 0.0)]
    junk = (b"%%garbage%% not json\n{\"type\":\"status\",\"mode\":\"auto\"}\n\x00\xff\xfe\x01\n{}\n")
    return [(junk + line, 0.0)]


def _rewrite(change):
    """A mangle that changes each message the controller sends by ``change(msg)``."""
    def mangle(line):
        msg = json.loads(line)
        change(msg)
        return [(json.dumps(msg).encode() + b"\n", 0.0)]
    return mangle


def _result_done(msg):
    if msg.get("type") == "outcome" and msg.get("result") == "success":
        msg["result"] = "done"


def _ids_as_strings(msg):
    if msg.get("type") in ("ack", "outcome"):
        msg["id"] = str(msg["id"])


def proto_v2(line):
    msg = json.loads(line)
    if msg.get("type") == "hello":
        msg["proto"] = "sortcal-link/2"
        return [(json.dumps(msg).encode() + b"\n", 0.0)]
    return [(line, 0.0)]


# ------------------------------------------------------------------------------------------
# scripted fakes
# ------------------------------------------------------------------------------------------
class SilentServer:
    """Accepts connections, reads what comes, never speaks."""

    def __init__(self):
        self.lsock = socket.create_server(("127.0.0.1", 0))
        self.lsock.settimeout(0.1)
        self.port = self.lsock.getsockname()[1]
        self.closed = threading.Event()
        self.socks = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while not self.closed.is_set():
            try:
                s, _ = self.lsock.accept()
                self.socks.append(s)
            except (socket.timeout, OSError):
                continue

    def close(self):
        self.closed.set()
        for s in self.socks:
            s.close()
        self.lsock.close()


# ------------------------------------------------------------------------------------------
# OPC UA servers unlike ours (asyncua, the ``link`` extra)
# ------------------------------------------------------------------------------------------
def make_pkis(out: Path) -> dict:
    """The sorter's --pki folders: ``ours`` (trusted by the controller, pinning its
    certificate), ``stranger`` (a client certificate the controller does not trust),
    ``other_server`` (pins another controller's certificate), ``no_server_pem``."""
    import shutil

    from runtime.link.certs import make_test_pki
    pki, other = out / "pki", out / "pki_other"
    if not (pki / "server.pem").exists():
        make_test_pki(str(pki))
        make_test_pki(str(other), stranger=False)
    folders = {"ours": pki}
    for name, files in (("stranger", {"client.pem": pki / "stranger.pem",
                                      "client-key.pem": pki / "stranger-key.pem",
                                      "server.pem": pki / "server.pem"}),
                        ("other_server", {"client.pem": pki / "client.pem",
                                          "client-key.pem": pki / "client-key.pem",
                                          "server.pem": other / "server.pem"}),
                        ("no_server_pem", {"client.pem": pki / "client.pem",
                                           "client-key.pem": pki / "client-key.pem"})):
        d = folders[name] = out / f"pki_{name}"
        d.mkdir(exist_ok=True)
        for f, src in files.items():
            shutil.copy(src, d / f)
    return folders


def _opcua_servers():
    from runtime.link.opcua import OpcuaServer

    class NoNodes(OpcuaServer):
        """Secured as ours, but no ``Controller`` object (another program's server)."""
        object_name = "Cell"

    class WrongNamespace(OpcuaServer):
        """Our nodes under another namespace URI (a controller configured by another make)."""
        namespace = "urn:acme:robotics:controller"

    class Unsecured(OpcuaServer):
        """Our nodes on an endpoint without security (policy None): must be refused."""

        async def _setup(self):
            from asyncua import ua
            server = await super()._setup()
            server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
            return server

    return {"no_nodes": NoNodes, "wrong_ns": WrongNamespace, "unsecured": Unsecured}


def _start_opcua(spec, ctl, pki: Path):
    """(url, stop) of the controller ``ctl`` served by the case's OPC UA server."""
    cls = _opcua_servers().get(spec["opcua"])
    if cls is None:                          # ours
        from runtime.link.opcua import OpcuaServer as cls
    server = cls("127.0.0.1", 0, ctl, pki_dir=str(pki))
    server.heartbeat_msg, ctl.server = ctl.heartbeat_msg, server
    stop = threading.Event()
    th = threading.Thread(target=ctl.run, args=(stop,), daemon=True)
    th.start()

    def close():
        stop.set()
        th.join(10)
        server.close()
    return f"opc.tcp://127.0.0.1:{server.port}", close


# ------------------------------------------------------------------------------------------
# the cases
# ------------------------------------------------------------------------------------------
# name → (what it is, spec): spec keys: ``variant`` (Controller subclass name), ``faults``
# (studies.controller_sim.Faults), ``proxy`` (mangle function) and ``coalesce_s``, ``fake``
# ("silent"), ``opcua`` (the server: "ours", "no_nodes", "wrong_ns", "unsecured") and ``pki``
# (the sorter's folder), ``stream`` (StreamConfig changes), ``encoder``, ``realtime``,
# ``no_link`` (no link is ever made), ``want_exit``, ``say`` (words stderr must hold when the
# exit is not 0)
CASES = {
    "reference (our controller-sim)": {"want_exit": 0},
    "acks 1 s late": {"faults": {"ack_delay_s": 1.0}, "want_exit": 0},
    "acks out of order (pairs reversed)": {"variant": "OutOfOrderAcks", "want_exit": 0},
    "every message twice": {"faults": {"duplicate_p": 1.0}, "want_exit": 0},
    "refuses every other pick": {"variant": "RefusesEveryOther", "want_exit": 3, "say": "refused"},
    "refuses every pick": {"variant": "RefusesAll", "want_exit": 3, "say": "refused"},
    "refuses each lump's first try, retry later": {"variant": "RefusesFirstTry", "want_exit": 0},
    "ack + success for a pick never sent": {"variant": "PhantomPicks", "want_exit": 3,
                                            "say": "never sent"},
    "lines split in 1-9 byte segments": {"proxy": "split_bytes", "want_exit": 0},
    "several lines per segment (30 ms)": {"proxy": "none", "coalesce_s": 0.03, "want_exit": 0},
    "CRLF line ends": {"proxy": "crlf", "want_exit": 0},
    "garbage, unknown type, binary lines": {"proxy": "garbage", "want_exit": 0},
    "protocol sortcal-link/2": {"no_link": True, "proxy": "proto_v2", "want_exit": 3,
                                "say": "sortcal-link/2"},
    "outcome result 'done' for success": {"proxy": "result_done", "want_exit": 3,
                                          "say": "no message of ours"},
    "ack/outcome ids echoed as strings": {"proxy": "ids_as_strings", "want_exit": 3,
                                          "say": "no message of ours"},
    "accepts, never speaks": {"no_link": True, "fake": "silent", "want_exit": 3, "say": "never"},
    "closes after each ack/outcome": {"variant": "ClosesAfterEachMessage", "want_exit": 3,
                                      "say": "no outcome"},
    "refuses connections for 5 s": {"variant": "RefusesConnectionsFirst5s", "want_exit": 0},
    "restart with picks queued (new boot)": {"variant": "RestartWithQueue", "want_exit": 0},
    "restart with picks queued, same boot id": {"variant": "RestartSameBoot", "want_exit": 0},
    "pushed readings, t_ctl jitter σ 2 ms": {"variant": "ReadingJitter", "encoder": "pushed",
                                             "want_exit": 0},
    "pushed readings, 32-bit wrap in the run": {"encoder": "pushed", "want_exit": 0,
                                                "stream": {"encoder_start": M32 - 60_000}},
    "pushed readings stop after 5 s, link up": {"variant": "ReadingsStop", "encoder": "pushed",
                                                "want_exit": 3, "say": "reading"},
    "controller clock +5 h (readings)": {"variant": "ClockPlus5h", "encoder": "controller",
                                         "want_exit": 0},
    "controller clock -5 h, negative (readings)": {"variant": "ClockMinus5h",
                                                   "encoder": "controller", "want_exit": 0},
    "controller clock Unix epoch s (pushed)": {"variant": "ClockUnixEpoch", "encoder": "pushed",
                                               "want_exit": 0},
    "real time: reference": {"realtime": True, "want_exit": 0},
    "real time: acks 1 s late": {"realtime": True, "faults": {"ack_delay_s": 1.0}, "want_exit": 0},
    "real time: pushed readings": {"realtime": True, "encoder": "pushed", "want_exit": 0},
    "real time: pushed, controller clock +5 h": {"realtime": True, "variant": "ClockPlus5h",
                                                 "encoder": "pushed", "want_exit": 0},
    "OPC UA: reference (our controller-sim)": {"opcua": "ours", "want_exit": 0},
    "OPC UA: a server without our nodes": {"no_link": True, "opcua": "no_nodes", "want_exit": 3,
                                           "say": "no Objects/Controller"},
    "OPC UA: our nodes in another namespace": {"no_link": True, "opcua": "wrong_ns", "want_exit": 3,
                                               "say": "in namespace 'urn:sortcal:controller'"},
    "OPC UA: an unsecured endpoint only": {"no_link": True, "opcua": "unsecured", "want_exit": 3,
                                           "say": "no secure session"},
    "OPC UA: our client certificate untrusted": {"no_link": True, "opcua": "ours", "pki": "stranger",
                                                 "want_exit": 3, "say": "BadCertificateUntrusted"},
    "OPC UA: server certificate not the pinned one": {"no_link": True, "opcua": "ours", "pki": "other_server",
                                                      "want_exit": 3, "say": "no secure session"},
    "OPC UA: no server certificate to pin": {"opcua": "ours", "pki": "no_server_pem",
                                             "want_exit": 2, "say": "server.pem"},
}


def _start_controller(spec, d: Path):
    """(url, close, controller or None) of the case's controller."""
    if spec.get("fake") == "silent":
        srv = SilentServer()
        return f"tcp://127.0.0.1:{srv.port}", srv.close, None
    cls = VARIANTS[spec.get("variant", "Recorded")]
    ctl = cls(load_cell(str(d / "calibration.json")), Faults(**spec.get("faults", {})),
              belt=_belt(d))
    if "opcua" in spec:
        return (*_start_opcua(spec, ctl, d.parent / "pki"), ctl)
    stop, ready = threading.Event(), {}
    th = threading.Thread(target=serve, args=(ctl, "tcp://127.0.0.1:0"), daemon=True,
                          kwargs={"stop": stop, "on_listening": lambda u: ready.setdefault("u", u)})
    th.start()
    t_end = time.monotonic() + 10
    while "u" not in ready and time.monotonic() < t_end:
        time.sleep(0.01)
    url, closers = ready["u"], [stop.set]
    if "proxy" in spec:
        port = int(url.rsplit(":", 1)[1])
        mangle = {"none": None, "split_bytes": split_bytes, "crlf": crlf, "garbage": garbage,
                  "proto_v2": proto_v2, "result_done": _rewrite(_result_done),
                  "ids_as_strings": _rewrite(_ids_as_strings)}[spec["proxy"]]
        px = Proxy(("127.0.0.1", port), mangle or (lambda ln: [(ln, 0.0)]),
                   spec.get("coalesce_s", 0.0))
        url = f"tcp://127.0.0.1:{px.port}"
        closers.append(px.close)

    def close():
        for c in closers:
            c()
        th.join(10)
    return url, close, ctl


def _outside_workspace(d: Path, targets) -> int:
    from calib.calfile import load_calibration
    from runtime.motion import ScalarIK
    ik = ScalarIK(load_calibration(str(d / "calibration.json")).nominal)
    return sum(1 for t in targets if ik(*t["cmd"]) is None)


def judge(r: dict, spec: dict, stderr: str) -> list[str]:
    """The case's faults (empty: right) from its figures ``r`` and the sorter's stderr."""
    faults = []
    if r["hang"]:
        faults.append("hang")
    if r["traceback"]:
        faults.append("traceback")
    if r.get("duplicate_picks"):
        faults.append("duplicate pick")
    if r.get("outside_workspace"):
        faults.append("pick outside the workspace")
    if r.get("reported_not_picked"):
        faults.append("reported picked, not picked")
    if r.get("picked_not_reported") and r["exit"] == 0:
        faults.append("picked, not reported, exit 0")
    if not r["hang"] and r["exit"] != spec["want_exit"]:
        faults.append(f"exit {r['exit']}, want {spec['want_exit']}")
    elif r["exit"] and spec.get("say") and spec["say"] not in stderr:
        faults.append(f"exit {r['exit']} without naming {spec['say']!r}")
    return faults


def run_case(name: str, spec: dict, out: Path, tree=None) -> dict:
    kw = dict(spec.get("stream", {}))
    if spec.get("realtime") or spec.get("no_link"):
        # in real time a shorter stream (≈ 8 s); so too where no link is ever made: the sorter
        # then paces the stream in real time, after waiting 10 s for the link
        kw["lumps"] = LUMPS // 3
    name = "_".join(f"{k}{v}" for k, v in sorted(kw.items())) or "base"
    d = make_stream(out, name, **kw)
    pkis = make_pkis(out) if "opcua" in spec else {}
    url, close, ctl = _start_controller(spec, d)
    cmd = [sys.executable, "-m", "calib.cli", "run", "--calibration", str(d / "calibration.json"),
           "--source", str(d / "stream.csv"), "--controller", url,
           "--encoder", spec.get("encoder", "stream"), "--status-every-s", "1000"]
    if pkis:
        cmd += ["--pki", str(pkis[spec.get("pki", "ours")])]
    if spec.get("realtime"):
        cmd.append("--realtime")
    from studies.bench.stream_sweep import _env
    env, cwd = _env(tree)
    t0 = time.monotonic()
    hang = False
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=CASE_TIMEOUT_S, env=env,
                           cwd=cwd)
        code, stdout, stderr = p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired as exc:
        hang, code = True, None
        stdout = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        stderr = exc.stderr.decode() if isinstance(exc.stderr, bytes) else (exc.stderr or "")
    wall = time.monotonic() - t0
    close()
    summary = {}
    for ln in reversed(stdout.splitlines()):
        if ln.startswith("{"):
            summary = json.loads(ln)
            break
    said = [ln for ln in stderr.splitlines() if ln.startswith("sortcal")]
    r = {"exit": code, "wall_s": round(wall, 1), "hang": hang, "traceback": "Traceback" in stderr,
         "targets": summary.get("targets"), "success": summary.get("success"),
         "said": said[-1] if said else "", "summary": summary, "stderr_tail": stderr[-2000:]}
    if ctl is not None:
        cs = ctl.summary()
        r.update(ctl_received=len(ctl.received), ctl_picked=cs["picked"],
                 duplicate_picks=cs["duplicate_picks"],
                 outside_workspace=_outside_workspace(d, ctl.received))
        real = len(ctl.sent_success & {t["id"] for t in ctl.received})
        r["reported_not_picked"] = max(0, (summary.get("success") or 0) - real)
        r["picked_not_reported"] = max(0, real - (summary.get("success") or 0))
    r["faults"] = judge(r, spec, stderr)
    return r


def main(argv=None) -> int:
    from studies.bench.options import sweep_parser
    args = sweep_parser(__doc__, "case").parse_args(argv)
    import logging
    for name in ("asyncua", "asyncuagds"):          # the servers' complaints of refused clients
        logging.getLogger(name).setLevel(logging.CRITICAL)
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for name, spec in CASES.items():
        if args.only and not any(s in name for s in args.only):
            continue
        r = results[name] = run_case(name, spec, args.out, args.tree)
        print(f"{name:44s} exit {r['exit']} {r['wall_s']:5.1f} s targets {r['targets']} ok "
              f"{r['success']} ctl picked {r.get('ctl_picked', '-')} | "
              f"{'; '.join(r['faults']) or 'right'} | {r['said'][:150]}", flush=True)
    n_bad = sum(1 for r in results.values() if r["faults"])
    print(f"{len(results)} cases, {n_bad} with faults")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 1 if n_bad else 0


if __name__ == "__main__":
    sys.exit(main())

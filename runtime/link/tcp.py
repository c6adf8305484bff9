"""TCP transport: newline-delimited JSON (spec §12). :class:`TcpLink` is the sorter (client);
:class:`TcpServer` the controller's end (used by ``sortcal controller-sim``).

Both ends send a heartbeat at least every 0.2 s and drop a connection on which nothing arrived
for ``dead_after_s`` (1 s); the sorter then reconnects every ``retry_s`` and resends.
"""
from __future__ import annotations

import logging
import socket
import threading
import time

from runtime.link import messages
from runtime.link.client import SorterEnd

log = logging.getLogger(__name__)


_TOO_LONG = b"x" * (messages.MAX_LINE_BYTES + 1)   # stands for a line dropped unread


class LineReader:
    """Split a byte stream into message lines (bounded): a line longer than
    ``MAX_LINE_BYTES`` is dropped as it arrives, up to its newline, and stands in the result
    as one line that :func:`messages.decode` refuses ("line too long"), so the connection
    goes on (before, the reader raised and the link's thread died)."""

    def __init__(self):
        self.buf = b""
        self.skipping = False           # inside an over-long line, dropping to its newline

    def feed(self, data: bytes) -> list[bytes]:
        self.buf += data
        *lines, self.buf = self.buf.split(b"\n")
        if self.skipping:
            if not lines:               # still inside it
                self.buf = b""
                return []
            lines, self.skipping = lines[1:], False     # its newline came
        if len(self.buf) > messages.MAX_LINE_BYTES:
            lines.append(_TOO_LONG)
            self.buf, self.skipping = b"", True
        return [ln for ln in lines if ln.strip()]


def _recv_lines(sock, reader: LineReader):
    """Lines available now (empty list on timeout); None when the peer closed."""
    try:
        data = sock.recv(65536)
    except socket.timeout:
        return []
    except OSError:
        return None
    if not data:
        return None
    return reader.feed(data)


class TcpLink(SorterEnd):
    """The sorter's TCP connection to the controller (reconnects in a background thread)."""

    def __init__(self, host: str, port: int, retry_s: float = 0.05, **options):
        super().__init__(**options)
        self.addr = (host, int(port))
        self.retry_s = float(retry_s)
        self._sock = None
        self._wlock = threading.Lock()
        self._last_tx = 0.0
        self._thread = threading.Thread(target=self._run, name="sortcal-link-tcp", daemon=True)
        self._thread.start()

    def _transmit(self, msg):
        with self._wlock:
            if self._sock is None:
                return False
            return self._write(msg)

    def _write(self, msg):          # caller holds _wlock
        if self._sock is None:      # dropped by an earlier write of the same batch
            return False
        try:
            self._sock.sendall(messages.encode(msg))
            self._last_tx = time.monotonic()
            self._on_wire(msg)
            return True
        except OSError:
            self._drop("send failed")
            return False

    def _drop(self, why):
        if self._sock is not None:
            log.warning("controller link lost: %s", why)
            try:
                self._sock.close()
            except OSError:
                pass
            self._sock = None
            self._connected.clear()
            self.health["disconnects"] += 1

    def _handshake(self, sock):
        """Send hello, wait for the controller's (≤ dead_after_s); the resend list or None."""
        sock.settimeout(0.05)
        sock.sendall(messages.encode(self._hello_msg()))
        reader, t_end = LineReader(), time.monotonic() + self.dead_after_s
        while time.monotonic() < t_end:
            lines = _recv_lines(sock, reader)
            if lines is None:
                self._refusal("closed the connection before its hello")
                return None, None, None
            for k, ln in enumerate(lines):
                msg = messages.decode(ln)
                if msg["type"] == "hello":     # what followed it in the same read comes next
                    if not self._hello_understood(msg):
                        return None, None, None
                    return self._on_controller_hello(msg), reader, lines[k + 1:]
        self._refusal(f"accepted the connection but sent no hello within {self.dead_after_s:.1f} s")
        return None, None, None

    def _connect_once(self):
        try:
            sock = socket.create_connection(self.addr, timeout=0.5)
        except OSError:
            return None
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            resend, reader, early = self._handshake(sock)
        except (OSError, messages.MessageError) as exc:
            self._refusal(f"handshake failed ({exc})")
            sock.close()                         # (it was left open, one per attempt)
            return None
        if resend is None:
            sock.close()
            return None
        with self._wlock:
            self._sock = sock
            self.health["connects"] += 1
            for msg in resend:
                if not self._write(msg):
                    break
                self.outbox.mark_sent(msg["id"], self.health["connects"])
            if self._clock[0] is not None:
                self._write(self._heartbeat_msg())
            if self._sock is None:      # the controller closed it while we resent
                return None
            self._connected.set()
        self._handle(early)
        return sock, reader

    def _run(self):
        while not self._closed.is_set():
            opened = self._connect_once()
            if opened is None:
                self._closed.wait(self.retry_s)
                continue
            self.last_rx_wall = time.monotonic()
            self._serve(*opened)

    def _serve(self, sock, reader):
        """Read the connection ``sock`` until it drops (it may have dropped already: a send
        from the runtime's thread failed in between; before, the reader then took the dropped
        ``None`` for its socket and the link's thread died with a traceback)."""
        while not self._closed.is_set() and self._sock is sock:
            lines = _recv_lines(sock, reader)
            now = time.monotonic()
            if lines is None:
                with self._wlock:
                    if self._sock is sock:
                        self._drop("controller closed the connection")
                return
            self._handle(lines)
            if now - self.last_rx_wall > self.dead_after_s:
                self.health["dead_peer"] += 1
                with self._wlock:
                    self._drop(f"no message for {self.dead_after_s:.1f} s")
                return
            if now - self._last_tx > self.heartbeat_every_s:
                self._transmit(self._heartbeat_msg())

    def _handle(self, lines):
        """The controller's lines: a bad one is counted and logged, never fatal."""
        for ln in lines:
            try:
                self._on_message(messages.decode(ln))
            except messages.MessageError as exc:
                self.health["bad_messages"] += 1
                self.health["bad_message"] = str(exc)         # the last one (the run's exit names it)
                log.warning("bad message from the controller: %s", exc)

    def close(self):
        self._closed.set()
        with self._wlock:
            if self._sock is not None:
                try:
                    self._sock.close()
                except OSError:
                    pass
                self._sock = None
        self._thread.join(2.0)


class TcpConnection:
    """One accepted sorter connection on the controller side; ``send`` is thread-safe."""

    def __init__(self, sock, addr):
        self.sock, self.addr = sock, addr
        self.lock = threading.Lock()
        self.open = True
        self.last_tx = 0.0

    def send(self, msg) -> bool:
        with self.lock:
            if not self.open:
                return False
            try:
                self.sock.sendall(messages.encode(msg))
                self.last_tx = time.monotonic()
                return True
            except OSError:
                self.close_locked()
                return False

    def close_locked(self):
        if self.open:
            self.open = False
            try:
                self.sock.close()
            except OSError:
                pass

    def close(self):
        with self.lock:
            self.close_locked()


class TcpServer:
    """The controller's listening end. ``handler`` gets ``on_message(conn, msg)`` (from the
    connection's reader thread) and ``on_disconnect(conn)``; connections are refused (accepted
    and closed at once) while ``refusing`` is set."""

    def __init__(self, host: str, port: int, handler, dead_after_s: float = 1.0,
                 heartbeat_every_s: float = 0.2):
        self.handler = handler
        self.dead_after_s, self.heartbeat_every_s = float(dead_after_s), float(heartbeat_every_s)
        self.refusing = False
        self.conns: list[TcpConnection] = []
        from runtime.hostport import address_family
        self._lsock = socket.create_server((host, int(port)), family=address_family(host))
        self._lsock.settimeout(0.1)
        self.port = self._lsock.getsockname()[1]
        self._closed = threading.Event()
        self.heartbeat_msg = None       # callable () → heartbeat dict, set by the controller
        self._thread = threading.Thread(target=self._accept_loop, name="controller-accept", daemon=True)
        self._thread.start()

    def _accept_loop(self):
        while not self._closed.is_set():
            try:
                sock, addr = self._lsock.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            if self.refusing:
                sock.close()
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            sock.settimeout(0.05)
            conn = TcpConnection(sock, addr)
            self.conns.append(conn)
            threading.Thread(target=self._serve, args=(conn,), name="controller-conn", daemon=True).start()

    def _serve(self, conn):
        reader, last_rx = LineReader(), time.monotonic()
        while not self._closed.is_set() and conn.open:
            lines = _recv_lines(conn.sock, reader)
            now = time.monotonic()
            if lines is None:
                break
            if lines:
                last_rx = now
            for ln in lines:
                try:
                    msg = messages.decode(ln)
                except messages.MessageError as exc:
                    log.warning("bad message from %s: %s", conn.addr, exc)
                    continue
                self.handler.on_message(conn, msg)
            if now - last_rx > self.dead_after_s:
                log.warning("sorter %s silent for %.1f s: closing", conn.addr, self.dead_after_s)
                break
            if self.heartbeat_msg is not None and now - conn.last_tx > self.heartbeat_every_s:
                conn.send(self.heartbeat_msg())
        conn.close()
        if conn in self.conns:
            self.conns.remove(conn)
        self.handler.on_disconnect(conn)

    def drop_all(self):
        for c in list(self.conns):
            c.close()

    def close(self):
        self._closed.set()
        self.drop_all()
        try:
            self._lsock.close()
        except OSError:
            pass
        self._thread.join(1.0)

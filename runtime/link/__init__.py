"""runtime.link — the sorter's link to the robot controller (spec §12).

One interface, :class:`Link`, and two transports, chosen by the URL:

- ``tcp://HOST:PORT`` — :class:`runtime.link.tcp.TcpLink`: the paper's way, the sorter connects
  to the controller's "target information database"; newline-delimited JSON
  (:mod:`runtime.link.messages`).
- ``opc.tcp://HOST:PORT`` — :class:`runtime.link.opcua.OpcuaLink`: the controller is an OPC UA
  server (asyncua, extra ``link``; imported only here), SignAndEncrypt with certificates.

Delivery (both transports, :mod:`runtime.link.delivery`): unique target ids, resent after a
reconnect until acknowledged (and after a controller restart until an outcome arrives), the
controller de-duplicates by id, bounded queues that drop expired targets first and count them,
heartbeats that find a dead peer within ``dead_after_s`` (1 s).

Importing this package needs the standard library only.
"""
from __future__ import annotations

import logging
from urllib.parse import urlparse

log = logging.getLogger(__name__)


class Link:
    """What the sorter needs from a controller link. Times are the line clock (seconds)."""

    def send_target(self, msg: dict, now_t: float) -> None:
        """Queue a target message (:mod:`runtime.link.messages`) and send it when connected."""
        raise NotImplementedError

    def cancel(self, target_id: int) -> None:
        raise NotImplementedError

    def heartbeat(self, t_s: float, encoder: int) -> None:
        """Tell the controller the line clock and encoder (and that the sorter is alive)."""
        raise NotImplementedError

    def read(self, t_s: float, timeout_s: float = 0.25) -> dict | None:
        """The controller's readings (its encoder count with its own time stamp, the robot's
        joints and TCP), asked at line time ``t_s``; None if none came (spec §12.1, ``read``)."""
        raise NotImplementedError

    def outcomes(self) -> list[dict]:
        """Outcome messages received since the last call (each target's once)."""
        raise NotImplementedError

    def status(self) -> dict:
        """Counters and health: connected, connects, dead peers, queue sizes, outbox counts."""
        raise NotImplementedError

    def wait_connected(self, timeout_s: float) -> bool:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError


# the path each transport's URL may carry: none (or "/"); OPC UA also its endpoint's, /sortcal/
URL_PATHS = {"tcp": ("", "/"), "opc.tcp": ("", "/", "/sortcal", "/sortcal/")}


def parse_url(url: str):
    """(scheme, host, port) of ``tcp://HOST:PORT`` or ``opc.tcp://HOST:PORT``; ValueError else,
    also for a path, query, fragment or user name that the link would silently ignore."""
    u = urlparse(url)
    form = f"controller URL must be tcp://HOST:PORT or opc.tcp://HOST:PORT, got {url!r}"
    try:
        port = u.port
    except ValueError as exc:               # urllib: 'Port out of range 0-65535' and the like
        raise ValueError(f"{form} ({exc})") from None
    if u.scheme not in URL_PATHS or not u.hostname or port is None:
        raise ValueError(form)
    ignored = [name for name, there in (("a path", u.path not in URL_PATHS[u.scheme]),
                                        ("a query", u.query or "?" in url),
                                        ("a fragment", u.fragment or "#" in url),
                                        ("a user name", "@" in u.netloc)) if there]
    if ignored:
        raise ValueError(f"{form}: {' and '.join(ignored)} would be ignored")
    from runtime.hostport import split_hostport
    try:                          # the HOST:PORT rule of every address (' 127.0.0.1', '+80')
        split_hostport(u.netloc)
    except ValueError as exc:
        raise ValueError(f"{form} ({exc})") from None
    return u.scheme, u.hostname, port


def connect(url: str, **options) -> Link:
    """A :class:`Link` to the controller at ``url`` (starts connecting in the background)."""
    scheme, host, port = parse_url(url)
    if scheme == "tcp":
        from runtime.link.tcp import TcpLink
        return TcpLink(host, port, **options)
    from runtime.link.opcua import OpcuaLink
    return OpcuaLink(url, **options)

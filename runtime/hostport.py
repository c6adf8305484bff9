"""Listening addresses of the line and the commissioning page: ``HOST:PORT`` with an IPv6
address in brackets (``[::1]:8088``), the socket family of a host, and the one rule for what
counts as loopback (standard library only: the runtime's light install uses it)."""
from __future__ import annotations

import ipaddress
import socket

LOOPBACK_NAMES = ("localhost",)


def split_hostport(text: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``[IPV6]:PORT`` → (host without brackets, port 0–65535); ValueError
    naming the form otherwise (an IPv6 address without brackets is ambiguous: ``::1:80``)."""
    if text.startswith("["):
        host, closed, rest = text[1:].partition("]")
        if not closed or not rest.startswith(":"):
            raise ValueError(f"expected [IPV6]:PORT, got {text!r}")
        port = rest[1:]
    else:
        host, _, port = text.rpartition(":")
        if ":" in host:
            raise ValueError(f"an IPv6 address goes in brackets, e.g. [::1]:PORT, got {text!r}")
    if not host or not port.isdigit():
        raise ValueError(f"expected HOST:PORT with PORT 0–65535, got {text!r}")
    if not port.isascii():                  # Unicode digits: int() reads them
        raise ValueError(f"port {port!r} is not ASCII digits")
    if int(port) > 65535:
        raise ValueError(f"port {port} outside 0–65535")
    return host, int(port)


def unbracket(host: str) -> str:
    """``[::1]`` → ``::1`` (a host as typed in a URL); other hosts unchanged."""
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def join_hostport(host: str, port: int) -> str:
    """The inverse of :func:`split_hostport` (brackets around an IPv6 address)."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def is_loopback(host: str) -> bool:
    """``localhost``, 127.0.0.0/8, ``::1`` (with or without brackets) and IPv4-mapped
    loopback (``::ffff:127.0.0.1``): a listener only this machine can reach."""
    host = unbracket(host)
    if host.lower() in LOOPBACK_NAMES:
        return True
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return False
    mapped = getattr(address, "ipv4_mapped", None)
    return (mapped or address).is_loopback


def address_family(host: str) -> socket.AddressFamily:
    """AF_INET6 for an IPv6 literal, AF_INET otherwise (names resolve as IPv4)."""
    return socket.AF_INET6 if ":" in host else socket.AF_INET

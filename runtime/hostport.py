"""Listening addresses of the line and the commissioning page: ``HOST:PORT`` with an IPv6
address in brackets (``[::1]:8088``), the socket family of a host, and the one rule for what
counts as loopback (standard library only: the runtime's light install uses it)."""
from __future__ import annotations

import ipaddress
import re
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
    check_host(host)
    if not port.isascii():                  # Unicode digits: int() reads them
        raise ValueError(f"port {port!r} is not ASCII digits")
    if int(port) > 65535:
        raise ValueError(f"port {port} outside 0–65535")
    return host, int(port)


_NAME_LABEL = re.compile(r"[A-Za-z0-9_](?:[A-Za-z0-9_-]{0,61}[A-Za-z0-9_])?")


def check_host(host: str) -> None:
    """A host as typed (brackets around an IPv6 address allowed): an IPv4 or IPv6 address, or
    a name of ASCII letters, digits, '-' and '_' between dots; ValueError naming it otherwise
    (``' 127.0.0.1'`` and ``256.1.1.1`` were taken, and the link then tried them for ever)."""
    bare = unbracket(host)
    if not bare:
        raise ValueError(f"an empty host in {host!r}")
    if ":" in bare or bare.replace(".", "").isdigit():
        try:
            ipaddress.ip_address(bare)
        except ValueError:
            raise ValueError(f"{host!r} is not an IP address") from None
        return
    labels = bare[:-1].split(".") if bare.endswith(".") else bare.split(".")
    if len(bare) > 253 or not all(_NAME_LABEL.fullmatch(label) for label in labels):
        raise ValueError(f"{host!r} is not a host name (ASCII letters, digits, '-' between "
                         "dots; no blanks)")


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

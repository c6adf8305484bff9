"""Certificates for the OPC UA link (SignAndEncrypt, Basic256Sha256).

Layout of a PKI directory (``--pki DIR`` on both ends):

- ``server.pem``, ``server-key.pem`` — the controller's certificate and key
  (application URI ``urn:sortcal:controller``);
- ``client.pem``, ``client-key.pem`` — the sorter's (application URI ``urn:sortcal:sorter``);
- ``trusted/`` — the controller's trust list: certificates of the clients it accepts.

The sorter pins the controller's certificate (``server.pem``); the controller accepts only
clients whose certificate is in ``trusted/``. :func:`make_test_pki` writes such a directory with
fresh self-signed certificates (tests, demos; a plant uses its own CA).
"""
from __future__ import annotations

import ipaddress
import logging
import os
import socket

log = logging.getLogger(__name__)

SERVER_URI = "urn:sortcal:controller"
CLIENT_URI = "urn:sortcal:sorter"


def _write_pair(pki, name, uri, server: bool):
    from asyncua.crypto import cert_gen
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = cert_gen.generate_private_key()
    sans = [x509.UniformResourceIdentifier(uri), x509.DNSName("localhost"),
            x509.DNSName(socket.gethostname()),
            x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    eku = [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]
    cert = cert_gen.generate_self_signed_app_certificate(key, f"sortcal {name}", {}, sans, eku, days=30)
    with open(os.path.join(pki, f"{name}.pem"), "wb") as fh:
        fh.write(cert.public_bytes(serialization.Encoding.PEM))
    with open(os.path.join(pki, f"{name}-key.pem"), "wb") as fh:
        fh.write(cert_gen.dump_private_key_as_pem(key))
    os.chmod(os.path.join(pki, f"{name}-key.pem"), 0o600)


def make_test_pki(pki_dir, stranger: bool = True) -> dict:
    """Server and client pairs, the client trusted; with ``stranger`` also an untrusted client
    pair ``stranger.pem``/``stranger-key.pem`` (same URI as the sorter, not in ``trusted/``)."""
    os.makedirs(os.path.join(pki_dir, "trusted"), exist_ok=True)
    _write_pair(pki_dir, "server", SERVER_URI, True)
    _write_pair(pki_dir, "client", CLIENT_URI, False)
    with open(os.path.join(pki_dir, "client.pem"), "rb") as src, \
            open(os.path.join(pki_dir, "trusted", "client.pem"), "wb") as dst:
        dst.write(src.read())
    if stranger:
        _write_pair(pki_dir, "stranger", CLIENT_URI, False)
    return {n: os.path.join(pki_dir, n) for n in ("server.pem", "client.pem", "trusted")}

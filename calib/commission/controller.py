"""Readings from the robot controller for the commissioning page (``sortcal commission serve
--controller URL``): the robot's joints and TCP and the belt's encoder count, taken over the
controller link (:mod:`runtime.link`, the ``read`` → ``reading`` messages of docs/spec.md
§12.5) to fill the touch form. The engineer still accepts the touch: the page posts it like a
typed entry, and the session reader validates it.
"""
from __future__ import annotations

import logging
import time

log = logging.getLogger(__name__)


class ControllerUnavailable(RuntimeError):
    """No reading could be taken (the message says why)."""


class ControllerReadings:
    """A link to the controller at ``url`` (``tcp://`` or ``opc.tcp://`` with ``pki_dir``),
    opened at once and kept; :meth:`read` answers within ``timeout_s``."""

    def __init__(self, url: str, pki_dir=None, timeout_s: float = 2.0):
        from calib.errors import InputError
        from runtime import link as linkmod
        try:
            scheme, _, _ = linkmod.parse_url(url)
        except ValueError as exc:
            raise InputError(str(exc), field="--controller") from None
        if scheme == "opc.tcp" and not pki_dir:
            raise InputError("an OPC UA controller needs --pki DIR (client.pem, client-key.pem, "
                             "server.pem)", field="--pki")
        self.url, self.timeout_s = url, float(timeout_s)
        self.link = linkmod.connect(url, **({"pki_dir": pki_dir} if scheme == "opc.tcp" else {}))
        self._logged = False

    def read(self) -> dict:
        """``{"joints_deg", "tcp", "encoder", "t_ctl", "boot"}`` from the controller now;
        :class:`ControllerUnavailable` when the link is down or the answer is missing or
        incomplete (logged once until a reading comes again)."""
        if not self.link.wait_connected(self.timeout_s):
            return self._fail(f"controller {self.url} not connected")
        r = self.link.read(time.monotonic(), self.timeout_s)
        if r is None:
            return self._fail(f"controller {self.url} did not answer within {self.timeout_s:.1f} s")
        if r.get("joints") is None:
            return self._fail(f"controller {self.url} reports no robot joints")
        self._logged = False
        return {"joints_deg": r["joints"], "tcp": r.get("tcp"), "encoder": r["encoder"],
                "t_ctl": r["t_ctl"], "boot": r["boot"]}

    def _fail(self, why):
        if not self._logged:
            log.warning("no reading: %s", why)
            self._logged = True
        raise ControllerUnavailable(why)

    def close(self):
        self.link.close()

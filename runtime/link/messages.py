"""The link's messages (spec §12): newline-delimited JSON objects, one per line, UTF-8.

Every message is a JSON object with ``type``. The same dictionaries travel over TCP (one per
line) and over OPC UA (as the string arguments and results of the controller's methods), so
this module is the one place that builds and checks them.

Sorter → controller: ``hello``, ``target``, ``cancel``, ``heartbeat`` (carries the line clock
and the outcome sequence number received so far, which acknowledges outcomes), ``read`` (a
request for the controller's readings, numbered ``req``, with the sorter's line clock ``t_s``).
Controller → sorter: ``hello`` (with its ``boot`` id), ``ack`` (of a target or cancel, by id),
``outcome`` (numbered ``seq``), ``heartbeat``, ``reading`` (the answer to a ``read``: the
encoder count the controller latched and the time of its own clock ``t_ctl`` it latched it at;
the robot's joints and TCP when it has them). A ``reading`` with ``req`` 0 is **pushed**: the
controller sends one every ``period_s`` of its clock (and when its robot's state changes) to a
sorter that asked for it in its hello (``readings`` = {``period_s``}), with ``hb``, the ``seq``
of the last sorter heartbeat it had received when it latched the reading (spec §12.6). A sorter
heartbeat with ``ask_reading`` true asks for a reading latched after it, in the controller's
reply: a ``heartbeat`` with ``ack`` (the sorter's ``seq``) and ``reading`` (a pushed reading
with ``hb`` ≥ ``ack``); a controller that ignores ``ask_reading`` still pushes.
"""
from __future__ import annotations

import json
import logging

from calib.number_text import is_finite_json_number

log = logging.getLogger(__name__)

PROTOCOL = "sortcal-link/1"
OUTCOMES = ("success", "miss", "expired", "cancelled", "refused")
MAX_LINE_BYTES = 64 * 1024
PUSHED = 0          # the ``req`` of a pushed reading (no request answered)
MAX_RETRY_AFTER_S = 60.0   # a refusal's ``retry_after_s`` beyond this is a final refusal

# required fields and their types per message type
_FIELDS = {
    "hello": {"proto": str},
    "target": {"id": int, "encoder_latch": int, "x_belt": float, "y_belt": float, "height": float,
               "class": str, "encoder_grasp": int, "t_grasp_s": float, "cmd": list,
               "encoder_deadline": int, "t_deadline_s": float},
    "cancel": {"id": int},
    "heartbeat": {"seq": int},
    "ack": {"id": int},
    "outcome": {"id": int, "seq": int, "result": str},
    "read": {"req": int, "t_s": float},
    "reading": {"req": int, "encoder": int, "t_ctl": float, "boot": str},
    "jog": {},          # the simulated pendant (controller-sim only): joints | tcp, encoder
}


class MessageError(ValueError):
    """A line that is not a valid link message (the peer logs it and drops the line)."""


def encode(msg: dict) -> bytes:
    """One message as a line (bytes, ending in ``\\n``)."""
    return (json.dumps(msg, separators=(",", ":"), allow_nan=False) + "\n").encode()


def _typed(value, kind) -> bool:
    """``kind`` int: a 64-bit integer; float: a finite number (an integer past the float range,
    10**400 is valid JSON, made math.isfinite raise OverflowError in the peer's reader)."""
    if kind is int:
        return isinstance(value, int) and not isinstance(value, bool) and -(1 << 63) <= value < 1 << 63
    if kind is float:
        return is_finite_json_number(value)
    return isinstance(value, kind)


def check(msg) -> dict:
    """The message if it is a valid link message, else :class:`MessageError` naming the field."""
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise MessageError("not a JSON object with a 'type'")
    fields = _FIELDS.get(msg["type"])
    if fields is None:
        raise MessageError(f"unknown message type {msg['type']!r}")
    for name, kind in fields.items():
        if name not in msg or not _typed(msg[name], kind):
            raise MessageError(f"{msg['type']}: field {name!r} missing or not {kind.__name__}")
    if msg["type"] == "target":
        cmd = msg["cmd"]
        if len(cmd) != 3 or not all(_typed(c, float) for c in cmd):
            raise MessageError("target: field 'cmd' must be three finite numbers (mm)")
    if msg["type"] in ("reading", "jog"):
        for name in ("joints", "tcp"):
            v = msg.get(name)
            ok = isinstance(v, list) and len(v) == 3 and all(_typed(c, float) for c in v)
            if v is not None and not ok:
                raise MessageError(f"{msg['type']}: field {name!r} must be three finite numbers")
    if msg["type"] == "reading" and msg["req"] == PUSHED and not _typed(msg.get("hb"), int):
        raise MessageError("reading: a pushed reading (req 0) needs 'hb' (int)")
    if msg["type"] == "heartbeat":
        _check_heartbeat(msg)
    if msg["type"] == "hello" and msg.get("readings") is not None:
        rd = msg["readings"]
        if not isinstance(rd, dict) or not _typed(rd.get("period_s"), float) or not rd["period_s"] > 0:
            raise MessageError("hello: field 'readings' must be {\"period_s\": > 0}")
    if msg["type"] == "outcome" and msg["result"] not in OUTCOMES:
        raise MessageError(f"outcome: result {msg['result']!r} not one of {', '.join(OUTCOMES)}")
    return msg


def retry_after_s(outcome: dict):
    """A refusal the sorter may act on: the ``retry_after_s`` of a ``refused`` outcome (the
    controller cannot take the pick now but may later: not reachable yet, robot busy, queue
    full), a finite number 0 … ``MAX_RETRY_AFTER_S``; None for a final refusal (none given, or
    not such a number: a refusal is never taken for more than it says)."""
    v = outcome.get("retry_after_s")
    if (outcome.get("result") != "refused" or isinstance(v, bool) or not _typed(v, float)
            or not 0 <= v <= MAX_RETRY_AFTER_S):
        return None
    return float(v)


def _check_heartbeat(msg):
    """A heartbeat's optional fields: ``ask_reading`` (bool, spec §12.6), ``take_replies``
    (bool, OPC UA's Heartbeat call, §12.2); in a controller's reply ``ack`` (int) and
    ``reading`` (a pushed reading latched after that heartbeat)."""
    for name in ("ask_reading", "take_replies"):
        if msg.get(name) is not None and not isinstance(msg[name], bool):
            raise MessageError(f"heartbeat: field {name!r} must be true or false")
    if msg.get("reading") is None:
        return
    if not _typed(msg.get("ack"), int):
        raise MessageError("heartbeat: a reply with 'reading' needs 'ack' (int)")
    r = msg["reading"]
    if not isinstance(r, dict) or r.get("type") != "reading":
        raise MessageError("heartbeat: field 'reading' must be a reading message")
    check(r)
    if r["req"] != PUSHED or r["hb"] < msg["ack"]:
        raise MessageError("heartbeat: 'reading' must have req 0 and hb >= 'ack'")


def decode(line: bytes | str) -> dict:
    """Parse and check one line; :class:`MessageError` if it is not a valid message."""
    if len(line) > MAX_LINE_BYTES:
        raise MessageError("line too long")
    try:
        return check(json.loads(line))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise MessageError(f"not JSON: {exc}") from None
    except RecursionError:                   # [[[[… nested past the parser's stack
        raise MessageError("not JSON: nested too deeply") from None
    except ValueError as exc:                # an integer of more than 4300 digits
        raise MessageError(f"not a message: {exc}") from None


def hello(role: str, **extra) -> dict:
    return {"type": "hello", "proto": PROTOCOL, "role": role, **extra}


def heartbeat(seq: int, **extra) -> dict:
    return {"type": "heartbeat", "seq": int(seq), **extra}


def ack(target_id: int, duplicate: bool = False, **extra) -> dict:
    return {"type": "ack", "id": int(target_id), "duplicate": bool(duplicate), **extra}


def cancel(target_id: int) -> dict:
    return {"type": "cancel", "id": int(target_id)}


def read(req: int, t_s: float) -> dict:
    return {"type": "read", "req": int(req), "t_s": float(t_s)}


def reading(req: int, encoder: int, t_ctl: float, boot: str, **extra) -> dict:
    return {"type": "reading", "req": int(req), "encoder": int(encoder), "t_ctl": float(t_ctl),
            "boot": str(boot), **extra}

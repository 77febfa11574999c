"""Wire format of the CFD coupling (docs/cfd_protocol.md is the normative description).

A message is a 4-byte unsigned big-endian length N followed by N bytes of UTF-8 JSON encoding
one object with a string field ``"type"``. No pickle, no binary payloads: any language with
sockets and JSON can implement either side.

Reading and writing take an optional *deadline* (a ``time.monotonic()`` instant): the whole
frame must be sent or received before it, however the bytes trickle in; :class:`Deadline` says
how much had arrived when it passed.
"""

from __future__ import annotations

import ipaddress
import json
import math
import socket
import struct
import time

TOKEN_ENV = "AERORL_CFD_TOKEN"  # where the client and our server find the shared token when none is given
PROTOCOL_VERSION = 2  # the version this code speaks
PROTOCOL_VERSIONS = (2,)  # the versions a server answers
# versions no longer served, and the last commit whose server still answers each (named in the refusal)
RETIRED_VERSIONS = {1: "516c99b"}
MAX_MESSAGE_BYTES = 1 << 20  # 1 MiB; longer frames are refused (the connection is then closed)
HEADER = struct.Struct(">I")

# error codes of {"type": "error", "code": ..., "message": ...}
ERROR_CODES = ("bad_json", "bad_message", "bad_value", "version", "not_ready", "too_large", "diverged", "internal",
               "busy", "auth")
# codes after which the server closes the connection
CLOSING_CODES = ("too_large", "busy", "auth")


class ProtocolError(Exception):
    """A frame arrived but its content is not a valid message (framing is intact)."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


class FramingError(Exception):
    """The byte stream cannot be parsed any more (oversized length); the connection must close."""


class ConnectionClosed(Exception):
    """The peer closed the connection (cleanly between messages, or in the middle of one)."""


class Deadline(TimeoutError):
    """The deadline passed before a whole frame was sent or received."""

    def __init__(self, message: str, received: int = 0, expected: int | None = None):
        super().__init__(message)
        self.received, self.expected = received, expected


def encode(obj: dict) -> bytes:
    data = json.dumps(obj, allow_nan=False, separators=(",", ":")).encode("utf-8")
    if len(data) > MAX_MESSAGE_BYTES:
        raise ValueError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    return HEADER.pack(len(data)) + data


def _left(deadline: float | None) -> float | None:
    if deadline is None:
        return None
    return deadline - time.monotonic()


def send_message(sock: socket.socket, obj: dict, deadline: float | None = None) -> None:
    data = encode(obj)
    if deadline is not None:
        left = _left(deadline)
        if left <= 0:
            raise Deadline("the deadline passed before the message could be sent")
        sock.settimeout(left)  # sendall: the timeout bounds the whole call
    try:
        sock.sendall(data)
    except socket.timeout:
        raise Deadline("the deadline passed while sending the message") from None


def _recv_exact(sock: socket.socket, n: int, started: int, deadline: float | None, expected: int | None) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        if deadline is not None:
            left = _left(deadline)
            if left <= 0:
                raise Deadline("the deadline passed", started + len(buf), expected)
            sock.settimeout(left)
        try:
            chunk = sock.recv(n - len(buf))
        except socket.timeout:
            if deadline is None:
                raise
            raise Deadline("the deadline passed", started + len(buf), expected) from None
        if not chunk:
            raise ConnectionClosed("peer closed the connection" + (" in the middle of a message" if (buf or started) else ""))
        buf += chunk
    return bytes(buf)


def recv_message(sock: socket.socket, deadline: float | None = None) -> dict:
    """Read one whole frame before ``deadline`` (monotonic time; None: the socket's own timeout).

    Raises ConnectionClosed, FramingError, ProtocolError, Deadline (or socket.timeout without a deadline).
    """
    (n,) = HEADER.unpack(_recv_exact(sock, HEADER.size, 0, deadline, None))
    if n > MAX_MESSAGE_BYTES:
        raise FramingError(f"frame length {n} exceeds the limit of {MAX_MESSAGE_BYTES} bytes")
    data = _recv_exact(sock, n, HEADER.size, deadline, HEADER.size + n)
    return decode(data)


def decode(data: bytes) -> dict:
    try:
        obj = json.loads(data.decode("utf-8"), parse_constant=_reject_constant)
    except RecursionError:
        raise ProtocolError("bad_json", "payload is nested too deeply to be parsed") from None
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as e:
        raise ProtocolError("bad_json", f"payload is not UTF-8 JSON: {e}") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("type"), str):
        raise ProtocolError("bad_message", "a message must be a JSON object with a string field 'type'")
    return obj


def _reject_constant(name):
    raise ValueError(f"{name} is not allowed (JSON has no NaN/Infinity)")


def error(code: str, message: str) -> dict:
    return {"type": "error", "code": code, "message": message}


def _short(v, limit: int = 80) -> str:
    """repr(v) cut to ``limit`` characters (error messages quote what they refuse)."""
    try:
        r = repr(v)
    except ValueError:  # an int too long to print
        r = f"<{type(v).__name__}>"
    return r if len(r) <= limit else r[: limit - 3] + "..."


def is_finite_number(v) -> bool:
    """A JSON number (int or float, not bool) that is a finite double."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:  # an integer beyond the double range
        return False


def number(msg: dict, key: str) -> float:
    """A required finite number field (bool is rejected)."""
    v = msg.get(key)
    if not is_finite_number(v):
        raise ProtocolError("bad_value", f"field '{key}' must be a finite number, got {_short(v)}")
    return float(v)


def integer(msg: dict, key: str, lo: int, hi: int, default=None) -> int:
    """An integer field in [lo, hi] (bool and non-integral numbers are rejected)."""
    v = msg.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ProtocolError("bad_value", f"field '{key}' must be an integer in [{lo}, {hi}], got {_short(v)}")
    return v


def vector(msg: dict, key: str, n: int, required: bool = True, value=None):
    """A list of ``n`` finite numbers, from ``msg[key]`` (or ``value`` when given)."""
    v = msg.get(key) if value is None else value
    if v is None and not required:
        return None
    if not isinstance(v, list) or len(v) != n or not all(is_finite_number(e) for e in v):
        raise ProtocolError("bad_value", f"field '{key}' must be a list of {n} finite numbers, got {_short(v)}")
    return [float(e) for e in v]


def is_loopback(host: str) -> bool:
    """Whether ``host`` names this machine's loopback interface (``localhost``, 127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False

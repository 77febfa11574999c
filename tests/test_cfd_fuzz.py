"""Fuzzing the CFD server (docs/cfd_protocol.md): random bytes and mutated valid frames.

A seeded generator sends, within a time budget of about 25 s, frames of these kinds: random
bytes, truncated payloads, fields swapped to values of other types, deep nesting, huge numbers
(beyond the double range, 400-digit integers), frame headers that lie about the length (shorter,
longer, above the 1 MiB limit). Every reply must be a valid frame of a documented type, every
error a documented code (never ``internal``), and the server may close a connection only as
documented (``too_large``, after ``close``, or a frame that never completes). Afterwards a
correct client is served. The counts are printed (``pytest -s``).
"""

import json
import math
import random
import socket
import struct
import sys
import time
from collections import Counter

import numpy as np
import pytest

from aerorl.cfd import protocol as P
from aerorl.cfd.client import CfdBatchPhysics, ServerProcess

TINY = {"cells_per_chord": 16, "nx": 64, "ny": 32, "levels": 2, "substeps": 1, "warmup_convective": 0.5,
        "center_x": 0.75, "diffusion": "explicit", "max_substeps": 24}  # the uniform grids' numerics
STATE0 = [0.0, 0.0, -10.0, 0.0, 0.0]
SEED = 20240621
BUDGET_S = 25.0
MAX_FRAMES = 2000
REPLY_TYPES = {"ready", "states", "pong", "bye", "error"}

VALID = [
    {"type": "hello", "version": 2, "params": TINY},
    {"type": "hello", "version": 2, "plates": 2, "params": TINY},
    {"type": "reset", "plates": [0], "states": [STATE0], "targets": [[-0.02, 0.002]], "params": [{"density_ratio": 30.0}]},
    {"type": "reset", "plates": [0, 1], "states": [STATE0, STATE0], "targets": [[-0.02, 0.0], [-0.02, 0.0]],
     "params": [None, {"density_ratio": 20.0}]},
    {"type": "step", "pitch_rates": [-100.0]},
    {"type": "step", "pitch_rates": [100.0, -100.0], "active": [True, False]},
    {"type": "ping"},
]
EVIL = ["", "x" * 50, None, True, False, [], {}, [1, 2, 3], {"a": {"b": 1}}, -1, 0, 1, 0.5, -0.0, 1e308, -1e308,
        2 ** 63, 2 ** 31, "__HUGE__", "__DIGITS__", "__NEGHUGE__"]
RAW = {'"__HUGE__"': "1e999", '"__DIGITS__"': "1" + "0" * 400, '"__NEGHUGE__"': "-1e400"}


def _paths(obj):
    """Every (container, key) in a JSON value, for mutation."""
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.append((obj, k))
            out += _paths(v)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.append((obj, i))
            out += _paths(v)
    return out


def _dump(obj) -> bytes:
    text = json.dumps(obj)
    for k, v in RAW.items():
        text = text.replace(k, v)
    return text.encode()


def _frame(payload: bytes, length: int | None = None) -> bytes:
    return struct.pack(">I", len(payload) if length is None else length) + payload


class Fuzzer:
    def __init__(self, rng: random.Random):
        self.rng = rng

    def valid(self) -> dict:
        return json.loads(json.dumps(self.rng.choice(VALID)))

    def case(self):
        """(kind, bytes, framed): framed is False when the header lies about the length."""
        r, kind = self.rng, self.rng.choice(["random_bytes", "truncated", "type_swap", "type_swap", "nesting", "huge_number",
                                             "short_length", "long_length", "too_large", "random_header", "valid"])
        if kind == "random_bytes":
            return kind, _frame(bytes(r.getrandbits(8) for _ in range(r.randrange(0, 200)))), True
        if kind == "truncated":
            data = _dump(self.valid())
            return kind, _frame(data[: r.randrange(0, len(data))]), True
        if kind in ("type_swap", "huge_number"):
            msg = self.valid()
            for _ in range(r.randrange(1, 4)):
                container, key = r.choice(_paths(msg))
                container[key] = r.choice(EVIL if kind == "type_swap" else [1e308, -1e308, "__HUGE__", "__DIGITS__", "__NEGHUGE__",
                                                                             2 ** 64, 1e-320])
            return kind, _frame(_dump(msg)), True
        if kind == "nesting":
            depth = r.choice([10, 100, 1000, 20000, 100000])
            msg = self.valid()
            container, key = r.choice(_paths(msg))
            text = _dump(msg).replace(json.dumps(container[key]).encode(), b"[" * depth + b"1" + b"]" * depth, 1)
            return kind, _frame(text), True
        if kind == "short_length":
            data = _dump(self.valid())
            return kind, _frame(data, r.randrange(0, len(data))), False
        if kind == "long_length":
            data = _dump(self.valid())
            return kind, _frame(data, len(data) + r.randrange(1, 100)), False
        if kind == "too_large":
            return kind, _frame(b"{}", r.randrange(P.MAX_MESSAGE_BYTES + 1, 1 << 32)), False
        if kind == "random_header":
            return kind, bytes(r.getrandbits(8) for _ in range(4)) + _dump(self.valid()), False
        return kind, _frame(_dump(self.valid())), True


def _read_reply(sock, timeout):
    """A reply dict, 'closed', or 'silent'."""
    try:
        return P.recv_message(sock, time.monotonic() + timeout)
    except P.ConnectionClosed:
        return "closed"
    except P.Deadline as e:
        assert e.received == 0, f"the server sent a partial frame ({e.received} bytes)"
        return "silent"
    except OSError:
        return "closed"


def _check_reply(reply, kind, counts):
    assert isinstance(reply, dict) and reply["type"] in REPLY_TYPES, (kind, reply)
    if reply["type"] == "error":
        assert reply["code"] in P.ERROR_CODES and reply["code"] != "internal", (kind, reply)
        assert isinstance(reply.get("message"), str)
        counts["error:" + reply["code"]] += 1
    else:
        counts[reply["type"]] += 1


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory):
    cmd = [sys.executable, "-m", "aerorl.cfd.server", "--frame-timeout", "1", "--idle-timeout", "60", "--log-level", "WARNING"]
    srv = ServerProcess(cache_dir=str(tmp_path_factory.mktemp("fuzz_cache")), start_timeout=60, server_cmd=cmd)
    yield srv
    srv.stop()


def test_fuzzed_frames_get_documented_answers_and_the_server_goes_on(fuzz_server):
    rng = random.Random(SEED)
    fz = Fuzzer(rng)
    counts, kinds = Counter(), Counter()
    frames = connections = 0
    t_end = time.monotonic() + BUDGET_S
    sock = None
    while time.monotonic() < t_end and frames < MAX_FRAMES:
        if sock is None:
            sock = socket.create_connection((fuzz_server.host, fuzz_server.port), timeout=10)
            connections += 1
            if rng.random() < 0.7:  # most connections first open a session, so steps reach the solver
                setup = [VALID[0], VALID[2]] if rng.random() < 0.5 else [VALID[1], VALID[3]]
                for msg in setup:
                    P.send_message(sock, msg)
                    assert P.recv_message(sock, time.monotonic() + 30)["type"] in ("ready", "states")
        kind, data, framed = fz.case()
        kinds[kind] += 1
        frames += 1
        try:
            sock.sendall(data)
        except OSError:  # the server closed during our send (a too_large frame): it then answers nothing more
            counts["closed_by_server"] += 1
            sock.close()
            sock = None
            continue
        if framed:
            reply = _read_reply(sock, 30)
            assert reply not in ("closed", "silent"), f"{kind}: the server {reply} after a well-framed request"
            _check_reply(reply, kind, counts)
            if reply["type"] == "bye":
                assert _read_reply(sock, 5) == "closed"
                counts["closed_by_server"] += 1
                sock.close()
                sock = None
            continue
        # the header lied: read what comes (documented replies only), then give up on this connection
        while True:
            reply = _read_reply(sock, 0.3 if kind != "too_large" else 5)
            if reply == "closed":
                counts["closed_by_server"] += 1
                break
            if reply == "silent":
                assert kind != "too_large", "no reply to an oversized frame"
                counts["abandoned_by_client"] += 1
                break
            _check_reply(reply, kind, counts)
            if reply["type"] == "error" and reply["code"] == "too_large":
                assert _read_reply(sock, 5) == "closed", "too_large must close the connection"
                counts["closed_by_server"] += 1
                break
        sock.close()
        sock = None
    if sock is not None:
        sock.close()
    print(f"\nfuzz: {frames} frames on {connections} connections in {BUDGET_S:.0f} s budget; kinds {dict(sorted(kinds.items()))}; "
          f"replies {dict(sorted(counts.items()))}")
    assert frames >= 200, frames
    assert all(kinds[k] > 0 for k in ("random_bytes", "truncated", "type_swap", "nesting", "huge_number", "short_length",
                                      "long_length", "too_large"))
    assert counts["error:bad_json"] > 0 and counts["error:bad_value"] > 0 and counts["error:too_large"] > 0
    assert fuzz_server.alive()
    with CfdBatchPhysics(2, TINY, host=fuzz_server.host, port=fuzz_server.port) as b:  # a correct client is served
        b.reset(np.array([STATE0, STATE0]))
        st = b.advance(np.array([200.0, -200.0]))
        assert b.status == ["ok", "ok"] and st[0, 4] == pytest.approx(200.0 * 2e-5) and math.isfinite(st[0, 0])

"""The CFD solver as a socket server: ``python -m aerorl.cfd.server --port 5555``.

Serves clients over TCP with the protocol of docs/cfd_protocol.md, each connection in its own
thread with its own session: N plates advanced together on one
:class:`~aerorl.cfd.solver.PlateSolver` (protocol version 2). A malformed message gets an error reply and
the connection goes on; a client that disconnects (even in the middle of an episode) only ends
its connection. With ``--port 0`` the operating system picks a free port; the server always
prints one line

    AERORL_CFD_SERVER LISTENING <host> <port>

on stdout once it accepts connections, which is how a parent process learns the port.

Resources are bounded (docs/cfd_protocol.md, *Limits*): grid and plate counts (``LIMITS`` of
the solver and ``SERVER_LIMITS`` here), plate masses and initial motions per session and per
reset, connections (``--max-connections``, ``--max-per-address``), the time a connection may
take to say ``hello`` (``--hello-timeout``), go without a request other than ``ping``
(``--idle-timeout``) or take to deliver a started frame (``--frame-timeout``), and the operator
sets kept with no session using them (``OperatorCache.max_idle``, least recently used dropped
first). A step or reset whose client leaves stops.
"""

from __future__ import annotations

import argparse
import dataclasses
import hmac
import logging
import math
import os
import select
import socket
import sys
import threading
import time
import traceback
from collections import OrderedDict

import numpy as np

from aerorl.cfd import protocol as P
from aerorl.cfd.flow_cache import initial_flow
from aerorl.cfd.solver import LIMITS, RETIRED, CfdParams, Operators, PlateSolver
from aerorl.errors import ConfigError

log = logging.getLogger("aerorl.cfd.server")
# the solver's parameters, and the retired ones a client written before may still send (CfdParams
# drops them at the value whose behaviour remains and refuses the others, naming the commit that runs them)
PARAM_FIELDS = {f.name for f in dataclasses.fields(CfdParams)} | set(RETIRED)
# per-plate parameters of a "reset" (the plate's mass); gravity and span are per session
PLATE_FIELDS = {"density_ratio", "thickness_ratio"}
SERVER_NAME = "aerorl-ibpm"
TOKEN_ENV = P.TOKEN_ENV

# Limits of this server beyond the solver's LIMITS (refused with bad_value / busy).
SERVER_LIMITS = {
    # grid nodes (all levels) x max(plates, 2 x markers): the largest field stack a session or an
    # operator build allocates (2^27 nodes: 1 GiB per float64 field set)
    "node_plates": 1 << 27,
    "connections": 32,  # default of --max-connections
    "per_address": 8,  # default of --max-per-address: connections from one address that is not loopback
    "hello_timeout": 10.0,  # default of --hello-timeout [s]: a connection's first 'hello' arrives within it
    "idle_timeout": 3600.0,  # default of --idle-timeout [s]: time without a request other than 'ping'
    "frame_timeout": 60.0,  # default of --frame-timeout [s]
    "idle_operator_sets": 4,  # operator sets kept with no session using them
    "masses": 64,  # distinct plate masses per session (each keeps a factorisation while a session uses it)
    "initial_flows": 4,  # distinct initial motions (u, v, beta) per reset frame (each may compute a flow)
    "session_initial_flows": 32,  # distinct initial motions per session (the initial-flow cache's size)
}


class ClientGone(Exception):
    """The client closed its connection while the server was working for it."""


# ------------------------------------------------------------------------------ shared operators
class _Entry:
    def __init__(self):
        self.lock = threading.Lock()  # held while this key's operators are built
        self.ops: Operators | None = None
        self.users = 0
        self.masses: dict[float, int] = {}  # plate mass -> sessions using it


def _forget_masses(ops: Operators, masses) -> None:
    """Drop the force-system factorisations of ``masses`` (no session uses them any more) from ``ops``;
    the grid's own mass (built with the operators) stays."""
    keep = float(ops.p.mass_per_span)
    gone = {("lu", float(m)) for m in masses if float(m) != keep}
    with ops._lock:  # noqa: SLF001 - the operators' per-step-size tables, guarded by their lock
        for table in ops._by_n.values():  # noqa: SLF001
            for k in gone & set(table):
                del table[k]


class _Watch(dict):
    """The solver's ``timers`` while it steps for a client: it adds the time of each part of every
    time step here, and this checks (at most every ``every`` seconds) that the client is still
    there, raising :class:`ClientGone` otherwise, so a step whose client has left stops."""

    def __init__(self, alive, what: str = "a step", every: float = 0.2):
        super().__init__()
        self.alive, self.what, self.every, self.next = alive, what, every, time.monotonic() + every

    def __missing__(self, key):
        return 0.0

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        now = time.monotonic()
        if now >= self.next:
            self.next = now + self.every
            if not self.alive():
                raise ClientGone(f"the client closed its connection during {self.what}")


def build_operators(p: CfdParams) -> Operators:
    """Operators of ``p``'s grid with the force-system factorisations of its base step built."""
    ops = Operators(p)
    n = max(p.substeps, ops.substeps_for_diffusion())
    ops.factor(n, None)  # prescribed motion (the initial flow)
    ops.factor(n, p.mass_per_span)  # free flight
    return ops


class OperatorCache:
    """Grid operators shared by the sessions, one set per flow-parameter key.

    ``acquire`` builds a missing set holding only that key's lock (clients on other grids go on);
    ``release`` ends a session's use. Sets in use are kept; of the unused ones at most
    ``max_idle`` stay, the least recently used dropped first.
    """

    def __init__(self, max_idle: int = SERVER_LIMITS["idle_operator_sets"], build=build_operators):
        self.max_idle = int(max_idle)
        self.build = build
        self._lock = threading.Lock()  # guards the table only; never held while building
        self._entries: OrderedDict[str, _Entry] = OrderedDict()

    def acquire(self, p: CfdParams) -> tuple[str, Operators]:
        key = p.key()
        with self._lock:
            e = self._entries.get(key)
            if e is None:
                e = self._entries[key] = _Entry()
            e.users += 1
            self._entries.move_to_end(key)
        try:
            with e.lock:
                if e.ops is None:
                    t0 = time.perf_counter()
                    e.ops = self.build(p)
                    log.info("built operators %s in %.2f s", key, time.perf_counter() - t0)
        except BaseException:
            self.release(key)
            raise
        return key, e.ops

    def release(self, key: str) -> None:
        with self._lock:
            e = self._entries.get(key)
            if e is not None:
                e.users -= 1
                if e.ops is None and e.users <= 0:
                    del self._entries[key]  # a failed build
            self._evict()

    def _evict(self) -> None:
        idle = [k for k, e in self._entries.items() if e.users <= 0]
        for k in idle[: max(0, len(idle) - self.max_idle)]:
            del self._entries[k]
            log.info("dropped unused operators %s", k)

    def admit_masses(self, key: str, masses, held: set) -> None:
        """Refuse (bad_value) masses that would take a session (its masses so far: ``held``, updated)
        beyond SERVER_LIMITS['masses'] distinct ones: the solver keeps one factorisation of the force
        system per mass, on the grid's shared operators, as long as a session uses it."""
        new = {float(m) for m in masses} - held
        if len(held) + len(new) > SERVER_LIMITS["masses"]:
            raise P.ProtocolError("bad_value", f"this session already uses {len(held)} distinct plate masses (density_ratio x "
                                  f"thickness_ratio), the limit is {SERVER_LIMITS['masses']} per session")
        with self._lock:
            e = self._entries[key]
            for m in new:
                e.masses[m] = e.masses.get(m, 0) + 1
        held |= new

    def release_masses(self, key: str, held: set) -> None:
        """A session ends its use of the masses ``held``; the factorisations no session uses are dropped."""
        with self._lock:
            e = self._entries.get(key)
            if e is None or e.ops is None:
                return
            unused = []
            for m in held:
                n = e.masses.get(m, 0) - 1
                if n > 0:
                    e.masses[m] = n
                else:
                    e.masses.pop(m, None)
                    unused.append(m)
            ops = e.ops
        if unused:
            _forget_masses(ops, unused)

    def keys(self) -> list[str]:
        with self._lock:
            return list(self._entries)

    def users(self, key: str) -> int:
        with self._lock:
            e = self._entries.get(key)
            return 0 if e is None else e.users


# ------------------------------------------------------------------------------ sessions
def _params(values, allowed: set, where: str) -> dict:
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise P.ProtocolError("bad_value", f"field '{where}' must be an object")
    unknown = sorted(set(values) - allowed)
    if unknown:
        raise P.ProtocolError("bad_value", f"unknown parameters {unknown} in '{where}'; allowed: {sorted(allowed)}")
    return values


def _make_params(base: CfdParams | None, values: dict) -> CfdParams:
    for k, v in values.items():  # numbers beyond the double range (1e999 parses as inf, 10**400 is an int)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and not P.is_finite_number(v):
            raise P.ProtocolError("bad_value", f"cfd.{k}={P._short(v)} is not allowed: a finite number")
    try:
        return CfdParams(**values) if base is None else dataclasses.replace(base, **values)
    except (ConfigError, TypeError, ValueError, OverflowError) as e:
        raise P.ProtocolError("bad_value", str(e)) from None


class Session:
    """The solver state behind one connection: N plates (protocol version 2)."""

    def __init__(self, cache_dir=None, operators: OperatorCache | None = None, token: str | None = None, alive=None):
        self.cache_dir = cache_dir
        self.operators = operators or OperatorCache()
        self.token = token
        self.alive = alive  # callable: False once the client has gone (long resets stop then)
        self.version = None  # set by hello
        self.solver: PlateSolver | None = None
        self.params: CfdParams | None = None
        self.op_key = None
        self.n = 0
        self.masses: set[float] = set()  # the distinct plate masses this session has used (SERVER_LIMITS)
        self.motions: set = set()  # the distinct initial motions (u, v, beta) it has asked for

    @property
    def ready(self) -> bool:
        return self.version is not None

    def close(self) -> None:
        """End the session: its operators (and the factorisations of its masses) may be dropped."""
        if self.op_key is not None:
            self.operators.release_masses(self.op_key, self.masses)
            self.masses = set()
            self.operators.release(self.op_key)
            self.op_key = None
        self.solver = None
        self.version = None

    # ------------------------------------------------------------------ dispatch
    def handle(self, msg: dict) -> dict:
        kind = msg["type"]
        handler = getattr(self, "on_" + kind, None)
        if handler is None:
            raise P.ProtocolError("bad_message", f"unknown message type {P._short(kind)}; expected hello, reset, step, ping or close")
        return handler(msg)

    def on_ping(self, msg):
        return {"type": "pong", "version": self.version or P.PROTOCOL_VERSION, "versions": list(P.PROTOCOL_VERSIONS)}

    def on_close(self, msg):
        return {"type": "bye"}

    # ------------------------------------------------------------------ hello
    def on_hello(self, msg):
        if self.token is not None:
            given = msg.get("token")
            if not isinstance(given, str) or not hmac.compare_digest(given.encode("utf-8", "replace"), self.token.encode()):
                raise P.ProtocolError("auth", "this server requires a valid 'token' in 'hello'; closing the connection")
        version = msg.get("version")
        if isinstance(version, bool) or not isinstance(version, int):
            raise P.ProtocolError("bad_value", f"field 'version' must be an integer, got {P._short(version)}")
        if version not in P.PROTOCOL_VERSIONS:
            retired = P.RETIRED_VERSIONS.get(version)
            raise P.ProtocolError("version", f"protocol version {P._short(version)} is not supported; this server speaks "
                                  f"{list(P.PROTOCOL_VERSIONS)}" + ("" if retired is None else
                                  f" (version {version} was retired: commit {retired} is the last that serves it)"))
        n = P.integer(msg, "plates", 1, LIMITS["plates"], default=1)
        p = _make_params(None, _params(msg.get("params"), PARAM_FIELDS, "params"))
        nodes = (p.nx + 1) * (p.ny + 1) * p.levels
        work = nodes * max(n, 2 * p.cells_per_chord)
        if work > SERVER_LIMITS["node_plates"]:
            raise P.ProtocolError("bad_value", f"grid nodes x max(plates, 2 cells_per_chord) = {nodes} x "
                                  f"{max(n, 2 * p.cells_per_chord)} = {work} is above this server's limit of {SERVER_LIMITS['node_plates']}")
        key, ops = self.operators.acquire(p)  # before releasing the old set: a re-hello on one grid reuses it
        self.close()
        self.op_key = key
        self.solver = PlateSolver(p, n, ops)
        self.params, self.n, self.version = p, n, version
        self.running = np.zeros(n, bool)  # reset since hello, not diverged since
        self.diverged = np.zeros(n, bool)
        self.steps = np.zeros(n, int)
        self.state = np.full((n, 5), np.nan)  # last finite state of each plate
        self.force = np.full((n, 2), np.nan)  # its fluid force [N] (for the span)
        self.time = np.zeros(n)
        self.substeps = np.zeros(n, int)
        return {"type": "ready", "version": version, "server": SERVER_NAME, "control_dt": p.control_dt,
                "params": dataclasses.asdict(p), "plates": n, "limits": {**LIMITS, "node_plates": SERVER_LIMITS["node_plates"]}}

    def _require_ready(self):
        if not self.ready:
            raise P.ProtocolError("not_ready", "send 'hello' first")

    # ------------------------------------------------------------------ reset
    def on_reset(self, msg):
        self._require_ready()
        plates = msg.get("plates")
        if (not isinstance(plates, list) or not plates or len(plates) > self.n
                or not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < self.n for i in plates)
                or len(set(plates)) != len(plates)):
            raise P.ProtocolError("bad_value", f"field 'plates' must be a non-empty list of distinct plate indices in "
                                  f"[0, {self.n - 1}], got {P._short(plates)}")
        states = msg.get("states")
        if not isinstance(states, list) or len(states) != len(plates):
            raise P.ProtocolError("bad_value", f"field 'states' must be a list of {len(plates)} states (one per plate), got {P._short(states)}")
        states = [P.vector(msg, f"states[{j}]", 5, value=s) for j, s in enumerate(states)]
        targets = msg.get("targets")
        if targets is not None:
            if not isinstance(targets, list) or len(targets) != len(plates):
                raise P.ProtocolError("bad_value", f"field 'targets' must be a list of {len(plates)} targets, got {P._short(targets)}")
            for j, t in enumerate(targets):
                P.vector(msg, f"targets[{j}]", 2, value=t)
        body = msg.get("params")
        if body is not None and (not isinstance(body, list) or len(body) != len(plates)):
            raise P.ProtocolError("bad_value", f"field 'params' must be a list of {len(plates)} objects (or null), got {P._short(body)}")
        masses = []
        for j in range(len(plates)):
            b = _params(None if body is None else body[j], PLATE_FIELDS, f"params[{j}]")
            masses.append((_make_params(self.params, b) if b else self.params).mass_per_span)
            self._check_speed(states[j], j)
        self._reset(plates, states, masses)
        return self._states(np.isin(np.arange(self.n), plates))

    def _check_speed(self, state, j):
        speed = math.hypot(state[2], state[3])
        if speed > 10 * self.params.speed0:
            raise P.ProtocolError("bad_value", f"state {j}: speed {speed:g} m/s is above 10 speed0 = {10 * self.params.speed0:g}")

    def _reset(self, plates, states, masses):
        motions = {(u, v, beta) for _x, _y, u, v, beta in states}
        if len(motions) > SERVER_LIMITS["initial_flows"]:
            raise P.ProtocolError("bad_value", f"a reset asks for {len(motions)} distinct initial motions (u, v, beta), each "
                                  f"an initial flow to compute; the limit is {SERVER_LIMITS['initial_flows']} per reset")
        new = motions - self.motions
        if len(self.motions) + len(new) > SERVER_LIMITS["session_initial_flows"]:
            raise P.ProtocolError("bad_value", f"this session has asked for {len(self.motions)} distinct initial motions "
                                  f"(u, v, beta); the limit is {SERVER_LIMITS['session_initial_flows']} per session")
        self.operators.admit_masses(self.op_key, masses, self.masses)
        self.motions |= new
        s = self.solver
        t0 = time.perf_counter()
        flows = {}
        for _x, _y, u, v, beta in states:  # every initial flow first: one that fails changes no plate
            if (u, v, beta) not in flows:
                try:
                    flows[u, v, beta] = initial_flow(s, vel=[u, v], beta=beta, cache=self.cache_dir, log_fn=self._progress,
                                                     timers=None if self.alive is None else _Watch(self.alive, "a reset"))
                except FloatingPointError as e:
                    raise P.ProtocolError("diverged", str(e)) from None
        for i, (x, y, u, v, beta), m in zip(plates, states, masses):
            s.reset_flow([i])
            s.set_flow(flows[u, v, beta], [i])  # with the force of the converged initial flow
            s.set_body([x, y], [u, v], beta, [i])
            s.set_mass(m, [i])
            s.t[i] = 0.0
        idx = np.asarray(plates)
        self.running[idx], self.diverged[idx], self.steps[idx], self.substeps[idx] = True, False, 0, 0
        self._record(idx)
        log.info("reset of %d plate(s) in %.2f s", len(plates), time.perf_counter() - t0)

    def _progress(self, text):
        log.info(text)
        if self.alive is not None and not self.alive():
            raise ClientGone("the client closed its connection during a reset")

    def _record(self, idx):
        s = self.solver
        self.state[idx] = np.column_stack([s.xy[idx], s.vel[idx], s.beta[idx]])
        self.force[idx] = s.force[idx] * self.params.span
        self.time[idx] = s.t[idx]

    # ------------------------------------------------------------------ step
    def on_step(self, msg):
        self._require_ready()
        rates = np.array(P.vector(msg, "pitch_rates", self.n))
        active = msg.get("active")
        if active is None:
            active = [True] * self.n
        if not isinstance(active, list) or len(active) != self.n or not all(isinstance(a, bool) for a in active):
            raise P.ProtocolError("bad_value", f"field 'active' must be a list of {self.n} booleans, got {P._short(active)}")
        go = np.array(active, bool) & self.running
        if go.any():
            try:
                if self.alive is not None:  # a step of many time steps stops when its client leaves
                    self.solver.timers = _Watch(self.alive)
                with np.errstate(all="ignore"):
                    self.solver.advance(np.where(go, rates, 0.0), free=True, active=go)
            except Exception:
                self.running[go] = False  # their states are not trusted any more: reset them
                self.diverged[go] = True
                raise
            finally:
                self.solver.timers = None
            ok = go & self.solver.finite()
            bad = go & ~ok
            self.running[bad], self.diverged[bad] = False, True
            self.steps[ok] += 1
            self.substeps[:] = np.where(go, self.solver.last_substeps, 0)
            self._record(np.flatnonzero(ok))
        else:
            self.substeps[:] = 0
        return self._states(go)

    # ------------------------------------------------------------------ replies
    def _states(self, done: np.ndarray):
        status, states, forces = [], [], []
        for i in range(self.n):
            if self.diverged[i]:
                status.append("diverged")
            elif not self.running[i]:
                status.append("not_reset")
            else:
                status.append("ok" if done[i] else "idle")
            fresh = self.running[i] or self.diverged[i]
            states.append([float(v) for v in self.state[i]] if fresh and np.isfinite(self.state[i]).all() else None)
            forces.append([float(v) for v in self.force[i]] if fresh and np.isfinite(self.force[i]).all() else None)
        return {"type": "states", "status": status, "step": [int(k) for k in self.steps], "time": [float(t) for t in self.time],
                "states": states, "forces": forces, "substeps": [int(k) for k in self.substeps]}


# ------------------------------------------------------------------------------ connections
def _peer_gone(conn: socket.socket) -> bool:
    """True if the peer has closed (a readable socket with nothing to read); pending requests are
    kept. Never waits: the socket keeps the timeout of its last read (up to the frame deadline),
    which a plain peek would wait for and then take for a closed peer."""
    try:
        readable, _, _ = select.select([conn], [], [], 0)
        if not readable:
            return False  # nothing to read: still connected
        return conn.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except (BlockingIOError, InterruptedError, socket.timeout):
        return False
    except (OSError, ValueError):  # reset by the peer, or closed here
        return True


def serve_connection(conn: socket.socket, session: Session, idle_timeout: float | None,
                     frame_timeout: float = SERVER_LIMITS["frame_timeout"],
                     hello_timeout: float | None = SERVER_LIMITS["hello_timeout"]) -> None:
    """Answer messages until the client closes, sends 'close', breaks the framing, sends no
    request but 'ping' for longer than ``idle_timeout`` (counted from its last other request
    answered without error, or from connecting), sends no valid 'hello' within ``hello_timeout`` of
    connecting, or takes longer than ``frame_timeout`` to deliver a started frame."""
    session.alive = lambda: not _peer_gone(conn)
    start = last_work = time.monotonic()
    while True:
        deadlines = []
        if idle_timeout is not None:
            deadlines.append((last_work + idle_timeout, f"with no request but 'ping' for {idle_timeout:g} s"))
        if hello_timeout is not None and not session.ready:
            deadlines.append((start + hello_timeout, f"that sent no valid 'hello' within {hello_timeout:g} s"))
        until, why = min(deadlines) if deadlines else (None, "")
        try:
            if until is not None:
                left = until - time.monotonic()
                if left <= 0:
                    raise socket.timeout
                conn.settimeout(left)
            else:
                conn.settimeout(None)
            if conn.recv(1, socket.MSG_PEEK) == b"":
                raise P.ConnectionClosed("peer closed the connection")
        except socket.timeout:
            log.info("closing a connection %s", why)
            return
        try:
            msg = P.recv_message(conn, time.monotonic() + frame_timeout)
        except P.Deadline as e:
            log.info("closing a connection whose frame did not arrive within %.0f s (%d bytes came)", frame_timeout, e.received)
            return
        except P.ProtocolError as e:
            P.send_message(conn, P.error(e.code, str(e)), time.monotonic() + frame_timeout)
            continue
        except P.FramingError as e:
            P.send_message(conn, P.error("too_large", str(e) + "; closing the connection"), time.monotonic() + frame_timeout)
            return
        try:
            reply = session.handle(msg)
        except P.ProtocolError as e:
            reply = P.error(e.code, str(e))
        except ClientGone:
            raise
        except Exception as e:  # a bug must not kill the server
            log.error("internal error: %s", traceback.format_exc())
            reply = P.error("internal", f"{type(e).__name__}: {P._short(str(e), 300)}")
        if msg["type"] != "ping" and reply["type"] != "error":
            last_work = time.monotonic()
        try:
            data = P.encode(reply)
        except ValueError as e:  # a reply that cannot be JSON (a non-finite value)
            log.error("unencodable reply %s: %s", reply.get("type"), e)
            data = P.encode(P.error("internal", f"the reply could not be encoded: {e}"))
        conn.settimeout(frame_timeout)
        conn.sendall(data)
        if msg["type"] == "close" or (reply["type"] == "error" and reply["code"] in P.CLOSING_CODES):
            return


def _client_thread(conn, addr, session, idle_timeout, frame_timeout, done, hello_timeout=SERVER_LIMITS["hello_timeout"]):
    log.info("client %s:%d connected", *addr[:2])
    with conn:
        try:
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            serve_connection(conn, session, idle_timeout, frame_timeout, hello_timeout)
        except (P.ConnectionClosed, P.Deadline, ClientGone, OSError) as e:
            log.info("client %s:%d gone: %s", addr[0], addr[1], e)
        except Exception:  # noqa: BLE001 - a bug must end this connection only, and be logged
            log.error("connection %s:%d ended by an internal error: %s", addr[0], addr[1], traceback.format_exc())
        finally:
            session.close()
            done()  # the connection's slot is free again, whatever happened
    log.info("client %s:%d done", *addr[:2])


def serve(host: str = "127.0.0.1", port: int = 0, once: bool = False, cache_dir=None,
          idle_timeout: float | None = SERVER_LIMITS["idle_timeout"], exit_with_parent: bool = False,
          max_connections: int = SERVER_LIMITS["connections"], frame_timeout: float = SERVER_LIMITS["frame_timeout"],
          token: str | None = None, hello_timeout: float | None = SERVER_LIMITS["hello_timeout"],
          max_per_address: int = SERVER_LIMITS["per_address"]) -> None:
    """Listen on host:port and serve each client in its own thread (each with its own session).

    ``once``: serve a single client, then return. ``exit_with_parent``: return when the process
    that started this one dies (so a killed trainer leaves no server behind). At most
    ``max_connections`` clients at a time, and ``max_per_address`` from one address other than
    loopback; one more is answered ``busy`` and closed. ``token``: the shared secret every
    ``hello`` must carry (None: none required). ``hello_timeout``: a connection's valid ``hello``
    arrives within it, else the connection is closed.
    """
    if not P.is_loopback(host):
        print(f"WARNING: the CFD server listens on {host}, not on loopback: any host that reaches it can use it"
              + ("" if token else " (no --token is set)") + "; the stream is plaintext: tunnel it (e.g. ssh -L) across networks",
              file=sys.stderr, flush=True)
    operators = OperatorCache()
    parent = os.getppid()
    count_lock = threading.Lock()
    open_count = [0]
    per_address: dict[str, int] = {}  # open connections from each address that is not loopback

    def done(address=None):
        with count_lock:
            open_count[0] -= 1
            if address is not None:
                per_address[address] -= 1
                if per_address[address] <= 0:
                    del per_address[address]

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as srv:
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((host, port))
        srv.listen(16)
        host, port = srv.getsockname()[:2]
        print(f"AERORL_CFD_SERVER LISTENING {host} {port}", flush=True)
        log.info("listening on %s:%d", host, port)
        srv.settimeout(1.0 if exit_with_parent else None)
        while True:
            try:
                conn, addr = srv.accept()
            except socket.timeout:
                if os.getppid() != parent:
                    log.info("parent process %d is gone; exiting", parent)
                    return
                continue
            remote = None if P.is_loopback(str(addr[0])) else str(addr[0])
            with count_lock:
                full = open_count[0] >= max_connections
                crowded = remote is not None and per_address.get(remote, 0) >= max_per_address
                if not (full or crowded):
                    open_count[0] += 1
                    if remote is not None:
                        per_address[remote] = per_address.get(remote, 0) + 1
            if full or crowded:
                why = (f"the server has {max_connections} connections open (its limit)" if full else
                       f"the server serves at most {max_per_address} connections from one address ({addr[0]})")
                log.warning("refusing %s:%d: %s", addr[0], addr[1], why)
                try:
                    conn.settimeout(1.0)
                    P.send_message(conn, P.error("busy", f"{why}; try again later"))
                except OSError:
                    pass
                conn.close()
                continue
            conn.settimeout(None)
            finished = threading.Event()

            def release(finished=finished, remote=remote):
                done(remote)
                finished.set()

            session = Session(cache_dir, operators, token)
            th = threading.Thread(target=_client_thread, args=(conn, addr, session, idle_timeout, frame_timeout, release,
                                                               hello_timeout), daemon=True)
            th.start()
            if once:
                th.join()
                return


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive number")
    return v


def _count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer")
    return v


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a TCP port: an integer in [0, 65535] (0 picks a free one)")
    return v


THREADS_MAX = max(os.cpu_count() or 1, 1)


def _threads(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if not 1 <= v <= THREADS_MAX:
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed: an integer in [1, {THREADS_MAX}] (this machine's CPUs)")
    return v


THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def with_threads(threads: int | None) -> None:
    """Give numpy/scipy's BLAS ``threads`` threads (None: $OMP_NUM_THREADS where set, else 1) in
    every variable of THREAD_VARS. BLAS reads them once, when numpy loads, which importing this
    module has done: where they change, the server starts again in its own process (exec, the
    same pid and pipes) with them set. The numbers depend on it: the batched corrector's matrix
    product rounds differently when shared by another count of threads."""
    want = str(threads) if threads is not None else os.environ.get("OMP_NUM_THREADS") or "1"
    if all(os.environ.get(var) == want for var in THREAD_VARS):
        return
    os.environ.update({var: want for var in THREAD_VARS})
    if os.name == "posix":
        os.execv(sys.executable, [sys.executable, "-m", "aerorl.cfd.server", *sys.argv[1:]])


LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def _log_level(text: str) -> str:
    if text.upper() not in LOG_LEVELS:
        raise argparse.ArgumentTypeError(f"{text!r} is not a log level: one of {', '.join(LOG_LEVELS)}")
    return text.upper()


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m aerorl.cfd.server", description=__doc__.split("\n")[0])
    ap.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; others are warned about)")
    ap.add_argument("--port", type=_port, default=5555, help="TCP port in [0, 65535]; 0 picks a free one (default 5555)")
    ap.add_argument("--once", action="store_true", help="exit after the first client disconnects")
    ap.add_argument("--cache-dir", default=None, help="initial-flow cache (default $AERORL_CFD_CACHE or ~/.cache/aerorl/cfd)")
    ap.add_argument("--idle-timeout", type=_positive, default=SERVER_LIMITS["idle_timeout"],
                    help="close a connection that sends no request but 'ping' for this long [s] (default %(default)s)")
    ap.add_argument("--frame-timeout", type=_positive, default=SERVER_LIMITS["frame_timeout"],
                    help="close a connection whose started frame is not complete after this long [s] (default %(default)s)")
    ap.add_argument("--max-connections", type=_count, default=SERVER_LIMITS["connections"],
                    help="clients served at a time; one more is answered 'busy' (default %(default)s)")
    ap.add_argument("--max-per-address", type=_count, default=SERVER_LIMITS["per_address"],
                    help="clients served at a time from one address other than loopback (default %(default)s)")
    ap.add_argument("--hello-timeout", type=_positive, default=SERVER_LIMITS["hello_timeout"],
                    help="close a connection that sends no valid 'hello' within this long [s] (default %(default)s)")
    ap.add_argument("--token", default=None, help=f"shared secret required in 'hello' (default ${TOKEN_ENV}; none if unset)")
    ap.add_argument("--exit-with-parent", action="store_true", help="exit when the parent process dies")
    ap.add_argument("--threads", type=_threads, default=None,
                    help=f"threads for numpy/scipy, 1 to {THREADS_MAX} (default: $OMP_NUM_THREADS where set, else 1)")
    ap.add_argument("--log-level", type=_log_level, default="INFO", help=f"one of {', '.join(LOG_LEVELS)} (default INFO)")
    a = ap.parse_args(argv)
    if argv is None:
        with_threads(a.threads)
    logging.basicConfig(level=a.log_level, stream=sys.stderr, format="%(asctime)s cfd-server %(levelname)s %(message)s")
    token = a.token if a.token is not None else (os.environ.get(TOKEN_ENV) or None)
    try:
        serve(a.host, a.port, a.once, a.cache_dir, a.idle_timeout, a.exit_with_parent, a.max_connections, a.frame_timeout, token,
              a.hello_timeout, a.max_per_address)
    except KeyboardInterrupt:
        pass
    except OSError as err:  # the address cannot be bound (in use, not this machine's)
        print(f"aerorl-cfd-server: cannot listen on {a.host}:{a.port}: {err}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()

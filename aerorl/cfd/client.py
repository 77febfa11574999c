"""Client side of the CFD coupling: :class:`~aerorl.envs.physics.Physics` objects over a socket.

``CfdBatchPhysics`` speaks version 2 of the protocol of docs/cfd_protocol.md: N plates on one
connection, advanced by the server in one array computation; each control step is one request
frame carrying all N pitch rates and one reply carrying all N states (no serial round trips).
``CfdClientPhysics`` is its one-plate case (used by :class:`aerorl.envs.cfd.CfdGliderEnv`).

By default a client starts its own server (``python -m aerorl.cfd.server --port 0``, with the
running interpreter) as a subprocess on a free loopback port and stops it on ``close()``; with
``host``/``port`` it connects to a running server instead (ours, or any other code implementing
the protocol). Every request has a deadline over the whole exchange (connect, send, the whole
reply frame): a server that dies, hangs, drips bytes or answers nonsense raises
:class:`CfdServerError` (or its subclass :class:`CfdTimeoutError`) with a message saying what
happened, instead of blocking. Clients are context managers; ``close()`` says goodbye to the
server, while garbage collection only drops the socket (no network I/O in ``__del__``).
"""

from __future__ import annotations

import os
import selectors
import socket
import subprocess
import sys
import tempfile
import time
import weakref
from dataclasses import dataclass

import numpy as np

from aerorl.cfd import protocol as P
from aerorl.errors import require
from aerorl.kinds import CPUS, Integer, Optional, Positive, Text, check_fields, setting


class CfdServerError(RuntimeError):
    """The CFD server is unreachable, died, or replied with an error."""


class CfdTimeoutError(CfdServerError, TimeoutError):
    """The CFD server did not answer within the configured timeout."""


class CfdDivergedError(CfdServerError):
    """The flow solution of some plates blew up; ``plates`` lists them (reset them to go on)."""

    def __init__(self, message: str, plates: list[int]):
        super().__init__(message)
        self.plates = plates


def _terminate(proc) -> None:
    if proc.poll() is None:
        proc.terminate()


@dataclass
class CfdConnection:
    """Where a CFD client finds its server and how long it waits: the ``env.cfd`` keys besides ``solver``.

    Attributes:
        host, port: a running server to connect to (None: start a local one on a free loopback port).
        cache_dir: the initial-flow cache of a started server (None: ``$AERORL_CFD_CACHE`` or
            ``~/.cache/aerorl/cfd``).
        threads: numpy threads of a started server.
        start_timeout [s]: for a started server to listen. connect_timeout [s]: the TCP connection
            and the handshake together (which builds the solver's operators on a new grid).
        step_timeout [s]: one control step of all plates (request and whole reply). reset_timeout
            [s]: a reset (the first on a new grid computes and caches the initial flow).
        token: the server's shared secret (None: ``$AERORL_CFD_TOKEN``, none if unset); never a key
            of the training configuration, which a run folder records.
    """

    host: str | None = setting(None, Optional(Text("a host name or address"), "start a local server"))
    port: int | None = setting(None, Optional(Integer(1, 65535, what="a TCP port"), "any free port"))
    cache_dir: str | None = setting(None, Optional(Text("a directory"), "$AERORL_CFD_CACHE or ~/.cache/aerorl/cfd"))
    threads: int = setting(1, Integer(1, CPUS, what="numpy threads of a started server; at most this machine's CPUs",
                                         hi_doc="CPUs"))
    start_timeout: float = setting(60.0, Positive("seconds"))
    connect_timeout: float = setting(120.0, Positive("seconds"))
    step_timeout: float = setting(300.0, Positive("seconds"))
    reset_timeout: float = setting(1800.0, Positive("seconds"))
    token: str | None = setting(None, Optional(Text("the server's shared secret")), in_conf=False)

    def __post_init__(self):
        check_fields(self, "env.cfd.")
        require(self.host is None or self.port is not None, "env.cfd.port", "a TCP port in 1..65535 when env.cfd.host is set",
                self.port)


class ServerProcess:
    """A CFD server started as a subprocess on a free loopback port (``--port 0``).

    Shared by several clients through ``acquire``/``release``; stopped when the last releases it
    (or on ``stop``). Its stderr goes to a temporary file whose tail is quoted in error messages.
    """

    def __init__(self, cache_dir=None, start_timeout: float = CfdConnection.start_timeout, threads: int = CfdConnection.threads,
                 server_cmd=None, once: bool = False):
        CfdConnection(start_timeout=start_timeout, threads=threads)  # checked, named env.cfd.*
        self.cmd = (list(server_cmd) if server_cmd else [sys.executable, "-m", "aerorl.cfd.server"])
        self.cmd += ["--host", "127.0.0.1", "--port", "0", "--exit-with-parent"] + (["--once"] if once else [])
        if cache_dir is not None:
            self.cmd += ["--cache-dir", str(cache_dir)]
        self.users = 0
        env = dict(os.environ)
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = str(int(threads))
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 - open for the server's life, closed by stop()
        # a session of its own: a kill or Ctrl-C meant for the trainer's process group leaves the solver
        # answering while the trainer checkpoints; the server exits with its parent (--exit-with-parent)
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=self._stderr, stdin=subprocess.DEVNULL, env=env,
                                     start_new_session=True)
        self._finalizer = weakref.finalize(self, _terminate, self.proc)
        try:
            self.host, self.port = self._wait_listening(float(start_timeout))
        except BaseException:
            self.stop()
            raise

    def _wait_listening(self, timeout: float):
        deadline = time.monotonic() + timeout
        line = b""
        with selectors.DefaultSelector() as sel:
            sel.register(self.proc.stdout, selectors.EVENT_READ)
            while b"\n" not in line:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise CfdTimeoutError(f"the CFD server {' '.join(self.cmd)!r} did not report its port within "
                                          f"{timeout:.0f} s (env.cfd.start_timeout)\n{self.stderr_tail()}")
                if sel.select(timeout=left):
                    chunk = os.read(self.proc.stdout.fileno(), 4096)
                    if not chunk:
                        try:
                            code = self.proc.wait(timeout=5)
                        except subprocess.TimeoutExpired:
                            code = "unknown"
                        raise CfdServerError(f"the CFD server {' '.join(self.cmd)!r} exited with code {code} before "
                                             f"listening:\n{self.stderr_tail()}")
                    line += chunk
                    if len(line) > 4096:
                        break  # no port line is this long: refused below
        line = line.split(b"\n")[0]
        parts = line.decode(errors="replace").split()
        port = parts[3] if len(parts) >= 4 else ""
        if (len(parts) < 4 or parts[:2] != ["AERORL_CFD_SERVER", "LISTENING"] or not port.isascii()
                or not port.isdigit() or not 0 < int(port) < 65536):
            raise CfdServerError(f"unexpected first line from the CFD server {' '.join(self.cmd)!r}: {line[:200]!r} "
                                 "(expected 'AERORL_CFD_SERVER LISTENING HOST PORT', PORT in 1..65535)")
        return parts[2], int(port)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def describe(self) -> str:
        if self.proc is not None and self.proc.poll() is not None:
            return f" (server process exited with code {self.proc.returncode})\n{self.stderr_tail()}"
        return ""

    def stderr_tail(self, n: int = 2000) -> str:
        if self._stderr is None:
            return ""
        try:
            self._stderr.seek(0, os.SEEK_END)
            size = self._stderr.tell()
            self._stderr.seek(max(0, size - n))
            return self._stderr.read().decode(errors="replace")
        except (OSError, ValueError):
            return ""

    def acquire(self):
        self.users += 1
        return self

    def release(self):
        self.users -= 1
        if self.users <= 0:
            self.stop()

    def stop(self, grace: float = 5.0):
        if self.proc is not None:
            if self.proc.poll() is None:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=grace)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait(timeout=grace)
            if self.proc.stdout is not None:
                self.proc.stdout.close()
        if self._stderr is not None:
            self._stderr.close()
            self._stderr = None


TOKEN_ENV = P.TOKEN_ENV


class CfdBatchPhysics:
    """N plates over one socket (protocol version 2), a :class:`~aerorl.envs.physics.Physics`:
    ``reset(state (n, 5), idx)`` and ``advance(beta_dot (N,), mask)`` return the full (N, 5)
    state; ``last_forces`` (N, 2) holds the fluid forces [N]. A context manager (``close()`` on exit).

    Args:
        plates: N.
        params: CFD parameters sent in the handshake (keys of :class:`aerorl.cfd.solver.CfdParams`).
        plate: the task's :class:`~aerorl.envs.physics.Plate`: its chord and speed0 are the
            solver's (different ones in ``params`` are refused, named ``env.cfd.solver.*``).
        host, port: connect to this server; ``host=None`` uses ``server`` or starts a local one.
        server: a shared :class:`ServerProcess` to connect to (acquired, released on close).
        connect_timeout: deadline [s] for the TCP connection and the handshake together (which
            builds the solver's operators on a new grid).
        step_timeout: deadline [s] for one control step of all N plates (request and whole reply).
        reset_timeout: deadline [s] for a reset (the first reset on a new grid computes and
            caches the initial flow: about a minute at the default resolution).
        token: the server's shared secret (default ``$AERORL_CFD_TOKEN``; none if unset).
        start_timeout, cache_dir, threads, server_cmd: of a server started by this client.

    A plate whose flow diverges raises :class:`CfdDivergedError` naming it after the others'
    states are taken in; reset it to go on.
    """

    batched = True  # an attribute older callers test for; the Physics protocol has no such flag
    restores_mid_episode = False  # a reset restarts the flow: exact at an episode's start only
    VERSION = P.PROTOCOL_VERSION  # the one version the server speaks (docs/cfd_protocol.md)

    def __init__(self, plates: int = 1, params: dict | None = None, host: str | None = CfdConnection.host,
                 port: int | None = CfdConnection.port, server: ServerProcess | None = None,
                 start_timeout: float = CfdConnection.start_timeout, connect_timeout: float = CfdConnection.connect_timeout,
                 step_timeout: float = CfdConnection.step_timeout, reset_timeout: float = CfdConnection.reset_timeout,
                 cache_dir: str | None = CfdConnection.cache_dir, server_cmd=None, threads: int = CfdConnection.threads,
                 token: str | None = CfdConnection.token, plate=None):
        self.sock = None
        self.server = None
        require(isinstance(plates, (int, np.integer)) and not isinstance(plates, bool) and plates >= 1, "plates",
                "a positive number of plates", plates)
        CfdConnection(host, port, None if cache_dir is None else str(cache_dir), threads, start_timeout, connect_timeout,
                      step_timeout, reset_timeout, token)  # checked, named env.cfd.*
        token = os.environ.get(TOKEN_ENV) if token is None else token
        require(token is None or isinstance(token, str), "$" + TOKEN_ENV, "a string", token)
        self.n = int(plates)
        self.params = dict(params or {}) if plate is None else plate.fill(params or {}, "env.cfd.solver")
        self.token = token or None
        self.timeouts = {"connect": float(connect_timeout), "step": float(step_timeout), "reset": float(reset_timeout)}
        self.server_info = None
        self.state = np.full((self.n, 5), np.nan)
        self.last_forces = np.full((self.n, 2), np.nan)
        self.status = ["not_reset"] * self.n
        if host is None:
            if server is None:
                server = ServerProcess(cache_dir, start_timeout, threads, server_cmd)
            self.server = server.acquire()
            host, port = server.host, server.port
        elif not P.is_loopback(str(host)):
            print(f"WARNING: connecting to the CFD server at {host}:{port}, not on loopback: the stream is plaintext"
                  + (f" and carries ${TOKEN_ENV}" if self.token else "") + "; tunnel it (e.g. ssh -L) across networks",
                  file=sys.stderr, flush=True)
        self.host, self.port = host, port
        self._connect()
        self.control_dt = float(self.server_info["control_dt"])

    # ------------------------------------------------------------------ messaging
    def _where(self) -> str:
        return f"CFD server at {self.host}:{self.port}" + (self.server.describe() if self.server is not None else "")

    def _connect(self):
        deadline = time.monotonic() + self.timeouts["connect"]
        try:
            self.sock = socket.create_connection((self.host, self.port), timeout=self.timeouts["connect"])
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except TimeoutError:
            where = self._where()
            self.close()
            raise CfdTimeoutError(f"could not connect to the {where} within {self.timeouts['connect']:g} s "
                                  "(env.cfd.connect_timeout)") from None
        except OSError as e:
            where = self._where()
            self.close()
            raise CfdServerError(f"could not connect to the {where}: {e}") from None
        hello = {"type": "hello", "version": self.VERSION, "params": self.params, "plates": self.n}
        if self.token:
            hello["token"] = self.token
        try:
            self.server_info = self.request(hello, "connect", expect="ready", deadline=deadline)
        except BaseException:
            self.close()
            raise

    def request(self, msg: dict, timeout: str, expect: str, deadline: float | None = None) -> dict:
        """Send ``msg`` and read a reply of type ``expect``, all before timeouts[timeout] s have passed
        (or before ``deadline``, a time.monotonic() instant)."""
        if self.sock is None:
            raise CfdServerError(f"the connection to the {self._where()} is closed")
        name = msg["type"]
        limit = self.timeouts[timeout]
        if deadline is None:
            deadline = time.monotonic() + limit
        try:
            P.send_message(self.sock, msg, deadline)
            reply = P.recv_message(self.sock, deadline)
        except TimeoutError as e:
            self._drop()
            got = getattr(e, "received", 0)
            exp = getattr(e, "expected", None)
            part = (f"; {got} of {exp} bytes of the reply had arrived" if exp else f"; {got} bytes of the reply had arrived") if got else ""
            raise CfdTimeoutError(f"the {self._where()} did not answer {name!r} within {limit:g} s (env.cfd.{timeout}_timeout)"
                                  f"{part}") from None
        except (P.ConnectionClosed, OSError) as e:
            self._drop()
            time.sleep(0.05)  # let a dying server process be reaped, for the message
            raise CfdServerError(f"lost the {self._where()} during {name!r}: {e}") from None
        except (P.ProtocolError, P.FramingError) as e:
            self._drop()
            raise CfdServerError(f"the {self._where()} sent an invalid reply to {name!r}: {e}") from None
        if reply["type"] == "error":
            if reply.get("code") in P.CLOSING_CODES:
                self._drop()
            raise CfdServerError(f"the {self._where()} refused {name!r}: [{reply.get('code')}] {reply.get('message')}")
        if reply["type"] != expect:
            self._drop()
            raise CfdServerError(f"the {self._where()} answered {name!r} with {reply['type']!r}, expected {expect!r}")
        return reply

    def _drop(self):
        if self.sock is not None:
            try:
                self.sock.close()
            except OSError:
                pass
            self.sock = None

    def _take(self, reply: dict) -> None:
        """Take the N states, forces and statuses of a ``states`` reply."""
        n = self.n
        try:
            status = reply.get("status")
            states, forces = reply.get("states"), reply.get("forces")
            if not (isinstance(status, list) and isinstance(states, list) and isinstance(forces, list)
                    and len(status) == len(states) == len(forces) == n):
                raise P.ProtocolError("bad_value", f"'status', 'states' and 'forces' must be lists of {n}")
            for i in range(n):
                if status[i] not in ("ok", "idle", "diverged", "not_reset"):
                    raise P.ProtocolError("bad_value", f"unknown status {status[i]!r} of plate {i}")
                if states[i] is None:
                    self.state[i] = np.nan
                    self.last_forces[i] = np.nan
                else:
                    self.state[i] = P.vector(reply, f"states[{i}]", 5, value=states[i])
                    self.last_forces[i] = P.vector(reply, f"forces[{i}]", 2, value=forces[i])
        except P.ProtocolError as e:
            raise CfdServerError(f"the {self._where()} sent a malformed 'states' reply: {e}") from None
        self.status = list(status)

    # ------------------------------------------------------------------ physics interface
    def _indices(self, idx, what="idx") -> list[int]:
        if idx is None:
            return list(range(self.n))
        out = [int(i) for i in np.atleast_1d(np.asarray(idx)).reshape(-1)]
        require(len(out) > 0 and len(set(out)) == len(out) and all(0 <= i < self.n for i in out), what,
                f"distinct plate indices in [0, {self.n - 1}]", idx)
        return out

    def reset(self, state, idx=None, body_params: list | None = None) -> np.ndarray:
        """Place plates ``idx`` (default all) at ``state`` (len(idx), 5), each in the converged flow
        of its steady motion; ``body_params``: one dict (density_ratio, thickness_ratio) or None
        per plate. Returns the full (N, 5) state."""
        plates = self._indices(idx)
        s = np.asarray(state, dtype=np.float64).reshape(-1, 5)
        require(len(s) == len(plates), "state", f"{len(plates)} rows of (x, y, u, v, beta)", s.shape)
        require(bool(np.isfinite(s).all()), "state", "finite numbers", s)
        msg = {"type": "reset", "plates": plates, "states": [[float(v) for v in row] for row in s]}
        if body_params is not None:
            require(isinstance(body_params, (list, tuple)) and len(body_params) == len(plates), "body_params",
                    f"a list of {len(plates)} dicts or None", body_params)
            msg["params"] = [None if b is None else dict(b) for b in body_params]
        self._take(self.request(msg, "reset", expect="states"))
        return self.state.copy()

    def advance(self, beta_dot, mask=None) -> np.ndarray:
        """One control step of the plates in ``mask`` (default all) at pitch rates ``beta_dot`` (N,)."""
        rate = np.asarray(beta_dot, dtype=np.float64).reshape(-1)
        require(rate.size == self.n, "beta_dot", f"{self.n} pitch rates", rate.shape)
        active = np.ones(self.n, bool) if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
        require(active.size == self.n, "mask", f"{self.n} booleans", active.shape)
        require(bool(np.isfinite(rate[active]).all()), "beta_dot", "finite pitch rates", rate)
        msg = {"type": "step", "pitch_rates": [float(r) if a else 0.0 for r, a in zip(rate, active)],
               "active": [bool(a) for a in active]}
        self._take(self.request(msg, "step", expect="states"))
        bad = [int(i) for i in np.flatnonzero(active) if self.status[i] == "diverged"]
        if bad:
            raise CfdDivergedError(f"the flow solution of plate(s) {bad} diverged on the {self._where()}; reset them", bad)
        missing = [int(i) for i in np.flatnonzero(active) if self.status[i] == "not_reset"]
        if missing:
            raise CfdServerError(f"plate(s) {missing} were stepped before a reset")
        return self.state.copy()

    def close(self) -> None:
        """Say goodbye to the server (bounded wait) and stop a server this client started."""
        if self.sock is not None:
            try:
                deadline = time.monotonic() + 2.0
                P.send_message(self.sock, {"type": "close"}, deadline)
                P.recv_message(self.sock, deadline)
            except (OSError, P.ConnectionClosed, P.FramingError, P.ProtocolError):
                pass  # closing: a dead or confused server needs no goodbye (TimeoutError is an OSError)
            self._drop()
        if self.server is not None:
            server, self.server = self.server, None
            server.release()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def __del__(self):
        # no network I/O here: only drop the socket (a server this client started stops at collection)
        sock = getattr(self, "sock", None)
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass


class CfdClientPhysics(CfdBatchPhysics):
    """One plate over a socket: ``reset(state (1, 5))``, ``advance(beta_dot (1,))``, ``close()``.

    The N = 1 case of :class:`CfdBatchPhysics` (same arguments, without ``plates``); a context
    manager like it.
    """

    def __init__(self, params: dict | None = None, **kwargs):
        super().__init__(1, params, **kwargs)

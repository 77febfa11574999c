"""Client side of the CFD coupling: a *physics* object for :class:`aerorl.envs.glider.GliderEnv`.

``CfdClientPhysics`` speaks the protocol of docs/cfd_protocol.md to a CFD server. By default it
starts its own server (``python -m aerorl.cfd.server --port 0``) as a subprocess on a free
loopback port and stops it on ``close()``; with ``host``/``port`` it connects to a running server
instead (ours, or any other code implementing the protocol). Every wait is bounded: a server
that dies, hangs or answers nonsense raises :class:`CfdServerError` (or its subclass
:class:`CfdTimeoutError`) with a message saying what happened, instead of blocking.
"""

from __future__ import annotations

import math
import os
import selectors
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np

from aerorl.cfd import protocol as P
from aerorl.errors import require


class CfdServerError(RuntimeError):
    """The CFD server is unreachable, died, or replied with an error."""


class CfdTimeoutError(CfdServerError, TimeoutError):
    """The CFD server did not answer within the configured timeout."""


class ServerProcess:
    """A CFD server started as a subprocess on a free loopback port (``--port 0``).

    Shared by several clients through ``acquire``/``release``; stopped when the last releases it
    (or on ``stop``). Its stderr goes to a temporary file whose tail is quoted in error messages.
    """

    def __init__(self, cache_dir=None, start_timeout: float = 60.0, threads: int = 1, server_cmd=None, once: bool = False):
        require(isinstance(start_timeout, (int, float)) and start_timeout > 0, "env.cfd.start_timeout", "a positive number of seconds", start_timeout)
        self.cmd = (list(server_cmd) if server_cmd else [sys.executable, "-m", "aerorl.cfd.server"])
        self.cmd += ["--host", "127.0.0.1", "--port", "0", "--exit-with-parent"] + (["--once"] if once else [])
        if cache_dir is not None:
            self.cmd += ["--cache-dir", str(cache_dir)]
        self.users = 0
        env = dict(os.environ)
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = str(int(threads))
        root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._stderr = tempfile.TemporaryFile()
        # a session of its own: a kill or Ctrl-C meant for the trainer's process group leaves the solver
        # answering while the trainer checkpoints; the server exits with its parent (--exit-with-parent)
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=self._stderr, stdin=subprocess.DEVNULL, env=env,
                                     start_new_session=True)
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
            while not line.endswith(b"\n"):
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
        parts = line.decode(errors="replace").split()
        if len(parts) < 4 or parts[:2] != ["AERORL_CFD_SERVER", "LISTENING"]:
            raise CfdServerError(f"unexpected first line from the CFD server: {line!r}")
        return parts[2], int(parts[3])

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


class CfdClientPhysics:
    """Physics over a socket: ``reset(state (1, 5))``, ``advance(beta_dot (1,))``, ``close()``.

    Args:
        params: CFD parameters sent in the handshake (keys of :class:`aerorl.cfd.solver.CfdParams`).
        host, port: connect to this server; ``host=None`` uses ``server`` or starts a local one.
        server: a shared :class:`ServerProcess` to connect to (acquired, released on close).
        connect_timeout: seconds for the TCP connection and the handshake (which builds the
            solver's operators on a new grid).
        step_timeout: seconds to wait for the answer to one control step.
        reset_timeout: seconds to wait for a reset (the first reset on a new grid computes and
            caches the initial flow: about a minute at the default resolution).
        start_timeout, cache_dir, threads, server_cmd: of a server started by this client.
    """

    def __init__(self, params: dict | None = None, host: str | None = None, port: int | None = None,
                 server: ServerProcess | None = None, start_timeout: float = 60.0, connect_timeout: float = 120.0,
                 step_timeout: float = 60.0, reset_timeout: float = 1800.0, cache_dir: str | None = None,
                 server_cmd=None, threads: int = 1):
        for key, v in (("connect_timeout", connect_timeout), ("step_timeout", step_timeout), ("reset_timeout", reset_timeout)):
            require(isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0, "env.cfd." + key, "a positive number of seconds", v)
        if host is not None:
            require(isinstance(port, int) and 0 < port < 65536, "env.cfd.port", "a TCP port in 1..65535 when env.cfd.host is set", port)
        self.params = dict(params or {})
        self.timeouts = {"connect": float(connect_timeout), "step": float(step_timeout), "reset": float(reset_timeout)}
        self.sock = None
        self.server = None
        self.last_forces = None
        self.state = None
        self.server_info = None
        if host is None:
            if server is None:
                server = ServerProcess(cache_dir, start_timeout, threads, server_cmd)
            self.server = server.acquire()
            host, port = server.host, server.port
        self.host, self.port = host, port
        self._connect()
        self.control_dt = float(self.server_info["control_dt"])

    # ------------------------------------------------------------------ messaging
    def _where(self) -> str:
        return f"CFD server at {self.host}:{self.port}" + (self.server.describe() if self.server is not None else "")

    def _connect(self):
        try:
            self.sock = socket.create_connection((self.host, self.port), timeout=self.timeouts["connect"])
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        except socket.timeout:
            where = self._where()
            self.close()
            raise CfdTimeoutError(f"could not connect to the {where} within {self.timeouts['connect']:.0f} s") from None
        except OSError as e:
            where = self._where()
            self.close()
            raise CfdServerError(f"could not connect to the {where}: {e}") from None
        try:
            self.server_info = self.request({"type": "hello", "version": P.PROTOCOL_VERSION, "params": self.params},
                                            "connect", expect="ready")
        except Exception:
            self.close()
            raise

    def request(self, msg: dict, timeout: str, expect: str) -> dict:
        """Send ``msg`` and wait (at most timeouts[timeout] s) for a reply of type ``expect``."""
        if self.sock is None:
            raise CfdServerError(f"the connection to the {self._where()} is closed")
        name = msg["type"]
        try:
            self.sock.settimeout(self.timeouts[timeout])
            P.send_message(self.sock, msg)
            reply = P.recv_message(self.sock)
        except socket.timeout:
            self._drop()
            raise CfdTimeoutError(f"the {self._where()} did not answer {name!r} within {self.timeouts[timeout]:.0f} s "
                                  f"(env.cfd.{timeout}_timeout)") from None
        except (P.ConnectionClosed, OSError) as e:
            self._drop()
            time.sleep(0.05)  # let a dying server process be reaped, for the message
            raise CfdServerError(f"lost the {self._where()} during {name!r}: {e}") from None
        except (P.ProtocolError, P.FramingError) as e:
            self._drop()
            raise CfdServerError(f"the {self._where()} sent an invalid reply to {name!r}: {e}") from None
        if reply["type"] == "error":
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

    def _parse_state(self, reply: dict) -> np.ndarray:
        try:
            st = P.vector(reply, "state", 5)
            force = P.vector(reply, "force", 2)
        except P.ProtocolError as e:
            raise CfdServerError(f"the {self._where()} sent a malformed state: {e}") from None
        self.last_forces = np.array([force])
        self.state = np.array([st])
        return self.state.copy()

    # ------------------------------------------------------------------ physics interface
    def reset(self, state: np.ndarray, target=None, body_params: dict | None = None) -> np.ndarray:
        s = np.asarray(state, dtype=np.float64).reshape(-1, 5)
        require(len(s) == 1, "state", "a single plate (the CFD physics has N = 1)", s.shape)
        msg = {"type": "reset", "state": [float(v) for v in s[0]]}
        if target is not None:
            msg["target"] = [float(v) for v in np.asarray(target).reshape(-1)[:2]]
        if body_params:
            msg["params"] = dict(body_params)
        return self._parse_state(self.request(msg, "reset", expect="state"))

    def advance(self, beta_dot) -> np.ndarray:
        rate = float(np.asarray(beta_dot, dtype=np.float64).reshape(-1)[0])
        require(math.isfinite(rate), "beta_dot", "a finite pitch rate", rate)
        return self._parse_state(self.request({"type": "step", "pitch_rate": rate}, "step", expect="state"))

    def close(self) -> None:
        if self.sock is not None:
            try:
                self.sock.settimeout(2.0)
                P.send_message(self.sock, {"type": "close"})
                P.recv_message(self.sock)
            except Exception:
                pass
            self._drop()
        if self.server is not None:
            server, self.server = self.server, None
            server.release()

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

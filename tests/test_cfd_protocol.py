"""The socket coupling: protocol round trips, error replies, dead/hung servers, the CFD Gymnasium env.

Only loopback addresses (127.0.0.1) are used. The solver runs on a tiny grid (c/16, two levels) so a control
step takes about a millisecond; physics is checked in test_cfd_solver.py.
"""

import json
import math
import os
import shutil
import signal
import socket
import struct
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from aerorl.cfd import protocol as P
from aerorl.cfd.client import CfdBatchPhysics, CfdClientPhysics, CfdServerError, CfdTimeoutError, ServerProcess
from aerorl.errors import ConfigError

TINY = {"cells_per_chord": 16, "nx": 64, "ny": 32, "levels": 2, "substeps": 1, "warmup_convective": 0.5,
        "center_x": 0.75, "diffusion": "explicit", "max_substeps": 24}  # the uniform grids' numerics
STATE0 = [0.0, 0.0, -10.0, 0.0, 0.0]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("cfd_cache"))


@pytest.fixture(scope="module")
def server(cache):
    srv = ServerProcess(cache_dir=cache, start_timeout=60)
    yield srv
    srv.stop()


def raw_connect(server):
    s = socket.create_connection((server.host, server.port), timeout=30)
    return s


def call(sock, msg):
    P.send_message(sock, msg)
    return P.recv_message(sock)


def hello(sock, params=TINY):
    r = call(sock, {"type": "hello", "version": 2, "params": params})
    assert r["type"] == "ready", r
    return r


# ------------------------------------------------------------------------------ framing
def test_frame_is_big_endian_length_and_utf8_json():
    data = P.encode({"type": "step", "pitch_rates": [-1.5], "note": "é"})
    n = struct.unpack(">I", data[:4])[0]
    assert n == len(data) - 4
    assert json.loads(data[4:].decode("utf-8")) == {"type": "step", "pitch_rates": [-1.5], "note": "é"}
    assert P.decode(data[4:])["pitch_rates"] == [-1.5]


@pytest.mark.parametrize("payload,code", [(b"{not json", "bad_json"), (b"\xff\xfe", "bad_json"), (b"[1, 2]", "bad_message"),
                                          (b'{"pitch_rates": [1]}', "bad_message"), (b'{"type": "step", "x": NaN}', "bad_json")])
def test_invalid_payloads_are_rejected_with_a_code(payload, code):
    with pytest.raises(P.ProtocolError) as e:
        P.decode(payload)
    assert e.value.code == code


def test_nan_cannot_be_sent():
    with pytest.raises(ValueError):
        P.encode({"type": "step", "pitch_rates": [float("nan")]})


# ------------------------------------------------------------------------------ server behaviour
def test_handshake_reset_step_close_round_trip(server):
    with raw_connect(server) as s:
        r = hello(s)
        assert r["version"] == 2 and r["plates"] == 1 and r["control_dt"] == pytest.approx(2e-5)
        assert r["params"]["cells_per_chord"] == 16 and r["params"]["reynolds"] == 300.0
        st = call(s, {"type": "reset", "plates": [0], "states": [STATE0], "targets": [[-0.02, 0.002]]})
        assert st["type"] == "states" and st["status"] == ["ok"] and st["step"] == [0] and st["states"] == [STATE0]
        fx, fy = st["forces"][0]
        assert fx > 0 and abs(fy) < 1e-4 * fx  # drag of the initial flow (float32 fields)
        st = call(s, {"type": "step", "pitch_rates": [-200.0]})
        assert st["type"] == "states" and st["status"] == ["ok"] and st["step"] == [1]
        x, y, u, v, beta = st["states"][0]
        assert beta == pytest.approx(-200.0 * 2e-5)
        assert x == pytest.approx(-10.0 * 2e-5, rel=0.01)
        assert u > -10.0  # drag decelerates the plate
        assert st["forces"][0][0] > 0  # drag points to +x for a plate flying to -x
        assert call(s, {"type": "ping"})["type"] == "pong"
        assert call(s, {"type": "close"})["type"] == "bye"
        assert s.recv(1) == b""  # the server closed this connection


def test_malformed_messages_get_error_replies_and_the_connection_goes_on(server):
    with raw_connect(server) as s:
        s.sendall(struct.pack(">I", 9) + b"{garbage!")
        r = P.recv_message(s)
        assert r == {"type": "error", "code": "bad_json", "message": r["message"]}
        assert call(s, {"type": "step", "pitch_rates": [1.0]})["code"] == "not_ready"  # no hello yet
        assert call(s, {"type": "hello", "version": 999})["code"] == "version"
        assert call(s, {"type": "hello", "version": 2, "params": {"nx": 30}})["code"] == "bad_value"
        assert call(s, {"type": "hello", "version": 2, "params": {"warp_drive": 1}})["code"] == "bad_value"
        hello(s)
        r = call(s, {"type": "step", "pitch_rates": [1.0]})  # no reset yet: nothing steps
        assert r["status"] == ["not_reset"] and r["states"] == [None] and r["step"] == [0]
        assert call(s, {"type": "reset", "plates": [0], "states": [[0, 0, -10]]})["code"] == "bad_value"
        assert call(s, {"type": "reset", "plates": [0], "states": [STATE0], "params": [{"nx": 64}]})["code"] == "bad_value"
        assert call(s, {"type": "dance"})["code"] == "bad_message"
        assert call(s, {"type": "reset", "plates": [0], "states": [STATE0]})["type"] == "states"
        assert call(s, {"type": "step", "pitch_rates": ["fast"]})["code"] == "bad_value"
        assert call(s, {"type": "step", "pitch_rates": [True]})["code"] == "bad_value"
        assert call(s, {"type": "step", "pitch_rates": [10.0]})["status"] == ["ok"]


def test_a_hello_of_a_client_written_before_the_retired_solver_settings_is_served(server):
    """A client of an older aerorl sends kernel and jump_correction: at the values whose behaviour
    remains they are accepted (the same solver), at a retired value refused naming the commit that runs it."""
    from aerorl.cfd.solver import RETIRED_LAST_COMMIT

    with raw_connect(server) as s:
        r = call(s, {"type": "hello", "version": 2, "params": {**TINY, "kernel": "hat"}})
        assert r["code"] == "bad_value" and f"kernel='hat' runs at commit {RETIRED_LAST_COMMIT}" in r["message"], r
        r = call(s, {"type": "hello", "version": 2, "params": {**TINY, "jump_correction": "shear"}})
        assert r["code"] == "bad_value" and "jump_correction='shear'" in r["message"], r
        hello(s, {**TINY, "kernel": "roma3", "jump_correction": "none"})
        assert call(s, {"type": "reset", "plates": [0], "states": [STATE0]})["type"] == "states"


def test_oversized_frame_closes_only_that_connection(server):
    with raw_connect(server) as s:
        s.sendall(struct.pack(">I", P.MAX_MESSAGE_BYTES + 1))
        assert P.recv_message(s)["code"] == "too_large"
        assert s.recv(1) == b""
    with raw_connect(server) as s:  # the server is still serving
        hello(s)


def test_server_survives_a_client_vanishing_mid_episode(server):
    s = raw_connect(server)
    hello(s)
    call(s, {"type": "reset", "plates": [0], "states": [STATE0]})
    call(s, {"type": "step", "pitch_rates": [0.0]})
    P.send_message(s, {"type": "step", "pitch_rates": [0.0]})  # no wait for the reply
    s.close()
    s2 = raw_connect(server)
    s2.sendall(struct.pack(">I", 100) + b'{"type": "st')  # then a client dying in the middle of a frame
    s2.close()
    with raw_connect(server) as s:
        hello(s)
        assert call(s, {"type": "reset", "plates": [0], "states": [STATE0]})["states"] == [STATE0]
        assert call(s, {"type": "step", "pitch_rates": [0.0]})["step"] == [1]
    assert server.alive()


def test_two_clients_have_independent_states(server):
    a = CfdClientPhysics(TINY, host=server.host, port=server.port)
    b = CfdClientPhysics(TINY, host=server.host, port=server.port)
    try:
        a.reset(np.array([STATE0]))
        b.reset(np.array([STATE0]))
        for _ in range(3):
            sa = a.advance(np.array([500.0]))
        sb = b.advance(np.array([0.0]))
        assert sa[0, 4] == pytest.approx(3 * 500.0 * 2e-5) and sb[0, 4] == 0.0
    finally:
        a.close()
        b.close()


# ------------------------------------------------------------------------------ client errors
def test_client_physics_interface(cache):
    c = CfdClientPhysics(TINY, cache_dir=cache)
    try:
        assert c.control_dt == pytest.approx(2e-5)
        s0 = c.reset(np.array([STATE0]))
        assert s0.shape == (1, 5)
        s1 = c.advance(np.array([100.0]))
        assert s1.shape == (1, 5) and c.last_forces.shape == (1, 2)
        assert s1[0, 4] == pytest.approx(100.0 * 2e-5)
        proc = c.server.proc
    finally:
        c.close()
    assert proc.wait(timeout=10) is not None  # the server it started is stopped


def test_server_killed_mid_episode_gives_a_clear_error(cache):
    c = CfdClientPhysics(TINY, cache_dir=cache, step_timeout=20)
    try:
        c.reset(np.array([STATE0]))
        c.advance(np.array([0.0]))
        os.kill(c.server.proc.pid, signal.SIGKILL)
        c.server.proc.wait(timeout=10)
        t0 = time.monotonic()
        with pytest.raises(CfdServerError, match="exited with code|lost the CFD server"):
            c.advance(np.array([0.0]))
        assert time.monotonic() - t0 < 5
    finally:
        c.close()


class SilentServer:
    """Accepts connections and reads, but never answers (a hung solver)."""

    def __init__(self):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.port = self.sock.getsockname()[1]
        self.conns = []
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.conns.append(conn)

    def close(self):
        for c in self.conns:
            c.close()
        self.sock.close()


def test_hung_server_times_out():
    srv = SilentServer()
    try:
        t0 = time.monotonic()
        with pytest.raises(CfdTimeoutError, match="did not answer 'hello' within 1 s"):
            CfdClientPhysics(TINY, host="127.0.0.1", port=srv.port, connect_timeout=1.0)
        assert time.monotonic() - t0 < 5
    finally:
        srv.close()


def test_server_hanging_during_a_step_times_out(server):
    """A real server that accepts a step, then a silent one: the step timeout bounds the wait."""
    c = CfdClientPhysics(TINY, host=server.host, port=server.port, step_timeout=1.0)
    try:
        c.reset(np.array([STATE0]))
        c.advance(np.array([0.0]))
        os.kill(server.proc.pid, signal.SIGSTOP)  # freeze the server
        try:
            t0 = time.monotonic()
            with pytest.raises(CfdTimeoutError, match="'step' within 1 s"):
                c.advance(np.array([0.0]))
            assert time.monotonic() - t0 < 5
        finally:
            os.kill(server.proc.pid, signal.SIGCONT)
    finally:
        c.close()


def test_server_that_fails_to_start_is_reported():
    with pytest.raises(CfdServerError, match="exited with code 3"):
        ServerProcess(server_cmd=[sys.executable, "-c", "import sys; print('boom', file=sys.stderr); sys.exit(3)"])
    with pytest.raises(CfdTimeoutError, match="did not report its port"):
        ServerProcess(server_cmd=[sys.executable, "-c", "import time; time.sleep(30)"], start_timeout=1.0)


def test_nothing_listening_is_reported():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(CfdServerError, match="could not connect"):
        CfdClientPhysics(TINY, host="127.0.0.1", port=port, connect_timeout=2.0)


def test_misbehaving_server_reply_is_reported():
    """A server answering a valid frame of the wrong type."""
    lst = socket.socket()
    lst.bind(("127.0.0.1", 0))
    lst.listen(1)

    def run():
        conn, _ = lst.accept()
        P.recv_message(conn)
        P.send_message(conn, {"type": "state", "state": [1, 2]})
        time.sleep(1)
        conn.close()

    threading.Thread(target=run, daemon=True).start()
    try:
        with pytest.raises(CfdServerError, match="answered 'hello' with 'state'"):
            CfdClientPhysics(TINY, host="127.0.0.1", port=lst.getsockname()[1], connect_timeout=5.0)
    finally:
        lst.close()


def test_bad_client_options_are_refused():
    with pytest.raises(ConfigError, match="env.cfd.step_timeout"):
        CfdClientPhysics(TINY, host="127.0.0.1", port=1, step_timeout=0)
    with pytest.raises(ConfigError, match="env.cfd.port"):
        CfdClientPhysics(TINY, host="127.0.0.1", port=None)


# ------------------------------------------------------------------------------ the Gymnasium env
def test_cfd_env_passes_the_gymnasium_checker_and_stops_its_server(cache):
    from gymnasium.utils.env_checker import check_env

    from aerorl.envs.cfd import CfdGliderEnv

    env = CfdGliderEnv(cfd={"solver": TINY, "cache_dir": cache})
    try:
        check_env(env, skip_render_check=True)
        obs, info = env.reset(seed=0)
        assert obs.shape == (6,) and info["x"] == 0.0
        obs, r, term, trunc, info = env.step(np.array([-1.0], dtype=np.float32))
        assert info["beta"] == pytest.approx(-500.0 * 2e-5)
        assert info["force"].shape == (2,) and info["force"][0] > 0
        assert r == pytest.approx(100 * (1 - math.hypot(info["x"] + 0.02, info["y"] - 0.002) / math.hypot(0.02, 0.002)), rel=1e-6)
        proc = env.physics.server.proc
    finally:
        env.close()
    assert proc.wait(timeout=10) is not None


def test_cfd_env_rejects_inconsistent_config():
    from aerorl.envs.cfd import CfdGliderEnv

    with pytest.raises(ConfigError, match="env.cfd.solver.chord"):
        CfdGliderEnv(cfd={"solver": {**TINY, "chord": 0.02}})
    with pytest.raises(ConfigError, match="env.cfd"):
        CfdGliderEnv(cfd={"solver": TINY, "hots": "127.0.0.1"})
    with pytest.raises(ConfigError, match="cfd.nx"):
        CfdGliderEnv(cfd={"solver": {**TINY, "nx": 30}})


def test_make_cfd_physics_carries_all_plates_on_one_connection(cache):
    from aerorl.cfd.client import CfdBatchPhysics
    from aerorl.envs.cfd import make_cfd_physics

    solver = {**TINY, "gravity": 0.0, "precision": "float64"}
    phys = make_cfd_physics({"physics_model": "cfd", "task": {}, "cfd": {"solver": solver, "cache_dir": cache}}, 2)
    try:
        assert isinstance(phys, CfdBatchPhysics) and phys.batched and phys.n == 2
        assert phys.server_info["version"] == 2 and phys.server_info["plates"] == 2
        st = phys.reset(np.array([STATE0, STATE0]))
        assert st.shape == (2, 5)
        st = phys.advance(np.array([100.0, -100.0]))
        assert st[0, 4] == pytest.approx(-st[1, 4])
        assert st[0, 1] != 0 and st[0, 1] == pytest.approx(-st[1, 1], rel=1e-6)  # mirror-symmetric flights
        assert phys.last_forces.shape == (2, 2) and phys.last_forces[0, 1] == pytest.approx(-phys.last_forces[1, 1], rel=1e-6)
        proc = phys.server.proc
    finally:
        phys.close()
    assert proc.wait(timeout=10) is not None


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return not any(line.startswith("State:") and ("Z" in line or "X" in line) for line in f)
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="uses /proc")
def test_started_server_exits_when_its_parent_dies():
    import subprocess

    code = ("import subprocess, sys, time\n"
            "p = subprocess.Popen([sys.executable, '-m', 'aerorl.cfd.server', '--port', '0', '--exit-with-parent'],"
            " stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)\n"
            "print(p.pid, p.stdout.readline().decode().strip(), flush=True)\n"
            "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                              env={**os.environ, "PYTHONPATH": os.path.dirname(os.path.dirname(os.path.abspath(__file__)))})
    try:
        line = parent.stdout.readline().decode().split()
        pid = int(line[0])
        assert line[1:3] == ["AERORL_CFD_SERVER", "LISTENING"]
        assert _running(pid)
        parent.kill()
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10
        while _running(pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _running(pid)
    finally:
        if parent.poll() is None:
            parent.kill()
        parent.stdout.close()


@pytest.mark.parametrize("env_name,target", [("cfd", "fixed"), ("cfd_variable", "variable")])
def test_hydra_env_configs_build_cfd_physics(compose_cfg, cache, env_name, target):
    """env=cfd / env=cfd_variable compose, and the shared factory dispatches to the socket physics."""
    from aerorl.envs import make_physics, make_task

    over = [f"env.cfd.solver.{k}={v}" for k, v in TINY.items()] + [f"env.cfd.cache_dir={cache}"]
    cfg = compose_cfg(f"env={env_name}", *over)
    assert cfg.env.physics_model == "cfd" and cfg.env.task.target == target
    task = make_task(cfg.env)
    phys = make_physics(cfg.env, 1)
    try:
        st = phys.reset(task.initial_state(1))
        st = phys.advance(np.array([250.0]))
        assert st.shape == (1, 5) and st[0, 4] == pytest.approx(250.0 * 2e-5)
        assert phys.control_dt == pytest.approx(2e-5)
    finally:
        phys.close()


def test_sigterm_to_the_process_group_lets_a_cfd_run_checkpoint(cache, tmp_path, train_signalled_at_tick, running):
    """A kill of the trainer's whole process group (Ctrl-C, a scheduler) does not reach the solver
    server it started (a session of its own): the tick ends, the trainer dies of the signal, and the
    server exits with its parent. A CFD run is checkpointed only where no plate is mid-episode
    (aerorl.training.loop, the hold of 37df3b7): a signal inside the first episode writes none."""
    run, mine = tmp_path / "run", tmp_path / "cache"  # a cache of its own: its server is the only one using it
    shutil.copytree(cache, mine)
    over = ["env=cfd", *(f"env.cfd.solver.{k}={v}" for k, v in TINY.items()), f"env.cfd.cache_dir={mine}",
            "episodes=3", "warmup_episodes=1", "checkpoint_every=50", "progress=false", f"hydra.run.dir={run}"]
    p = train_signalled_at_tick(40, "os.killpg(0, signal.SIGTERM)", over)
    assert p.returncode == -15, p.stderr[-3000:]
    assert not (run / "checkpoint").exists() and not (run / "results.json").exists()
    deadline = time.monotonic() + 30
    while running(f"--cache-dir {mine}"):
        assert time.monotonic() < deadline, "the solver server outlived its trainer"
        time.sleep(0.5)


# ------------------------------------------------------------------------------ deadlines (a dripping server)
class DrippingServer:
    """Answers 'hello' (and, with ``at_step``, 'reset' too) properly, then drips its next reply one byte
    every ``every`` seconds: a frame header announcing 200 bytes, then the bytes one at a time."""

    def __init__(self, at_step: bool = False, every: float = 0.5):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.port = self.sock.getsockname()[1]
        self.at_step, self.every = at_step, every
        self.dripped = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        self.sock.settimeout(10)
        try:
            conn, _ = self.sock.accept()
        except OSError:
            return
        with conn:
            try:
                conn.settimeout(10)
                P.recv_message(conn)
                if self.at_step:
                    P.send_message(conn, {"type": "ready", "version": 2, "plates": 1, "control_dt": 2e-5, "params": {}})
                    P.recv_message(conn)
                    P.send_message(conn, {"type": "states", "status": ["ok"], "step": [0], "time": [0.0], "states": [STATE0],
                                          "forces": [[0.0, 0.0]], "substeps": [0]})
                    P.recv_message(conn)
                data = struct.pack(">I", 200) + b" " * 200
                for i in range(len(data)):  # bounded: 204 bytes at most
                    if self.stop.wait(self.every if i >= 4 else 0):
                        return
                    conn.sendall(data[i:i + 1])
                    self.dripped += 1
            except OSError:
                return

    def close(self):
        self.stop.set()
        self.sock.close()
        self.thread.join(timeout=5)


def test_a_dripping_server_is_abandoned_at_the_connect_deadline():
    srv = DrippingServer()
    try:
        t0 = time.monotonic()
        with pytest.raises(CfdTimeoutError) as e:
            CfdClientPhysics(TINY, host="127.0.0.1", port=srv.port, connect_timeout=2.0)
        waited = time.monotonic() - t0
        assert 1.9 < waited < 3.0, waited  # one deadline for the whole request, not 2 s per byte
        msg = str(e.value)
        assert "did not answer 'hello' within 2 s (env.cfd.connect_timeout)" in msg, msg
        assert "of 204 bytes of the reply had arrived" in msg, msg
        assert srv.dripped >= 5  # bytes did arrive: a per-recv timeout would have waited for ever
    finally:
        srv.close()


def test_a_server_dripping_a_step_reply_is_abandoned_at_the_step_deadline():
    srv = DrippingServer(at_step=True)
    try:
        c = CfdClientPhysics(TINY, host="127.0.0.1", port=srv.port, connect_timeout=5.0, step_timeout=1.5)
        c.reset(np.array([STATE0]))
        t0 = time.monotonic()
        with pytest.raises(CfdTimeoutError, match=r"did not answer 'step' within 1.5 s \(env.cfd.step_timeout\); \d+ of 204 bytes"):
            c.advance(np.array([0.0]))
        assert 1.4 < time.monotonic() - t0 < 2.5
        c.close()
    finally:
        srv.close()


# ------------------------------------------------------------------------------ bad inputs to the server
def raw_frame(payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + payload


def call_raw(sock, payload: bytes) -> dict:
    sock.sendall(raw_frame(payload))
    return P.recv_message(sock)


def test_deeply_nested_json_is_bad_json_and_the_connection_goes_on(server):
    with raw_connect(server) as s:
        for depth in (100_000, 5000):
            r = call_raw(s, b'{"type": "hello", "params": ' + b"[" * depth + b"]" * depth + b"}")
            assert r["type"] == "error" and r["code"] == "bad_json", r
            assert "nested too deeply" in r["message"]
        r = call_raw(s, b"{" * 100_000)  # unbalanced too
        assert r["code"] == "bad_json"
        hello(s)


HELLO_BAD = [
    (b'{"type": "hello", "version": 2, "params": {"nx": "big"}}', "cfd.nx"),
    (b'{"type": "hello", "version": 2, "params": {"nx": 1e999}}', "cfd.nx"),
    (b'{"type": "hello", "version": 2, "params": {"nx": 1' + b"0" * 400 + b'}}', "cfd.nx"),
    (b'{"type": "hello", "version": 2, "params": {"nx": 64.5}}', "cfd.nx"),
    (b'{"type": "hello", "version": 2, "params": {"levels": true}}', "cfd.levels"),
    (b'{"type": "hello", "version": 2, "params": {"reynolds": -1e999}}', "cfd.reynolds"),
    (b'{"type": "hello", "version": 2, "params": {"markers": 3}}', "cfd.markers"),
    (b'{"type": "hello", "version": 2, "params": [1, 2]}', "'params' must be an object"),
    (b'{"type": "hello", "version": true}', "field 'version' must be an integer"),
    (b'{"type": "hello", "version": 2.0}', "field 'version' must be an integer"),
    (b'{"type": "hello", "version": "2"}', "field 'version' must be an integer"),
    (b'{"type": "hello", "version": 2, "plates": 2.0}', "field 'plates'"),
    (b'{"type": "hello", "version": 2, "plates": true}', "field 'plates'"),
    (b'{"type": "hello", "version": 2, "plates": 0}', "field 'plates'"),
]


@pytest.mark.parametrize("payload,says", HELLO_BAD)
def test_wrong_types_in_hello_are_bad_value(server, payload, says):
    with raw_connect(server) as s:
        r = call_raw(s, payload)
        assert r["type"] == "error" and r["code"] == "bad_value", r
        assert says in r["message"], r["message"]
        assert call(s, {"type": "ping"})["type"] == "pong"  # the connection goes on


LIMIT_BAD = [({"nx": 8192}, "cfd.nx"), ({"ny": 4100}, "cfd.ny"), ({"levels": 13}, "cfd.levels"),
             ({"substeps": 1001}, "cfd.substeps"), ({"substeps": 1000000000}, "cfd.substeps"),
             ({"max_substeps": 10 ** 6}, "cfd.max_substeps"), ({"cells_per_chord": 2048}, "cfd.cells_per_chord"),
             ({"nx": 4096, "ny": 4096, "levels": 2}, "grid nodes"), ({"warmup_convective": 1e6}, "cfd.warmup_convective"),
             ({"nx": 1024, "ny": 1024, "levels": 8}, "limit of 134217728")]


@pytest.mark.parametrize("params,says", LIMIT_BAD)
def test_requests_beyond_the_limits_are_bad_value(server, params, says):
    with raw_connect(server) as s:
        t0 = time.monotonic()
        r = call(s, {"type": "hello", "version": 2, "params": {**TINY, **params}})
        assert r["type"] == "error" and r["code"] == "bad_value", r
        assert says in r["message"], r["message"]
        assert time.monotonic() - t0 < 5  # refused before anything is built


def test_too_many_plates_are_bad_value(server):
    with raw_connect(server) as s:
        r = call(s, {"type": "hello", "version": 2, "plates": 257, "params": TINY})
        assert r["code"] == "bad_value" and "[1, 256]" in r["message"]
        assert call(s, {"type": "hello", "version": 3})["code"] == "version"


@pytest.mark.parametrize("rate", [1e5, 1e8, 1e300])
def test_huge_pitch_rates_answer_diverged_then_a_reset_goes_on(server, rate):
    with raw_connect(server) as s:
        hello(s)
        call(s, {"type": "reset", "plates": [0], "states": [STATE0]})
        r = call(s, {"type": "step", "pitch_rates": [rate]})
        assert r["type"] == "states" and r["status"] == ["diverged"], r
        r = call(s, {"type": "step", "pitch_rates": [0.0]})  # not stepped until it is reset
        assert r["status"] == ["diverged"] and r["step"] == [0] and r["substeps"] == [0], r
        r = call(s, {"type": "reset", "plates": [0], "states": [STATE0]})
        assert r["status"] == ["ok"] and r["states"] == [STATE0]
        assert call(s, {"type": "step", "pitch_rates": [0.0]})["step"] == [1]


def test_an_initial_flow_that_diverges_answers_diverged_and_the_connection_goes_on(server):
    """Settings whose initial flow cannot keep the Courant limit (one step of 1e-4 s at c/24). In a
    version-2 reset of two plates, the one whose flow would be fine (at rest) is left as it was."""
    bad = {**TINY, "cells_per_chord": 24, "nx": 96, "ny": 64, "levels": 4, "warmup_convective": 3.0,
           "control_dt": 1e-4, "diffusion": "crank_nicolson", "max_substeps": 1, "precision": "float64"}
    with raw_connect(server) as s:
        hello(s, bad)
        r = call(s, {"type": "reset", "plates": [0], "states": [STATE0]})
        assert r["type"] == "error" and r["code"] == "diverged" and "initial flow diverged" in r["message"], r
        assert call(s, {"type": "ping"})["type"] == "pong"
    rest = [0.0, 0.0, 0.0, 0.0, 0.0]
    replies = []
    for failed_reset in (True, False):
        with raw_connect(server) as s:
            call(s, {"type": "hello", "version": 2, "plates": 2, "params": bad})
            call(s, {"type": "reset", "plates": [0], "states": [rest]})
            assert call(s, {"type": "step", "pitch_rates": [100.0, 0.0]})["step"] == [1, 0]
            if failed_reset:
                r = call(s, {"type": "reset", "plates": [0, 1], "states": [rest, STATE0]})
                assert r["type"] == "error" and r["code"] == "diverged", r
            replies.append(call(s, {"type": "step", "pitch_rates": [100.0, 0.0]}))
    assert replies[0]["status"] == ["ok", "not_reset"] and replies[0]["step"] == [2, 0]
    assert replies[0]["states"] == replies[1]["states"] and replies[0]["forces"] == replies[1]["forces"]  # plate 0 untouched


def test_pitch_rate_of_1e4_never_answers_internal(server):
    with raw_connect(server) as s:
        hello(s)
        call(s, {"type": "reset", "plates": [0], "states": [STATE0]})
        for _ in range(5):
            r = call(s, {"type": "step", "pitch_rates": [1e4]})
            assert r["type"] == "states" and r["status"][0] in ("ok", "diverged"), r
            if r["status"] != ["ok"]:
                break


V2_BAD = [({"type": "reset", "plates": [0, 0], "states": [STATE0, STATE0]}, "distinct"),
          ({"type": "reset", "plates": [3], "states": [STATE0]}, "field 'plates'"),
          ({"type": "reset", "plates": [True], "states": [STATE0]}, "field 'plates'"),
          ({"type": "reset", "plates": [], "states": []}, "field 'plates'"),
          ({"type": "reset", "plates": [0], "states": [STATE0, STATE0]}, "field 'states'"),
          ({"type": "reset", "plates": [0], "states": [[0, 0, -10]]}, "states[0]"),
          ({"type": "reset", "plates": [0], "states": [[0, 0, -1000, 0, 0]]}, "above 10 speed0"),
          ({"type": "reset", "plates": [0], "states": [STATE0], "params": [{"gravity": 0}]}, "params[0]"),
          ({"type": "reset", "plates": [0], "states": [STATE0], "params": [{"density_ratio": -1}]}, "cfd.density_ratio"),
          ({"type": "reset", "plates": [0], "states": [STATE0], "params": {"density_ratio": 2}}, "field 'params'"),
          ({"type": "step", "pitch_rates": [0.0, 0.0]}, "list of 3 finite numbers"),
          ({"type": "step", "pitch_rates": [0.0, "x", 0.0]}, "list of 3 finite numbers"),
          ({"type": "step", "pitch_rates": [0, 0, 0], "active": [1, 0, 1]}, "list of 3 booleans"),
          ({"type": "step", "pitch_rate": 0.0}, "pitch_rates")]


def test_version_2_bad_requests_are_bad_value_and_change_nothing(server):
    with raw_connect(server) as s:
        assert call(s, {"type": "hello", "version": 2, "plates": 3, "params": TINY})["plates"] == 3
        ok = call(s, {"type": "reset", "plates": [0, 1, 2], "states": [STATE0] * 3})
        assert ok["status"] == ["ok"] * 3
        for msg, says in V2_BAD:
            r = call(s, msg)
            assert r["type"] == "error" and r["code"] == "bad_value", (msg, r)
            assert says in r["message"], (msg, r["message"])
        r = call(s, {"type": "step", "pitch_rates": [0.0, 0.0, 0.0]})
        assert r["status"] == ["ok"] * 3 and r["step"] == [1, 1, 1]  # nothing was stepped or reset before


def test_step_before_reset_reports_not_reset_plates(server):
    with raw_connect(server) as s:
        call(s, {"type": "hello", "version": 2, "plates": 2, "params": TINY})
        call(s, {"type": "reset", "plates": [1], "states": [STATE0]})
        r = call(s, {"type": "step", "pitch_rates": [0.0, 0.0]})
        assert r["status"] == ["not_reset", "ok"] and r["states"][0] is None and r["step"] == [0, 1]


# ------------------------------------------------------------------------------ server resources
class _SlowBuild:
    def __init__(self, seconds):
        self.seconds, self.calls = seconds, []

    def __call__(self, p):
        self.calls.append(p.nx)
        time.sleep(self.seconds if p.nx == 128 else 0.0)
        return object()


def _params(**kw):
    from aerorl.cfd.solver import CfdParams

    return CfdParams(**{**TINY, **kw})


def test_building_one_grid_does_not_block_other_grids():
    from aerorl.cfd.server import OperatorCache

    build = _SlowBuild(2.0)
    cache = OperatorCache(build=build)
    slow = threading.Thread(target=cache.acquire, args=(_params(nx=128),))
    slow.start()
    time.sleep(0.2)
    t0 = time.monotonic()
    key, _ = cache.acquire(_params())  # another grid while the first is being built
    assert time.monotonic() - t0 < 0.5
    t0 = time.monotonic()
    cache.acquire(_params(nx=128))  # the same grid waits for that one build
    assert time.monotonic() - t0 > 1.0
    slow.join()
    assert build.calls == [128, 64]  # built once each


def test_operator_cache_keeps_sets_in_use_and_a_bounded_number_of_unused_ones():
    from aerorl.cfd.server import OperatorCache

    cache = OperatorCache(max_idle=2, build=lambda p: object())
    keys = [cache.acquire(_params(nx=64 + 8 * i))[0] for i in range(5)]
    assert len(cache.keys()) == 5  # all in use
    for k in keys[:4]:
        cache.release(k)
    assert cache.keys() == [keys[2], keys[3], keys[4]]  # the two most recently used unused ones, and the one in use
    cache.release(keys[4])
    assert cache.keys() == [keys[3], keys[4]]
    k2, ops = cache.acquire(_params(nx=64 + 8 * 3))
    assert k2 == keys[3] and cache.users(k2) == 1


def test_is_loopback():
    from aerorl.cfd.protocol import is_loopback

    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.10") and not is_loopback("example.org")


@pytest.fixture(scope="module")
def strict_server(cache):
    cmd = [sys.executable, "-m", "aerorl.cfd.server", "--max-connections", "2", "--idle-timeout", "1.5",
           "--frame-timeout", "1", "--token", "s3cret"]
    srv = ServerProcess(cache_dir=cache, start_timeout=60, server_cmd=cmd)
    yield srv
    srv.stop()


def _closed_within(sock, seconds) -> bool:
    sock.settimeout(seconds)
    try:
        return sock.recv(1) == b""
    except socket.timeout:
        return False


def test_token_is_required_when_set(strict_server):
    with _pinged_connection(strict_server) as s:
        r = call(s, {"type": "hello", "version": 2, "params": TINY})
        assert r["code"] == "auth" and _closed_within(s, 5)
    with raw_connect(strict_server) as s:
        assert call(s, {"type": "hello", "version": 2, "params": TINY, "token": "s3cre"})["code"] == "auth"
    with raw_connect(strict_server) as s:
        assert call(s, {"type": "hello", "version": 2, "params": TINY, "token": 12})["code"] == "auth"
    with raw_connect(strict_server) as s:
        assert call(s, {"type": "hello", "version": 2, "params": TINY, "token": "s3cret"})["type"] == "ready"
    with CfdClientPhysics(TINY, host=strict_server.host, port=strict_server.port, token="s3cret") as c:
        assert c.reset(np.array([STATE0])).shape == (1, 5)
    with pytest.raises(CfdServerError, match=r"\[auth\]"):
        CfdClientPhysics(TINY, host=strict_server.host, port=strict_server.port, token="wrong")


def test_connections_beyond_the_cap_are_refused_politely(strict_server):
    a, b = _pinged_connection(strict_server), _pinged_connection(strict_server)
    try:
        with raw_connect(strict_server) as c:
            r = P.recv_message(c)
            assert r["code"] == "busy" and "2 connections" in r["message"]
            assert _closed_within(c, 5)
    finally:
        a.close()
        b.close()
    _pinged_connection(strict_server).close()  # the slots come free


def _pinged_connection(server):
    """A connection that the server serves (retrying while earlier connections are being closed)."""
    deadline = time.monotonic() + 5
    while True:
        s = raw_connect(server)
        if call(s, {"type": "ping"})["type"] == "pong":
            return s
        s.close()
        assert time.monotonic() < deadline, "the server stayed busy"
        time.sleep(0.1)


def test_idle_and_dripping_connections_are_closed(strict_server):
    with _pinged_connection(strict_server) as s:
        t0 = time.monotonic()
        assert _closed_within(s, 6)  # silent: closed after the idle timeout
        assert 1.2 < time.monotonic() - t0 < 5
    with _pinged_connection(strict_server) as s:
        s.sendall(struct.pack(">I", 50) + b'{"type"')  # a frame that never completes
        t0 = time.monotonic()
        assert _closed_within(s, 6)
        assert 0.8 < time.monotonic() - t0 < 4


# ------------------------------------------------------------------------------ version 2 sessions
F64 = {**TINY, "precision": "float64"}


def test_version_1_is_refused_naming_the_last_commit_that_serves_it(server):
    """Protocol version 1 (one plate per connection) was retired: its hello is refused with error
    'version', naming the versions served and the last commit whose server answers version 1; the
    connection goes on, and a version-1 request in a version-2 session is bad_value."""
    with raw_connect(server) as s:
        r = call(s, {"type": "hello", "version": 1, "params": TINY})
        assert r == {"type": "error", "code": "version", "message": "protocol version 1 is not supported; this server speaks [2] "
                     "(version 1 was retired: commit 516c99b is the last that serves it)"}, r
        assert call(s, {"type": "ping"}) == {"type": "pong", "version": 2, "versions": [2]}
        assert call(s, {"type": "reset", "state": STATE0})["code"] == "not_ready"  # no session was opened
        assert hello(s)["version"] == 2
        r = call(s, {"type": "reset", "state": STATE0})
        assert r["code"] == "bad_value" and "field 'plates'" in r["message"], r
        r = call(s, {"type": "step", "pitch_rate": 0.0})
        assert r["code"] == "bad_value" and "pitch_rates" in r["message"], r
        assert call(s, {"type": "reset", "plates": [0], "states": [STATE0]})["status"] == ["ok"]


def test_the_commit_named_for_version_1_serves_it():
    """RETIRED_VERSIONS names a commit whose protocol module still answers version 1 (where the
    history is at hand: a git checkout holding that commit)."""
    import subprocess

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    commit = P.RETIRED_VERSIONS[1]
    try:
        old = subprocess.run(["git", "show", f"{commit}:aerorl/cfd/protocol.py"], cwd=root, capture_output=True, text=True,
                             timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        pytest.skip("git is not available")
    if old.returncode != 0:
        pytest.skip(f"commit {commit} is not in this checkout's history")
    assert "PROTOCOL_VERSIONS = (1, 2)" in old.stdout
    assert 1 not in P.PROTOCOL_VERSIONS and P.PROTOCOL_VERSIONS == (P.PROTOCOL_VERSION,)


def _alone(server, rates, state=STATE0, body=None):
    with CfdClientPhysics(F64, host=server.host, port=server.port) as c:
        c.reset(np.array([state]), body_params=None if body is None else [body])
        out = []
        for r in rates:
            out.append((c.advance(np.array([r]))[0].copy(), c.last_forces[0].copy()))
        return out


def test_plates_of_a_session_advance_exactly_as_alone(server):
    rng = np.random.default_rng(3)
    rates = rng.uniform(-500, 500, size=(8, 3))
    bodies = [None, {"density_ratio": 5.0}, {"thickness_ratio": 0.05}]
    states = [STATE0, [0.0, 0.0, -9.0, 0.5, 0.1], STATE0]
    with CfdBatchPhysics(3, F64, host=server.host, port=server.port) as b:
        b.reset(np.array(states), body_params=bodies)
        got = [(b.advance(r).copy(), b.last_forces.copy()) for r in rates]
    for i in range(3):
        alone = _alone(server, rates[:, i], states[i], bodies[i])
        for k in range(len(rates)):
            np.testing.assert_allclose(got[k][0][i], alone[k][0], rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(got[k][1][i], alone[k][1], rtol=1e-10, atol=1e-15)
    assert not np.allclose(got[-1][0][0], got[-1][0][2])  # the plates did differ


def test_a_diverging_plate_answers_diverged_and_the_others_go_on(server):
    from aerorl.cfd.client import CfdDivergedError

    rates = np.array([[200.0, 1e7, -300.0], [100.0, 0.0, 50.0], [-100.0, 0.0, 0.0]])
    with CfdBatchPhysics(3, F64, host=server.host, port=server.port) as b:
        b.reset(np.array([STATE0] * 3))
        before = b.state[1].copy()
        with pytest.raises(CfdDivergedError, match=r"plate\(s\) \[1\] diverged") as e:
            b.advance(rates[0])
        assert e.value.plates == [1] and b.status == ["ok", "diverged", "ok"]
        np.testing.assert_array_equal(b.state[1], before)  # its last finite state
        mask = np.array([True, False, True])
        s1 = b.advance(rates[1], mask)
        assert b.status == ["ok", "diverged", "ok"]
        np.testing.assert_array_equal(s1[1], before)
        s2 = b.advance(rates[2], mask)
    alone0 = _alone(server, rates[:, 0])
    alone2 = _alone(server, rates[:, 2])
    np.testing.assert_allclose(s2[0], alone0[2][0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(s2[2], alone2[2][0], rtol=1e-12, atol=1e-15)


def test_plates_reset_mid_batch(server):
    rates = np.array([[300.0, -300.0]] * 6)
    with CfdBatchPhysics(2, F64, host=server.host, port=server.port) as b:
        b.reset(np.array([STATE0, STATE0]))
        for k in range(3):
            b.advance(rates[k])
        st = b.reset(np.array([STATE0]), [1])  # plate 1 starts over while plate 0 flies on
        assert st[1].tolist() == STATE0 and b.status == ["idle", "ok"]
        for k in range(3, 6):
            st = b.advance(rates[k])
    alone0 = _alone(server, rates[:, 0])
    alone1 = _alone(server, rates[3:, 1])
    np.testing.assert_allclose(st[0], alone0[5][0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(st[1], alone1[2][0], rtol=1e-12, atol=1e-15)


def test_clients_are_context_managers_and_collection_does_no_network_io(server, cache, monkeypatch):
    from aerorl.envs.cfd import CfdGliderEnv

    with CfdGliderEnv(cfd={"solver": TINY, "cache_dir": cache}) as env:
        env.reset(seed=0)
        proc = env.physics.server.proc
    assert proc.wait(timeout=10) is not None  # closed at the end of the block
    c = CfdClientPhysics(TINY, host=server.host, port=server.port)
    sent = []
    monkeypatch.setattr(P, "send_message", lambda *a, **k: sent.append(a))  # any message sent from __del__ lands here
    monkeypatch.setattr(P, "recv_message", lambda *a, **k: sent.append(a))
    sock = c.sock
    c.__del__()
    assert sent == [] and sock.fileno() == -1


def test_distinct_plate_masses_per_grid_are_bounded(server):
    from aerorl.cfd.server import SERVER_LIMITS

    limit = SERVER_LIMITS["masses"]
    with raw_connect(server) as s:
        call(s, {"type": "hello", "version": 2, "plates": 1, "params": {**TINY, "reynolds": 299.0}})  # a grid of its own
        for k in range(limit):
            r = call(s, {"type": "reset", "plates": [0], "states": [STATE0], "params": [{"density_ratio": 10.0 + k}]})
            assert r["type"] == "states", (k, r)
        r = call(s, {"type": "reset", "plates": [0], "states": [STATE0], "params": [{"density_ratio": 1000.0}]})
        assert r["code"] == "bad_value" and f"the limit is {limit}" in r["message"]
        assert call(s, {"type": "reset", "plates": [0], "states": [STATE0], "params": [{"density_ratio": 10.0}]})["type"] == "states"


def test_a_reset_whose_client_has_gone_stops(server):
    """The initial flow of a long warm-up is abandoned when its client disconnects."""
    with raw_connect(server) as s:
        hello(s, {**TINY, "warmup_convective": 200.0})  # 10000 time steps: many seconds
        P.send_message(s, {"type": "reset", "plates": [0], "states": [[0.0, 0.0, -10.0, 0.0, 0.0123]]})
        time.sleep(0.3)
    deadline = time.monotonic() + 20
    while "closed its connection during a reset" not in server.stderr_tail(20000):
        assert time.monotonic() < deadline, server.stderr_tail(2000)
        time.sleep(0.2)
    with raw_connect(server) as s:
        hello(s)


def test_peer_check_during_a_long_reset_never_waits_and_sees_a_live_peer():
    """While a reset computes an initial flow, the server checks between progress steps whether the
    client is still there. The socket keeps the timeout of its last read (the frame deadline): the
    check must neither wait for it nor take its expiry for a closed peer."""
    import socket
    import time

    from aerorl.cfd.server import _peer_gone

    a, b = socket.socketpair()
    try:
        a.settimeout(0.5)  # as left by the last frame read
        t0 = time.monotonic()
        assert not _peer_gone(a)
        assert time.monotonic() - t0 < 0.1
        b.sendall(b"x")  # a pending request is not a closed peer, and stays unread
        assert not _peer_gone(a) and a.recv(1) == b"x"
        b.close()
        assert _peer_gone(a)
    finally:
        a.close()


# ------------------------------------------------------------------------------ work per frame and per session (issue 37)
def test_a_step_whose_client_has_gone_stops(server):
    """A step of many plates and time steps (half a minute of CPU) stops within a second or two of
    its client leaving, and the server serves the next client at once."""
    with raw_connect(server) as s:
        n = 8
        r = call(s, {"type": "hello", "version": 2, "plates": n,
                     "params": {**TINY, "substeps": 1000, "max_substeps": 1000, "warmup_convective": 0.0}})
        assert r["type"] == "ready", r
        assert call(s, {"type": "reset", "plates": list(range(n)), "states": [STATE0] * n})["type"] == "states"
        P.send_message(s, {"type": "step", "pitch_rates": [100.0] * n})
        time.sleep(0.5)
    t0 = time.monotonic()
    while "closed its connection during a step" not in server.stderr_tail(20000):
        assert time.monotonic() - t0 < 5, server.stderr_tail(2000)
        time.sleep(0.1)
    with raw_connect(server) as s:
        hello(s)
        assert time.monotonic() - t0 < 10


def test_plate_masses_are_bounded_per_session_not_per_grid(server):
    from aerorl.cfd.server import SERVER_LIMITS

    limit = SERVER_LIMITS["masses"]
    grid = {**TINY, "reynolds": 298.0}  # a grid of its own
    with raw_connect(server) as a, raw_connect(server) as b:
        for s in (a, b):
            assert call(s, {"type": "hello", "version": 2, "plates": 1, "params": grid})["type"] == "ready"
        for k in range(limit):
            r = call(a, {"type": "reset", "plates": [0], "states": [STATE0], "params": [{"density_ratio": 10.0 + k}]})
            assert r["type"] == "states", (k, r)
        r = call(a, {"type": "reset", "plates": [0], "states": [STATE0], "params": [{"density_ratio": 1000.0}]})
        assert r["code"] == "bad_value" and "per session" in r["message"]
        for k in range(3):  # another client on the grid is not locked out of masses of its own
            r = call(b, {"type": "reset", "plates": [0], "states": [STATE0], "params": [{"density_ratio": 500.0 + k}]})
            assert r["type"] == "states", r
        assert call(b, {"type": "step", "pitch_rates": [10.0]})["type"] == "states"


def test_a_reset_asks_for_a_bounded_number_of_initial_flows(server):
    from aerorl.cfd.server import SERVER_LIMITS

    n = 40
    with raw_connect(server) as s:
        assert call(s, {"type": "hello", "version": 2, "plates": n, "params": TINY})["type"] == "ready"
        states = [[0.0, 0.0, -10.0, 0.0, 0.01 * k] for k in range(n)]  # 40 angles: 40 initial flows
        t0 = time.monotonic()
        r = call(s, {"type": "reset", "plates": list(range(n)), "states": states})
        assert r["code"] == "bad_value" and f"the limit is {SERVER_LIMITS['initial_flows']} per reset" in r["message"]
        assert time.monotonic() - t0 < 2  # refused before any flow is computed
        ok = call(s, {"type": "reset", "plates": list(range(n)), "states": [STATE0] * n})
        assert ok["type"] == "states"  # one motion for all the plates: one flow


class _Listening:
    def __init__(self, port):
        self.host, self.port = "127.0.0.1", port


@pytest.fixture(scope="module")
def guarded_server(cache):
    """A server on every address (0.0.0.0), with a hello deadline of 1 s, an idle one of 2.5 s, 3
    connections and 1 per address other than loopback."""
    import subprocess

    cmd = [sys.executable, "-m", "aerorl.cfd.server", "--max-connections", "3", "--hello-timeout", "1", "--idle-timeout",
           "2.5", "--max-per-address", "1", "--host", "0.0.0.0", "--port", "0", "--cache-dir", cache, "--exit-with-parent"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        words = proc.stdout.readline().split()
        assert words[:2] == ["AERORL_CFD_SERVER", "LISTENING"], words
        yield _Listening(int(words[3]))
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_silent_and_pinging_connections_do_not_hold_slots(guarded_server):
    srv = guarded_server
    silent = [raw_connect(srv) for _ in range(3)]  # every slot, none says hello
    pinger = None
    try:
        t0 = time.monotonic()
        assert all(_closed_within(s, 5) for s in silent)
        assert time.monotonic() - t0 < 3  # closed at the hello deadline, not the idle one
        pinger = raw_connect(srv)
        hello(pinger)
        for _ in range(10):  # a ping every 0.4 s is not a request that keeps the connection
            try:
                call(pinger, {"type": "ping"})
            except (P.ConnectionClosed, OSError):
                break
            time.sleep(0.4)
        assert _closed_within(pinger, 3) and time.monotonic() - t0 < 8
        with raw_connect(srv) as s:  # the real client is served
            hello(s)
    finally:
        for s in [*silent, *([pinger] if pinger else [])]:
            s.close()


def _own_address():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.connect(("10.255.255.255", 9))  # no packet is sent: the address the route would use
        return s.getsockname()[0]
    except OSError:
        return None
    finally:
        s.close()


def test_one_remote_address_gets_a_share_of_the_connections(guarded_server):
    from aerorl.cfd.protocol import is_loopback

    me = _own_address()
    if me is None or is_loopback(me):
        pytest.skip("no address other than loopback on this machine")
    with socket.create_connection((me, guarded_server.port), timeout=10) as a:
        hello(a)
        with socket.create_connection((me, guarded_server.port), timeout=10) as b:
            r = P.recv_message(b)
            assert r["code"] == "busy" and f"from one address ({me})" in r["message"]
        with raw_connect(guarded_server) as c:  # loopback is not that address
            hello(c)


def server_thread_environment(args: list, env: dict) -> dict:
    """The BLAS thread variables of a server started as a program with ``args`` under ``env``, read
    from /proc once it listens (after any start again with them set)."""
    import subprocess

    from aerorl.cfd.server import THREAD_VARS

    proc = subprocess.Popen([sys.executable, "-m", "aerorl.cfd.server", "--host", "127.0.0.1", "--port", "0", "--once", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env)
    try:
        line = proc.stdout.readline().decode()
        assert line.startswith("AERORL_CFD_SERVER LISTENING"), line
        entries = (Path(f"/proc/{proc.pid}/environ").read_bytes().split(b"\0"))
        found = dict(e.decode().split("=", 1) for e in entries if e)
        return {var: found.get(var) for var in THREAD_VARS}
    finally:
        proc.kill()
        proc.wait(10)


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="reads a process's environment from /proc")
def test_the_server_gives_blas_the_thread_count_it_is_asked_for():
    from aerorl.cfd.server import THREAD_VARS

    bare = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    # numpy is loaded before the arguments are read: the variables must be there when it loads
    assert set(server_thread_environment([], bare).values()) == {"1"}  # the default
    assert set(server_thread_environment([], {**bare, "OMP_NUM_THREADS": "2"}).values()) == {"2"}  # the environment's
    assert set(server_thread_environment(["--threads", "1"], {**bare, **dict.fromkeys(THREAD_VARS, "2")}).values()) == {"1"}

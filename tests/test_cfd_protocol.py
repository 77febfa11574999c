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

import numpy as np
import pytest

from aerorl.cfd import protocol as P
from aerorl.cfd.client import CfdClientPhysics, CfdServerError, CfdTimeoutError, ServerProcess
from aerorl.errors import ConfigError

TINY = {"cells_per_chord": 16, "nx": 64, "ny": 32, "levels": 2, "substeps": 1, "warmup_convective": 0.5}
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
    r = call(sock, {"type": "hello", "version": 1, "params": params})
    assert r["type"] == "ready", r
    return r


# ------------------------------------------------------------------------------ framing
def test_frame_is_big_endian_length_and_utf8_json():
    data = P.encode({"type": "step", "pitch_rate": -1.5, "note": "é"})
    n = struct.unpack(">I", data[:4])[0]
    assert n == len(data) - 4
    assert json.loads(data[4:].decode("utf-8")) == {"type": "step", "pitch_rate": -1.5, "note": "é"}
    assert P.decode(data[4:])["pitch_rate"] == -1.5


@pytest.mark.parametrize("payload,code", [(b"{not json", "bad_json"), (b"\xff\xfe", "bad_json"), (b"[1, 2]", "bad_message"),
                                          (b'{"pitch_rate": 1}', "bad_message"), (b'{"type": "step", "x": NaN}', "bad_json")])
def test_invalid_payloads_are_rejected_with_a_code(payload, code):
    with pytest.raises(P.ProtocolError) as e:
        P.decode(payload)
    assert e.value.code == code


def test_nan_cannot_be_sent():
    with pytest.raises(ValueError):
        P.encode({"type": "step", "pitch_rate": float("nan")})


# ------------------------------------------------------------------------------ server behaviour
def test_handshake_reset_step_close_round_trip(server):
    with raw_connect(server) as s:
        r = hello(s)
        assert r["version"] == 1 and r["control_dt"] == pytest.approx(2e-5)
        assert r["params"]["cells_per_chord"] == 16 and r["params"]["reynolds"] == 300.0
        st = call(s, {"type": "reset", "state": STATE0, "target": [-0.02, 0.002]})
        assert st["type"] == "state" and st["step"] == 0 and st["state"] == STATE0
        assert st["force"][0] > 0 and abs(st["force"][1]) < 1e-4 * st["force"][0]  # drag of the initial flow (float32 fields)
        st = call(s, {"type": "step", "pitch_rate": -200.0})
        assert st["type"] == "state" and st["step"] == 1
        x, y, u, v, beta = st["state"]
        assert beta == pytest.approx(-200.0 * 2e-5)
        assert x == pytest.approx(-10.0 * 2e-5, rel=0.01)
        assert u > -10.0  # drag decelerates the plate
        assert st["force"][0] > 0  # drag points to +x for a plate flying to -x
        assert call(s, {"type": "ping"})["type"] == "pong"
        assert call(s, {"type": "close"})["type"] == "bye"
        assert s.recv(1) == b""  # the server closed this connection


def test_malformed_messages_get_error_replies_and_the_connection_goes_on(server):
    with raw_connect(server) as s:
        s.sendall(struct.pack(">I", 9) + b"{garbage!")
        r = P.recv_message(s)
        assert r == {"type": "error", "code": "bad_json", "message": r["message"]}
        assert call(s, {"type": "step", "pitch_rate": 1.0})["code"] == "not_ready"  # no hello yet
        assert call(s, {"type": "hello", "version": 999})["code"] == "version"
        assert call(s, {"type": "hello", "version": 1, "params": {"nx": 30}})["code"] == "bad_value"
        assert call(s, {"type": "hello", "version": 1, "params": {"warp_drive": 1}})["code"] == "bad_value"
        hello(s)
        assert call(s, {"type": "step", "pitch_rate": 1.0})["code"] == "not_ready"  # no reset yet
        assert call(s, {"type": "reset", "state": [0, 0, -10]})["code"] == "bad_value"
        assert call(s, {"type": "reset", "state": STATE0, "params": {"nx": 64}})["code"] == "bad_value"
        assert call(s, {"type": "dance"})["code"] == "bad_message"
        assert call(s, {"type": "reset", "state": STATE0})["type"] == "state"
        assert call(s, {"type": "step", "pitch_rate": "fast"})["code"] == "bad_value"
        assert call(s, {"type": "step", "pitch_rate": True})["code"] == "bad_value"
        assert call(s, {"type": "step", "pitch_rate": 10.0})["type"] == "state"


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
    call(s, {"type": "reset", "state": STATE0})
    call(s, {"type": "step", "pitch_rate": 0.0})
    P.send_message(s, {"type": "step", "pitch_rate": 0.0})  # no wait for the reply
    s.close()
    s2 = raw_connect(server)
    s2.sendall(struct.pack(">I", 100) + b'{"type": "st')  # then a client dying in the middle of a frame
    s2.close()
    with raw_connect(server) as s:
        hello(s)
        assert call(s, {"type": "reset", "state": STATE0})["state"] == STATE0
        assert call(s, {"type": "step", "pitch_rate": 0.0})["step"] == 1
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
    server it started (a session of its own): the tick ends, the checkpoint is written, the trainer
    dies of the signal, and the server exits with its parent."""
    run, mine = tmp_path / "run", tmp_path / "cache"  # a cache of its own: its server is the only one using it
    shutil.copytree(cache, mine)
    over = ["env=cfd", *(f"env.cfd.solver.{k}={v}" for k, v in TINY.items()), f"env.cfd.cache_dir={mine}",
            "episodes=3", "warmup_episodes=1", "checkpoint_every=50", "progress=false", f"hydra.run.dir={run}"]
    p = train_signalled_at_tick(40, "os.killpg(0, signal.SIGTERM)", over)
    assert p.returncode == -15, p.stderr[-3000:]
    meta = json.loads((run / "checkpoint" / "trainer.json").read_text())
    assert len(meta["history"]) == 1 and not (run / "results.json").exists()
    deadline = time.monotonic() + 30
    while running(f"--cache-dir {mine}"):
        assert time.monotonic() < deadline, "the solver server outlived its trainer"
        time.sleep(0.5)

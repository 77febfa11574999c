"""Files a user may receive from someone else are refused when they carry code, and never run it."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from aerorl import run_format as rf
from aerorl.agents import SAC
from aerorl.errors import FileFormatError
from aerorl.tensorfile import load_tensors

ROOT = Path(__file__).resolve().parent.parent


class Payload:
    """Unpickling this object calls ``os.system`` with a command that creates ``marker``."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def crafted(path, marker, **extra):
    torch.save({"actor": {"w": torch.zeros(2)}, "payload": Payload(marker), **extra}, path)
    return path


def test_a_crafted_tensor_file_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "ran"
    with pytest.raises(FileFormatError, match="not a valid tensor file") as err:
        load_tensors(crafted(tmp_path / "policy.pt", marker))
    assert str(tmp_path / "policy.pt") in str(err.value)
    assert not marker.exists()


@pytest.mark.parametrize("content, problem", [(b"", "not a valid tensor file"), (b"\x00" * 64, "not a valid tensor file"),
                                              (b"PK\x03\x04 truncated", "not a valid tensor file")])
def test_a_corrupted_tensor_file_is_refused_naming_it(tmp_path, content, problem):
    (tmp_path / "x.pt").write_bytes(content)
    with pytest.raises(FileFormatError, match=problem):
        load_tensors(tmp_path / "x.pt")
    with pytest.raises(FileFormatError, match="no such file"):
        load_tensors(tmp_path / "absent.pt")


def test_a_tensor_file_of_the_wrong_kind_is_refused(tmp_path):
    torch.save([torch.zeros(1)], tmp_path / "list.pt")
    with pytest.raises(FileFormatError, match="holds a list"):
        load_tensors(tmp_path / "list.pt")


def test_agent_load_refuses_a_crafted_file(tmp_path):
    agent = SAC(3, 1, hidden_sizes=[8], seed=0)
    agent.save(tmp_path / "agent.pt")
    agent.load(tmp_path / "agent.pt")  # its own file loads
    marker = tmp_path / "ran"
    state = agent.state_dict()
    state["meta"]["note"] = Payload(marker)
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(FileFormatError):
        agent.load(tmp_path / "bad.pt")
    assert not marker.exists()


def test_evaluate_and_resume_refuse_crafted_files_and_run_nothing(tmp_path):
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.run([sys.executable, "-m", "aerorl.train", "episodes=2", "warmup_episodes=1", "progress=false",
                        "checkpoint_every=1", f"hydra.run.dir={run}"], cwd=ROOT, capture_output=True, text=True,
                       env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    marker = tmp_path / "ran"
    good = (run / "policy.pt").read_bytes()
    policy = torch.load(run / "policy.pt", weights_only=True)
    crafted(run / "policy.pt", marker, **{k: v for k, v in policy.items() if k != "actor"})
    q = subprocess.run([sys.executable, "-m", "aerorl.evaluate", str(run)], cwd=ROOT, capture_output=True, text=True,
                       env=env, timeout=600)
    assert q.returncode == 2 and "policy.pt" in q.stderr and "Traceback" not in q.stderr, q.stderr
    assert not marker.exists()
    (run / "policy.pt").write_bytes(good)
    # a checkpoint whose agent.pt carries a payload: the resume refuses it
    (run / "results.json").unlink()
    ck = torch.load(run / "checkpoint" / "agent.pt", weights_only=True)
    ck["payload"] = Payload(marker)
    torch.save(ck, run / "checkpoint" / "agent.pt")
    # a consistent manifest, as a sender would write it: only weights_only stands in the way
    names = json.loads((run / "checkpoint" / rf.MANIFEST).read_text())["files"]
    rf.write_manifest(run / "checkpoint", list(names))
    r = subprocess.run([sys.executable, "-m", "aerorl.train", "episodes=2", "warmup_episodes=1", "progress=false",
                        "checkpoint_every=1", f"hydra.run.dir={run}"], cwd=ROOT, capture_output=True, text=True,
                       env=env, timeout=600)
    assert r.returncode == 2 and "agent.pt" in r.stderr and "not a valid tensor file" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert not marker.exists()


def test_evaluate_refuses_a_policy_that_does_not_fit_the_run(tmp_path):
    """A policy.pt of other sizes or with NaN is refused naming the file (exit 2), not a traceback."""
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.run([sys.executable, "-m", "aerorl.train", "episodes=2", "warmup_episodes=1", "progress=false",
                        f"hydra.run.dir={run}"], cwd=ROOT, capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    policy = torch.load(run / "policy.pt", weights_only=True)
    for spoil, message in (("shape", "does not match the run's configuration"), ("nan", "NaN or infinite")):
        bad = {**policy, "actor": {k: v.clone() for k, v in policy["actor"].items()}}
        first = next(iter(bad["actor"]))
        if spoil == "shape":
            bad["actor"][first] = bad["actor"][first][:-1]
        else:
            bad["actor"][first][0] = float("nan")
        torch.save(bad, run / "policy.pt")
        q = subprocess.run([sys.executable, "-m", "aerorl.evaluate", str(run)], cwd=ROOT, capture_output=True, text=True,
                           env=env, timeout=600)
        assert q.returncode == 2 and message in q.stderr and "policy.pt" in q.stderr, q.stderr[-2000:]
        assert "Traceback" not in q.stderr


# ------------------------------------------------------------------ a run folder and the CFD token
class Listener:
    """A loopback socket that accepts connections and records every byte it is sent."""

    def __init__(self):
        import socket
        import threading

        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.received, self.connections = b"", 0
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.connections += 1
            conn.settimeout(2.0)
            try:
                while chunk := conn.recv(65536):
                    self.received += chunk
            except OSError:
                pass
            conn.close()

    def close(self):
        self.sock.close()


TOKEN = "s3cret-token-of-the-user"
TINY_CFD = {"cells_per_chord": 16, "nx": 64, "ny": 32, "levels": 2, "substeps": 1, "warmup_convective": 0.5,
            "center_x": 0.75, "diffusion": "explicit", "max_substeps": 24}


def received_cfd_run(tmp_path, compose_cfg, port: int) -> Path:
    """A finished CFD run folder (tiny grid, 3 control steps) whose config.yaml points its solver at
    127.0.0.1:``port``: what someone else could send."""
    from omegaconf import OmegaConf

    from aerorl.envs import make_task
    from aerorl.training import agent_kwargs

    over = ["env=cfd", "env.task.max_steps=3", *[f"env.cfd.solver.{k}={v}" for k, v in TINY_CFD.items()],
            "env.cfd.host=127.0.0.1", f"env.cfd.port={port}", f"env.cfd.cache_dir={tmp_path / 'theirs'}"]
    cfg = compose_cfg(*over)
    run = tmp_path / "received"
    run.mkdir()
    OmegaConf.save(cfg, run / rf.CONFIG)
    task = make_task(cfg.env)
    agent = SAC(task.obs_dim, task.act_dim, seed=0, **agent_kwargs(cfg))
    torch.save({"actor": agent.actor_state(0), "algo": "sac", "policy": "final", "episode": 0}, run / rf.POLICY)
    return run


def test_a_received_run_folder_does_not_send_the_token_to_its_server(tmp_path, compose_cfg, monkeypatch, capsys):
    """evaluate RUN starts a local server (or the one of --cfd-host): the address in RUN/config.yaml
    gets no connection, so no token, and the user is told; the cache directory is the user's too."""
    from aerorl.evaluate import main

    fake = Listener()
    try:
        run = received_cfd_run(tmp_path, compose_cfg, fake.port)
        monkeypatch.setenv("AERORL_CFD_TOKEN", TOKEN)
        monkeypatch.setenv("AERORL_CFD_CACHE", str(tmp_path / "mine"))
        code = main([str(run)])
        assert code in (0, 1)  # evaluated (won or lost), on a local server
        assert fake.connections == 0 and TOKEN.encode() not in fake.received
        err = capsys.readouterr().err
        assert f"127.0.0.1:{fake.port}" in err and "not used" in err
        assert not (tmp_path / "theirs").exists() and (tmp_path / "mine").is_dir()
    finally:
        fake.close()


def test_the_cfd_server_of_an_evaluation_is_the_command_lines(tmp_path, compose_cfg, monkeypatch):
    """--cfd-host/--cfd-port are where the token goes (here a listener that is not a server: the
    evaluation fails with a message, after sending its hello there)."""
    from aerorl.evaluate import main

    fake, theirs = Listener(), Listener()
    try:
        run = received_cfd_run(tmp_path, compose_cfg, theirs.port)
        monkeypatch.setenv("AERORL_CFD_TOKEN", TOKEN)
        monkeypatch.setenv("AERORL_CFD_CACHE", str(tmp_path / "mine"))
        fake.sock.settimeout(None)
        code = main([str(run), "--cfd-host", "127.0.0.1", "--cfd-port", str(fake.port)])
        assert code == 2  # no answer: a CfdServerError, reported
        assert theirs.connections == 0 and fake.connections == 1 and TOKEN.encode() in fake.received
        with pytest.raises(SystemExit):
            main([str(run), "--cfd-host", "127.0.0.1"])  # a host without its port
    finally:
        fake.close()
        theirs.close()


def test_a_resumed_run_takes_its_cfd_server_from_the_command(tmp_path, compose_cfg):
    """resume=RUN keeps the run's numbers (its solver) but not its server address: null (a local
    server) unless this command names one; a checkpoint written with the old address still matches."""
    from aerorl.train import resumed_config
    from aerorl.training.settings import free_on_resume, run_config, without_user_keys

    fake = Listener()
    try:
        run = received_cfd_run(tmp_path, compose_cfg, fake.port)
        cfg = resumed_config(compose_cfg(), str(run), [f"resume={run}"])
        assert cfg.env.cfd.host is None and cfg.env.cfd.port is None and cfg.env.cfd.cache_dir is None
        assert cfg.env.cfd.solver.cells_per_chord == 16  # the run's own solver
        mine = resumed_config(compose_cfg("+env.cfd.host=localhost", "+env.cfd.port=5555"), str(run),
                              [f"resume={run}", "+env.cfd.host=localhost", "+env.cfd.port=5555"])
        assert (mine.env.cfd.host, mine.env.cfd.port) == ("localhost", 5555)
        from omegaconf import OmegaConf

        saved = OmegaConf.to_container(OmegaConf.load(run / rf.CONFIG), resolve=True)
        old = {k: v for k, v in saved.items() if k not in (*free_on_resume(saved), "record_training")}  # as checkpoints hold it
        assert old["env"]["cfd"]["port"] == fake.port and without_user_keys(old) == run_config(cfg)
        assert fake.connections == 0
    finally:
        fake.close()


def test_a_client_warns_before_it_speaks_to_a_server_off_loopback(capsys, monkeypatch):
    """0.0.0.0 is not a loopback address (on Linux it reaches this machine): the warning names the
    address and the token before anything is sent; the server's absence is then a CfdServerError."""
    from aerorl.cfd.client import CfdBatchPhysics, CfdServerError

    monkeypatch.setenv("AERORL_CFD_TOKEN", TOKEN)
    fake = Listener()
    try:
        with pytest.raises(CfdServerError):
            CfdBatchPhysics(1, TINY_CFD, host="0.0.0.0", port=fake.port, connect_timeout=1.0)
    finally:
        fake.close()
    err = capsys.readouterr().err
    assert f"WARNING: connecting to the CFD server at 0.0.0.0:{fake.port}, not on loopback" in err and "AERORL_CFD_TOKEN" in err


def test_a_received_config_with_an_interpolation_is_refused_before_it_reads_the_environment(tmp_path, monkeypatch):
    """A run folder whose config.yaml holds ${oc.env:AERORL_CFD_TOKEN} could make the token appear in
    a message, TensorBoard or a file: resume, evaluate and init_from read it through read_config,
    which refuses any interpolation (a run saves its configuration resolved), naming the key."""
    from aerorl.run_format import read_config

    monkeypatch.setenv("AERORL_CFD_TOKEN", TOKEN)
    f = tmp_path / "config.yaml"
    f.write_text("seed: 0\nenv:\n  cfd:\n    solver:\n      markers: ${oc.env:AERORL_CFD_TOKEN}\n")
    with pytest.raises(FileFormatError, match=r"interpolation at env\.cfd\.solver\.markers") as err:
        read_config(f)
    assert TOKEN not in str(err.value)
    f.write_text("tags: [a, '${oc.env:HOME}']\n")
    with pytest.raises(FileFormatError, match=r"interpolation at tags\[1\]"):
        read_config(f)
    f.write_text("seed: 0\nagent: {name: sac}\n")
    assert read_config(f).agent.name == "sac"

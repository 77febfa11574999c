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

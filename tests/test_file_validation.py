"""Files read back are checked before use: the replay buffer's ranges, types and values, each
checkpoint file against its manifest's sha256, the checkpoint's structure against the run's; every
refusal is a FileFormatError naming the file and the problem, and a refused file changes nothing."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from aerorl import run_format as rf
from aerorl.buffers import ReplayBuffer
from aerorl.errors import FileFormatError
from aerorl.trainer import Trainer

ROOT = Path(__file__).resolve().parent.parent
OBS, ACT, CAP = 3, 1, 8


def saved_buffer(tmp_path, n=5, members=2):
    buf = ReplayBuffer(CAP, OBS, ACT, members)
    for i in range(n):
        v = np.full((members, 1), float(i))
        buf.add(np.repeat(v, OBS, 1), v / 10, v[:, 0], np.repeat(v, OBS, 1), np.full(members, i % 2, np.float32))
    buf.save(tmp_path / "b.npz")
    with np.load(tmp_path / "b.npz") as f:
        return {k: f[k] for k in f.files}


def refused(tmp_path, arrays, match, members=2):
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    buf = ReplayBuffer(CAP, OBS, ACT, members)
    buf.add(np.ones((members, OBS)), np.zeros((members, ACT)), np.ones(members), np.ones((members, OBS)), np.zeros(members))
    before = buf.data.clone(), buf.size.copy(), buf.pos.copy()
    with pytest.raises(FileFormatError, match=match) as err:
        buf.load(path)
    assert err.value.path == str(path)
    assert torch.equal(buf.data, before[0]) and (buf.size == before[1]).all() and (buf.pos == before[2]).all()  # untouched


def test_a_good_buffer_file_loads(tmp_path):
    saved_buffer(tmp_path)
    buf = ReplayBuffer(CAP, OBS, ACT, 2)
    buf.load(tmp_path / "b.npz")
    assert buf.size.tolist() == [5, 5] and buf.pos.tolist() == [5, 5]


@pytest.mark.parametrize("change,match", [
    (lambda a: a.update(size=np.array([9, 9])), r"size \[9, 9\] outside \[0, capacity=8\]"),
    (lambda a: a.update(size=np.array([-1, 5])), "outside"),
    (lambda a: a.update(size=np.array([5, 5]), data=a["data"][:, :3]), "rows stored"),
    (lambda a: a.update(size=np.array([5.0, 5.0])), "expected integers"),
    (lambda a: a.update(size=np.array([5, 5]), pos=np.array([8, 5])), r"pos \[8, 5\] outside \[0, capacity=8\)"),
    (lambda a: a.update(pos=np.array([-1, 5])), "outside"),
    (lambda a: a.update(pos=np.array([2, 5])), "next write position"),
    (lambda a: a["data"].__setitem__((0, 1, 0), np.nan), "NaN or infinite"),
    (lambda a: a["data"].__setitem__((1, 4, 2), np.inf), "NaN or infinite"),
    (lambda a: a["data"].__setitem__((0, 2, -1), 7.0), r"terminated flags \[7.0\]"),
    (lambda a: a.update(data=a["data"].astype(np.float64)), "float32"),
    (lambda a: a.update(capacity=np.array(8.5)), "capacity is float64"),
    (lambda a: a.pop("pos"), "lacks"),
])
def test_a_buffer_file_out_of_range_is_refused_naming_the_problem(tmp_path, change, match):
    arrays = saved_buffer(tmp_path)
    change(arrays)
    refused(tmp_path, arrays, match)


@pytest.mark.parametrize("content", [b"", b"PK\x03\x04 not really a zip", b"\x00" * 100])
def test_a_buffer_file_that_is_no_archive_is_refused(tmp_path, content):
    (tmp_path / "b.npz").write_bytes(content)
    with pytest.raises(FileFormatError, match="not a readable NumPy archive"):
        ReplayBuffer(CAP, OBS, ACT).load(tmp_path / "b.npz")
    with pytest.raises(FileFormatError, match="no such file"):
        ReplayBuffer(CAP, OBS, ACT).load(tmp_path / "none.npz")


def test_a_truncated_buffer_file_is_refused(tmp_path):
    saved_buffer(tmp_path)
    data = (tmp_path / "b.npz").read_bytes()
    (tmp_path / "b.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(FileFormatError, match="b.npz"):
        ReplayBuffer(CAP, OBS, ACT, 2).load(tmp_path / "b.npz")


# ------------------------------------------------------------------------------------ checkpoints
OVERRIDES = ["agent=td3", "members=2", "episodes=4", "warmup_episodes=1", "progress=false", "checkpoint_every=2", "seed=3"]


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory):
    """A run killed after its first checkpoint (episode 2 of 4)."""
    from tests.conftest import compose_config

    cfg = compose_config(*OVERRIDES)
    run = tmp_path_factory.mktemp("killed") / "run"

    class Killed(Exception):
        pass

    def kill(trainer):
        raise Killed

    with pytest.raises(Killed):
        Trainer(cfg, run).run(on_checkpoint=kill)
    return run


@pytest.fixture
def run_copy(killed_run, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(killed_run, dst)
    return dst


def snapshot(d: Path) -> dict:
    return {p.relative_to(d).as_posix(): (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(d.rglob("*")) if p.is_file()}


def resume_refused(run, compose_cfg, match, path_end):
    before = snapshot(run)
    with pytest.raises(FileFormatError, match=match) as err:
        Trainer(compose_cfg(*OVERRIDES), run).run()
    assert err.value.path.endswith(path_end), err.value.path
    assert snapshot(run) == before  # a refused checkpoint overwrites nothing in the run directory


def test_a_checkpoint_lists_a_checksum_per_file_and_resumes(run_copy, compose_cfg):
    ck = run_copy / rf.CHECKPOINT
    files = json.loads((ck / rf.MANIFEST).read_text())["files"]
    assert set(files) == {p.name for p in ck.iterdir()} - {rf.MANIFEST}
    assert {rf.CHECKPOINT_AGENT, rf.CHECKPOINT_BUFFER, rf.CHECKPOINT_META, rf.CHECKPOINT_ARRAYS} <= set(files)
    assert all(v["sha256"] == rf.sha256(ck / k) for k, v in files.items())
    res = Trainer(compose_cfg(*OVERRIDES), run_copy).run()
    assert [r["episodes"] for r in res] == [4, 4]


def test_flipped_bytes_in_agent_pt_are_refused_by_the_manifest(run_copy, compose_cfg):
    f = run_copy / rf.CHECKPOINT / rf.CHECKPOINT_AGENT
    data = bytearray(f.read_bytes())
    for i in range(len(data) // 2, len(data) // 2 + 64):
        data[i] ^= 0xFF
    f.write_bytes(bytes(data))
    resume_refused(run_copy, compose_cfg, "sha256 differs", "agent.pt")


@pytest.mark.parametrize("name", [rf.CHECKPOINT_BUFFER, rf.CHECKPOINT_META, rf.CHECKPOINT_ARRAYS])
def test_a_truncated_or_missing_checkpoint_file_is_refused(run_copy, compose_cfg, name):
    f = run_copy / rf.CHECKPOINT / name
    f.write_bytes(f.read_bytes()[:100])
    resume_refused(run_copy, compose_cfg, "sha256 differs", name)
    f.unlink()
    resume_refused(run_copy, compose_cfg, "missing", name)


def test_a_checkpoint_without_or_with_a_bad_manifest_is_refused(run_copy, compose_cfg):
    m = run_copy / rf.CHECKPOINT / rf.MANIFEST
    m.write_text("{not json")
    resume_refused(run_copy, compose_cfg, "not a checkpoint manifest", rf.MANIFEST)
    m.write_text(json.dumps({"files": {"../../x": {"sha256": "0"}}}))
    resume_refused(run_copy, compose_cfg, "not a checkpoint file name", rf.MANIFEST)
    m.unlink()
    resume_refused(run_copy, compose_cfg, "missing", rf.MANIFEST)


def resign(run):
    """Re-sign the manifest after a change: what only the validation of the contents can catch."""
    ck = run / rf.CHECKPOINT
    rf.write_manifest(ck, sorted(p.name for p in ck.iterdir() if p.name != rf.MANIFEST))


def test_a_buffer_of_nan_is_refused_even_with_a_matching_checksum(run_copy, compose_cfg):
    f = run_copy / rf.CHECKPOINT / rf.CHECKPOINT_BUFFER
    with np.load(f) as z:
        a = {k: z[k] for k in z.files}
    a["data"][:] = np.nan
    np.savez(f, **a)
    resign(run_copy)
    resume_refused(run_copy, compose_cfg, "NaN", rf.CHECKPOINT_BUFFER)


@pytest.mark.parametrize("key,value,match", [
    ("episode", np.array([1.5, 2.0]), "float64"),
    ("env_steps", np.zeros(3, dtype=np.int64), r"\(3,\)"),
    ("obs", np.full((2, 6), np.nan, dtype=np.float32), "NaN"),
    ("evaluator/busy", None, "lacks the arrays"),
])
def test_checkpoint_arrays_of_the_wrong_kind_are_refused(run_copy, compose_cfg, key, value, match):
    f = run_copy / rf.CHECKPOINT / rf.CHECKPOINT_ARRAYS
    with np.load(f) as z:
        a = {k: z[k] for k in z.files}
    if value is None:
        del a[key]
    else:
        a[key] = value
    np.savez(f, **a)
    resign(run_copy)
    resume_refused(run_copy, compose_cfg, match, rf.CHECKPOINT_ARRAYS)


def test_agent_tensors_of_nan_or_another_shape_are_refused(run_copy, compose_cfg):
    f = run_copy / rf.CHECKPOINT / rf.CHECKPOINT_AGENT
    good = torch.load(f, weights_only=True)
    bad = {"": {**good[""], "actor": {k: torch.full_like(v, float("nan")) for k, v in good[""]["actor"].items()}}}
    torch.save(bad, f)
    resign(run_copy)
    resume_refused(run_copy, compose_cfg, "NaN", rf.CHECKPOINT_AGENT)
    k0 = next(iter(good[""]["actor"]))
    torch.save({"": {**good[""], "actor": {**good[""]["actor"], k0: torch.zeros(3)}}}, f)
    resign(run_copy)
    resume_refused(run_copy, compose_cfg, "expected", rf.CHECKPOINT_AGENT)


def test_a_checkpoint_json_of_another_structure_is_refused(run_copy, compose_cfg):
    f = run_copy / rf.CHECKPOINT / rf.CHECKPOINT_META
    meta = json.loads(f.read_text())
    del meta["rng"]
    f.write_text(json.dumps(meta))
    resign(run_copy)
    resume_refused(run_copy, compose_cfg, "does not hold a checkpoint of this run", rf.CHECKPOINT)


def test_the_cli_reports_a_refused_checkpoint_and_exits_2(run_copy):
    f = run_copy / rf.CHECKPOINT / rf.CHECKPOINT_BUFFER
    f.write_bytes(b"garbage")
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.run([sys.executable, "-m", "aerorl.train", *OVERRIDES, f"hydra.run.dir={run_copy}"], cwd=ROOT,
                       capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 2 and "refused file" in p.stderr and "buffer.npz" in p.stderr, p.stderr[-2000:]
    assert "Traceback" not in p.stderr


def test_a_crafted_checkpoint_tensor_file_with_a_matching_checksum_runs_nothing(run_copy, compose_cfg, tmp_path):
    """The checksum is integrity, not security: a re-signed agent.pt carrying a __reduce__ payload
    is still refused by the weights-only loader, and its code does not run."""
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    f = run_copy / rf.CHECKPOINT / rf.CHECKPOINT_AGENT
    state = torch.load(f, weights_only=True)
    state["payload"] = Payload()
    torch.save(state, f)
    resign(run_copy)
    resume_refused(run_copy, compose_cfg, "not a valid tensor file", rf.CHECKPOINT_AGENT)
    assert not marker.exists()

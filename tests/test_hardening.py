"""Inputs that used to crash, hang, exhaust memory or leave a run looking finished (issue 37, items
2-4): each is refused with a message naming the file or key, within bounded time and memory."""

import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from aerorl import run_format as rf
from aerorl.errors import ConfigError, FileFormatError
from aerorl.tensorfile import load_tensors
from aerorl.trainer import Trainer

ROOT = Path(__file__).resolve().parent.parent
OVERRIDES = ["episodes=2", "warmup_episodes=1", "progress=false", "checkpoint_every=1", "agent.batch_size=8"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}


def cli(*args, timeout=120):
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, env=ENV, timeout=timeout)


def no_traceback(p):
    assert "Traceback" not in p.stderr + p.stdout, p.stderr[-3000:]


def evaluate(capsys, *argv) -> tuple[int, str]:
    """``python -m aerorl.evaluate ARGV`` in this process: (exit code, stderr)."""
    from aerorl.evaluate import main

    capsys.readouterr()
    code = main([str(a) for a in argv])
    return code, capsys.readouterr().err


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    from tests.conftest import compose_config

    cfg = compose_config(*OVERRIDES)
    run = tmp_path_factory.mktemp("finished") / "run"
    Trainer(cfg, run).run()
    return run


@pytest.fixture
def run_copy(finished_run, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(finished_run, dst)
    return dst


# ------------------------------------------------------------------ 4. a run that looks finished but is not
def test_results_json_is_written_after_every_other_output(compose_cfg, tmp_path, monkeypatch):
    import aerorl.plots

    class Killed(Exception):
        pass

    def killed(*a, **k):
        raise Killed

    monkeypatch.setattr(aerorl.plots.RunFigure, "save", killed)  # a kill between the outputs
    with pytest.raises(Killed):
        Trainer(compose_cfg(*OVERRIDES), tmp_path).run()
    assert not (tmp_path / rf.RESULTS).exists()  # so the run does not look finished
    monkeypatch.undo()
    (res,) = Trainer(compose_cfg(*OVERRIDES), tmp_path).run()  # the resume finishes it
    assert (tmp_path / rf.RUN_FIGURE).is_file() and (tmp_path / rf.POLICY).is_file()
    assert rf.read_results(tmp_path / rf.RESULTS)["episodes"] == res["episodes"] == 2
    names = sorted(p.name for p in tmp_path.iterdir())
    assert not [n for n in names if n.endswith(".tmp")]
    newest = max((p for p in tmp_path.iterdir() if p.is_file() and p.name != rf.CONFIG), key=lambda p: p.stat().st_mtime_ns)
    assert newest.name == rf.RESULTS


# ------------------------------------------------------------------ 3. crashes and hangs
def test_a_cfd_server_failure_ends_training_with_a_message(tmp_path):
    p = cli("-m", "aerorl.train", "env=cfd", "episodes=2", "warmup_episodes=1", "progress=false", "+env.cfd.host=127.0.0.1",
            "+env.cfd.port=9", f"hydra.run.dir={tmp_path / 'run'}")
    no_traceback(p)
    assert p.returncode == 3 and "CFD server error: could not connect to the CFD server at 127.0.0.1:9" in p.stderr


@pytest.mark.parametrize("line", ["AERORL_CFD_SERVER LISTENING 127.0.0.1 notaport", "AERORL_CFD_SERVER LISTENING 127.0.0.1 99999",
                                  "x" * 10000], ids=["word", "99999", "long"])
def test_a_bad_port_line_is_a_cfd_server_error(line):
    from aerorl.cfd.client import CfdServerError, ServerProcess

    code = f"import sys, time; sys.stdout.write({line!r} + '\\n'); sys.stdout.flush(); time.sleep(30)"
    t0 = time.monotonic()
    with pytest.raises(CfdServerError, match="unexpected first line from the CFD server"):
        ServerProcess(server_cmd=[sys.executable, "-c", code], start_timeout=20)
    assert time.monotonic() - t0 < 15


def deep(n=100_000):
    return "[" * n + "]" * n


@pytest.mark.parametrize("text", [deep(), '{"a": ' * 50_000 + "1" + "}" * 50_000, '{"files": ' + deep(500) + "}"],
                         ids=["lists", "objects", "manifest"])
def test_deeply_nested_json_is_refused_naming_the_file(tmp_path, text):
    for name, read in ((rf.RESULTS, rf.read_results), (rf.CHECKPOINT_META, lambda p: rf.read_json_object(p, "a checkpoint")),
                       (rf.MANIFEST, lambda p: rf.verify_manifest(p.parent))):
        f = tmp_path / name
        f.write_text(text)
        with pytest.raises(FileFormatError, match="nests deeper than 100 levels") as err:
            read(f)
        assert err.value.path == str(f)


def test_a_deep_results_json_refuses_the_resume_of_a_finished_run(run_copy, compose_cfg):
    (run_copy / rf.RESULTS).write_text(deep())
    with pytest.raises(FileFormatError, match="nests deeper"):
        Trainer(compose_cfg(*OVERRIDES), run_copy).run()


@pytest.mark.parametrize("value", ["Infinity", "NaN", "-1"])
def test_a_checkpoint_with_an_infinite_elapsed_time_is_refused(run_copy, compose_cfg, value):
    ck = run_copy / rf.CHECKPOINT
    meta = json.loads((ck / rf.CHECKPOINT_META).read_text())
    (ck / rf.CHECKPOINT_META).write_text(json.dumps(meta).replace(f'"elapsed": {meta["elapsed"]!r}', f'"elapsed": {value}'))
    rf.write_manifest(ck, sorted(p.name for p in ck.iterdir() if p.name != rf.MANIFEST))
    (run_copy / rf.RESULTS).unlink()
    with pytest.raises(FileFormatError, match="elapsed"):
        Trainer(compose_cfg(*OVERRIDES), run_copy).run()
    assert not (run_copy / rf.RESULTS).exists()


BAD_YAML = ["agent: [", "- a\n- b\n", "\xff\xfe", "a: " + "[" * 5000 + "]" * 5000, "a: " + "[" * 100000 + "]" * 100000,
            "a: [" + ",".join(["1"] * 300000) + "]",
            'a: &a ["x","x","x","x","x","x","x","x","x"]\n' + "".join(
                f"{chr(98 + i)}: &{chr(98 + i)} [" + ",".join([f"*{chr(97 + i)}"] * 9) + "]\n" for i in range(8))]


@pytest.mark.parametrize("text", BAD_YAML, ids=["unclosed", "list", "bytes", "deep", "deeper", "wide", "aliases"])
def test_a_malformed_config_yaml_is_refused_naming_it(tmp_path, text):
    f = tmp_path / rf.CONFIG
    f.write_bytes(text.encode("latin-1"))
    t0 = time.process_time()
    with pytest.raises(FileFormatError) as err:
        rf.read_config(f)
    assert err.value.path == str(f) and time.process_time() - t0 < 1


def test_a_malformed_config_yaml_stops_resume_and_evaluate_with_a_message(run_copy, capsys):
    (run_copy / rf.CONFIG).write_text("agent: [\n")
    p = cli("-m", "aerorl.train", f"resume={run_copy}")
    no_traceback(p)
    assert p.returncode == 2 and f"refused file: {run_copy / rf.CONFIG}: not a readable configuration" in p.stderr
    code, err = evaluate(capsys, run_copy)
    assert code == 2 and f"error: {run_copy / rf.CONFIG}: not a readable configuration" in err


@pytest.mark.parametrize("override, key", [
    ("threads=100000", "threads"), ("threads=5000", "threads"), ("env.physics.substeps=1e9", "env.physics.substeps"),
    ("env.task.max_steps=1e12", "env.task.max_steps"), ("agent.hidden_sizes=[100000,100000]", "agent.hidden_sizes"),
])
def test_config_values_that_ask_for_unbounded_work_are_refused(compose_cfg, override, key):
    from aerorl.config_schema import validate

    with pytest.raises(ConfigError, match=rf"^{key}=") as err:
        validate(compose_cfg(override), memory=64 << 30)
    assert "is not allowed" in str(err.value)


def test_cfd_threads_are_bounded(compose_cfg):
    from aerorl.config_schema import validate

    with pytest.raises(ConfigError, match=r"^env.cfd.threads=100000 is not allowed"):
        validate(compose_cfg("env=cfd", "env.cfd.threads=100000"), memory=None)


def test_init_from_a_folder_without_an_agent_or_a_bad_file_is_said_once(finished_run, tmp_path, compose_cfg):
    src = tmp_path / "src"
    src.mkdir()
    (src / rf.CONFIG).write_text("seed: 0\nmembers: 1\n")
    with pytest.raises(FileFormatError, match="needs agent.name") as err:
        Trainer(compose_cfg(*OVERRIDES, f"init_from={src}"), tmp_path / "a").run()
    assert err.value.path == str(src / rf.CONFIG)
    shutil.copy(finished_run / rf.CONFIG, src / rf.CONFIG)
    (src / rf.NETWORKS).write_bytes(b"not a torch file")
    with pytest.raises(FileFormatError) as err:
        Trainer(compose_cfg(*OVERRIDES, f"init_from={src}"), tmp_path / "b").run()
    assert str(err.value).count(str(src / rf.NETWORKS)) == 1, str(err.value)


def test_evaluate_names_an_unknown_agent_and_huge_networks(run_copy, capsys):
    cfg = (run_copy / rf.CONFIG).read_text()
    (run_copy / rf.CONFIG).write_text(cfg.replace("name: sac", "name: nope", 1))
    code, err = evaluate(capsys, run_copy)
    assert code == 2 and "agent.name='nope' is not allowed: one of ddpg, sac, td3" in err
    (run_copy / rf.CONFIG).write_text(cfg.replace("hidden_sizes:\n  - 32\n  - 32", "hidden_sizes:\n  - 100000\n  - 100000", 1))
    code, err = evaluate(capsys, run_copy)
    assert code == 2 and "agent.hidden_sizes=[100000, 100000] is not allowed" in err
    (run_copy / rf.CONFIG).write_text(cfg.replace("max_steps: 150", "max_steps: 1000000000000", 1))
    code, err = evaluate(capsys, run_copy)
    assert code == 2 and "env.task.max_steps=1000000000000 is not allowed" in err


@pytest.mark.parametrize("name", [rf.POLICY, rf.NETWORKS])
def test_a_byte_flip_in_policy_or_networks_is_refused(finished_run, tmp_path, name):
    f = tmp_path / name
    data = (finished_run / name).read_bytes()
    load_tensors(finished_run / name)  # the run's own file loads
    for i in (0, 40, len(data) // 2, len(data) - 30, len(data) - 1):
        flipped = bytearray(data)
        flipped[i] ^= 0x01
        f.write_bytes(bytes(flipped))
        with pytest.raises(FileFormatError) as err:
            load_tensors(f)
        assert err.value.path == str(f)


def test_a_policy_without_a_digest_loads_as_before_and_evaluate_refuses_a_flip(run_copy, capsys):
    from aerorl.tensorfile import save_tensors

    obj = load_tensors(run_copy / rf.POLICY)
    torch.save(obj, run_copy / rf.POLICY)  # as aerorl wrote it before digests
    assert load_tensors(run_copy / rf.POLICY).keys() == obj.keys()
    save_tensors(obj, run_copy / rf.POLICY)
    data = bytearray((run_copy / rf.POLICY).read_bytes())
    data[len(data) // 2] ^= 0x10
    (run_copy / rf.POLICY).write_bytes(bytes(data))
    code, err = evaluate(capsys, run_copy)
    assert code == 2 and f"error: {run_copy / rf.POLICY}: its sha256 differs" in err


@pytest.mark.parametrize("args, match", [(["--port", "99999"], "--port"), (["--port", "-1"], "--port"),
                                         (["--log-level", "nonsense"], "--log-level"), (["--threads", "-5"], "--threads"),
                                         (["--threads", "100000"], "--threads")])
def test_server_command_line_values_are_refused(args, match, capsys):
    from aerorl.cfd.server import main

    with pytest.raises(SystemExit) as code:
        main(args)
    assert code.value.code == 2 and f"argument {match}:" in capsys.readouterr().err


def test_a_refused_tensor_file_never_advises_turning_the_protection_off(tmp_path):
    class Payload:
        def __reduce__(self):
            return (os.system, ("true",))

    torch.save({"a": Payload()}, tmp_path / "p.pt")
    with pytest.raises(FileFormatError) as err:
        load_tensors(tmp_path / "p.pt")
    assert "weights_only" not in str(err.value) and "posix.system" in str(err.value)


# ------------------------------------------------------------------ 2. small inputs that exhaust memory or CPU
def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def test_an_agent_file_stating_huge_sizes_is_refused_before_building(tmp_path):
    from aerorl.agents import SAC

    SAC(3, 1, hidden_sizes=[8], seed=0).save(tmp_path / "a.pt")
    obj = torch.load(tmp_path / "a.pt", weights_only=True)
    for obs_dim in (4_000_000, 1_000_000_000, 500_000):
        meta = json.loads(obj["metadata"])
        meta["obs_dim"] = obs_dim
        torch.save({**obj, "metadata": json.dumps(meta)}, tmp_path / "bad.pt")
        assert (tmp_path / "bad.pt").stat().st_size < 1 << 20
        before, t0 = peak_mb(), time.process_time()
        with pytest.raises(FileFormatError, match="obs_dim") as err:
            SAC.load(tmp_path / "bad.pt")
        assert time.process_time() - t0 < 1 and peak_mb() - before < 200
        assert err.value.path == str(tmp_path / "bad.pt")


def test_a_compressed_tensor_file_is_refused_before_it_unpacks(tmp_path):
    import zipfile

    torch.save({"a": torch.zeros(1)}, tmp_path / "small.pt")
    big = tmp_path / "big.pt"
    with zipfile.ZipFile(tmp_path / "small.pt") as z, zipfile.ZipFile(big, "w", zipfile.ZIP_DEFLATED) as out:
        for info in z.infolist():
            out.writestr(info.filename, z.read(info.filename))
    with pytest.raises(FileFormatError, match="compressed"):
        load_tensors(big)
    os.mkfifo(tmp_path / "fifo.pt")
    with pytest.raises(FileFormatError, match="not a regular file"):
        load_tensors(tmp_path / "fifo.pt")
    with pytest.raises(FileFormatError, match="not a regular file"):
        load_tensors(tmp_path)


def test_numbers_do_not_change_with_the_digest(finished_run):
    obj = load_tensors(finished_run / rf.POLICY)
    assert set(obj) == {"actor", "algo", "policy", "episode"}
    assert all(np.isfinite(v.numpy()).all() for v in obj["actor"].values())


C16 = {"cells_per_chord": 16, "nx": 64, "ny": 32, "levels": 2, "substeps": 1, "warmup_convective": 0.2,
       "center_x": 0.75, "diffusion": "explicit", "max_substeps": 24}


@pytest.fixture
def flow_cache_dir(tmp_path):
    """(solver, cache folder, its flow file at beta 0, another valid flow's file at beta 0.1)."""
    from aerorl.cfd.flow_cache import initial_flow
    from aerorl.cfd.solver import CfdParams, PlateSolver

    s = PlateSolver(CfdParams(**C16))
    initial_flow(s, cache=tmp_path)
    (f,) = tmp_path.glob("ibpm_*.npz")
    initial_flow(s, beta=0.1, cache=tmp_path)
    (other,) = set(tmp_path.glob("ibpm_*.npz")) - {f}
    return s, tmp_path, f, other


def _refused_then_recomputed(s, folder, f, caplog, cached=True):
    from aerorl.cfd.flow_cache import initial_flow

    import tracemalloc

    caplog.clear()
    tracemalloc.start()
    t0 = time.process_time()
    try:
        with caplog.at_level("WARNING", logger="aerorl.cfd.flow_cache"):
            flow = initial_flow(s, cache=folder)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert str(f) in caplog.text and "refused" in caplog.text, caplog.text
    assert peak < 50e6 and time.process_time() - t0 < 5, (peak, time.process_time() - t0)  # the grid's flow is ~0.1 MB
    assert np.isfinite(flow["omega"]).all() and flow["omega"].dtype == np.float32
    return flow


def test_a_compressed_initial_flow_is_refused_before_it_unpacks(flow_cache_dir, caplog):
    import zipfile

    import io

    s, folder, f, _ = flow_cache_dir
    with zipfile.ZipFile(f) as z:
        members = {n: z.read(n) for n in z.namelist()}
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (16_000_000,)})
    with zipfile.ZipFile(f, "w", zipfile.ZIP_DEFLATED) as z:
        for name, data in members.items():
            if name != "omega.npy":
                z.writestr(name, data)
        with z.open("omega.npy", "w", force_zip64=True) as out:  # 128 MB of zeros, deflated to a few hundred KB
            out.write(header.getvalue())
            for _ in range(128):
                out.write(bytes(1_000_000))
    assert f.stat().st_size < 1 << 20
    _refused_then_recomputed(s, folder, f, caplog)


def test_a_fifo_or_folder_at_the_cache_path_neither_hangs_nor_crashes(flow_cache_dir, caplog):
    s, folder, f, _ = flow_cache_dir
    f.unlink()
    os.mkfifo(f)
    _refused_then_recomputed(s, folder, f, caplog)  # not waited on; replaced by the computed flow
    assert f.is_file()
    f.unlink()
    f.mkdir()
    _refused_then_recomputed(s, folder, f, caplog)
    assert "not cached" in caplog.text and f.is_dir()  # the user's folder stays


def test_a_float16_or_another_flows_file_is_refused(flow_cache_dir, caplog):
    s, folder, f, other = flow_cache_dir
    with np.load(f) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(f, **{**arrays, "omega": arrays["omega"].astype(np.float16)})
    _refused_then_recomputed(s, folder, f, caplog)
    shutil.copy(other, f)  # a valid flow, of another motion
    _refused_then_recomputed(s, folder, f, caplog)
    assert "not of its name's" in caplog.text


def _tar(path, members, mode="w:xz"):
    import io
    import tarfile

    with tarfile.open(path, mode) as tar:
        for name, data in members:
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return path


def test_an_archive_whose_member_is_also_a_folder_writes_nothing(tmp_path):
    from experiments import archive as AR

    src = _tar(tmp_path / "a.tar.xz", [("seed_0/results.json", b"{}"), ("seed_0/results.json/x", b"1")])
    with pytest.raises(FileFormatError, match="also the folder") as err:
        AR.unpack(src, tmp_path / "cell")
    assert err.value.path == str(src) and not (tmp_path / "cell").exists()


def test_an_archive_never_writes_through_a_link_in_the_cell(tmp_path):
    from experiments import archive as AR

    outside, cell = tmp_path / "outside", tmp_path / "cell"
    outside.mkdir()
    cell.mkdir()
    (cell / "seed_0").symlink_to(outside)
    src = _tar(tmp_path / "a.tar.xz", [("config.yaml", b"a: 1\n"), ("seed_0/results.json", b"{}")])
    with pytest.raises(FileFormatError, match="is a link"):
        AR.unpack(src, cell)
    assert list(outside.iterdir()) == [] and not (cell / "config.yaml").exists()
    (cell / "seed_0").unlink()
    (cell / "seed_0").mkdir()
    (cell / "seed_0" / "results.json").symlink_to(outside / "r.json")
    with pytest.raises(FileFormatError, match="is a link"):
        AR.unpack(src, cell, replace=["seed_0"])
    assert list(outside.iterdir()) == []


def _gzip_of_zeros(path, header: bytes, megabytes: int):
    """A gzip file of ``header`` then ``megabytes`` MB of zeros, built from one compressed MB repeated
    (deflate blocks after a full flush do not depend on what came before): seconds faster than gzip."""
    import struct
    import zlib

    zeros = bytes(1 << 20)
    co = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = co.compress(header) + co.flush(zlib.Z_FULL_FLUSH)
    co.compress(zeros)
    co.flush(zlib.Z_FULL_FLUSH)
    block = co.compress(zeros) + co.flush(zlib.Z_FULL_FLUSH)
    crc, tail = zlib.crc32(header), co.flush()
    for _ in range(megabytes):
        crc = zlib.crc32(zeros, crc)
    with open(path, "wb") as f:
        f.write(b"\x1f\x8b\x08\x00\x00\x00\x00\x00\x00\xff" + head)
        for _ in range(megabytes):
            f.write(block)
        f.write(tail + struct.pack("<II", crc, (len(header) + (megabytes << 20)) & 0xFFFFFFFF))
    return path


def test_a_huge_archive_member_is_refused_at_its_header(tmp_path):
    import tarfile

    from experiments import archive as AR

    info = tarfile.TarInfo("seed_0/eval.csv")
    info.size = 600 << 20  # 600 MB of zeros: the tar's data (its end blocks are zeros too)
    src = _gzip_of_zeros(tmp_path / "big.tar.gz", info.tobuf(format=tarfile.GNU_FORMAT), 601)
    assert src.stat().st_size < 1 << 20
    t0 = time.process_time()
    with pytest.raises(FileFormatError, match="more than the limit"):
        AR.unpack(src, tmp_path / "cell")
    assert time.process_time() - t0 < 0.5 and not (tmp_path / "cell").exists()

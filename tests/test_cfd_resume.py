"""A CFD run stopped at any moment resumes to the same numbers: its checkpoints are taken where no
plate is mid-episode (aerorl.training.loop: the members are held there), and a stop between two of
them resumes from the last one, on this machine or on a fresh one through the study's carry of
unfinished checkpoints (experiments.archive.carry / restore_unfinished).

Tiny grid (c/16, two levels), 3 members, episodes of 10 control steps: about a minute in all."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from aerorl import run_format as rf

ROOT = Path(__file__).resolve().parent.parent
TINY = {"cells_per_chord": 16, "nx": 64, "ny": 32, "levels": 2, "substeps": 1, "warmup_convective": 0.5,
        "center_x": 0.75, "diffusion": "explicit", "max_substeps": 24}
EPISODES, EVERY, STEPS = 6, 2, 10


def overrides(run_dir: Path) -> list:
    return ["env=cfd", "agent=td3", "members=3", "seed=4", f"episodes={EPISODES}", "warmup_episodes=1",
            f"checkpoint_every={EVERY}", f"env.task.max_steps={STEPS}", "progress=false", "agent.batch_size=16",
            *[f"env.cfd.solver.{k}={v}" for k, v in TINY.items()], f"hydra.run.dir={run_dir}"]


def train(args: list, cache: Path, timeout: float = 600):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "AERORL_CFD_CACHE": str(cache)}
    return subprocess.run([sys.executable, "-m", "aerorl.train", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env=env, start_new_session=True)


def outputs(run_dir: Path) -> dict:
    """Each member's eval.csv (bytes) and results.json (without its wall time)."""
    out = {}
    for e in range(3):
        d = rf.member_dir(run_dir, e, 3)
        res = json.loads((d / rf.RESULTS).read_text())
        res.pop("wall_time", None)
        out[e] = ((d / rf.EVAL).read_bytes(), res)
    return out


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cfd_resume")
    run = tmp / "whole"
    p = train(overrides(run), tmp / "cache")
    assert p.returncode == 0, p.stderr[-3000:]
    assert "CFD grid custom: not a named grid (no validated accuracy or cost); training plates on one solver server, " \
           "evaluation plates on another (3 + 3); the first reset on a grid computes" in p.stdout + p.stderr  # what it runs on, said at the start
    return tmp, outputs(run)


def stopped(tmp: Path, name: str, tick: int, train_signalled_at_tick, monkeypatch) -> Path:
    """A run sent SIGTERM before its tick ``tick``, after its first checkpoint; its directory."""
    run = tmp / name
    monkeypatch.setenv("AERORL_CFD_CACHE", str(tmp / "cache"))
    p = train_signalled_at_tick(tick, "os.kill(os.getpid(), signal.SIGTERM)", overrides(run))
    assert p.returncode != 0 and not (rf.member_dir(run, 0, 3) / rf.RESULTS).exists(), p.stderr[-3000:]
    assert (run / rf.CHECKPOINT).is_dir(), "no checkpoint before the stop"
    assert "stopped by SIGTERM: it resumes from its last checkpoint" in p.stderr and "taken where no plate was mid-episode" \
        in p.stderr, p.stderr[-2000:]
    return run


@pytest.mark.parametrize("tick", [36, 66])
def test_a_cfd_run_stopped_mid_episode_resumes_to_the_same_bytes(uninterrupted, tick, train_signalled_at_tick,
                                                                  monkeypatch):
    """Stopped mid-episode (10-step episodes, held for the evaluation after episodes 2 and 4: ticks
    36 and 66 are inside episodes 3 and 5, after the first and the second checkpoint), resumed in
    place: eval.csv and results.json as the uninterrupted run's."""
    tmp, whole = uninterrupted
    run = stopped(tmp, f"stopped_{tick}", tick, train_signalled_at_tick, monkeypatch)
    p = train([f"resume={run}"], tmp / "cache")
    assert p.returncode == 0, p.stderr[-3000:]
    assert outputs(run) == whole
    again = train([f"resume={run}"], tmp / "cache")  # a finished run: said, not trained again
    assert again.returncode == 0 and f"{run} is finished (results.json of every member): skipped" in again.stderr


def test_a_stopped_cfd_run_resumes_exactly_on_a_fresh_machine_from_the_carried_checkpoint(
        uninterrupted, tmp_path, train_signalled_at_tick, monkeypatch):
    """The study carries the stopped run's checkpoint into the archive; a fresh root (and an empty
    initial-flow cache: the flow is computed again) restores it, the same command continues it from
    there, to the same bytes."""
    from experiments.archive import carry, restore_unfinished

    tmp, whole = uninterrupted
    run = stopped(tmp, "carried", 45, train_signalled_at_tick, monkeypatch)
    cells = {("cfd", "td3"): (run, [rf.member_dir(run, e, 3) / rf.RESULTS for e in range(3)])}
    written = carry(tmp_path / "archive", cells, log=lambda *a: None)
    assert written
    fresh = tmp_path / "fresh" / "run"
    back = restore_unfinished(tmp_path / "archive", {("cfd", "td3"): (fresh, [rf.member_dir(fresh, e, 3) / rf.RESULTS
                                                                           for e in range(3)])})
    assert back == [fresh] and (fresh / rf.CHECKPOINT).is_dir()
    p = train(overrides(fresh), tmp_path / "fresh_cache")  # the study reruns the same command there
    assert p.returncode == 0, p.stderr[-3000:]
    assert outputs(fresh) == whole


def written_before_the_solver_settings_left(run: Path, **solver) -> None:
    """Put env.cfd.solver.kernel and jump_correction (default: at roma3 and none, as every run
    wrote them up to commit 516c99b) into a run folder's config.yaml and its checkpoint's configuration."""
    from omegaconf import OmegaConf

    solver = solver or {"kernel": "roma3", "jump_correction": "none"}
    cfg = OmegaConf.load(run / rf.CONFIG)
    cfg.env.cfd.solver.update(solver)
    OmegaConf.save(cfg, run / rf.CONFIG)
    d = run / rf.CHECKPOINT
    if d.is_dir():
        names = rf.verify_manifest(d)
        meta = json.loads((d / rf.CHECKPOINT_META).read_text())
        meta["config"]["env"]["cfd"]["solver"].update(solver)
        (d / rf.CHECKPOINT_META).write_text(json.dumps(meta))
        rf.write_manifest(d, names)


def test_a_cfd_run_stopped_before_the_solver_settings_left_resumes_to_the_same_bytes(
        uninterrupted, tmp_path, train_signalled_at_tick, monkeypatch):
    """A run stopped when its config.yaml and checkpoint held env.cfd.solver.kernel=roma3 and
    jump_correction=none resumes (also with the old command's override repeated, ignored with a
    note) to the uninterrupted run's bytes, and its config.yaml no longer names them; one that
    held kernel=hat is refused before anything runs, naming the key, the value and the last commit
    that runs it."""
    from omegaconf import OmegaConf

    tmp, whole = uninterrupted
    run = stopped(tmp, "before_retirement", 36, train_signalled_at_tick, monkeypatch)
    written_before_the_solver_settings_left(run)
    p = train([f"resume={run}", "env.cfd.solver.kernel=roma3"], tmp / "cache")
    assert p.returncode == 0, p.stderr[-3000:]
    assert "note: env.cfd.solver.kernel=roma3 is ignored: kernel was removed from the solver" in p.stderr
    assert outputs(run) == whole
    assert set(OmegaConf.load(run / rf.CONFIG).env.cfd.solver) == set(OmegaConf.load(tmp / "whole" / rf.CONFIG).env.cfd.solver)
    hat = tmp_path / "hat"
    hat.mkdir()
    (hat / rf.CONFIG).write_bytes((tmp / "whole" / rf.CONFIG).read_bytes())
    written_before_the_solver_settings_left(hat, kernel="hat")
    p = train([f"resume={hat}"], tmp / "cache")
    assert p.returncode == 2 and p.stderr.startswith(
        "configuration error: env.cfd.solver.kernel='hat' is not allowed: kernel was removed from the solver, "
        "which always runs kernel='roma3' now; kernel='hat' runs at commit 516c99b and before"), p.stderr[-2000:]
    assert set(os.listdir(hat)) <= {rf.CONFIG, "train.log"}  # nothing trained, no checkpoint (train.log: Hydra's)


def test_a_cfd_run_keeps_its_checkpoint_spacing_on_resume(uninterrupted, train_signalled_at_tick, monkeypatch):
    """checkpoint_every sets where a CFD run's members are held: a resume may not change it."""
    tmp, _ = uninterrupted
    run = stopped(tmp, "respaced", 36, train_signalled_at_tick, monkeypatch)
    p = train([f"resume={run}", "checkpoint_every=3"], tmp / "cache")
    assert p.returncode == 2 and "checkpoint_every=3 is not allowed with resume=" in p.stderr, p.stderr[-2000:]


def test_a_cfd_run_shows_its_progress_inside_episodes(tmp_path, compose_cfg, monkeypatch, capsys):
    """The bar of a CFD run says the control step of the episode, the time per tick and the time left."""
    from aerorl.training.progress import TickMeter
    from aerorl.trainer import Trainer

    monkeypatch.setattr(TickMeter, "EVERY", 0.0)
    monkeypatch.setenv("AERORL_CFD_CACHE", str(tmp_path / "cache"))
    over = [o for o in overrides(tmp_path / "run") if not o.startswith(("hydra.", "progress=", "members=", "episodes="))]
    cfg = compose_cfg(*over, "members=1", "episodes=2", "warmup_episodes=1", "progress=true")
    Trainer(cfg, tmp_path / "run").run()
    err = capsys.readouterr().err
    assert "step=" in err and "s/tick=" in err and "left=~0:" in err


class RecordingPhysics:
    """A Physics that records the states it is reset to (and moves nothing)."""

    control_dt, last_forces = 2e-5, None

    def __init__(self, n: int, restores: bool):
        self.restores_mid_episode = restores
        self.state, self.resets = np.zeros((n, 5)), []

    def reset(self, state, idx=None):
        idx = range(len(self.state)) if idx is None else idx
        self.state[list(idx)] = state
        self.resets.append(np.array(state))
        return self.state.copy()

    def advance(self, beta_dot, mask=None):
        return self.state.copy()

    def close(self):
        pass


@pytest.mark.parametrize("restores", [True, False])
def test_a_restored_batch_resets_its_plates_where_its_physics_can_restore_them(restores):
    """The low-order model is reset to every plate's recorded state; a CFD-like physics (a reset
    restarts the flow) to A for every plate, one initial motion for the server, whatever states the
    idle plates were left in; the batch's recorded states are kept either way."""
    from aerorl.envs.batch import GliderBatch
    from aerorl.envs.task import GliderTask, TaskConfig

    task = GliderTask(TaskConfig())
    saved = GliderBatch(task, RecordingPhysics(6, restores), 6).state_dict()
    saved["state"] = saved["state"] + np.arange(6)[:, None] * [0.001, 0.0, 0.1, 0.05, 0.01]  # six distinct motions
    phys = RecordingPhysics(6, restores)
    batch = GliderBatch(task, phys, 6)
    phys.resets.clear()
    batch.load_state_dict(saved)
    assert np.array_equal(batch.state, saved["state"])
    expect = saved["state"] if restores else task.initial_state(6)
    assert len(phys.resets) == 1 and np.array_equal(phys.resets[0], expect)

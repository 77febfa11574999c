"""The trainer end to end: outputs, Hydra multirun, resume, bad configuration, learning."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from aerorl.errors import ConfigError
from aerorl.trainer import Trainer

ROOT = Path(__file__).resolve().parent.parent
SHORT = ["episodes=4", "warmup_episodes=1", "progress=false", "checkpoint_every=2"]


def read_csv(path):
    return np.genfromtxt(path, delimiter=",", skip_header=1, ndmin=2)


def run_cli(*args, cwd=ROOT, timeout=600):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)


def test_multirun_writes_every_output(tmp_path):
    sweep = tmp_path / "sweep"
    p = run_cli("aerorl.train", "-m", "agent=sac,td3,ddpg", "seed=0,1", *SHORT, f"hydra.sweep.dir={sweep}")
    assert p.returncode == 0, p.stderr[-3000:]
    jobs = sorted(d for d in sweep.iterdir() if d.is_dir() and d.name != ".hydra")
    assert len(jobs) == 6
    names = {d.name for d in jobs}
    assert any(n.startswith("agent=td3,") and ",seed=1," in n for n in names)  # Hydra's override_dirname
    for d in jobs:
        res = json.loads((d / "results.json").read_text())
        assert set(res) >= {"won", "test_return", "steps", "episodes", "wall_time", "seed", "settings", "tests"}
        assert res["episodes"] == 4 and isinstance(res["won"], bool)
        hist = read_csv(d / "eval.csv")
        assert hist.shape == (4, 6)
        assert res["steps"] == int(hist[-1, 1]) == int(hist[:, 3].sum())
        assert any(f.name.startswith("events.out.tfevents") for f in (d / "tb").iterdir())
        assert (d / "run.png").stat().st_size > 10_000
        assert (d / "policy.pt").exists() and (d / "checkpoint" / "buffer.npz").exists()
        traj = (d / "test_trajectory.csv").read_text().splitlines()
        assert traj[0].startswith("set,target") and len(traj) > 10
        assert "agent" in (d / "config.yaml").read_text()
    assert "seed 1" in p.stdout and ("WON" in p.stdout or "LOST" in p.stdout)
    # the tensorboard scalars carry the documented names
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    sac0 = next(d for d in jobs if d.name.startswith("agent=sac,") and ",seed=0," in d.name)
    ea = EventAccumulator(str(sac0 / "tb"))
    ea.Reload()
    tags = set(ea.Tags()["scalars"])
    assert {"train/return", "eval/return", "eval/won", "loss/critic", "loss/actor", "q/mean", "sac/alpha",
            "sac/entropy", "perf/steps_per_second"} <= tags
    # a rerun of the same sweep skips finished jobs (restartable) and reports the same verdicts
    again = run_cli("aerorl.train", "-m", "agent=sac,td3,ddpg", "seed=0,1", *SHORT, f"hydra.sweep.dir={sweep}")
    assert again.returncode == 0
    assert sorted(s for s in again.stdout.splitlines() if s[:3] in ("WON", "LOS")) == \
        sorted(s for s in p.stdout.splitlines() if s[:3] in ("WON", "LOS"))


@pytest.mark.parametrize("agent,members", [("sac", 1), ("td3", 1), ("ddpg", 2)])
def test_resume_after_kill_matches_uninterrupted(compose_cfg, tmp_path, agent, members):
    overrides = [f"agent={agent}", f"members={members}", "episodes=6", "warmup_episodes=2", "progress=false",
                 "checkpoint_every=2", "seed=3"]
    ref = Trainer(compose_cfg(*overrides), tmp_path / "ref").run()

    class Killed(Exception):
        pass

    calls = []

    def kill_at_second_checkpoint(trainer):
        calls.append(int(trainer.episode[0]))
        if len(calls) == 2:
            raise Killed

    with pytest.raises(Killed):
        Trainer(compose_cfg(*overrides), tmp_path / "run").run(on_checkpoint=kill_at_second_checkpoint)
    assert not (tmp_path / "run" / "results.json").exists()
    resumed = Trainer(compose_cfg(*overrides), tmp_path / "run").run()
    for a, b in zip(ref, resumed):
        assert a["test_return"] == b["test_return"]
        assert a["steps"] == b["steps"] and a["won"] == b["won"]
    sub = "" if members == 1 else "member_01"
    np.testing.assert_array_equal(read_csv(tmp_path / "ref" / sub / "eval.csv"), read_csv(tmp_path / "run" / sub / "eval.csv"))


def test_sigterm_checkpoints_the_tick_then_dies_and_the_resume_matches(compose_cfg, tmp_path, train_signalled_at_tick):
    # checkpoint_every=50 > episodes: the only checkpoint before the end is the one SIGTERM asks for
    overrides = ["agent=ddpg", "members=2", "episodes=6", "warmup_episodes=2", "progress=false", "checkpoint_every=50", "seed=5"]
    ref = Trainer(compose_cfg(*overrides), tmp_path / "ref").run()
    run = tmp_path / "run"
    p = train_signalled_at_tick(500, "os.kill(os.getpid(), signal.SIGTERM)", [*overrides, f"hydra.run.dir={run}"])
    assert p.returncode == -15, p.stderr[-3000:]  # killed by the signal, as without the handler
    assert "stopped by SIGTERM: its checkpoint of " in p.stderr and f"(continue: aerorl-train resume={run})" in p.stderr
    meta = json.loads((run / "checkpoint" / "trainer.json").read_text())
    assert 0 < min(len(h) for h in meta["history"]) < 6 and not (run / "member_00" / "results.json").exists()
    resumed = Trainer(compose_cfg(*overrides), run).run()
    for a, b in zip(ref, resumed):
        assert (a["test_return"], a["steps"], a["won"]) == (b["test_return"], b["steps"], b["won"])
    np.testing.assert_array_equal(read_csv(tmp_path / "ref" / "member_01" / "eval.csv"), read_csv(run / "member_01" / "eval.csv"))


def test_ctrl_c_checkpoints_then_raises_keyboardinterrupt(compose_cfg, tmp_path, monkeypatch, request):
    import signal

    # Python's own Ctrl-C handler, also where this process inherited SIGINT ignored (a shell's
    # background job), in which case the trainer rightly leaves it ignored
    found = signal.signal(signal.SIGINT, signal.default_int_handler)
    request.addfinalizer(lambda: signal.signal(signal.SIGINT, found))
    overrides = ["agent=sac", "episodes=5", "warmup_episodes=1", "progress=false", "checkpoint_every=50", "seed=2"]
    ref = Trainer(compose_cfg(*overrides), tmp_path / "ref").run()
    tick, n = Trainer._train_tick, [0]

    def train_tick(self, *a):
        n[0] += 1
        if n[0] == 300:
            signal.raise_signal(signal.SIGINT)
        return tick(self, *a)

    monkeypatch.setattr(Trainer, "_train_tick", train_tick)
    with pytest.raises(KeyboardInterrupt):
        Trainer(compose_cfg(*overrides), tmp_path / "run").run()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler found is back
    meta = json.loads((tmp_path / "run" / "checkpoint" / "trainer.json").read_text())
    assert 0 < len(meta["history"][0]) < 5 and not (tmp_path / "run" / "results.json").exists()
    monkeypatch.setattr(Trainer, "_train_tick", tick)
    resumed = Trainer(compose_cfg(*overrides), tmp_path / "run").run()
    assert (ref[0]["test_return"], ref[0]["steps"]) == (resumed[0]["test_return"], resumed[0]["steps"])
    np.testing.assert_array_equal(read_csv(tmp_path / "ref" / "eval.csv"), read_csv(tmp_path / "run" / "eval.csv"))


def test_an_ignored_signal_stays_ignored(monkeypatch):
    import signal

    from aerorl.trainer import CheckpointOnSignal

    monkeypatch.setattr(signal, "getsignal", lambda s: signal.SIG_IGN if s == signal.SIGTERM else signal.default_int_handler)
    installed = []
    monkeypatch.setattr(signal, "signal", lambda s, h: installed.append(s) or signal.SIG_DFL)
    with CheckpointOnSignal():
        pass
    assert installed[0] == signal.SIGINT and signal.SIGTERM not in installed


def test_resume_with_another_configuration_is_refused(compose_cfg, tmp_path):
    o = ["episodes=4", "warmup_episodes=1", "progress=false", "checkpoint_every=2"]

    class Killed(Exception):
        pass

    def kill(trainer):
        raise Killed

    with pytest.raises(Killed):
        Trainer(compose_cfg(*o), tmp_path).run(on_checkpoint=kill)
    with pytest.raises(ConfigError, match="another configuration"):
        Trainer(compose_cfg(*o, "agent.batch_size=32"), tmp_path).run()
    # a recording resumed from a run that did not record would miss its first episodes
    with pytest.raises(ConfigError, match="another configuration"):
        Trainer(compose_cfg(*o, "record_training=true"), tmp_path).run()
    # record_training=false is what checkpoints written before the key existed mean
    assert "record_training" not in Trainer(compose_cfg(*o), tmp_path / "new")._run_config()


def test_recorded_training_episodes_are_what_happened_and_survive_a_resume(compose_cfg, tmp_path):
    from aerorl.envs import make_physics
    from aerorl.envs.batch import GliderBatch
    from aerorl.trainer import load_training_paths

    o = ["agent=td3", "members=2", "episodes=6", "warmup_episodes=2", "progress=false", "checkpoint_every=2", "seed=3"]
    plain = Trainer(compose_cfg(*o), tmp_path / "plain").run()
    ref_trainer = Trainer(compose_cfg(*o, "record_training=true"), tmp_path / "ref")
    ref = ref_trainer.run()
    assert [r["test_return"] for r in ref] == [r["test_return"] for r in plain]  # recording changes no number
    np.testing.assert_array_equal(read_csv(tmp_path / "ref" / "member_00" / "eval.csv"),
                                  read_csv(tmp_path / "plain" / "member_00" / "eval.csv"))
    assert (tmp_path / "ref" / "member_00" / "training.png").stat().st_size > 0
    assert not (tmp_path / "ref" / "member_01" / "training_paths.npz").exists()
    assert not (tmp_path / "plain" / "member_00" / "training_paths.npz").exists()
    episodes, targets = load_training_paths(tmp_path / "ref" / "member_00" / "training_paths.npz")
    history = read_csv(tmp_path / "ref" / "member_00" / "eval.csv")
    assert len(episodes) == 6 and targets.shape == (6, 2)
    assert [len(p) for p in episodes] == [int(n) + 1 for n in history[:, 3]]  # a row per step and the final state
    for p in episodes:
        assert np.all(p[0, :2] == 0) and np.isnan(p[-1, 5]) and np.all(np.abs(p[:-1, 5]) <= 1)
    # replaying an episode's recorded actions (no action noise) gives its recorded states
    task = ref_trainer.task
    for p, b in ((episodes[0], targets[0]), (episodes[-1], targets[-1])):
        env = GliderBatch(task, make_physics(compose_cfg(*o).env, 1), 1)
        env.reset([0], b[None])
        for k in range(len(p) - 1):
            env.step(p[k:k + 1, 5:6])
            np.testing.assert_allclose(env.state[0], p[k + 1, :5], rtol=1e-6, atol=1e-9)

    class Killed(Exception):
        pass

    calls = []

    def kill_at_second_checkpoint(trainer):
        calls.append(1)
        if len(calls) == 2:
            raise Killed

    with pytest.raises(Killed):
        Trainer(compose_cfg(*o, "record_training=true"), tmp_path / "run").run(on_checkpoint=kill_at_second_checkpoint)
    Trainer(compose_cfg(*o, "record_training=true"), tmp_path / "run").run()
    with np.load(tmp_path / "ref" / "member_00" / "training_paths.npz") as x, \
            np.load(tmp_path / "run" / "member_00" / "training_paths.npz") as y:
        assert x.files == y.files
        for k in x.files:
            np.testing.assert_array_equal(x[k], y[k])


@pytest.mark.parametrize("override,key", [
    ("agent.hidden_sizes=[]", "hidden_sizes"),
    ("buffer.capacity=-5", "buffer.capacity"),
    ("agent.batch_size=1000", "agent.batch_size"),  # with capacity 500 below
    ("env.task.target_xy=[0.02,0.0]", "target_xy"),
    ("env.eval_set=nowhere", "eval set"),
    ("warmup_episodes=2000", "warmup_episodes"),
    ("env.physics.density_ratio=-1", "density_ratio"),
    ("env.task.c1=oops", "c1"),
    ("record_training=3", "record_training"),
])
def test_bad_config_fails_before_training_naming_the_key(compose_cfg, tmp_path, override, key):
    overrides = [override, "progress=false"]
    if "batch_size" in override:
        overrides.append("buffer.capacity=500")
    with pytest.raises(ConfigError, match=key.replace("[", r"\[")):
        Trainer(compose_cfg(*overrides), tmp_path)
    assert not (tmp_path / "checkpoint").exists()


def test_cli_errors_name_the_key():
    p = run_cli("aerorl.train", "buffer.capacity=0", "progress=false", "hydra.run.dir=/tmp/aerorl_bad_cfg")
    assert p.returncode == 2 and "buffer.capacity" in p.stderr
    p = run_cli("aerorl.train", "agent=ppo")
    assert p.returncode != 0 and "agent" in p.stderr and "sac" in p.stderr


def test_ensemble_members_have_their_own_outputs_and_seeds(compose_cfg, tmp_path):
    res = Trainer(compose_cfg("members=3", "episodes=3", "warmup_episodes=1", "progress=false", "seed=5"), tmp_path).run()
    assert [r["member_seed"] for r in res] == [5, 6, 7]
    for e in range(3):
        assert (tmp_path / f"member_{e:02d}" / "results.json").exists()
    # members start from different networks: their evaluation returns differ
    h = [read_csv(tmp_path / f"member_{e:02d}" / "eval.csv")[:, 4] for e in range(3)]
    assert not np.allclose(h[0], h[1])


def test_variable_target_run_tests_the_best_policy_on_every_set(compose_cfg, tmp_path):
    o = ["+experiment=bvar_lo", "episodes=3", "warmup_episodes=1", "progress=false"]
    (res,) = Trainer(compose_cfg(*o), tmp_path / "all").run()
    assert res["tested_policy"] == "best"
    assert {k: v["total"] for k, v in res["tests"].items()} == {"eval4": 4, "random100": 100, "eval11": 11, "ood": 6,
                                                                 "fixed": 1}
    assert res["test_set"] == "eval4"
    # a test set added at the end (Task 1's B, for Figure 19) leaves every other set's numbers as they were
    (fewer,) = Trainer(compose_cfg(*o, "env.test_sets=[eval4,random100,eval11,ood]"), tmp_path / "fewer").run()
    assert {k: v for k, v in res["tests"].items() if k != "fixed"} == fewer["tests"]


def test_evaluate_cli_reloads_the_policy(tmp_path):
    p = run_cli("aerorl.train", "episodes=2", "warmup_episodes=1", "progress=false", f"hydra.run.dir={tmp_path}")
    assert p.returncode == 0, p.stderr[-2000:]
    res = json.loads((tmp_path / "results.json").read_text())
    q = run_cli("aerorl.evaluate", str(tmp_path))
    assert q.returncode == (0 if res["won"] else 1), q.stderr
    assert f"mean return {res['test_return']:.2f}" in q.stdout
    assert (tmp_path / "test.png").exists()


def test_same_seed_same_results(compose_cfg, tmp_path):
    o = ["episodes=3", "warmup_episodes=1", "progress=false", "agent=td3", "seed=11"]
    a = Trainer(compose_cfg(*o), tmp_path / "a").run()[0]
    b = Trainer(compose_cfg(*o), tmp_path / "b").run()[0]
    assert a["test_return"] == b["test_return"]
    np.testing.assert_array_equal(read_csv(tmp_path / "a" / "eval.csv"), read_csv(tmp_path / "b" / "eval.csv"))


def test_sac_learns_to_reach_the_target(compose_cfg, tmp_path):
    """The learning test: SAC, fixed seed, Task 1 baseline, reaches B (paper: 20/20 at 1000 episodes)."""
    (res,) = Trainer(compose_cfg("agent=sac", "seed=0", "episodes=300", "progress=false", "checkpoint_every=0"), tmp_path).run()
    assert res["won"], res
    assert 108.0 < res["test_return"] < 111.0  # paper: a path that reaches B returns about 109-110


def test_readme_library_example_runs(tmp_path, monkeypatch):
    """The README's examples of the agents as a library, shortened: learn / save / load / predict,
    then the hand-written loop."""
    import re

    monkeypatch.chdir(tmp_path)  # the first example saves sac_pendulum.pt in the working directory
    src = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", src, re.S)
    first, loop = blocks[0], blocks[1]
    assert "agent.learn(20_000)" in first and "SAC.load(" in first and "predict(obs, deterministic=True)" in first
    ns = {}
    exec(first.replace("20_000", "1_100"), ns)
    assert ns["agent"].num_timesteps == 1_100 and ns["agent"].updates.item() == 100
    assert ns["action"].shape == (1,) and (tmp_path / "sac_pendulum.pt").is_file()
    assert "from aerorl.agents import SAC" in loop
    ns = {}
    exec(loop.replace("20_000", "1_100"), ns)
    assert ns["agent"].updates.item() > 0 and len(ns["buffer"]) == 1_100


def test_tensorboard_has_losses_every_n_steps_config_and_hparams(compose_cfg, tmp_path):
    """tb_loss_every=10: updates/* every 10 gradient steps; the config as text; the HParams tab's
    records with the final verdict as metrics; the documented per-episode names kept."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (res,) = Trainer(compose_cfg("agent=td3", "episodes=3", "warmup_episodes=1", "progress=false", "checkpoint_every=0",
                                 "tb_loss_every=10"), tmp_path).run()
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"train/return", "eval/return", "eval/won", "loss/critic", "loss/actor", "q/mean"} <= tags
    warm = int(np.loadtxt(tmp_path / "eval.csv", delimiter=",", skiprows=1, ndmin=2)[0, 1])  # steps of the warm-up episode
    steps = [e.step for e in acc.Scalars("updates/critic_loss")]
    assert steps == list(range(warm + 10, res["steps"] + 1, 10))
    assert "config/text_summary" in acc.Tags()["tensors"]
    assert {"_hparams_/experiment", "_hparams_/session_start_info"} <= set(acc.PluginTagToContent("hparams"))
    assert acc.Scalars("final/test_return")[-1].value == pytest.approx(res["test_return"], rel=1e-6)
    assert acc.Scalars("final/won")[-1].value == float(res["won"])


def test_tb_loss_every_is_validated(compose_cfg, tmp_path):
    for bad in ("-1", "1.5", "true"):
        with pytest.raises(ConfigError, match="tb_loss_every"):
            Trainer(compose_cfg(f"tb_loss_every={bad}", "progress=false"), tmp_path)


def test_ensemble_progress_bar_and_evaluate_of_the_top_directory(compose_cfg, tmp_path, capsys):
    """members=2: the bar counts both members' evaluations and shows won k/E, the mean and the min of
    their last evaluation returns; evaluate on the ensemble's top directory tests every member."""
    from aerorl import evaluate

    run = tmp_path / "ens"
    trainer = Trainer(compose_cfg("members=2", "episodes=2", "warmup_episodes=1", "progress=true", "checkpoint_every=0"), run)
    results = trainer.run()
    err = capsys.readouterr().err
    last = [np.loadtxt(run / f"member_0{e}" / "eval.csv", delimiter=",", skiprows=1, ndmin=2)[-1] for e in range(2)]
    returns, won = np.array([r[4] for r in last]), np.array([r[5] for r in last])
    assert "(2 members)" in err and "4/4" in err  # 2 members x 2 episodes
    want = {"won": f"{int((won == 1.0).sum())}/2", "eval_mean": f"{returns.mean():.1f}", "eval_min": f"{returns.min():.1f}"}
    assert trainer.bar.postfix() == want
    assert f"eval_mean={want['eval_mean']}" in err and f"eval_min={want['eval_min']}" in err
    code = evaluate.main([str(run)])
    out = capsys.readouterr().out
    assert "[member_00, 1/2]" in out and "[member_01, 2/2]" in out
    assert f"ensemble of 2 members in {run}: {sum(r['won'] for r in results)}/2 won" in out
    assert code == (0 if all(r["won"] for r in results) else 1)
    assert (run / "member_00" / "test.png").is_file() and (run / "member_01" / "test.png").is_file()
    assert evaluate.main([str(tmp_path)]) == 2  # no run there: the error names what a run directory holds
    assert "member_XX/" in capsys.readouterr().err


def test_multirun_says_job_k_of_n_and_logs_the_summary(tmp_path):
    sweep = tmp_path / "sweep"
    p = subprocess.run([sys.executable, "-m", "aerorl.train", "-m", "seed=0,1", "episodes=1", "warmup_episodes=0",
                        "progress=false", f"hydra.sweep.dir={sweep}"], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    for k, seed in ((1, 0), (2, 1)):
        job = sweep / f"episodes=1,seed={seed},warmup_episodes=0"
        log = (job / "train.log").read_text()
        assert f"job {k}/2: sac seed {seed}" in log
        assert f"sac seed {seed}: test return" in log and f"outputs in {job}" in log
        assert f"job {k}/2" in p.stdout


def test_task2_figure_pairs_paths_with_targets():
    """Each Task 2 path is drawn in its target's colour, the target labelled B_i."""
    import matplotlib.pyplot as plt

    from aerorl.plots import plot_trajectory

    fig, ax = plt.subplots()
    path = np.zeros((3, 5))
    path[:, 0] = [0.0, -0.01, -0.02]
    line = plot_trajectory(ax, path, [-0.02, 0.0], target_label="B2", color="tab:green", target_color=None)
    star = [ln for ln in ax.lines if ln.get_marker() == "*"][0]
    assert star.get_color() == line.get_color() == "tab:green"
    assert [t.get_text() for t in ax.texts] == ["A", "B2"]
    plt.close(fig)


def test_eval_records_keep_the_rows_and_the_best_policy_and_round_trip():
    from aerorl.training.records import EvalRecords

    rec, asked = EvalRecords(2), []

    def actor(tag):
        return lambda: asked.append(tag) or {"w": tag}

    rec.add(0, {"episode": 0, "steps": 10, "return": -3.0, "length": 10}, 5.0, 0.0, actor("a"))
    rec.add(0, {"episode": 1, "steps": 25, "return": -1.0, "length": 15}, 4.0, 0.0, actor("b"))  # lower: not the best
    rec.add(0, {"episode": 2, "steps": 35, "return": 2.0, "length": 10}, 9.0, 1.0, actor("c"))
    assert asked == ["a", "c"]  # the snapshot's actor is copied only where it is the best so far
    assert rec.best[0] == (9.0, 2, {"w": "c"}) and rec.best[1] == (-np.inf, -1, None)
    np.testing.assert_array_equal(rec.rows(0)[:, 1], [10, 25, 35])
    assert rec.rows(1).shape == (0, 6) and rec.slowest() == 0
    assert rec.last()[0] == (9.0, 1.0) and np.isnan(rec.last()[1]).all()
    other = EvalRecords(2)
    other.load_state_dict(rec.state_dict())
    assert other.history == rec.history and other.best == rec.best
    with pytest.raises(ValueError, match="records of 2 members, expected 3"):
        EvalRecords(3).load_state_dict(rec.state_dict())

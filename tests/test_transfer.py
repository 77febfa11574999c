"""Transfer: a member's networks copied between agents, ``init_from=<run dir>`` starting a run from a
finished run's final networks (by member seed), its refusals, and the zero-shot experiment's CFD
configuration (the cell's task kept, the physics replaced)."""

import json

import numpy as np
import pytest
import torch

from aerorl import run_format as rf
from aerorl.agents import DDPG, SAC, TD3
from aerorl.errors import ConfigError, FileFormatError
from aerorl.tensorfile import load_tensors
from aerorl.trainer import Trainer

AGENTS = [SAC, TD3, DDPG]


@pytest.mark.parametrize("cls", AGENTS)
def test_member_networks_move_one_member_into_another_agent(cls):
    src, dst = cls(5, 1, members=3, seed=1), cls(5, 1, members=2, seed=7)
    obs = np.random.default_rng(0).normal(size=(4, 5)).astype(np.float32)
    before = dst.act(np.stack([obs] * 2), deterministic=True)
    dst.load_member_networks(1, src.member_networks(2))
    after = dst.act(np.stack([obs] * 2), deterministic=True)
    np.testing.assert_array_equal(after[1], src.act(np.stack([obs] * 3), deterministic=True)[2])
    np.testing.assert_array_equal(after[0], before[0])  # the other member untouched
    assert not np.array_equal(before[1], after[1])
    for name, params in src.member_networks(2).items():  # critics and targets too (every module)
        for k, v in params.items():
            assert torch.equal(dst.member_networks(1)[name][k], v), (name, k)
    if cls is SAC:
        with torch.no_grad():
            src.log_alpha[2] = -3.0
        dst.load_member_networks(0, src.member_networks(2))
        assert float(dst.log_alpha.detach()[0]) == -3.0


@pytest.mark.parametrize("cls", AGENTS)
def test_bad_member_networks_are_refused_and_change_nothing(cls):
    src, dst = cls(5, 1, members=1, seed=1), cls(5, 1, members=1, seed=2)
    keep = dst.member_networks(0)
    nets = src.member_networks(0)
    bad_shape = {**nets, "actor": {k: v[..., :1] for k, v in nets["actor"].items()}}
    bad_value = {**nets, "critic": {k: torch.full_like(v, float("nan")) for k, v in nets["critic"].items()}}
    missing = {k: v for k, v in nets.items() if k != "critic_target"}
    for bad, match in ((bad_shape, "shape"), (bad_value, "NaN"), (missing, "critic_target")):
        with pytest.raises(ValueError, match=match):
            dst.load_member_networks(0, bad)
        for name, params in keep.items():
            for k, v in params.items():
                assert torch.equal(dst.member_networks(0)[name][k], v)


def run(tmp_path, compose_cfg, name, *overrides, learn=False):
    """A 2-episode run; without ``learn`` warm-up covers both (no gradient step: the final
    networks are the initial ones), with it the second episode makes gradient steps."""
    cfg = compose_cfg("episodes=2", f"warmup_episodes={1 if learn else 2}", "progress=false", "checkpoint_every=0",
                      "tb_loss_every=0", *overrides)
    Trainer(cfg, tmp_path / name).run()
    return tmp_path / name


def networks(path):
    return load_tensors(path)["networks"]


def same(a, b) -> bool:
    return all(torch.equal(a[n][k], b[n][k]) for n in a for k in a[n])


def test_init_from_starts_each_member_from_the_source_member_of_its_seed(tmp_path, compose_cfg):
    src = run(tmp_path, compose_cfg, "src", "agent=td3", "members=3", "seed=4", learn=True)
    files = [rf.member_dir(src, e, 3) / rf.NETWORKS for e in range(3)]
    assert all(f.is_file() for f in files)
    blob = load_tensors(files[0])
    assert blob["format"] == rf.NETWORKS_FORMAT and blob["algo"] == "td3" and blob["episode"] == 2
    dst = run(tmp_path, compose_cfg, "dst", "agent=td3", "members=2", "seed=5", f"init_from={src}")
    for e, j in ((0, 1), (1, 2)):  # member seeds 5 and 6 are the source's members 1 and 2
        assert same(networks(rf.member_dir(dst, e, 2) / rf.NETWORKS), networks(files[j]))
    fresh = run(tmp_path, compose_cfg, "fresh", "agent=td3", "members=2", "seed=5")  # the source's seeds, untrained
    assert not same(networks(rf.member_dir(fresh, 0, 2) / rf.NETWORKS), networks(files[1]))
    single = run(tmp_path, compose_cfg, "single", "agent=td3", "seed=6", f"init_from={src}")
    assert same(networks(single / rf.NETWORKS), networks(files[2]))


def test_init_from_refusals_name_the_key_or_the_file(tmp_path, compose_cfg):
    src = run(tmp_path, compose_cfg, "src", "agent=sac", "members=2", "seed=0")
    cases = [(("agent=sac", f"init_from={tmp_path / 'nowhere'}"), ConfigError, "init_from=.*config.yaml"),
             (("agent=td3", f"init_from={src}"), ConfigError, "that run trained sac"),
             (("agent=sac", "seed=1", "members=2", f"init_from={src}"), ConfigError, "member seeds 0..1, member 1 needs 2"),
             (("agent=sac", "agent.hidden_sizes=[8,8]", f"init_from={src}"), ConfigError, "hidden_sizes")]
    for overrides, exc, match in cases:
        with pytest.raises(exc, match=match):
            run(tmp_path, compose_cfg, "dst", *overrides)
    f = rf.member_dir(src, 1, 2) / rf.NETWORKS
    blob = load_tensors(f)
    blob["networks"]["actor"] = {k: v[..., :3] for k, v in blob["networks"]["actor"].items()}
    torch.save(blob, f)
    with pytest.raises(FileFormatError, match="do not fit") as err:
        run(tmp_path, compose_cfg, "dst2", "agent=sac", "seed=1", f"init_from={src}")
    assert err.value.path == str(f)
    torch.save({"format": "something else", "algo": "sac", "networks": {}}, f)
    with pytest.raises(FileFormatError, match="format"):
        run(tmp_path, compose_cfg, "dst3", "agent=sac", "seed=1", f"init_from={src}")


def test_zero_shot_configuration_keeps_the_cells_task_and_sets_the_solver(compose_cfg):
    from experiments.transfer import SOLVERS, cfd_config

    cell = compose_cfg("agent=ddpg", "+experiment=c2_1000", "members=20")
    for solver in SOLVERS:
        cfg = cfd_config(cell, solver)
        assert cfg.env.physics_model == "cfd" and cfg.env.task.c2 == 1000.0 and list(cfg.env.test_sets) == ["fixed"]
        assert cfg.members == 20 and cfg.agent.name == "ddpg"
        for k, v in SOLVERS[solver].items():
            assert cfg.env.cfd.solver[k] == v
    from omegaconf import OmegaConf

    from aerorl.cfd.grids import grid_name

    named = {sv: grid_name(OmegaConf.to_container(cfd_config(cell, sv).env.cfd.solver)) for sv in SOLVERS}
    assert named == {"c50": "c50", "c50_in200": "c50_in200", "gen1": "custom", "gen1_box6": "custom"}
    gen1 = cfd_config(cell, "gen1").env.cfd.solver
    assert (gen1.cells_per_chord, gen1.levels, gen1.ib_retraction, gen1.markers) == (50, 4, 2.0, "ends")
    assert cell.env.physics_model == "low_order"  # the cell's configuration is not changed


def test_the_closest_approach_is_measured_between_control_steps():
    """B = (0, 0): a path passing it at 0.3 between two points 1 apart (each 0.58 away) has its
    closest approach 0.3; a single point is its own distance; a repeated point is harmless."""
    from experiments.transfer import closest_approach

    assert closest_approach([[-0.5, 0.3], [0.5, 0.3]], [0.0, 0.0]) == pytest.approx(0.3)
    # the second segment, (-1, 1) + t (2, 1), is closest at t = 1/5: (-0.6, 1.2), at sqrt(1.8) (the points: sqrt(2), sqrt(5))
    assert closest_approach([[-2.0, 1.0], [-1.0, 1.0], [1.0, 2.0]], [0.0, 0.0]) == pytest.approx(np.sqrt(1.8))
    assert closest_approach([[3.0, 4.0]], [0.0, 0.0]) == pytest.approx(5.0)
    assert closest_approach([[3.0, 4.0], [3.0, 4.0], [0.0, 4.0]], [0.0, 0.0]) == pytest.approx(4.0)
    assert closest_approach([[1.0, -1.0], [1.0, 1.0]], [0.0, 0.0]) == pytest.approx(1.0)  # the segment's middle


def test_a_finished_run_is_archived_as_a_transfer_source_with_its_networks(tmp_path, compose_cfg):
    import json
    import tarfile

    from experiments.transfer import archive_source

    src = run(tmp_path, compose_cfg, "src", "agent=ddpg", "members=2", "seed=0")
    dest = archive_source(src, "baseline/ddpg", commit="abc1234", archive=tmp_path / "archive")
    with tarfile.open(dest) as tar:
        names = set(tar.getnames())
    for e in range(2):
        assert {f"member_{e:02d}/{rf.POLICY}", f"member_{e:02d}/{rf.NETWORKS}", f"member_{e:02d}/{rf.RESULTS}"} <= names
    prov = json.loads((tmp_path / "archive" / "baseline" / "ddpg.provenance.json").read_text())
    assert prov["commit"] == "abc1234" and prov["cpu"]
    with pytest.raises(FileNotFoundError, match="not a finished td3 run"):
        archive_source(src, "baseline/td3", archive=tmp_path / "archive")
    (rf.member_dir(src, 1, 2) / rf.NETWORKS).unlink()
    with pytest.raises(FileNotFoundError, match=r"members \[1\] hold no networks.pt"):
        archive_source(src, "baseline/ddpg", archive=tmp_path / "archive")


# ------------------------------------------------------------------ the study: experiments.reproduce transfer
def test_the_transfer_preset_trains_on_the_cfd_and_needs_init_from(compose_cfg):
    from aerorl.config_schema import validate

    cfg = compose_cfg("+experiment=transfer", "agent=td3")
    assert cfg.env.physics_model == "cfd" and cfg.warmup_episodes == 0 and cfg.episodes == 50
    with pytest.raises(ConfigError, match="init_from is missing"):
        validate(cfg, memory=None)
    ok = compose_cfg("+experiment=transfer", "agent=td3", "init_from=/runs/source/${agent.name}")
    assert validate(ok, memory=None)["init_from"] == "/runs/source/td3"


def _finish(cells: dict, key) -> None:
    """Fake a finished cell: the results.json of each of its members."""
    for p in cells[key][1]:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("{}")


def test_the_transfer_plan_trains_each_source_once_and_fine_tunes_from_finished_ones(tmp_path):
    import experiments.transfer as X

    cmds = X.source_commands(tmp_path, python="py")
    by = {c.presets[0]: c.argv for c in cmds}
    assert set(by) == {"baseline", "tune", "bvar_lo"}
    assert {"+experiment=baseline", "members=5", "seed=100", "agent=ddpg,td3,sac"} <= set(by["tune"])
    assert {"+experiment=bvar_lo", "members=20", "seed=0"} <= set(by["bvar_lo"])
    assert f"hydra.sweep.dir={tmp_path.resolve() / 'source' / 'tune'}" in by["tune"]
    # an archived source is restored, not retrained; a finished one is skipped
    (tmp_path / "out" / "source" / "baseline").mkdir(parents=True)
    (tmp_path / "out" / "source" / "baseline" / "sac.tar.xz").write_bytes(b"")
    _finish(X.source_cells(tmp_path), ("tune", "sac"))
    cmds = X.source_commands(tmp_path, archive=tmp_path / "out" / "source", python="py")
    assert {c.presets[0]: c.agents for c in cmds} == {"baseline": ["ddpg", "td3"], "tune": ["ddpg", "td3"],
                                                      "bvar_lo": ["ddpg", "td3", "sac"]}
    # fine-tuning waits for its source; then starts each member from the source member of its seed
    assert X.fine_tune_commands(tmp_path, "tune", ["ddpg"], python="py") == []
    (ft,) = X.fine_tune_commands(tmp_path, "tune", episodes=3, variant="lr", extra=["agent.actor_lr=1e-4"], python="py")
    assert ft.agents == ["sac"] and ft.presets == ["tune-lr"]
    assert {"+experiment=transfer", "members=5", "seed=100", "episodes=3", "agent.actor_lr=1e-4",
            f"init_from={tmp_path.resolve() / 'source' / 'tune'}/${{agent.name}}"} <= set(ft.argv)
    assert "warmup_episodes=2" not in ft.argv  # the preset's warm-up is 0: nothing to lower
    # one job per agent: its run directory, the members' seeds and its episodes (the deadline's projection)
    assert ft.job == tmp_path.resolve() / "fine_tune" / "tune-lr" / "sac" and f"hydra.run.dir={ft.job}" in ft.argv
    assert ft.seeds == [100, 101, 102, 103, 104] and ft.episodes == 3 and "-m" not in ft.argv[3:]  # a run, not a multirun
    _finish(X.fine_tune_cells(tmp_path, "tune", variant="lr"), ("tune-lr", "sac"))
    assert X.fine_tune_commands(tmp_path, "tune", variant="lr", python="py") == []
    assert len(X.fine_tune_commands(tmp_path, "tune", python="py")) == 1  # another variant: its own runs


def test_fine_tuning_jobs_run_in_slots_within_a_deadline(tmp_path, capsys):
    """--jobs N --stop-after D: an agent's job starts while its projection (seconds per member and CFD
    episode x members x episodes) ends in time; the figure is the median of the finished fine-tuning
    cells (archived provenance or runs here), else the CFD row's planning figure per trial and episode."""
    import experiments.transfer as X
    from experiments import reproduce as R
    from experiments.paper import CFD_EPISODES, CFD_TRIAL_CORE_H

    root, out = tmp_path / "runs", tmp_path / "out"
    for agent in X.AGENT_NAMES:
        _finish(X.source_cells(root), ("baseline", agent))
    assert X.member_episode_seconds(root, out) == (3600 * CFD_TRIAL_CORE_H["cfd"] / CFD_EPISODES,
                                                   "the CFD row's planning figure per trial and episode")
    (out / "fine_tune" / "tune-base").mkdir(parents=True)
    (out / "fine_tune" / "tune-base" / "ddpg.provenance.json").write_text(json.dumps({"wall_time_s": 1250.0}))
    assert X.member_episode_seconds(root, out)[0] == 1250.0 / (5 * 50)  # 5 tuning members, 50 episodes
    run = root / "fine_tune" / "tune-base" / "ddpg" / "member_00"  # the same cell's run here counts instead
    run.mkdir(parents=True)
    (run / "results.json").write_text(json.dumps({"wall_time": 1000.0, "members": 5, "episodes": 50}))
    assert X.member_episode_seconds(root, out) == (4.0, "median of 1 finished fine-tuning run(s) of transfer")
    # Task 2's preset: none of those counts; its own planning figure, then its finished jobs (5 members each)
    assert X.member_episode_seconds(root, out, "transfer_task2") == (3600 * CFD_TRIAL_CORE_H["bvar_cfd"] / CFD_EPISODES,
                                                                     "the Bvar^CFD row's planning figure per trial and episode")
    (out / "fine_tune" / "bvar_lo").mkdir(parents=True)
    (out / "fine_tune" / "bvar_lo" / "sac.provenance.json").write_text(json.dumps({"wall_time_s": 6000.0}))
    assert X.member_episode_seconds(root, out, "transfer_task2")[0] == 6000.0 / (5 * 100)
    job = root / "fine_tune" / "bvar_lo" / "td3" / "seeds_5-9" / "member_00"
    job.mkdir(parents=True)
    (job / "results.json").write_text(json.dumps({"wall_time": 4000.0, "members": 5, "episodes": 100}))
    assert X.member_episode_seconds(root, out, "transfer_task2") == (12.0, "median of 2 finished fine-tuning run(s) of transfer_task2")  # the upper of two

    def plan(hours):
        capsys.readouterr()
        assert R.main(["transfer", "--stages", "fine-tune", "--dry-run", "--jobs", "2", "--stop-after", f"{hours}h",
                       "--root", str(root), "--out", str(out)]) == 0
        return [x for x in capsys.readouterr().out.splitlines() if x.startswith(("[slot", "not started", "left"))]

    lines = plan(2.5)  # 20 members x 50 episodes x 4 s = 1.11 h a job: two slots, then the third ends at 2.22 h
    assert [x.split(":")[0] for x in lines] == ["[slot 0] ddpg seeds 0-19 (projected 1.11 h)",
                                                "[slot 1] td3 seeds 0-19 (projected 1.11 h)",
                                                "[slot 0] sac seeds 0-19 (projected 1.11 h)"]
    lines = plan(2.0)
    assert lines[2].startswith("not started: sac seeds 0-19 and the 0 job(s) after it: projected 1.11 h, 0.89 h left")
    assert lines[3].startswith("left for a later command: 1 job(s) (sac 0-19)")
    with pytest.raises(SystemExit):
        R.main(["transfer", "--stages", "fine-tune", "--stop-after", "soon", "--root", str(root), "--out", str(out)])


def test_a_cells_jobs_fly_as_one_batch_across_a_retired_setting_at_its_remaining_value(tmp_path, compose_cfg):
    """A CFD row's jobs written before a solver setting left the configuration (kernel: roma3) and
    after it are one configuration; a retired setting at another value, or any other difference,
    is refused naming the file."""
    from omegaconf import OmegaConf

    from experiments.transfer import cell_trials

    base = OmegaConf.to_container(compose_cfg("env=cfd", "agent=sac", "members=2"), resolve=False)

    def job(cell, seeds, **solver):
        d = cell / f"seeds_{seeds}"
        plain = {**base, "seed": int(seeds.split("-")[0]),
                 "env": {**base["env"], "cfd": {**base["env"]["cfd"], "solver": {**base["env"]["cfd"]["solver"], **solver}}}}
        d.mkdir(parents=True)
        OmegaConf.save(OmegaConf.create(plain), d / "config.yaml")
        for e in range(2):
            (d / f"member_{e:02d}").mkdir()
            (d / f"member_{e:02d}" / "results.json").write_text("{}")

    cell = tmp_path / "cfd" / "sac"
    job(cell, "0-1", kernel="roma3", jump_correction="none")  # as the row's first jobs wrote it
    job(cell, "2-3")
    cfg, trials = cell_trials(cell)
    assert int(cfg.members) == 4 and [t.parent.name for t in trials] == ["seeds_0-1"] * 2 + ["seeds_2-3"] * 2
    job(tmp_path / "hat", "0-1", kernel="hat")
    job(tmp_path / "hat", "2-3")
    with pytest.raises(ConfigError, match="kernel"):
        cell_trials(tmp_path / "hat")
    job(tmp_path / "other", "0-1", max_substeps=7)
    job(tmp_path / "other", "2-3")
    with pytest.raises(ConfigError, match="seeds_2-3/config.yaml: its configuration differs from seeds_0-1's"):
        cell_trials(tmp_path / "other")


def test_budget_statistics_read_each_members_evaluations(tmp_path):
    from experiments.transfer import budget_record

    won = {0: [0, 0, 1, 1, 0, 1], 1: [1, 1, 1, 1, 1, 1], 2: [0, 0, 0, 0, 0, 0]}
    dirs = []
    for e, w in won.items():
        d = tmp_path / f"member_{e:02d}"
        d.mkdir()
        rf.write_eval(d / rf.EVAL, [(k, 100 * (k + 1), 1.0, 100, 2.0, w[k]) for k in range(6)])
        dirs.append(d)
    rec = budget_record(dirs, budgets=(1, 3, 5, 10))
    # after exactly b episodes: the evaluation of episode b (row b - 1); 10 is past the runs
    assert rec["won_after"] == {"1": 1, "3": 2, "5": 1}
    assert rec["steps_to_first_win"] == [300, 100, None]
    assert rec["won_fraction"] == pytest.approx([1 / 3, 1 / 3, 2 / 3, 2 / 3, 1 / 3, 2 / 3], abs=1e-4)


def test_reproduce_transfer_tiny_end_to_end_and_restart(tmp_path, capsys, monkeypatch):
    """The real entry point: the tuning seeds' source (2 episodes, one agent) and its tuning run on a
    tiny CFD grid, archived and reported; a rerun trains nothing."""
    from experiments import reproduce as R

    tiny = {"cells_per_chord": 16, "nx": 64, "ny": 32, "levels": 2, "substeps": 1, "warmup_convective": 0.5,
            "center_x": 0.75, "diffusion": "explicit", "max_substeps": 24}
    over = [f"--override=env.cfd.solver.{k}={v}" for k, v in tiny.items()]
    over += [f"--override=env.cfd.cache_dir={tmp_path / 'cache'}", "--override=env.task.max_steps=5"]
    root, out = tmp_path / "runs", tmp_path / "out"
    args = ["transfer", "--stages", "sources,tune,report", "--sources", "tune", "--agents", "sac", "--episodes", "2",
            "--root", str(root), "--out", str(out), *over]
    assert R.main(args) == 0
    assert (out / "source" / "tune" / "sac.tar.xz").is_file() and (out / "source" / "tune" / "sac.provenance.json").is_file()
    assert not (out / "source" / "baseline").exists()  # --sources tune
    assert (out / "fine_tune" / "tune" / "sac.tar.xz").is_file()
    res = [rf.read_results(p) for p in sorted((root / "fine_tune" / "tune" / "sac").glob("member_*/results.json"))]
    assert [r["member_seed"] for r in res] == [100, 101, 102, 103, 104] and all(r["env"] == "cfd" for r in res)
    table = (out / "fine_tune.md").read_text()
    assert "| tune | sac | 5 |" in table and (out / "img" / "fine_tune_won_fraction.png").is_file()
    stamps = {p: p.stat().st_mtime_ns for p in (out / "source").rglob("*.tar.xz")}
    capsys.readouterr()
    assert R.main(args) == 0
    assert "aerorl.train" not in capsys.readouterr().out  # nothing retrained
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert R.main(["transfer", "--status", "--root", str(root), "--out", str(out), "--agents", "sac"]) == 0
    assert "fine-tune tune/sac: archived" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        R.main(["transfer", "--stages", "everything"])
    # the fine-tuned policies re-tested on another grid (here the same tiny one, under a name of its own)
    from experiments import transfer as TR

    monkeypatch.setitem(TR.SOLVERS, "tiny", tiny)
    monkeypatch.setenv("AERORL_CFD_CACHE", str(tmp_path / "cache"))
    assert TR.main(["retest", "tune/sac", "--solver", "tiny", "--archive", str(out / "fine_tune"), "--out", str(out)]) == 0
    got = json.loads((out / "retest" / "tune.sac.tiny.json").read_text())
    assert [t["member_seed"] for t in got["trials"]] == [100, 101, 102, 103, 104] and got["solver_settings"]["nx"] == 64
    assert [t["low_order_won"] for t in got["trials"]] == [r["won"] for r in res]  # their own final test, where they trained
    assert "| tune/sac | tiny |" in (out / "retest.md").read_text()


def test_the_cfd_task2_test_sets_are_the_low_order_ones_point_by_point(compose_cfg):
    """env=cfd_variable tests on the sets of env=low_order_variable, in the same order, and each set
    holds the same targets (random100 the same 100 seeded points, ood Table B1's six)."""
    from aerorl.envs import make_task
    from aerorl.envs.task import eval_set

    lo, cfd = compose_cfg("env=low_order_variable"), compose_cfg("env=cfd_variable")
    assert list(cfd.env.test_sets) == list(lo.env.test_sets) == ["eval4", "random100", "eval11", "ood", "fixed"]
    t_lo, t_cfd = make_task(lo.env), make_task(cfd.env)
    for name in lo.env.test_sets:
        a, b = eval_set(name, t_lo), eval_set(name, t_cfd)
        assert a.shape == b.shape and np.array_equal(a, b), name
    assert len(eval_set("random100", t_cfd)) == 100 and len(np.unique(eval_set("random100", t_cfd), axis=0)) == 100


def test_a_large_test_set_is_flown_in_chunks_with_the_same_results(compose_cfg):
    """test_policy: 3 members x 7 targets with at most 6 plates at once (chunks of 2 targets) gives
    the verdicts of the unchunked test and its returns and paths to round-off (the actors' forward
    pass rounds by its batch's shape: 8e-8 of the returns here), member-major (low-order model)."""
    from aerorl.agents import TD3
    from aerorl.envs import make_task
    from aerorl.envs.task import eval_set
    from aerorl.training import test_policy
    from aerorl.training.rollout import test_plates_cap

    cfg = compose_cfg("env=low_order_variable")
    task = make_task(cfg.env)
    agent = TD3(task.obs_dim, task.act_dim, members=3, seed=5)
    targets = eval_set("eval11", task)[:7]
    whole = test_policy(agent, task, cfg.env, {"s": targets}, np.random.default_rng(0))["s"]
    rngs = [np.random.default_rng(i) for i in range(21)]
    parts = test_policy(agent, task, cfg.env, {"s": targets}, rngs, max_plates=6)["s"]
    assert np.array_equal(whole["won"], parts["won"]) and np.allclose(whole["return"], parts["return"], rtol=1e-6, atol=0)
    assert all(np.allclose(a, b, rtol=0, atol=1e-7) for a, b in zip(whole["paths"], parts["paths"], strict=True))
    assert not np.allclose(whole["return"][0], whole["return"][1])  # the members differ: their order is tested
    assert test_plates_cap(cfg.env) is None and test_plates_cap(compose_cfg("env=cfd_variable").env) == 200


def test_the_task2_zero_shot_report_counts_in_the_papers_metrics(tmp_path):
    """eval4/random100: a trial counts when it reaches every target of the set; ood: per point
    (Table B1's labels, in order); beside the paper's Bvar^CFD row with Fisher's p."""
    import json

    from experiments import stats
    from experiments.transfer import task2_report

    d = tmp_path / "zero_shot_task2"
    d.mkdir()
    base = {"solver": "c50", "commit": "abc", "cpu": "AMD EPYC", "date": "2026-12-23", "wall_s": 60.0}
    eval4 = [{"low_order_won": [True] * 4, "cfd_won": [True, True, True, j != 0]} for j in range(3)]  # 2 of 3 win all
    (d / "bvar_lo.sac.c50.eval4.json").write_text(json.dumps({**base, "cell": "bvar_lo/sac", "test_set": "eval4",
                                                               "targets": [[0, 0]] * 4, "trials": eval4}))
    ood = [{"low_order_won": [True, False, True, True, True, True], "cfd_won": [j < 2, True, False, True, True, True]}
           for j in range(3)]
    (d / "bvar_lo.sac.c50.ood.json").write_text(json.dumps({**base, "cell": "bvar_lo/sac", "test_set": "ood",
                                                             "targets": [[0, 0]] * 6, "trials": ood}))
    rows = {r.split(" | ")[2]: r.split(" | ") for r in task2_report(tmp_path).splitlines() if r.startswith("| bvar_lo/sac")}
    assert rows["won_eval"][3:5] == ["3/3", "2/3 [{:.2f}, {:.2f}]".format(*stats.wilson(2, 3))]
    assert rows["won_eval"][5] == "20/20" and rows["won_eval"][6] == f"{stats.fisher_p(2, 3, 20, 20):.3f}"
    assert rows["won_eval"][7] == "11/12"
    assert rows["won_ood_y=+0.4c"][3:5] == ["3/3", "2/3 [{:.2f}, {:.2f}]".format(*stats.wilson(2, 3))]
    assert rows["won_ood_y=-0.4c"][3] == "0/3" and rows["won_ood_y=+0.6c"][4].startswith("0/3")
    assert (tmp_path / "zero_shot_task2.md").read_text().count("| bvar_lo/sac |") == 7


def test_a_source_archive_keeps_only_the_trajectories_a_figure_reads(tmp_path):
    import tarfile

    from experiments.archive import _write_tar
    from experiments.transfer import compact_source

    traj = ("set,target,target_x,target_y,step,x,y,u,v,beta,action\n"
            + "".join(f"{s},0,-0.02,0.002,{k},0,0,-10,0,0,0.5\n" for s in ("eval4", "random100", "eval11", "fixed", "ood")
                      for k in range(2)))
    dest = _write_tar([("member_00/test_trajectory.csv", traj.encode()), ("member_00/results.json", b'{"won": true}')],
                      tmp_path / "sac.tar.xz")
    assert compact_source(dest) is True
    with tarfile.open(dest) as tar:
        rows = tar.extractfile("member_00/test_trajectory.csv").read().decode().splitlines()
        assert tar.extractfile("member_00/results.json").read() == b'{"won": true}'
    assert rows[0].startswith("set,target") and [r.split(",")[0] for r in rows[1:]] == ["eval4"] * 2 + ["fixed"] * 2
    assert compact_source(dest) is False  # nothing left to drop: the file is not rewritten


def test_the_results_folder_keeps_its_size_rule():
    """docs/study.md: everything under docs/results stays under 60 MB."""
    from pathlib import Path

    results = Path(__file__).resolve().parent.parent / "docs" / "results"
    total = sum(f.stat().st_size for f in results.rglob("*") if f.is_file())
    assert total < 60 * 2 ** 20, f"docs/results holds {total / 2 ** 20:.1f} MB"


def test_the_status_names_the_archived_variants_of_a_fine_tuning_label(tmp_path):
    from experiments.transfer import study_status

    out = tmp_path / "out"
    for a in ("ddpg", "sac"):
        f = out / "fine_tune" / "tune-base" / f"{a}.tar.xz"
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_bytes(b"")
    text = study_status(tmp_path / "runs", out)
    assert "fine-tune tune-base (variant base): archived ddpg, sac of ddpg, td3, sac" in text
    assert "fine-tune tune/td3: 0/5 members finished" in text  # the label without a variant: not run
    assert "tune-base (variant" not in study_status(tmp_path / "runs", out, variant="base")  # shown as the cell itself


def test_a_task2_zero_shot_test_stopped_at_its_deadline_resumes_with_the_same_results(tmp_path, compose_cfg, monkeypatch):
    """Two untrained Task 2 policies on eval4 on a tiny grid, 4 plates at a time (2 chunks of 2
    targets): flown whole, then stopped after its first chunk (a deadline already past) and rerun
    from the kept chunk, the two give the same verdicts, returns, distances and paths; the kept
    chunks of another test are refused naming the file."""
    from omegaconf import OmegaConf

    from aerorl.agents import AGENTS
    from aerorl.envs import make_task
    from aerorl.tensorfile import save_tensors
    from aerorl.training import agent_kwargs, rollout
    from experiments import transfer
    from tests.test_cfd_row import TINY, pack_cell, results

    monkeypatch.setenv("AERORL_CFD_CACHE", str(tmp_path / "cache"))
    monkeypatch.setitem(transfer.SOLVERS, "tiny", dict(TINY))
    monkeypatch.setattr(rollout, "CFD_TEST_PLATES", 4)
    cfg = compose_cfg("env=low_order_variable", "agent=td3", "members=2", "seed=0", "env.task.max_steps=6")
    cell = tmp_path / "runs" / "bvar_lo" / "td3"
    cell.mkdir(parents=True)
    (cell / rf.CONFIG).write_text(OmegaConf.to_yaml(cfg, resolve=True))
    task = make_task(cfg.env)
    agent = AGENTS["td3"](task.obs_dim, task.act_dim, seed=3, **agent_kwargs(cfg))
    for e in range(2):
        m = rf.member_dir(cell, e, 2)
        m.mkdir()
        rf.write_results(m / rf.RESULTS, results("td3", e, False, 50.0, env="low_order", grid=None, episodes=2))
        save_tensors({"actor": agent.actor_state(e), "algo": "td3", "policy": "best", "episode": 1}, m / rf.POLICY)
    arch = tmp_path / "archive"
    pack_cell(cell, arch / "bvar_lo" / "td3.tar.xz")

    whole = transfer.zero_shot_task2("bvar_lo/td3", "tiny", "eval4", arch, log=lambda *_: None)
    part = tmp_path / "kept.partial.json"
    assert transfer.zero_shot_task2("bvar_lo/td3", "tiny", "eval4", arch, log=lambda *_: None, partial=part,
                                    deadline=0.0) is None
    assert list(json.loads(part.read_text())["chunks"]) == ["0"]  # the first chunk always flies, then the deadline
    resumed = transfer.zero_shot_task2("bvar_lo/td3", "tiny", "eval4", arch, log=lambda *_: None, partial=part)
    assert resumed["trials"] == whole["trials"] and len(whole["trials"][0]["cfd_won"]) == 4
    assert [p["chunks"] for p in resumed["parts"]] == [[0], [2]] and [p["chunks"] for p in whole["parts"]] == [[0, 2]]
    assert not np.allclose(whole["trials"][0]["cfd_returns"], whole["trials"][1]["cfd_returns"])  # members apart
    with pytest.raises(FileFormatError, match="kept for another test"):
        transfer.zero_shot_task2("bvar_lo/td3", "tiny", "ood", arch, log=lambda *_: None, partial=part)


def test_task2_fine_tuning_runs_in_jobs_of_five_seeds_from_the_bvar_lo_sources(tmp_path):
    """Task 2's setting (transfer_task2: CFD Task 2, 100 episodes) trains each agent's 20 Bvar^LO seeds
    in 4 jobs of 5 (the CFD row's layout seeds_A-B/member_XX), in (job, agent) order, each member
    from the source member of its seed; a finished job is not run again."""
    import experiments.transfer as X

    assert X.fine_tune_jobs("bvar_lo") == [(0, 4), (5, 9), (10, 14), (15, 19)] and X.fine_tune_jobs("baseline") is None
    for agent in ("td3", "sac"):
        _finish(X.source_cells(tmp_path), ("bvar_lo", agent))
    cmds = X.fine_tune_commands(tmp_path, "bvar_lo", ["td3", "sac"], python="py")
    assert [(c.agents[0], c.seeds[0], c.seeds[-1]) for c in cmds] == [(a, f, f + 4) for f in (0, 5, 10, 15) for a in ("td3", "sac")]
    c = cmds[3]  # sac, seeds 5-9
    assert c.job == tmp_path.resolve() / "fine_tune" / "bvar_lo" / "sac" / "seeds_5-9" and c.episodes == 100
    assert {"+experiment=transfer_task2", "members=5", "seed=5", f"hydra.run.dir={c.job}",
            f"init_from={tmp_path.resolve() / 'source' / 'bvar_lo'}/${{agent.name}}"} <= set(c.argv)
    cells = X.fine_tune_cells(tmp_path, "bvar_lo", ["sac"])
    results = cells[("bvar_lo", "sac")][1]
    assert len(results) == 20 and results[7] == c.job / "member_02" / "results.json"
    for p in results[5:10]:  # the job of seeds 5-9 finished
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text("{}")
    left = X.fine_tune_commands(tmp_path, "bvar_lo", ["sac"], python="py")
    assert [c.seeds[0] for c in left] == [0, 10, 15]


def test_the_task2_preset_is_the_task1_recipe_on_cfd_task2(compose_cfg):
    t1 = compose_cfg("+experiment=transfer", "agent=sac", "init_from=/src")
    t2 = compose_cfg("+experiment=transfer_task2", "agent=sac", "init_from=/src")
    assert (t2.env.name, t2.env.task.target, t2.env.eval_set, t2.env.physics_model, t2.episodes) == \
        ("cfd_variable", "variable", "eval4", "cfd", 100)
    same = ("warmup_episodes", "checkpoint_every", "init_from", "agent")
    assert all(t1[k] == t2[k] for k in same) and t1.env.cfd == t2.env.cfd
    assert list(t2.env.test_sets) == ["eval4", "fixed"]  # the final test: B and the 4 evaluation points


def test_reproduce_transfer_task2_fine_tuning_tiny_in_jobs_end_to_end(tmp_path, capsys, monkeypatch):
    """The real entry point on Task 2: a 4-member Bvar^LO source (2 low-order episodes), fine-tuned on
    a tiny CFD grid in 2 jobs of 2 members (2 CFD episodes, the 4-point evaluation after each),
    archived whole once both jobs finished, and reported in fine_tune.md's Task 2 table."""
    import dataclasses

    from experiments import reproduce as R
    from experiments import transfer as X

    monkeypatch.setitem(X.SOURCES, "bvar_lo", ("bvar_lo", 0, 4))
    monkeypatch.setitem(X.FINE_TUNE, "bvar_lo", dataclasses.replace(X.FINE_TUNE["bvar_lo"], job_members=2))
    tiny = {"cells_per_chord": 16, "nx": 64, "ny": 32, "levels": 2, "substeps": 1, "warmup_convective": 0.5,
            "center_x": 0.75, "diffusion": "explicit", "max_substeps": 24}
    over = [f"--override=env.cfd.solver.{k}={v}" for k, v in tiny.items()]
    over += [f"--override=env.cfd.cache_dir={tmp_path / 'cache'}", "--override=env.task.max_steps=5"]
    root, out = tmp_path / "runs", tmp_path / "out"
    args = ["transfer", "--stages", "sources,fine-tune-task2,report", "--sources", "bvar_lo", "--agents", "sac",
            "--episodes", "2", "--root", str(root), "--out", str(out), *over]
    assert R.main(args) == 0
    assert (out / "fine_tune" / "bvar_lo" / "sac.tar.xz").is_file()
    cell = root / "fine_tune" / "bvar_lo" / "sac"
    assert [d.name for d in sorted(cell.glob("seeds_*"))] == ["seeds_0-1", "seeds_2-3"]
    res = [rf.read_results(p) for p in sorted(cell.glob("seeds_*/member_*/results.json"))]
    assert [r["member_seed"] for r in res] == [0, 1, 2, 3]
    assert all(r["env"] == "cfd_variable" and set(r["tests"]) == {"eval4", "fixed"} for r in res)
    table = (out / "fine_tune.md").read_text()
    assert "## Task 2" in table and "| bvar_lo | sac | 4 |" in table
    capsys.readouterr()
    assert R.main(args) == 0
    assert "aerorl.train" not in capsys.readouterr().out  # nothing retrained


def test_a_task2_cell_is_retested_on_b_and_on_its_4_evaluation_points(tmp_path, monkeypatch):
    """retest: a fine-tuned Task 2 cell (bvar_lo/AGENT) flies B (OUT/retest, as a Task 1 cell) and its
    4 evaluation points (OUT/retest_task2); a Task 1 cell flies B alone; a done re-test is kept."""
    from experiments import transfer as X

    flown = []

    def b(cell, solver, archive):
        flown.append((cell, "fixed"))
        path = [[0.0, 0.0], [-0.02, 0.002]]
        return {"cell": cell, "solver": solver, "tolerance": 1e-4, "target": [-0.02, 0.002], "commit": "abc", "cpu": "x",
                "date": "d", "wall_s": 1.0, "trials": [{"member_seed": 0, "low_order_won": True, "low_order_return": 1.0,
                                                        "cfd_won": True, "cfd_return": 1.0, "cfd_distance_to_B": 0.0,
                                                        "cfd_path": path, "low_order_path": path}]}

    def eval4(cell, solver, test_set, archive):
        flown.append((cell, test_set))
        return {"cell": cell, "solver": solver, "test_set": test_set, "trials": []}

    monkeypatch.setattr(X, "zero_shot", b)
    monkeypatch.setattr(X, "zero_shot_task2", eval4)
    args = ["retest", "bvar_lo/sac", "tune-base/td3", "--archive", str(tmp_path / "ft"), "--out", str(tmp_path)]
    assert X.main(args) == 0
    assert flown == [("bvar_lo/sac", "fixed"), ("bvar_lo/sac", "eval4"), ("tune-base/td3", "fixed")]
    assert (tmp_path / "retest" / "bvar_lo.sac.c50_in200.json").is_file()
    assert (tmp_path / "retest_task2" / "bvar_lo.sac.c50_in200.eval4.json").is_file()
    assert not (tmp_path / "retest_task2" / "tune-base.td3.c50_in200.eval4.json").exists()
    flown.clear()
    assert X.main(args) == 0 and flown == []

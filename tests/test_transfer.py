"""Transfer: a member's networks copied between agents, ``init_from=<run dir>`` starting a run from a
finished run's final networks (by member seed), its refusals, and the zero-shot experiment's CFD
configuration (the cell's task kept, the physics replaced)."""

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
    assert cfd_config(cell, "default").env.cfd.solver.ib_retraction == 0.0
    assert cell.env.physics_model == "low_order"  # the cell's configuration is not changed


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

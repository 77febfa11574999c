"""Ensembles: E members in one process are E independent learners."""


import numpy as np
import pytest
import torch

from aerorl.agents import DDPG, SAC, TD3
from aerorl.trainer import Trainer


def read_csv(path):
    return np.genfromtxt(path, delimiter=",", skip_header=1, ndmin=2)


def batch(E, B=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"obs": torch.randn(E, B, 6, generator=g), "action": torch.rand(E, B, 1, generator=g) * 2 - 1,
            "reward": torch.randn(E, B, generator=g), "next_obs": torch.randn(E, B, 6, generator=g),
            "terminated": (torch.rand(E, B, generator=g) < 0.1).float()}


@pytest.mark.parametrize("cls,kw", [(DDPG, {}), (TD3, {"target_noise": 0.0}), (SAC, {})])
def test_batched_members_compute_what_single_agents_compute(cls, kw, monkeypatch):
    """An E = 3 agent whose members start as three single agents follows them update for update."""
    batches = [batch(3, seed=k) for k in range(6)]
    if cls is SAC:  # make SAC's sampling deterministic so that the two paths can be compared exactly
        monkeypatch.setattr(torch, "randn", lambda shape, generator=None, device=None, **k: torch.zeros(shape))
    singles = [cls(6, 1, seed=s, hidden_sizes=[16, 16], **kw) for s in (1, 2, 3)]
    ens = cls(6, 1, seed=0, hidden_sizes=[16, 16], members=3, **kw)
    with torch.no_grad():
        for name, mod in ens._modules().items():
            for p, *qs in zip(mod.parameters(), *(getattr(a, name).parameters() for a in singles)):
                p.copy_(torch.cat(qs, dim=0))
    for b in batches:
        ens.update(b)
        for e, a in enumerate(singles):
            a.update({key: v[e:e + 1] for key, v in b.items()})
    for name, mod in ens._modules().items():
        for p, *qs in zip(mod.parameters(), *(getattr(a, name).parameters() for a in singles)):
            torch.testing.assert_close(p, torch.cat(qs, dim=0), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("agent", ["sac", "td3"])
def test_perturbing_one_member_leaves_the_others_unchanged(compose_cfg, tmp_path, agent):
    """Member 1's rewards are altered inside the training environment; members 0 and 2 are bit-identical."""
    cfg = compose_cfg(f"agent={agent}", "members=3", "episodes=6", "warmup_episodes=2", "progress=false",
                      "checkpoint_every=0", "seed=4", "env.action_noise=0.1")
    ref = Trainer(cfg, tmp_path / "ref")
    ref.run()
    pert = Trainer(cfg, tmp_path / "pert")
    step = pert.train_env.step

    def perturbed_step(action, mask=None):
        out = list(step(action, mask))
        out[1] = out[1].copy()
        out[1][1] *= 3.0  # member 1 sees different rewards
        return tuple(out)

    pert.train_env.step = perturbed_step
    pert.run()
    def h(d, e):
        return read_csv(d / f"member_{e:02d}" / "eval.csv")

    for e in (0, 2):
        np.testing.assert_array_equal(h(tmp_path / "ref", e), h(tmp_path / "pert", e))
    assert not np.array_equal(h(tmp_path / "ref", 1), h(tmp_path / "pert", 1))


def test_single_member_is_the_single_run(compose_cfg, tmp_path):
    """members=1 is a single run: same outputs in the run directory itself, same numbers on a rerun."""
    o = ["agent=ddpg", "episodes=3", "warmup_episodes=1", "progress=false", "seed=2"]
    a = Trainer(compose_cfg(*o), tmp_path / "a").run()
    b = Trainer(compose_cfg(*o, "members=1"), tmp_path / "b").run()
    assert {**a[0], "wall_time": 0} == {**b[0], "wall_time": 0}
    assert (tmp_path / "a" / "results.json").exists() and not (tmp_path / "a" / "member_00").exists()

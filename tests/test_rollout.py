"""The one deterministic rollout: members on their own plates, stepwise or to the end."""

import numpy as np

from aerorl.agents import AGENTS
from aerorl.envs import make_physics
from aerorl.envs.batch import GliderBatch
from aerorl.envs.task import GliderTask, TaskConfig
from aerorl.training import rollout as R
from aerorl.training.rollout import Rollout


class EnvCfg(dict):
    __getattr__ = dict.get


def test_each_member_s_episodes_are_those_it_runs_alone():
    task = GliderTask(TaskConfig(target="variable"))
    env_cfg = EnvCfg(physics={}, task={}, action_noise=0.0)
    targets = task.sample_targets(np.random.default_rng(0), 3)
    ens = AGENTS["sac"](6, 1, seed=0, members=2, hidden_sizes=[8])
    both = R.test_policy(ens, task, env_cfg, {"s": targets}, np.random.default_rng(0))["s"]
    for e in range(2):
        alone = AGENTS["sac"](6, 1, seed=0, members=1, hidden_sizes=[8])
        alone.load_actor_state(0, ens.actor_state(e))
        one = R.test_policy(alone, task, env_cfg, {"s": targets}, np.random.default_rng(0))["s"]
        np.testing.assert_allclose(both["return"][e], one["return"][0], rtol=1e-6)
        assert (both["won"][e] == one["won"][0]).all()
        assert [len(p) for p in both["paths"][e * 3:(e + 1) * 3]] == [len(p) for p in one["paths"]]


def test_a_plate_started_later_runs_its_own_episode():
    task = GliderTask(TaskConfig())
    agent = AGENTS["ddpg"](6, 1, seed=1, members=1, hidden_sizes=[8])
    env = GliderBatch(task, make_physics(EnvCfg(physics={}, task={}), 2), 2)
    r = Rollout(env, members=1)
    b = np.tile(task.default_target(), (1, 1))
    r.start([0], b)
    for _ in range(5):
        r.step(agent)
    assert r.active.tolist() == [True, False]
    r.start([1], b)  # plate 1 starts five steps behind plate 0, with the same policy and target
    r.run(agent)
    assert not r.active.any() and r.code[0] == r.code[1] != 0
    assert r.ret[0] == r.ret[1]

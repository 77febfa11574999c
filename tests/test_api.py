"""The high-level agent API: SAC(env).learn(...), predict, save, SAC.load, members from a factory."""

from __future__ import annotations

import inspect

import gymnasium as gym
import numpy as np
import pytest
import torch

import aerorl
from aerorl.agents import DDPG, SAC, TD3
from aerorl.agents import io as agent_io
from aerorl.errors import ConfigError, FileFormatError

PENDULUM = "Pendulum-v1"


def pendulum():
    return gym.make(PENDULUM)


def params(agent):
    return torch.cat([agent.actor.flat, agent.critic.flat, agent.critic_target.flat])


@pytest.fixture(scope="module")
def learned(tmp_path_factory):
    """A SAC agent after a short learn on Pendulum-v1, and the file it saved."""
    agent = SAC(pendulum(), hidden_sizes=[16, 16], seed=0)
    agent.learn(300, learning_starts=100)
    path = tmp_path_factory.mktemp("api") / "sac.pt"
    agent.save(path)
    return agent, path


def test_learn_then_save_load_predict_equal(learned):
    agent, path = learned
    assert agent.num_timesteps == 300 and int(agent.updates[0]) == 200  # one gradient step per step past 100
    loaded = SAC.load(path)  # from the file alone: no agent built first
    assert type(loaded) is SAC and loaded.num_timesteps == 300 and loaded.cfg.hidden_sizes == [16, 16]
    np.testing.assert_array_equal(loaded.action_low, agent.action_low)
    obs = np.random.default_rng(1).uniform(-1, 1, size=(7, 3)).astype(np.float32)
    a, state = agent.predict(obs, deterministic=True)
    b, _ = loaded.predict(obs, deterministic=True)
    assert state is None and a.shape == (7, 1)
    np.testing.assert_array_equal(a, b)
    assert np.all(np.abs(a) <= 2.0)  # Pendulum's torque bounds
    single, _ = loaded.predict(obs[0], deterministic=True)
    np.testing.assert_array_equal(single, b[0])
    torch.testing.assert_close(params(agent), params(loaded), rtol=0, atol=0)
    # the RNG state comes back too: the same stochastic actions
    np.testing.assert_array_equal(SAC.load(path).predict(obs)[0], SAC.load(path).predict(obs)[0])


def test_the_file_holds_versions_and_plain_metadata(learned):
    _, path = learned
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "aerorl.agent" and raw["format_version"] == agent_io.FORMAT_VERSION
    assert raw["aerorl_version"] == aerorl.__version__
    import json

    meta = json.loads(raw["metadata"])
    assert meta["algo"] == "SAC" and meta["env_id"] == PENDULUM and meta["config"]["hidden_sizes"] == [16, 16]


def test_a_file_of_another_format_version_is_refused(learned, tmp_path):
    _, path = learned
    raw = torch.load(path, weights_only=True)
    raw["format_version"] = agent_io.FORMAT_VERSION + 1
    raw["aerorl_version"] = "9.9.9"
    torch.save(raw, tmp_path / "future.pt")
    with pytest.raises(FileFormatError, match=r"future\.pt.*format version 2 \(written by aerorl 9\.9\.9\)"):
        SAC.load(tmp_path / "future.pt")
    with pytest.raises(FileFormatError, match="future.pt"):
        SAC(3, 1, hidden_sizes=[16, 16]).load(tmp_path / "future.pt")
    # a bare state dict (no format entry) is not an agent file
    torch.save(SAC(3, 1).state_dict(), tmp_path / "bare.pt")
    with pytest.raises(FileFormatError, match=r"bare\.pt: not an agent file"):
        SAC.load(tmp_path / "bare.pt")


def test_load_refuses_another_algorithm_and_dispatches_from_the_base(learned):
    from aerorl.agents import OffPolicyAgent

    _, path = learned
    with pytest.raises(FileFormatError, match="holds a SAC agent, not a TD3"):
        TD3.load(path)
    assert type(OffPolicyAgent.load(path)) is SAC


def test_instance_load_keeps_loading_into_the_agent(learned):
    agent, path = learned
    other = SAC(3, 1, hidden_sizes=[16, 16], seed=5)
    assert other.load(path) is other
    torch.testing.assert_close(params(other), params(agent), rtol=0, atol=0)


@pytest.mark.parametrize("cls", [SAC, TD3, DDPG])
def test_public_signatures_and_docstrings(cls):
    sig = inspect.signature(cls.__init__)
    assert list(sig.parameters)[:3] == ["self", "env", "act_dim"] and "config" in sig.parameters
    assert sig.parameters["seed"].annotation in (int, "int")
    assert cls.__doc__ and len(cls.__doc__) > 100
    for name in ("learn", "predict", "save", "load"):
        assert getattr(cls, name).__doc__


def test_py_typed_is_there():
    from pathlib import Path

    assert (Path(aerorl.__file__).parent / "py.typed").is_file()


def test_members_learn_from_a_factory():
    agent = TD3(pendulum, members=2, hidden_sizes=[16, 16], seed=3)
    agent.learn(250, learning_starts=50, eval_freq=250, n_eval_episodes=1)
    ln = agent._learner
    assert len(ln.envs) == 2 and ln.envs[0] is not ln.envs[1]
    assert ln.buffer.size.tolist() == [250, 250]
    assert agent.updates.tolist() == [200, 200]
    assert len(ln.evaluations) == 1 and len(ln.evaluations[0]["returns"]) == 2
    first, second = agent.actor_state(0), agent.actor_state(1)
    assert any(not torch.equal(first[k], second[k]) for k in first)  # independent members
    obs = np.zeros((2, 3), dtype=np.float32)
    assert agent.predict(obs, deterministic=True)[0].shape == (2, 1)


def test_members_need_a_factory_and_bad_arguments_are_named():
    with pytest.raises(ConfigError, match="env=.*function returning a new env for members=2"):
        SAC(pendulum(), members=2).learn(10)
    with pytest.raises(ConfigError, match="total_steps"):
        SAC(pendulum()).learn(-1)
    with pytest.raises(ConfigError, match="env.action_space"):
        SAC(gym.make("CartPole-v1"))
    with pytest.raises(ConfigError, match="resume"):
        SAC(pendulum()).learn(10, resume=True)


def test_checkpoint_and_resume_continue_exactly(tmp_path):
    """A learn stopped at step 200 (a callback returns False) and resumed from its checkpoint ends
    as the uninterrupted learn (Pendulum's episodes are 200 steps: the restarted episode is a new one)."""
    kw = dict(learning_starts=50, checkpoint_dir=tmp_path / "ck", checkpoint_freq=100)
    whole = SAC(pendulum(), hidden_sizes=[16, 16], seed=2)
    whole.learn(300, learning_starts=50)
    cut = SAC(pendulum(), hidden_sizes=[16, 16], seed=2)
    cut.learn(300, callback=lambda ln: ln.num_timesteps < 200, **kw)
    assert cut.num_timesteps == 200
    resumed = SAC(pendulum(), hidden_sizes=[16, 16], seed=2)
    resumed.learn(300, resume=True, **kw)
    assert resumed.num_timesteps == 300
    torch.testing.assert_close(params(resumed), params(whole), rtol=0, atol=0)
    with pytest.raises(ConfigError, match="learning_starts"):
        SAC(pendulum(), hidden_sizes=[16, 16], seed=2).learn(300, resume=True, **{**kw, "learning_starts": 7})


def test_tensorboard_of_learn_has_losses_per_window_and_hparams(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    agent = SAC(pendulum(), hidden_sizes=[8], seed=0)
    agent.learn(260, learning_starts=50, tensorboard_log=tmp_path / "tb", log_interval=20, eval_freq=130, n_eval_episodes=1)
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    steps = [e.step for e in acc.Scalars("updates/critic_loss")]
    assert steps == list(range(70, 261, 20))  # every 20 gradient steps, from step 51 on
    assert {"train/return", "eval/return", "loss/critic", "final/eval_return"} <= set(tags)
    assert {"_hparams_/experiment", "_hparams_/session_start_info"} <= set(acc.PluginTagToContent("hparams"))

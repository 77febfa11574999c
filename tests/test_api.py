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


# --------------------------------------------------------------------- Stable-Baselines3's conventions
def test_learn_takes_total_timesteps_and_reset_num_timesteps():
    by_name = SAC(pendulum(), hidden_sizes=[8], seed=1)
    by_name.learn(total_timesteps=120, learning_starts=50)
    positional = SAC(pendulum(), hidden_sizes=[8], seed=1)
    positional.learn(120, learning_starts=50)
    assert by_name.num_timesteps == 120
    torch.testing.assert_close(params(by_name), params(positional), rtol=0, atol=0)
    # False (the default here): the count continues, every step past learning_starts updates
    positional.learn(total_timesteps=80, learning_starts=50, reset_num_timesteps=False)
    assert positional.num_timesteps == 200 and int(positional.updates[0]) == 70 + 80
    # True: counted from 0 again, so the first 50 steps are random again; the buffer is kept
    by_name.learn(total_timesteps=80, learning_starts=50, reset_num_timesteps=True)
    assert by_name.num_timesteps == 80 and int(by_name.updates[0]) == 70 + 30
    assert by_name._learner.buffer.size.tolist() == [200]
    with pytest.raises(TypeError, match="total_steps.*total_timesteps"):
        by_name.learn(10, total_timesteps=10)
    with pytest.raises(TypeError, match="total_timesteps"):
        by_name.learn()
    with pytest.raises(ConfigError, match="total_timesteps"):
        by_name.learn(total_timesteps=-5)
    with pytest.raises(ConfigError, match="reset_num_timesteps"):
        by_name.learn(10, reset_num_timesteps=True, resume=True, checkpoint_dir="unused")


@pytest.mark.parametrize("cls", [SAC, TD3, DDPG])
def test_the_policy_string_form_is_the_env_form(cls):
    sb3 = cls("MlpPolicy", pendulum(), hidden_sizes=[8], seed=3)
    ours = cls(pendulum(), hidden_sizes=[8], seed=3)
    assert sb3.env.spec.id == PENDULUM and sb3.members == 1
    torch.testing.assert_close(params(sb3), params(ours), rtol=0, atol=0)
    by_id = cls("MlpPolicy", PENDULUM, hidden_sizes=[8], seed=3)  # an env id, made with gymnasium.make
    assert by_id.env.spec.id == PENDULUM
    torch.testing.assert_close(params(by_id), params(ours), rtol=0, atol=0)
    assert cls(PENDULUM, members=2).env_factory is not None  # an id is a factory: members work
    with pytest.raises(ConfigError, match=rf"policy='CnnPolicy'.*{cls.__name__}\('MlpPolicy', env\)"):
        cls("CnnPolicy", pendulum())
    with pytest.raises(ConfigError, match=r"env=None.*after the policy name"):
        cls("MlpPolicy")
    with pytest.raises(ConfigError, match="registered Gymnasium id"):
        cls("MlpPolicy", "NoSuchEnv-v0")


def test_a_sync_vector_env_gives_one_member_per_sub_env():
    vec = gym.make_vec(PENDULUM, 2, vectorization_mode="sync")
    agent = SAC(vec, hidden_sizes=[8], seed=2)
    assert agent.members == 2 and agent.vector_env is vec
    agent.learn(120, learning_starts=50)
    ln = agent._learner
    assert ln.envs[0] is vec.envs[0] and ln.envs[1] is vec.envs[1]
    agent.learn(30, learning_starts=20)  # another learning_starts: the learner is built anew, same sub-envs
    assert agent._learner is not ln and [id(e) for e in agent._learner.envs] == [id(e) for e in vec.envs]
    # the same numbers as members from a factory
    factory = SAC(pendulum, members=2, hidden_sizes=[8], seed=2)
    factory.learn(120, learning_starts=50)
    factory.learn(30, learning_starts=20)
    torch.testing.assert_close(params(agent), params(factory), rtol=0, atol=0)
    assert SAC(gym.make_vec(PENDULUM, 3), members=3).members == 3
    assert SAC(gym.make_vec(PENDULUM, 1)).env_factory is None  # one sub-env: a single env
    with pytest.raises(ConfigError, match=r"members=3 is not allowed: 2, the vector env's num_envs"):
        SAC(vec, members=3)


def test_async_and_wrapped_vector_envs_are_refused_naming_the_alternatives():
    from gymnasium.wrappers.vector import RecordEpisodeStatistics

    wrapped = RecordEpisodeStatistics(gym.make_vec(PENDULUM, 2, vectorization_mode="sync"))
    with pytest.raises(ConfigError, match=r"vectorization_mode='sync'.*members=2"):
        SAC(wrapped)
    vec = gym.make_vec(PENDULUM, 2, vectorization_mode="async")
    try:
        with pytest.raises(ConfigError, match=r"env=AsyncVectorEnv.*vectorization_mode='sync'.*members=2"):
            SAC(vec)
    finally:
        vec.close()


def test_predict_names_the_expected_observation_shape():
    agent = SAC(pendulum(), hidden_sizes=[8])
    for bad in (np.zeros(5), np.zeros(6), np.zeros((4, 2))):
        with pytest.raises(ConfigError, match=r"obs.shape=.*expected \(3,\) .* or \(B, 3\)"):
            agent.predict(bad)
    assert agent.predict(np.zeros(3))[0].shape == (1,) and agent.predict(np.zeros((4, 3)))[0].shape == (4, 1)
    members = SAC(3, 1, members=2, hidden_sizes=[8])
    with pytest.raises(ConfigError, match=r"obs.shape=\(4, 3\).*expected \(2, 3\) .* or \(2, B, 3\)"):
        members.predict(np.zeros((4, 3)))
    with pytest.raises(ConfigError, match=r"obs.shape=\(3,\)"):
        members.act(np.zeros(3))
    assert members.predict(np.zeros((2, 5, 3)))[0].shape == (2, 5, 1)


def test_learn_threads_sets_torchs_thread_count_for_the_call():
    before = torch.get_num_threads()
    seen = []
    try:
        torch.set_num_threads(2)
        agent = SAC(pendulum(), hidden_sizes=[8])
        agent.learn(3, threads=1, callback=lambda ln: seen.append(torch.get_num_threads()))
        assert seen == [1, 1, 1] and torch.get_num_threads() == 2  # put back after the call
        seen.clear()
        agent.learn(2, threads=0, callback=lambda ln: seen.append(torch.get_num_threads()))
        assert seen == [2, 2]  # 0: left as it is
        with pytest.raises(ConfigError, match="threads"):
            agent.learn(2, threads=-1)
    finally:
        torch.set_num_threads(before)

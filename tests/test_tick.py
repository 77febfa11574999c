"""The one tick shared by the trainer and learn() (aerorl.training.tick), and the observers both
loops call (aerorl.training.observer: TensorBoard, the progress bar)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from aerorl.agents import TD3
from aerorl.buffers import ReplayBuffer
from aerorl.run_format import read_eval
from aerorl.training.observer import Observer
from aerorl.training.progress import evaluation_postfix
from aerorl.training.tick import Members, tick


class LineEnv:
    """E members on a line: o' = o + a, r = -|o'|; member e's episode ends after ``lengths[e]`` steps
    (terminated), and ``steps[e]`` counts the steps it was asked to make."""

    def __init__(self, lengths):
        self.lengths = np.asarray(lengths)
        self.t = np.zeros(len(lengths), dtype=int)
        self.o = np.zeros((len(lengths), 2), dtype=np.float32)
        self.steps = np.zeros(len(lengths), dtype=int)

    def step(self, a, mask=None):
        m = np.ones(len(self.t), dtype=bool) if mask is None else np.asarray(mask)
        self.o[m] += a[m]
        self.t[m] += 1
        self.steps += m
        r = -np.abs(self.o).sum(axis=1).astype(np.float64)
        term = m & (self.t >= self.lengths)
        return self.o.copy(), r, term, np.zeros_like(term), {}


def setup(E):
    agent = TD3(2, 2, seed=1, members=E, hidden_sizes=[8], batch_size=4)
    buffer = ReplayBuffer(64, 2, 2, E, generator=agent.generator)
    members = Members(E, agent.device)
    members.obs = np.zeros((E, 2), dtype=np.float32)
    return agent, buffer, members


def test_a_tick_explores_from_each_members_stream_stores_only_training_members_and_sums_their_returns():
    agent, buffer, members = setup(3)
    env = LineEnv([5, 5, 5])
    rng = [np.random.default_rng(10 + e) for e in range(3)]
    ref = [np.random.default_rng(10 + e) for e in range(3)]
    everyone = np.ones(3, dtype=bool)
    tick(agent, buffer, members, env, 4, training=everyone, explore=everyone, rng=rng, lockstep=True)
    first = [g.uniform(-1.0, 1.0, size=2).astype(np.float32) for g in ref]  # every member explored once
    np.testing.assert_array_equal(buffer.sample(1)["action"][:, 0].cpu().numpy(), np.stack(first))
    return0 = members.ep_return.copy()
    training = np.array([True, False, True])
    explore = np.array([True, True, False])
    seen = []
    r, term, trunc, learn, m = tick(agent, buffer, members, env, 4, training=training, explore=explore, rng=rng,
                                    lockstep=True, before_step=lambda a: seen.append(a.copy()))
    np.testing.assert_array_equal(seen[0][0], ref[0].uniform(-1.0, 1.0, size=2).astype(np.float32))  # its stream's next draw
    assert rng[1].uniform() == ref[1].uniform()  # member 1 does not train: nothing drawn from its stream
    assert env.steps.tolist() == [2, 1, 2]
    assert buffer.size.tolist() == [2, 1, 2]
    assert learn.tolist() == [False, False, True]  # training and not exploring
    assert m is not None  # lock-step: every tick updates (masked), whoever learns
    np.testing.assert_array_equal(members.ep_return, return0 + np.where(training, r, 0.0))
    assert members.ep_length.tolist() == [2, 1, 2]
    np.testing.assert_array_equal(members.obs, env.o)


def test_without_lockstep_the_members_update_together_or_not_at_all():
    agent, buffer, members = setup(2)
    env = LineEnv([9, 9])
    rng = [np.random.default_rng(e) for e in range(2)]
    before = [p.detach().clone() for p in agent.critic.parameters()]
    ones = np.ones(2, dtype=bool)
    *_, m = tick(agent, buffer, members, env, 4, training=ones, explore=np.array([False, True]), rng=rng, lockstep=False)
    assert m is None and all(torch.equal(a, b) for a, b in zip(before, agent.critic.parameters()))
    *_, m = tick(agent, buffer, members, env, 4, training=ones, explore=~ones, rng=rng, lockstep=False)
    assert m is not None and not all(torch.equal(a, b) for a, b in zip(before, agent.critic.parameters()))


def test_an_episode_ends_with_its_return_length_and_metric_means_and_the_next_starts_at_zero():
    agent, buffer, members = setup(1)
    env = LineEnv([3])
    rng = [np.random.default_rng(0)]
    rewards = []
    for _ in range(3):
        r, term, *_ = tick(agent, buffer, members, env, 1, training=np.ones(1, dtype=bool), explore=np.zeros(1, dtype=bool),
                           rng=rng, lockstep=False)
        rewards.append(r[0])
    assert term[0]
    stats = members.end_episode(0)
    assert stats["return"] == pytest.approx(sum(rewards), rel=1e-12) and stats["length"] == 3
    assert set(stats["metrics"]) >= {"critic_loss"}
    assert members.ep_return[0] == 0.0 and members.ep_length[0] == 0
    assert members.end_episode(0)["metrics"] == {}  # the means restart with the episode


def test_episode_metric_means_skip_nan_and_the_members_not_learning():
    """Each member's mean over its own gradient steps: a NaN entry (TD3's actor loss between actor
    updates) and a member outside the mask add nothing; a metric of one value counts for all;
    float32 sums as the agents' tensors would add them; the state round-trips."""
    from aerorl.training.metrics import EpisodeMetrics

    m = EpisodeMetrics(3, "cpu")
    m.add({"q": torch.tensor([1.0, 2.0, 3.0]), "actor_loss": torch.tensor([0.5, float("nan"), 7.0]), "alpha": 0.25},
          np.array([True, True, False]))
    m.add({"q": torch.tensor([0.1, 4.0, 5.0]), "actor_loss": torch.tensor([1.5, 2.5, 7.0]), "alpha": 0.75},
          np.array([True, True, True]))
    assert m.sums["q"].dtype == np.float32 and m.sums["q"][0] == np.float32(1.0) + np.float32(0.1)
    state = m.state_dict()
    again = EpisodeMetrics(3, "cpu")
    again.load_state_dict(state)
    for got in (m, again):
        assert got.pop(0) == {"q": float(np.float32(1.1)) / 2, "actor_loss": 1.0, "alpha": 0.5}
        assert got.pop(1) == {"q": 3.0, "actor_loss": 2.5, "alpha": 0.5}  # its NaN skipped
        assert got.pop(2) == {"q": 5.0, "actor_loss": 7.0, "alpha": 0.75}  # the first step masked out
        assert got.pop(0) == {}  # a fresh start


def test_members_state_round_trips():
    agent, buffer, members = setup(2)
    env = LineEnv([9, 9])
    tick(agent, buffer, members, env, 4, training=np.ones(2, dtype=bool), explore=np.zeros(2, dtype=bool),
         rng=[np.random.default_rng(e) for e in range(2)], lockstep=True)
    other = Members(2, agent.device)
    other.load_state_dict(members.state_dict())
    np.testing.assert_array_equal(other.obs, members.obs)
    np.testing.assert_array_equal(other.ep_return, members.ep_return)
    assert other.end_episode(1) == members.end_episode(1)


def test_the_bar_shows_one_members_or_an_ensembles_last_evaluations():
    assert evaluation_postfix(np.array([np.nan]), np.array([np.nan])) == {}
    assert evaluation_postfix(np.array([103.26]), np.array([1.0])) == {"eval_return": "103.3", "won": "yes"}
    assert evaluation_postfix(np.array([-4.0]), np.array([0.5])) == {"eval_return": "-4.0", "won": "no"}
    assert evaluation_postfix(np.array([-4.0]), np.array([np.nan])) == {"eval_return": "-4.0"}  # the env does not say
    got = evaluation_postfix(np.array([10.0, np.nan, 4.0]), np.array([1.0, np.nan, 0.0]))
    assert got == {"won": "1/3", "eval_mean": "7.0", "eval_min": "4.0"}
    assert evaluation_postfix(np.array([1.0, 3.0]), np.array([np.nan, np.nan])) == {"eval_mean": "2.0", "eval_min": "1.0"}


class Recording(Observer):
    def __init__(self):
        self.calls = {"ticked": 0, "updated": 0, "episode": [], "evaluation": [], "speed": 0, "close": 0}

    def ticked(self):
        self.calls["ticked"] += 1

    def updated(self, metrics, learn, steps):
        self.calls["updated"] += 1

    def episode(self, e, stats):
        self.calls["episode"].append((e, stats["steps"], stats["return"], stats["length"]))

    def evaluation(self, e, steps, score, won):
        self.calls["evaluation"].append((e, steps, score, won))

    def speed(self, e, steps, steps_per_second):
        self.calls["speed"] += 1

    def close(self):
        self.calls["close"] += 1


def test_the_trainer_tells_its_observers_each_episode_and_evaluation_of_eval_csv(compose_cfg, tmp_path):
    from aerorl.trainer import Trainer

    tr = Trainer(compose_cfg("members=2", "episodes=3", "warmup_episodes=1", "progress=false", "checkpoint_every=0"), tmp_path)
    rec = Recording()
    tr.observers.append(rec)
    tr.run()
    for e in range(2):
        h = read_eval(tmp_path / f"member_0{e}" / "eval.csv")
        got = np.array([c[1:] for c in rec.calls["episode"] if c[0] == e])
        np.testing.assert_allclose(got, np.stack([h["steps"], h["train_return"], h["train_length"]], axis=1), rtol=1e-12)
        got = np.array([c[1:] for c in rec.calls["evaluation"] if c[0] == e])
        np.testing.assert_allclose(got, np.stack([h["steps"], h["eval_return"], h["eval_won"]], axis=1), rtol=1e-12)
    last = read_eval(tmp_path / "member_00" / "eval.csv")["steps"][-1]
    assert rec.calls["close"] == 1 and rec.calls["ticked"] >= last
    assert rec.calls["updated"] > 0 and rec.calls["speed"] == 6


def test_learn_logs_through_the_same_observer_hooks(tmp_path, monkeypatch):
    """learn()'s TensorBoard observer gets every finished episode, with the step it ended at."""
    from aerorl.training import tblog

    got = []
    monkeypatch.setattr(tblog.TensorBoard, "episode", lambda self, e, stats: got.append((e, stats["steps"], stats["length"])))
    agent = TD3(gym.make("Pendulum-v1"), seed=0, hidden_sizes=[16], batch_size=16)
    agent.learn(450, learning_starts=100, tensorboard_log=tmp_path / "tb")
    assert got == [(0, 200, 200), (0, 400, 200)]  # Pendulum's episodes: 200 steps (truncated)
    assert agent._learner.episodes.tolist() == [2]

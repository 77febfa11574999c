"""``agent.learn(total_steps)``: the agents trained on any Gymnasium env with Box spaces.

The protocol is the trainer's, counted in steps instead of episodes: every member steps its own
env (E members: E envs from the agent's env factory) in lock-step; the first ``learning_starts``
steps take uniform random actions and make no gradient step, then each environment step is
followed by one gradient step of ``batch_size`` transitions per member from the member's FIFO
replay buffer. Critic targets bootstrap through time-limit truncation (``terminated`` alone stops
the bootstrap). Each episode of member e starts with ``env.reset(seed=s)``, s drawn from
(member seed, episode index), so that a run repeats and a resume restarts an episode exactly.

Evaluation (``eval_freq`` > 0): every ``eval_freq`` steps each member's deterministic policy
plays ``n_eval_episodes`` episodes on its evaluation env, started from the same seeds each time;
the mean return (and, where the env's last ``info`` has ``won``, the fraction won) is logged and
kept in :attr:`Learner.evaluations`.

TensorBoard (``tensorboard_log=DIR``; ``DIR/member_XX`` per member when E > 1): the trainer's
names (docs/outputs.md): ``train/return``, ``train/length`` per episode, ``eval/return`` and
``eval/won``, the per-episode means ``loss/critic``, ``loss/actor``, ``q/mean``, ``sac/*``, the
means over every ``log_interval`` gradient steps ``updates/*``, ``perf/steps_per_second``, and at
the end the hyper-parameters with ``final/eval_return`` for the HParams tab.

Checkpoints (``checkpoint_dir=DIR``): every ``checkpoint_freq`` steps, at the end, and on SIGTERM
or Ctrl-C, the agent, the replay buffer and this loop's counters and RNG states are written to
``DIR/checkpoint/`` with the trainer's checkpoint code (manifest of sha256, checked on reading).
``learn(..., checkpoint_dir=DIR, resume=True)`` continues from it to the total of the call that
wrote it; the episodes in progress restart (a Gymnasium env's state cannot be saved in general).

Callbacks: ``callback(learner)`` after every step (a callable or a list of them); returning
``False`` stops training. :class:`Learner` exposes ``agent``, ``num_timesteps``, ``episodes``,
``last_returns``, ``evaluations``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable, Sequence, Union

import numpy as np
import torch

from aerorl import run_format as rf
from aerorl.buffers import ReplayBuffer
from aerorl.errors import ConfigError, require
from aerorl.training import checkpoint
from aerorl.training.observer import notify
from aerorl.training.progress import ProgressBar
from aerorl.training.signals import CheckpointOnSignal
from aerorl.training.tblog import TensorBoard
from aerorl.training.tick import Members, tick

Callback = Callable[["Learner"], Union[bool, None]]

# the arguments a resume must repeat (they change the numbers)
RESUME_KEYS = ("learning_starts", "buffer_size")  # what a resumed learn() must repeat


def _as_int(value, key: str, low: int) -> int:
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool) and value >= low
    require(bool(ok), key, f"an integer >= {low}", value)
    return int(value)


def make_envs(env, members: int, what: str) -> list:
    """``members`` envs from ``env``: an env (members = 1 only) or a factory called once per member."""
    import gymnasium as gym

    if isinstance(env, gym.Env):
        require(members == 1, what, f"a function returning a new env for members={members} (one env per member), "
                "e.g. lambda: gymnasium.make('Pendulum-v1')", env)
        return [env]
    require(callable(env), what, "a Gymnasium env, or a function returning one", env)
    return [env() for _ in range(members)]


def _reset_seed(member_seed: int, episode: int, stream: int) -> int:
    return int(np.random.SeedSequence([member_seed, stream, episode]).generate_state(1)[0])


TRAIN_STREAM, EVAL_STREAM, ACTION_STREAM = 0, 1, 2


class GymMembers:
    """The members' Gymnasium envs behind the tick's env interface: ``step(a, mask)`` with actions in
    [-1, 1] (scaled to each env's bounds), float32 observations (E, obs_dim); an episode that ends
    is started again by the learner (:meth:`Learner.reset`)."""

    def __init__(self, envs: list, to_env: Callable[[np.ndarray], np.ndarray]):
        self.envs, self.to_env = envs, to_env

    def step(self, a: np.ndarray, mask=None):
        require(mask is None, "mask", "None: every member of learn() steps at every tick", mask)
        act = self.to_env(a)
        E = len(self.envs)
        rows, reward = [], np.zeros(E)
        term, trunc = np.zeros(E, dtype=bool), np.zeros(E, dtype=bool)
        for e, env in enumerate(self.envs):
            o2, r, te, tr, _ = env.step(act[e])
            rows.append(np.asarray(o2, dtype=np.float32).reshape(-1))
            reward[e], term[e], trunc[e] = float(r), te, tr
        return np.stack(rows), reward, term, trunc, None


class Learner:
    """The state of ``learn`` on an agent: its envs, replay buffer, counters and RNG streams (kept
    on the agent between calls, so that a second ``learn`` continues)."""

    def __init__(self, agent, buffer_size: int, learning_starts: int):
        self.agent = agent
        E = self.E = agent.members
        if agent.env_factory is not None:
            envs = [agent.env] + make_envs(agent.env_factory, E - 1, "env") if E > 1 else [agent.env]
        else:
            require(agent.env is not None, "env", "a Gymnasium env given to the agent (SAC(env, ...)) before learn()", None)
            envs = make_envs(agent.env, E, "env")
        self.envs = envs
        self.buffer_size, self.learning_starts = int(buffer_size), int(learning_starts)
        self.buffer = ReplayBuffer(self.buffer_size, agent.obs_dim, agent.act_dim, E, agent.device, generator=agent.generator)
        self.member_seeds = [agent.member_seed(agent.seed, e) for e in range(E)]
        self.rng = [np.random.default_rng(np.random.SeedSequence([s, ACTION_STREAM])) for s in self.member_seeds]
        self.gym = GymMembers(envs, self.to_env)
        self.members = Members(E, agent.device)  # observations (None: the episodes start at the next learn) ...
        self.episodes = np.zeros(E, dtype=np.int64)  # ... and completed training episodes
        self.last_returns = np.full(E, np.nan)  # each member's last finished training episode
        self.evaluations: list[dict] = []  # {"steps", "returns" (E,), "won" (E,) or None}
        self.eval_envs = None
        self.target = agent.num_timesteps

    @property
    def num_timesteps(self) -> int:
        return self.agent.num_timesteps

    # ------------------------------------------------------------------ envs
    def reset(self, e: int) -> np.ndarray:
        obs, _ = self.envs[e].reset(seed=_reset_seed(self.member_seeds[e], int(self.episodes[e]), TRAIN_STREAM))
        return np.asarray(obs, dtype=np.float32).reshape(-1)

    def start_episodes(self) -> None:
        self.members.obs = np.stack([self.reset(e) for e in range(self.E)])
        self.members.ep_return[:] = 0.0
        self.members.ep_length[:] = 0

    def to_env(self, a: np.ndarray) -> np.ndarray:
        ag = self.agent
        return ag.action_low + (a + 1.0) * 0.5 * (ag.action_high - ag.action_low)

    # ------------------------------------------------------------------ one step of every member
    def step(self, batch_size: int, observers=()) -> None:
        """One tick (:func:`aerorl.training.tick.tick`) of every member: at random and without a
        gradient step for the first ``learning_starts`` steps; an episode that ends starts again."""
        ag, E = self.agent, self.E
        explore = np.full(E, ag.num_timesteps < self.learning_starts)
        _, term, trunc, learn, m = tick(ag, self.buffer, self.members, self.gym, batch_size, training=np.ones(E, dtype=bool),
                                        explore=explore, rng=self.rng, lockstep=False)
        ag.num_timesteps += 1
        step = ag.num_timesteps
        if m is not None:
            notify(observers, "updated", m, learn, np.full(E, step))
        for e in np.flatnonzero(term | trunc):
            stats = {"steps": step, **self.members.end_episode(e)}
            self.last_returns[e] = stats["return"]
            notify(observers, "episode", e, stats)
            self.episodes[e] += 1
            self.members.obs[e] = self.reset(e)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, n_episodes: int) -> dict:
        """Each member's deterministic policy on its evaluation env, ``n_episodes`` episodes from
        the same seeds at every evaluation; {"steps", "returns" (E,), "won" (E,) or None}."""
        ag, E = self.agent, self.E
        returns, won = np.zeros((E, n_episodes)), np.full((E, n_episodes), np.nan)
        for i in range(n_episodes):
            obs = np.stack([np.asarray(env.reset(seed=_reset_seed(self.member_seeds[e], i, EVAL_STREAM))[0],
                                       dtype=np.float32).reshape(-1) for e, env in enumerate(self.eval_envs)])
            active = np.ones(E, dtype=bool)
            while active.any():
                with torch.no_grad():
                    a = ag.policy(torch.as_tensor(obs, device=ag.device).view(E, 1, -1), True).view(E, -1).cpu().numpy()
                act = self.to_env(a)
                for e in np.flatnonzero(active):
                    o2, r, te, tr, info = self.eval_envs[e].step(act[e])
                    obs[e] = np.asarray(o2, dtype=np.float32).reshape(-1)
                    returns[e, i] += float(r)
                    if te or tr:
                        active[e] = False
                        if isinstance(info, dict) and "won" in info:
                            won[e, i] = float(bool(info["won"]))
        result = {"steps": int(ag.num_timesteps), "returns": returns.mean(axis=1).tolist(),
                  "won": None if np.isnan(won).any() else won.mean(axis=1).tolist()}
        self.evaluations.append(result)
        return result

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        return {"learn": {"target": int(self.target), "num_timesteps": int(self.agent.num_timesteps),
                          "args": {"learning_starts": self.learning_starts, "buffer_size": self.buffer_size},
                          "rng": [g.bit_generator.state for g in self.rng], "evaluations": self.evaluations,
                          "last_returns": [None if np.isnan(x) else float(x) for x in self.last_returns]},
                "episodes": self.episodes.copy(), "agent": self.agent.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.agent.load_state_dict(state["agent"])
        plain = state["learn"]
        self.target = int(plain["target"])
        self.agent.num_timesteps = int(plain["num_timesteps"])
        for g, s in zip(self.rng, plain["rng"], strict=True):
            g.bit_generator.state = s
        self.evaluations = list(plain["evaluations"])
        self.last_returns = np.array([np.nan if x is None else x for x in plain["last_returns"]], dtype=np.float64)
        self.episodes = state["episodes"].copy()


def _callbacks(callback) -> list:
    if callback is None:
        return []
    cbs = list(callback) if isinstance(callback, (list, tuple)) else [callback]
    for cb in cbs:
        require(callable(cb), "callback", "a callable taking the Learner (or a list of them)", cb)
    return cbs


def _resume(learner: Learner, d: Path, args: dict) -> None:
    plain = checkpoint.read_meta(d)
    saved = (plain.get("learn") or {}).get("args", {})
    for k in RESUME_KEYS:
        if k in saved and saved[k] != args[k]:
            raise ConfigError(f"{k}={args[k]!r} is not allowed with resume=True: the checkpoint in {d} was written "
                              f"with {k}={saved[k]!r}; repeat it, or use a new checkpoint_dir")
    checkpoint.restore(d, plain, learner, learner.buffer, learner.agent.device, "a learn() checkpoint of this agent")


def learn(agent, total_steps: int, *, callback: Callback | Sequence[Callback] | None, eval_env: Any, eval_freq: int,
          n_eval_episodes: int, learning_starts: int, buffer_size: int, progress_bar: bool, tensorboard_log,
          log_interval: int, checkpoint_dir, checkpoint_freq: int, resume: bool) -> Learner:
    """Train ``agent`` for ``total_steps`` more environment steps per member (see the module's text).
    Every option is given: its default is :meth:`aerorl.agents.base.OffPolicyAgent.learn`'s, the one
    public signature.

    ``eval_env``: an env, or a factory (one env per member; required for members > 1); None: a new
    env of the training env's Gymnasium id (``gymnasium.make(env.spec)``) when ``eval_freq`` > 0.
    ``log_interval``: gradient steps per ``updates/*`` TensorBoard point (0: none).
    """
    total_steps = _as_int(total_steps, "total_steps", 0)
    eval_freq = _as_int(eval_freq, "eval_freq", 0)
    n_eval_episodes = _as_int(n_eval_episodes, "n_eval_episodes", 1)
    learning_starts = _as_int(learning_starts, "learning_starts", 0)
    buffer_size = _as_int(buffer_size, "buffer_size", 1)
    log_interval = _as_int(log_interval, "log_interval", 0)
    checkpoint_freq = _as_int(checkpoint_freq, "checkpoint_freq", 0)
    require(buffer_size >= agent.cfg.batch_size, "buffer_size", f"at least batch_size={agent.cfg.batch_size}", buffer_size)
    require(not resume or checkpoint_dir is not None, "resume", "True only with a checkpoint_dir", resume)
    cbs = _callbacks(callback)
    ln = agent._learner  # noqa: SLF001 - the agent keeps its learning state between calls
    if ln is None or ln.buffer_size != buffer_size or ln.learning_starts != learning_starts:
        ln = agent._learner = Learner(agent, buffer_size, learning_starts)
    E = agent.members
    ckpt_dir = None if checkpoint_dir is None else Path(checkpoint_dir)
    resumed = False
    if resume:
        d = checkpoint.find(ckpt_dir)
        if d is not None:
            _resume(ln, d, {"learning_starts": learning_starts, "buffer_size": buffer_size})
            resumed = True
    if not resumed:
        ln.target = agent.num_timesteps + total_steps
    if resumed or ln.members.obs is None:
        ln.start_episodes()
    if eval_freq:
        if eval_env is None:
            spec = getattr(ln.envs[0], "spec", None)
            require(spec is not None, "eval_env", "an env or an env factory (the training env has no Gymnasium id "
                    "to make one from)", None)
            import gymnasium as gym

            eval_env = lambda: gym.make(spec)  # noqa: E731
        if ln.eval_envs is None or eval_env is not getattr(ln, "_eval_source", None):
            ln.eval_envs, ln._eval_source = make_envs(eval_env, E, "eval_env"), eval_env
    observers = []
    tb = None
    if tensorboard_log is not None:  # the writers open now, dropping a resumed run's events after its checkpoint
        tb = TensorBoard([rf.member_dir(tensorboard_log, e, E) for e in range(E)],
                         lambda e: agent.num_timesteps + 1 if resumed else None, log_interval, agent.device)
        tb.writer(0)
        observers.append(tb)
    if progress_bar:
        observers.append(ProgressBar(ln.target, agent.num_timesteps, f"{type(agent).__name__} seed {agent.seed}"
                                     + (f" ({E} members)" if E > 1 else ""), "step", E))
    B = int(agent.cfg.batch_size)
    t0, start = time.perf_counter(), agent.num_timesteps
    stopped = False
    try:
        with CheckpointOnSignal(enabled=ckpt_dir is not None) as stop:
            while agent.num_timesteps < ln.target and not stopped:
                ln.step(B, observers)
                n = agent.num_timesteps
                if eval_freq and n % eval_freq == 0:
                    ev = ln.evaluate(n_eval_episodes)
                    for e in range(E):
                        notify(observers, "evaluation", e, n, ev["returns"][e], None if ev["won"] is None else ev["won"][e])
                if n % 1000 == 0:
                    rate = (n - start) / max(time.perf_counter() - t0, 1e-9)
                    for e in range(E):
                        notify(observers, "speed", e, n, rate)
                notify(observers, "ticked")
                for cb in cbs:
                    if cb(ln) is False:
                        stopped = True
                killed = stop.received is not None
                if ckpt_dir is not None and ((checkpoint_freq and n % checkpoint_freq == 0) or killed):
                    _save(ln, ckpt_dir)
                    if killed:
                        stop.pass_on()
        if ckpt_dir is not None:
            _save(ln, ckpt_dir)
        if tb is not None:
            _final_hparams(ln, tb)
    finally:
        notify(observers, "close")
    return ln


def _save(ln: Learner, d: Path) -> None:
    d.mkdir(parents=True, exist_ok=True)
    checkpoint.save(d, ln.state_dict(), ln.buffer)


def _final_hparams(ln: Learner, tb: TensorBoard) -> None:
    import dataclasses

    ag = ln.agent
    for e in range(ln.E):
        hp = {"agent": type(ag).__name__.lower(), "seed": ag.seed, "member_seed": ln.member_seeds[e], "members": ln.E,
              "env": getattr(getattr(ln.envs[e], "spec", None), "id", None) or type(ln.envs[e]).__name__,
              "learning_starts": ln.learning_starts, "buffer_size": ln.buffer_size,
              "agent_cfg": {k: v for k, v in dataclasses.asdict(ag.cfg).items() if k not in ("members", "device")}}
        metrics = {"train_return": ln.last_returns[e]} if np.isfinite(ln.last_returns[e]) else {}
        if ln.evaluations:
            metrics["eval_return"] = ln.evaluations[-1]["returns"][e]
            if ln.evaluations[-1]["won"] is not None:
                metrics["won"] = ln.evaluations[-1]["won"][e]
        if metrics:
            tb.hparams(e, hp, metrics, ag.num_timesteps)

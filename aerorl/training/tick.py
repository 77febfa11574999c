"""One tick of training, shared by the CLI trainer (:mod:`aerorl.training.loop`) and ``agent.learn()``
(:mod:`aerorl.training.learner`), and :class:`Members`, the state it advances.

In one tick every training member of the ensemble

1. acts: its stochastic policy's action a = pi(o), or (while it explores: the trainer's warm-up
   episodes, ``learn``'s first ``learning_starts`` steps) a uniform random action from its own
   numpy stream;
2. steps its plate (or env) with a: (o', r, terminated, truncated);
3. stores (o, a, r, o', terminated) in its FIFO replay buffer (truncation is not stored: its
   target bootstraps);
4. makes one gradient step on ``batch_size`` transitions of its buffer, unless it explores;
5. adds r to its episode's return and its update metrics to the episode's means.

The loops differ only around the tick: what ends an episode (the trainer's snapshot evaluation,
``learn``'s resets from seeds), when to evaluate and checkpoint, and what the observers log.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from aerorl.training.metrics import EpisodeMetrics


class Members:
    """E members' current observations and training episodes: ``obs`` (E, obs_dim), the return and
    length of each member's episode so far, and the means of its gradient steps' metrics."""

    def __init__(self, members: int, device):
        self.E = int(members)
        self.obs: np.ndarray | None = None
        self.ep_return = np.zeros(self.E)
        self.ep_length = np.zeros(self.E, dtype=np.int64)
        self.metrics = EpisodeMetrics(self.E, device)

    def end_episode(self, e: int) -> dict:
        """Member e's finished episode (its return, length and metric means); its next one starts at 0."""
        stats = {"return": float(self.ep_return[e]), "length": int(self.ep_length[e]), "metrics": self.metrics.pop(e)}
        self.ep_return[e], self.ep_length[e] = 0.0, 0
        return stats

    def state_dict(self) -> dict:
        return {"obs": self.obs, "episode_return": self.ep_return.copy(), "episode_length": self.ep_length.copy(),
                "metrics": self.metrics.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.obs = state["obs"].copy()
        self.ep_return = np.asarray(state["episode_return"], dtype=np.float64).copy()
        self.ep_length = np.asarray(state["episode_length"], dtype=np.int64).copy()
        self.metrics.load_state_dict(state["metrics"])


def gradient_step(agent, buffer, batch_size: int, learn: np.ndarray, lockstep: bool) -> dict | None:
    """One update of the members in ``learn``; its metrics, or None where none was made.

    ``lockstep`` (an ensemble whose members may be in different phases): every tick makes the same
    call, hence the same random draws and the same arithmetic, whatever the other members do; a
    member not learning now is masked out (its parameters, moments and targets stay bit-identical).
    Otherwise the members learn all together or not at all."""
    if lockstep:
        return agent.update(buffer.sample(batch_size), torch.as_tensor(learn, device=agent.device))
    if learn.all():
        return agent.update(buffer.sample(batch_size))
    return None


def tick(agent, buffer, members: Members, env, batch_size: int, *, training: np.ndarray, explore: np.ndarray,
         rng: list, lockstep: bool, before_step: Callable[[np.ndarray], None] | None = None):
    """Steps 1-5 above for the members in ``training`` (bool (E,)); ``explore`` (E,): who acts at
    random, from ``rng[e]``. ``env.step(a, mask)`` steps the members of ``mask`` (None: every one)
    with actions in [-1, 1]. ``before_step(a)`` sees the actions before the env does.

    Returns (r, terminated, truncated, learn, metrics): the env's (E,) arrays, who learned, and the
    update's metrics (None where no update was made)."""
    E = members.E
    with torch.no_grad():
        o = torch.as_tensor(members.obs, device=agent.device).view(E, 1, -1)
        a = agent.policy(o, deterministic=False).view(E, -1).cpu().numpy()
    for e in np.flatnonzero(explore & training):
        a[e] = rng[e].uniform(-1.0, 1.0, size=a.shape[1])
    mask = None if training.all() else training
    if before_step is not None:
        before_step(a)
    obs2, r, term, trunc, _ = env.step(a, mask)
    buffer.add(members.obs, a, r, obs2, term, mask)
    learn = training & ~explore
    m = gradient_step(agent, buffer, batch_size, learn, lockstep)
    if m is not None:
        members.metrics.add(m, learn)
    members.ep_return[training] += r[training]
    members.ep_length[training] += 1
    members.obs = obs2
    return r, term, trunc, learn, m

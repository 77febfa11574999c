"""Deterministic episodes of E members' policies on E * K plates: the one rollout behind the
snapshot evaluation during training, the final test and every re-test of a saved policy.

Plates are member-major: plate ``e * K + j`` is member e's j-th plate. A :class:`Rollout` advances
its plates one control step per :meth:`~Rollout.step` (so that the trainer can interleave it with
training), or to the end of their episodes with :meth:`~Rollout.run`.
"""

from __future__ import annotations

import numpy as np
import torch

from aerorl.envs import make_physics
from aerorl.envs.batch import GliderBatch
from aerorl.envs.task import WON


def deterministic_actions(agent, obs: np.ndarray, members: int, actor=None) -> np.ndarray:
    """The normalised deterministic actions (N, act_dim) of the agent's members (or of ``actor``,
    an :meth:`~aerorl.agents.base.OffPolicyAgent.actor_snapshot`) for plate observations (N, obs_dim)."""
    with torch.no_grad():
        o = torch.as_tensor(obs, device=agent.device).view(members, -1, obs.shape[-1])
        a = agent.policy(o, deterministic=True) if actor is None else agent.policy_with(actor, o, True)
        return a.view(len(obs), -1).cpu().numpy()


class Rollout:
    """Deterministic episodes on the plates of ``env`` (a :class:`GliderBatch` of members * K plates).

    Per plate: ``active`` (its episode runs), ``ret`` (return so far), ``code`` (outcome code of
    its ended episode, 0 while it runs); with ``record``, ``paths`` (the states) and ``actions``.
    """

    def __init__(self, env: GliderBatch, members: int, record: bool = False):
        self.env, self.members = env, int(members)
        self.per_member = env.n // self.members
        self.obs = env.observe()  # the plates' observations, from their last step or reset
        self.active = np.zeros(env.n, dtype=bool)
        self.ret = np.zeros(env.n)
        self.code = np.zeros(env.n, dtype=np.int8)
        self.record = record
        self.paths: list = [[] for _ in range(env.n)]
        self.actions: list = [[] for _ in range(env.n)]

    def start(self, idx, targets) -> None:
        """Reset plates ``idx`` to A with ``targets`` and start their episodes."""
        idx = np.asarray(idx)
        self.obs[idx] = self.env.reset(idx, targets)
        self.active[idx] = True
        self.ret[idx] = 0.0
        self.code[idx] = 0
        if self.record:
            for i in idx:
                self.paths[i], self.actions[i] = [self.env.state[i].copy()], []

    def step(self, agent, actor=None) -> None:
        """One control step of every active plate, with the members' deterministic actions."""
        a = deterministic_actions(agent, self.obs, self.members, actor)
        act = self.active.copy()
        self.obs, r, term, trunc, code = self.env.step(a, act)
        self.ret += r * act
        if self.record:
            for i in np.flatnonzero(act):
                self.paths[i].append(self.env.state[i].copy())
                self.actions[i].append(float(a[i, 0]))
        fin = act & (term | trunc)
        self.code[fin] = code[fin]
        self.active[fin] = False

    def run(self, agent, actor=None) -> None:
        """Step until every episode started has ended."""
        while self.active.any():
            self.step(agent, actor)

    def won(self) -> np.ndarray:
        return self.code == WON


# the most plates one test asks a CFD solver for at once (aerorl.cfd.solver.LIMITS["plates"] is 256):
# a larger set is flown in chunks of targets
CFD_TEST_PLATES = 200


def test_plates_cap(env_cfg) -> int | None:
    """The most plates a test of ``env_cfg`` flies at once: CFD_TEST_PLATES on the CFD, no limit
    on the low-order model (whose plates cost nothing to batch)."""
    model = env_cfg.get("physics_model", "low_order") if hasattr(env_cfg, "get") else "low_order"
    return CFD_TEST_PLATES if model == "cfd" else None


def test_policy(agent, task, env_cfg, test_sets: dict, rng, max_plates: int | None = None) -> dict:
    """Deterministic episodes of each of the agent's E members on every target of every test set.

    ``rng``: the action-noise Generator, or a list of E * Tmax of them (member e, target j uses
    ``rng[e * Tmax + j]``, Tmax the largest set), so that no member's noise depends on another.
    ``max_plates`` (default :func:`test_plates_cap`): a set of T targets with E * T above it is
    flown in chunks of consecutive targets, each chunk on physics of its own (E plates per target).

    Returns, per set: targets (T, 2), return (E, T), won (E, T), paths and actions (lists of
    E*T per-episode arrays, member-major).
    """
    out = {}
    E = agent.members
    cap = test_plates_cap(env_cfg) if max_plates is None else int(max_plates)
    for name, targets in test_sets.items():
        T = len(targets)
        chunk = T if cap is None else max(1, min(T, cap // E))
        ret, won = np.zeros((E, T)), np.zeros((E, T), dtype=bool)
        paths, actions = [None] * (E * T), [None] * (E * T)
        for j0 in range(0, T, chunk):
            js = np.arange(j0, min(j0 + chunk, T))
            plate_rng = rng
            if isinstance(rng, (list, tuple)):  # one generator per (member, target): rng[e * Tmax + j]
                t_max = len(rng) // E
                plate_rng = [rng[e * t_max + j] for e in range(E) for j in js]
            n = E * len(js)
            with GliderBatch(task, make_physics(env_cfg, n), n, float(env_cfg.action_noise), plate_rng) as env:
                rollout = Rollout(env, E, record=True)
                rollout.start(np.arange(n), np.tile(targets[js], (E, 1)))
                rollout.run(agent)
            ret[:, js], won[:, js] = rollout.ret.reshape(E, -1), rollout.won().reshape(E, -1)
            for e in range(E):
                for k, j in enumerate(js):
                    paths[e * T + j], actions[e * T + j] = rollout.paths[e * len(js) + k], rollout.actions[e * len(js) + k]
        out[name] = {"targets": targets, "return": ret, "won": won, "paths": paths, "actions": actions}
    return out

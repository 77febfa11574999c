"""N plates of the glider task stepped together: the vectorised form behind every environment.

``GliderBatch`` applies the task (:mod:`aerorl.envs.task`) to N plates advanced by one
:class:`~aerorl.envs.physics.Physics`, with array operations only. The Gymnasium environment is
its N = 1 case; the trainer uses it with one plate per ensemble member (and evaluation plates
beside them).

Seeding: a list of N numpy Generators, one per plate, so that each plate's target draws and
action noise depend on that plate alone.
"""

from __future__ import annotations

import numpy as np

from aerorl.envs.physics import Physics, restores_mid_episode
from aerorl.envs.task import RUNNING, GliderTask
from aerorl.errors import require


class GliderBatch:
    """N plates of the glider task; a context manager (closes its physics on exit).

    Args:
        task: the shared :class:`GliderTask`.
        physics: the :class:`~aerorl.envs.physics.Physics` advancing the N plates.
        n: number of plates.
        action_noise: std of the Gaussian noise on the pitch rate, fraction of ``pitch_rate_max``.
        rng: a list of N numpy Generators for target draws and action noise, plate i drawing
            from ``rng[i]`` (active plates only); None: N fresh unseeded ones. A lone Generator
            is still taken, as one stream drawn for all N plates at once, for the callers outside
            :mod:`aerorl.envs` whose recorded numbers come from it (``evaluate``, ``noise_robustness``).
    """

    def __init__(self, task: GliderTask, physics: Physics, n: int, action_noise: float = 0.0, rng=None):
        require(action_noise >= 0, "env.action_noise", "a standard deviation >= 0 (fraction of pitch_rate_max)", action_noise)
        require(isinstance(physics, Physics), "physics", "a Physics (aerorl.envs.physics: control_dt, last_forces, "
                "reset, advance, close)", type(physics).__name__)
        self.task, self.physics, self.n = task, physics, int(n)
        self.action_noise = float(action_noise)
        if rng is None:
            rng = [np.random.default_rng(s) for s in np.random.SeedSequence().spawn(self.n)]
        self.shared_rng = isinstance(rng, np.random.Generator)
        self.rng = [rng] if self.shared_rng else list(rng)
        require(self.shared_rng or len(self.rng) == self.n, "rng", f"a list of {self.n} Generators, one per plate", len(self.rng))
        self.state = task.initial_state(self.n)
        self.targets = np.tile(task.default_target(), (self.n, 1))
        self.rho0 = task.rho0(self.targets)
        self.steps = np.zeros(self.n, dtype=np.int64)
        self.physics.reset(self.state)

    def reset(self, idx, targets=None) -> np.ndarray:
        """Reset plates ``idx`` to A; place their targets (or draw them); return their observations."""
        idx = np.atleast_1d(np.asarray(idx, dtype=np.int64))
        if targets is None:
            if self.shared_rng:
                targets = self.task.sample_targets(self.rng[0], len(idx))
            else:
                targets = np.concatenate([self.task.sample_targets(self.rng[i], 1) for i in idx])
        self.targets[idx] = targets
        self.rho0[idx] = self.task.rho0(self.targets[idx])
        self.steps[idx] = 0
        s0 = self.task.initial_state(len(idx))
        self.state = self.physics.reset(s0, idx)
        return self.observe(idx)

    def observe(self, idx=None) -> np.ndarray:
        idx = slice(None) if idx is None else idx
        return self.task.observe(self.state[idx], self.targets[idx], self.rho0[idx])

    def step(self, action, mask=None):
        """Advance plates (all, or those where ``mask``) by one control step.

        ``action``: normalised actions (N, 1) in [-1, 1] (clipped). Returns obs (N, 6), reward (N,),
        terminated (N,), truncated (N,), outcome codes (N,); entries of masked-out plates are
        meaningless (zero reward, not done).
        """
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(self.n), -1.0, 1.0)
        beta_dot = a * self.task.cfg.pitch_rate_max
        if self.action_noise > 0:
            std = self.action_noise * self.task.cfg.pitch_rate_max
            if self.shared_rng:
                beta_dot = beta_dot + self.rng[0].normal(0.0, std, size=self.n)
            else:  # per plate, active plates only
                active_idx = range(self.n) if mask is None else np.flatnonzero(mask)
                beta_dot = beta_dot.copy()
                for i in active_idx:
                    beta_dot[i] += self.rng[i].normal(0.0, std)
        prev = self.state
        self.state = self.physics.advance(beta_dot, mask)
        reward, code = self.task.outcome(prev, self.state, self.targets, self.rho0)
        active = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        self.steps[active] += 1
        terminated = active & (code != RUNNING)
        truncated = active & ~terminated & (self.steps >= self.task.cfg.max_steps)
        reward = np.where(active, reward, 0.0)
        return self.observe(), reward, terminated, truncated, code

    def get_state(self) -> dict:
        return {"state": self.state.copy(), "targets": self.targets.copy(), "rho0": self.rho0.copy(), "steps": self.steps.copy()}

    def set_state(self, d: dict) -> None:
        """Restore plate states: exactly, on a physics whose reset restores a plate mid-episode (the
        low-order model). On one that does not (the CFD solver's flow), a plate is only restored
        where its episode starts (where the trainer checkpoints it): every plate is reset to A (one
        initial flow for all; a plate elsewhere is reset again before it is stepped) and the
        recorded states are kept."""
        self.targets, self.rho0, self.steps = d["targets"].copy(), d["rho0"].copy(), d["steps"].copy()
        if restores_mid_episode(self.physics):
            self.state = self.physics.reset(d["state"].copy())
        else:
            self.physics.reset(self.task.initial_state(self.n))
            self.state = np.asarray(d["state"], dtype=float).copy()

    def state_dict(self) -> dict:
        """:meth:`get_state` and the states of the random generators (JSON-able dicts)."""
        return {**self.get_state(), "rng": [g.bit_generator.state for g in self.rng]}

    def load_state_dict(self, d: dict) -> None:
        require(len(d["rng"]) == len(self.rng), "rng", f"states of {len(self.rng)} generators", len(d["rng"]))
        for g, s in zip(self.rng, d["rng"]):
            g.bit_generator.state = s
        self.set_state(d)

    def close(self) -> None:
        self.physics.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

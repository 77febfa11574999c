"""N plates of the glider task stepped together: the vectorised form behind every environment.

``GliderBatch`` applies the task (:mod:`aerorl.envs.task`) to N plates advanced by one physics
object, with array operations only. The Gymnasium environment is its N = 1 case; the trainer
uses it with one plate per ensemble member (and evaluation plates beside them).

Physics objects advance N plates (see :mod:`aerorl.envs.glider`). ``PlateList`` turns N
single-plate physics objects (e.g. N CFD solver clients) into one N-plate physics object.
"""

from __future__ import annotations

import numpy as np

from aerorl.envs.task import RUNNING, GliderTask
from aerorl.errors import require


def as_batched(physics, n: int = 1):
    """A physics object that advances N plates: batched ones as they are, a single plate in a PlateList."""
    if getattr(physics, "batched", False):
        return physics
    require(n == 1, "physics", "a batched physics object for more than one plate", n)
    return PlateList([physics])


class PlateList:
    """N single-plate physics objects seen as one N-plate physics object (``reset``/``advance``
    of each take and return arrays of one row)."""

    batched = True

    def __init__(self, plates: list):
        self.plates = list(plates)
        self.control_dt = self.plates[0].control_dt
        self.state = np.zeros((len(self.plates), 5))

    def reset(self, state, idx=None):
        idx = range(len(self.plates)) if idx is None else idx
        for j, i in enumerate(idx):
            self.state[i] = self.plates[i].reset(np.asarray(state)[j : j + 1])[0]
        return self.state.copy()

    def advance(self, beta_dot, mask=None):
        for i, p in enumerate(self.plates):
            if mask is None or mask[i]:
                self.state[i] = p.advance(np.asarray(beta_dot)[i : i + 1])[0]
        return self.state.copy()

    @property
    def last_forces(self):
        forces = [getattr(p, "last_forces", None) for p in self.plates]
        return None if any(f is None for f in forces) else np.concatenate([np.asarray(f) for f in forces])

    def close(self):
        for p in self.plates:
            p.close()


class GliderBatch:
    """N plates of the glider task.

    Args:
        task: the shared :class:`GliderTask`.
        physics: advances the N plates; ``reset(state, idx)`` and ``advance(beta_dot, mask)``.
        n: number of plates.
        action_noise: std of the Gaussian noise on the pitch rate, fraction of ``pitch_rate_max``.
        rng: numpy Generator for target draws and action noise, or a list of N Generators, one
            per plate: then each plate's draws depend on that plate alone (independent members).
    """

    def __init__(self, task: GliderTask, physics, n: int, action_noise: float = 0.0, rng=None):
        require(action_noise >= 0, "env.action_noise", "a standard deviation >= 0 (fraction of pitch_rate_max)", action_noise)
        self.task, self.physics, self.n = task, physics, int(n)
        self.action_noise = float(action_noise)
        self.rng = rng if rng is not None else np.random.default_rng()
        if isinstance(self.rng, (list, tuple)):
            require(len(self.rng) == self.n, "rng", f"one Generator or a list of {self.n}", len(self.rng))
        self.state = task.initial_state(self.n)
        self.targets = np.tile(task.default_target(), (self.n, 1))
        self.rho0 = task.rho0(self.targets)
        self.steps = np.zeros(self.n, dtype=np.int64)
        self.physics.reset(self.state)

    def reset(self, idx, targets=None) -> np.ndarray:
        """Reset plates ``idx`` to A; place their targets (or draw them); return their observations."""
        idx = np.atleast_1d(np.asarray(idx, dtype=np.int64))
        if targets is None:
            if isinstance(self.rng, (list, tuple)):
                targets = np.concatenate([self.task.sample_targets(self.rng[i], 1) for i in idx])
            else:
                targets = self.task.sample_targets(self.rng, len(idx))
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
            if isinstance(self.rng, (list, tuple)):  # per plate, active plates only
                active_idx = range(self.n) if mask is None else np.flatnonzero(mask)
                beta_dot = beta_dot.copy()
                for i in active_idx:
                    beta_dot[i] += self.rng[i].normal(0.0, std)
            else:
                beta_dot = beta_dot + self.rng.normal(0.0, std, size=self.n)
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
        """Restore plate states (exact for the low-order model; a CFD solver restarts its flow)."""
        self.targets, self.rho0, self.steps = d["targets"].copy(), d["rho0"].copy(), d["steps"].copy()
        self.state = self.physics.reset(d["state"].copy())

    def state_dict(self) -> dict:
        """:meth:`get_state` and the states of the random generators (JSON-able dicts)."""
        gens = self.rng if isinstance(self.rng, (list, tuple)) else [self.rng]
        return {**self.get_state(), "rng": [g.bit_generator.state for g in gens]}

    def load_state_dict(self, d: dict) -> None:
        gens = self.rng if isinstance(self.rng, (list, tuple)) else [self.rng]
        require(len(d["rng"]) == len(gens), "rng", f"states of {len(gens)} generators", len(d["rng"]))
        for g, s in zip(gens, d["rng"]):
            g.bit_generator.state = s
        self.set_state(d)

    def close(self):
        self.physics.close()

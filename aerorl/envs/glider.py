"""The Gymnasium environment of the glider task, over any physics model.

``GliderEnv`` is the task of :mod:`aerorl.envs.task` wired to a one-plate
:class:`~aerorl.envs.physics.Physics` (the interface every physics model implements):
``QuasiSteadyPhysics`` (low-order) and the CFD socket client implement it, and the environments
differ in nothing else. A model's ``last_forces`` (fluid force on the plate [N]), where it reports
one, is given in ``info["force"]``.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from aerorl.envs.batch import GliderBatch
from aerorl.envs.physics import Physics
from aerorl.envs.task import (
    BETA,
    LOST_BACKWARDS,
    LOST_PASSED,
    RUNNING,
    STATE_FIELDS,
    WON,
    GliderTask,
    TaskConfig,
    task_config,
)
from aerorl.errors import require

OUTCOMES = {RUNNING: "running", WON: "won", LOST_PASSED: "passed", LOST_BACKWARDS: "backwards"}


class GliderEnv(gym.Env):
    """Reach a target B from A = (0, 0) by controlling the pitch rate of a gliding flat plate.

    Observation: Box(6) of Eq. 5. Action: Box([-1, 1]), the pitch rate in units of
    ``task.pitch_rate_max``. Optional Gaussian action noise of std ``action_noise *
    pitch_rate_max`` is added to the pitch rate inside the environment (paper, Table 4).

    ``reset(options={"target": [x, y]})`` places B (metres); otherwise B is the fixed target
    (Task 1) or drawn in the ring (Task 2). ``terminated`` on won/lost, ``truncated`` after
    ``task.max_steps`` control steps (also lost, as in the paper). ``info`` carries ``won``,
    ``lost``, ``outcome`` (running, won, passed, backwards, truncated), the plate
    state (``x, y, u, v, beta``), ``target`` and ``time``.
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, physics: Physics, task: TaskConfig | dict | None = None, action_noise: float = 0.0,
                 render_mode: str | None = None):
        task = task_config(task)
        require(isinstance(physics, Physics), "physics", "a Physics (aerorl.envs.physics: control_dt, last_forces, "
                "reset, advance, close)", type(physics).__name__)
        require(action_noise >= 0, "env.action_noise", "a standard deviation >= 0 (fraction of pitch_rate_max)", action_noise)
        require(render_mode in (None, "rgb_array"), "render_mode", "None or 'rgb_array'", render_mode)
        self.task = GliderTask(task)
        self.physics = physics
        self.action_noise = float(action_noise)
        self.render_mode = render_mode
        # Generous finite bounds: |rho/k1|, |rho_dot/k2|, |v_theta/k3| and |beta| stay far below 1e3.
        high = np.array([1e3, 1.0, 1.0, 1e3, 1e3, 1e3], dtype=np.float32)
        low = -high
        low[0] = 0.0
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._batch = None
        self._path = []

    # ------------------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if self._batch is None or self._batch.rng[0] is not self.np_random:
            self._batch = GliderBatch(self.task, self.physics, 1, self.action_noise, [self.np_random])
        options = options or {}
        target = None
        if options.get("target") is not None:
            target = self.task.check_target(options["target"], "reset options['target']").reshape(1, 2)
        obs = self._batch.reset([0], target)[0]
        self._path = [self._batch.state[0].copy()]
        return obs, self._info(RUNNING)

    def step(self, action):
        if self._batch is None:
            raise RuntimeError("call reset() before step()")
        obs, reward, terminated, truncated, code = self._batch.step(np.asarray(action, dtype=np.float64).reshape(1, -1)[:, :1])
        self._path.append(self._batch.state[0].copy())
        info = self._info(int(code[0]))
        if truncated[0]:  # the paper counts reaching the step limit as lost
            info.update(lost=True, outcome="truncated")
        return obs[0], float(reward[0]), bool(terminated[0]), bool(truncated[0]), info

    def _info(self, code: int) -> dict:
        b = self._batch
        s = b.state[0]
        info = {name: float(s[i]) for i, name in enumerate(STATE_FIELDS)}
        info.update(won=code == WON, lost=code in (LOST_PASSED, LOST_BACKWARDS), outcome=OUTCOMES[code],
                    target=b.targets[0].copy(), time=int(b.steps[0]) * self.physics.control_dt, steps=int(b.steps[0]))
        forces = self.physics.last_forces
        if forces is not None:
            info["force"] = np.asarray(forces)[0].copy()
        return info

    @property
    def path(self) -> np.ndarray:
        """States (x, y, u, v, beta) visited since the last reset, shape (steps + 1, 5)."""
        return np.array(self._path)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from aerorl.plots import render_frame

        return render_frame(self.path, self._batch.targets[0], self.task.cfg.chord, self._batch.state[0, BETA])

    def close(self):
        self.physics.close()

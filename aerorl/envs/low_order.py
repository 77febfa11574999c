"""The glider task on the quasi-steady low-order model (the cheap end of the benchmark)."""

from __future__ import annotations

from aerorl.envs.glider import GliderEnv
from aerorl.envs.physics import Plate, low_order_physics
from aerorl.envs.task import TaskConfig, task_config
from aerorl.quasi_steady import PlateParams


class LowOrderGliderEnv(GliderEnv):
    """``GliderEnv`` with :class:`~aerorl.quasi_steady.QuasiSteadyPhysics`.

    Args:
        task: a :class:`TaskConfig` or a dict of its fields (target, rewards, tolerance, ...).
        physics: a :class:`PlateParams` or a dict of its fields (density_ratio, substeps, ...); the
            chord is the task's.
        action_noise: std of the Gaussian noise on the pitch rate, as a fraction of its maximum.
        target: shorthand for ``task["target"]``: ``"fixed"`` (Task 1) or ``"variable"`` (Task 2).
    """

    def __init__(self, task: TaskConfig | dict | None = None, physics: PlateParams | dict | None = None,
                 action_noise: float = 0.0, render_mode: str | None = None, target: str | None = None):
        task_cfg = task_config(task, target)
        super().__init__(low_order_physics(Plate.of(task_cfg), physics), task_cfg, action_noise, render_mode)

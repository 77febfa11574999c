"""Environments: the shared glider task over the low-order model and over the CFD solver.

The task is :mod:`aerorl.envs.task` (with ``make_task``), the physics interface, the plate and
``make_physics`` are :mod:`aerorl.envs.physics`, N plates stepped together :mod:`aerorl.envs.batch`,
the Gymnasium environment :mod:`aerorl.envs.glider` (over :mod:`~aerorl.envs.low_order` and
:mod:`~aerorl.envs.cfd`).

Registered Gymnasium ids (available after ``import aerorl``):

- ``aerorl/GliderFixedTarget-v0``: Task 1, B = (-2c, 0.2c), low-order model;
- ``aerorl/GliderVariableTarget-v0``: Task 2, B drawn in the ring at each reset, low-order model;
- ``aerorl/GliderFixedTargetCFD-v0``: Task 1 on the Navier-Stokes solver (:class:`~aerorl.envs.cfd.CfdGliderEnv`,
  which starts a solver server subprocess and stops it on ``close()``);
- ``aerorl/GliderVariableTargetCFD-v0``: Task 2 on the Navier-Stokes solver.

Every id truncates after 150 control steps (``spec.max_episode_steps``, the task's ``max_steps``).
``gymnasium.make("aerorl/GliderFixedTarget-v0", physics={"density_ratio": 150})`` passes its
keyword arguments to :class:`LowOrderGliderEnv`; ``gymnasium.make("aerorl/GliderFixedTargetCFD-v0",
cfd={"solver": {...}, "host": ...})`` to :class:`~aerorl.envs.cfd.CfdGliderEnv`. The CFD ids train on the
training grid ``c50`` of :mod:`aerorl.cfd.grids`; ``grid="c50_in200"`` selects the reference grid.
"""

from __future__ import annotations

import gymnasium as gym

from aerorl.envs.glider import GliderEnv
from aerorl.envs.low_order import LowOrderGliderEnv
from aerorl.envs.physics import PHYSICS_MODELS, Physics, Plate, PlateList, make_physics
from aerorl.envs.task import GliderTask, TaskConfig, make_task

__all__ = ["ENV_IDS", "PHYSICS_MODELS", "GliderEnv", "GliderTask", "LowOrderGliderEnv", "Physics", "Plate", "PlateList",
           "TaskConfig", "make_physics", "make_task", "register_envs"]


MAX_EPISODE_STEPS = TaskConfig.max_steps  # the paper's time limit
ENV_IDS = {
    "aerorl/GliderFixedTarget-v0": ("aerorl.envs.low_order:LowOrderGliderEnv", "fixed"),
    "aerorl/GliderVariableTarget-v0": ("aerorl.envs.low_order:LowOrderGliderEnv", "variable"),
    "aerorl/GliderFixedTargetCFD-v0": ("aerorl.envs.cfd:CfdGliderEnv", "fixed"),
    "aerorl/GliderVariableTargetCFD-v0": ("aerorl.envs.cfd:CfdGliderEnv", "variable"),
}


def register_envs() -> None:
    for env_id, (entry_point, target) in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry_point, kwargs={"target": target}, max_episode_steps=MAX_EPISODE_STEPS)


register_envs()

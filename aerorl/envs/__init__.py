"""Environments: the shared glider task over the low-order model and over the CFD solver.

Registered Gymnasium ids (available after ``import aerorl``):

- ``aerorl/GliderFixedTarget-v0``: Task 1, B = (-2c, 0.2c), low-order model;
- ``aerorl/GliderVariableTarget-v0``: Task 2, B drawn in the ring at each reset, low-order model;
- ``aerorl/GliderFixedTargetCFD-v0``: Task 1 on the Navier-Stokes solver (:class:`~aerorl.envs.cfd.CfdGliderEnv`,
  which starts a solver server subprocess and stops it on ``close()``);
- ``aerorl/GliderVariableTargetCFD-v0``: Task 2 on the Navier-Stokes solver.

Every id truncates after 150 control steps (``spec.max_episode_steps``, the task's ``max_steps``).
``gymnasium.make("aerorl/GliderFixedTarget-v0", physics={"density_ratio": 150})`` passes its
keyword arguments to :class:`LowOrderGliderEnv`; ``gymnasium.make("aerorl/GliderFixedTargetCFD-v0",
cfd={"solver": {...}, "host": ...})`` to :class:`~aerorl.envs.cfd.CfdGliderEnv`.
"""

from __future__ import annotations

import gymnasium as gym

from aerorl.envs.glider import GliderEnv
from aerorl.envs.low_order import LowOrderGliderEnv
from aerorl.envs.task import GliderTask, TaskConfig
from aerorl.errors import require

__all__ = ["ENV_IDS", "GliderEnv", "GliderTask", "LowOrderGliderEnv", "TaskConfig", "make_physics", "make_task", "register_envs"]

PHYSICS_MODELS = ("low_order", "cfd")


def _plain(node) -> dict:
    try:
        from omegaconf import OmegaConf

        if OmegaConf.is_config(node):
            return OmegaConf.to_container(node, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return dict(node or {})


def make_task(env_cfg) -> GliderTask:
    """The shared task from an ``env`` config node (its ``task`` mapping of TaskConfig fields)."""
    task = _plain(env_cfg.get("task"))
    unknown = sorted(set(task) - set(TaskConfig.__dataclass_fields__))
    require(not unknown, "env.task", f"keys among {sorted(TaskConfig.__dataclass_fields__)}", unknown)
    return GliderTask(TaskConfig(**task))


def make_physics(env_cfg, n: int):
    """A physics object advancing ``n`` plates, from an ``env`` config node.

    ``env.physics_model``: ``low_order`` (the quasi-steady model, ``env.physics`` holds PlateParams
    fields) or ``cfd`` (one Navier-Stokes solver client per plate, see :mod:`aerorl.envs.cfd`).
    """
    from aerorl.quasi_steady import PlateParams, QuasiSteadyPhysics

    model = env_cfg.get("physics_model", "low_order")
    require(model in PHYSICS_MODELS, "env.physics_model", f"one of {PHYSICS_MODELS}", model)
    if model == "cfd":
        from aerorl.envs.cfd import make_cfd_physics

        return make_cfd_physics(env_cfg, n)
    phys = _plain(env_cfg.get("physics"))
    unknown = sorted(set(phys) - set(PlateParams.__dataclass_fields__))
    require(not unknown, "env.physics", f"keys among {sorted(PlateParams.__dataclass_fields__)}", unknown)
    params = PlateParams(**phys)
    chord = _plain(env_cfg.get("task")).get("chord", TaskConfig.chord)
    require(params.chord == chord, "env.physics.chord", f"equal to env.task.chord={chord}", params.chord)
    return QuasiSteadyPhysics(params)


MAX_EPISODE_STEPS = 150  # TaskConfig.max_steps: the paper's time limit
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

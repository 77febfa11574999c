"""The glider task on the Navier-Stokes solver, coupled through a socket (docs/cfd.md).

``CfdGliderEnv`` is :class:`~aerorl.envs.glider.GliderEnv` whose physics is a
:class:`~aerorl.cfd.client.CfdClientPhysics`: each control step is a round trip to a CFD server
speaking the protocol of docs/cfd_protocol.md. By default the environment starts its own server
(a subprocess on a free loopback port) and stops it on ``close()`` (or at the end of a ``with``
block); ``cfd={"host": ..., "port": ...}`` connects to a running server instead (ours, or
another code implementing the protocol). ``make_cfd_physics`` gives the trainer N plates on one
connection (:class:`~aerorl.cfd.client.CfdBatchPhysics`): one request and one reply per tick.

The ``cfd`` mapping (also ``env.cfd`` in the Hydra config):

    solver:           CfdParams fields (grid, Reynolds number, density ratio, ...); chord and
                      speed0 are the task's (:class:`~aerorl.envs.physics.Plate`): leave them out.
                      The Gymnasium env puts them over its ``grid`` (default the training grid c50)
    host, port:       a running server; host null starts one
    start_timeout, connect_timeout, step_timeout, reset_timeout:  seconds (see CfdBatchPhysics)
    token:            the server's shared secret (default $AERORL_CFD_TOKEN)
    cache_dir:        initial-flow cache of a started server (default ~/.cache/aerorl/cfd)
    threads:          numpy/BLAS threads of a started server
"""

from __future__ import annotations

from aerorl.cfd.client import CfdClientPhysics
from aerorl.cfd.grids import GRIDS, TRAINING
from aerorl.errors import require
from aerorl.envs.glider import GliderEnv
from aerorl.envs.physics import Plate, cfd_keys, cfd_settings, make_physics
from aerorl.envs.task import TaskConfig, config_dict, task_config

__all__ = ["CfdGliderEnv", "cfd_keys", "make_cfd_physics"]


def make_cfd_physics(env_cfg, n: int):
    """:func:`~aerorl.envs.physics.make_physics` of an ``env`` node, on the CFD solver whatever its
    ``physics_model``: ``n`` plates on one connection to one server."""
    return make_physics({**config_dict(env_cfg, "env"), "physics_model": "cfd"}, n)


class CfdGliderEnv(GliderEnv):
    """``GliderEnv`` over the Navier-Stokes solver, through a socket.

    Args:
        task: a :class:`TaskConfig` or a dict of its fields.
        cfd: the ``cfd`` mapping described in the module docstring.
        grid: the named grid of :mod:`aerorl.cfd.grids` under ``cfd["solver"]`` (whose own grid keys
            override it): ``c50``, the training grid, by default; ``c50_in200``, the reference grid.
        action_noise, render_mode: as for :class:`GliderEnv`.
        target: shorthand for ``task["target"]`` (``"fixed"`` or ``"variable"``).
    """

    def __init__(self, task: TaskConfig | dict | None = None, cfd: dict | None = None, action_noise: float = 0.0,
                 render_mode: str | None = None, target: str | None = None, grid: str = TRAINING):
        task_cfg = task_config(task, target)
        plate = Plate.of(task_cfg)
        require(grid in GRIDS, "grid", f"a named CFD grid: one of {sorted(GRIDS)}", grid)
        cfd = config_dict(cfd, "env.cfd")
        cfd["solver"] = {**GRIDS[grid], **config_dict(cfd.get("solver"), "env.cfd.solver")}
        solver, conn = cfd_settings(plate, cfd)
        physics = CfdClientPhysics(solver, plate=plate, **conn)
        try:
            super().__init__(physics, task_cfg, action_noise, render_mode)
        except BaseException:
            physics.close()
            raise

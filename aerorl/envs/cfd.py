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
                      speed0 default to the task's and must agree with it
    host, port:       a running server; host null starts one
    start_timeout, connect_timeout, step_timeout, reset_timeout:  seconds (see CfdBatchPhysics)
    token:            the server's shared secret (default $AERORL_CFD_TOKEN)
    cache_dir:        initial-flow cache of a started server (default ~/.cache/aerorl/cfd)
    threads:          numpy/BLAS threads of a started server
"""

from __future__ import annotations

import dataclasses

from aerorl.cfd.client import CfdBatchPhysics, CfdClientPhysics
from aerorl.cfd.solver import CfdParams
from aerorl.envs import _plain
from aerorl.envs.glider import GliderEnv
from aerorl.envs.task import TaskConfig
from aerorl.errors import require

CFD_KEYS = ("solver", "host", "port", "start_timeout", "connect_timeout", "step_timeout", "reset_timeout", "cache_dir", "threads",
            "token")
_SOLVER_FIELDS = {f.name for f in dataclasses.fields(CfdParams)}


def _client_kwargs(cfd: dict, task: TaskConfig) -> tuple[dict, dict]:
    """(solver params, connection kwargs) from a ``cfd`` mapping, validated against the task."""
    cfd = dict(cfd or {})
    unknown = sorted(set(cfd) - set(CFD_KEYS))
    require(not unknown, "env.cfd", f"keys among {list(CFD_KEYS)}", unknown)
    solver = dict(cfd.pop("solver", None) or {})
    unknown = sorted(set(solver) - _SOLVER_FIELDS)
    require(not unknown, "env.cfd.solver", f"keys among {sorted(_SOLVER_FIELDS)}", unknown)
    solver.setdefault("chord", task.chord)
    solver.setdefault("speed0", task.speed0)
    require(solver["chord"] == task.chord, "env.cfd.solver.chord", f"equal to env.task.chord={task.chord}", solver["chord"])
    require(solver["speed0"] == task.speed0, "env.cfd.solver.speed0", f"equal to env.task.speed0={task.speed0}", solver["speed0"])
    CfdParams(**solver)  # validate here, with the config's key names, before starting anything
    return solver, cfd


def make_cfd_physics(env_cfg, n: int) -> CfdBatchPhysics:
    """``n`` CFD plates on one connection to one server (protocol version 2): the server advances
    them in one array computation, and each tick is one request and one reply.

    The server is the one at ``env.cfd.host:port``, or one started here (stopped on ``close()``).
    """
    task = TaskConfig(**_plain(env_cfg.get("task")))
    solver, conn = _client_kwargs(_plain(env_cfg.get("cfd")), task)
    return CfdBatchPhysics(int(n), solver, **{k: v for k, v in conn.items() if v is not None})


class CfdGliderEnv(GliderEnv):
    """``GliderEnv`` over the Navier-Stokes solver, through a socket.

    Args:
        task: a :class:`TaskConfig` or a dict of its fields.
        cfd: the ``cfd`` mapping described in the module docstring.
        action_noise, render_mode: as for :class:`GliderEnv`.
        target: shorthand for ``task["target"]`` (``"fixed"`` or ``"variable"``).
    """

    def __init__(self, task: TaskConfig | dict | None = None, cfd: dict | None = None, action_noise: float = 0.0,
                 render_mode: str | None = None, target: str | None = None):
        if isinstance(task, TaskConfig):
            task = dataclasses.asdict(task)
        task = dict(task or {})
        if target is not None:
            task["target"] = target
        task_cfg = TaskConfig(**task)
        solver, conn = _client_kwargs(cfd, task_cfg)
        physics = CfdClientPhysics(solver, **{k: v for k, v in conn.items() if v is not None})
        try:
            super().__init__(physics, task_cfg, action_noise, render_mode)
        except BaseException:
            physics.close()
            raise

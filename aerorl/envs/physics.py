"""The physics behind the glider task: its interface, the plate every model is given, the factories.

- :class:`Physics`: the protocol every physics model implements. It advances N plates by control
  steps; the plate state is an array (N, 5) of ``x, y, u, v, beta`` (:mod:`aerorl.envs.task`).
  :class:`~aerorl.quasi_steady.QuasiSteadyPhysics` (low-order) and
  :class:`~aerorl.cfd.client.CfdBatchPhysics` (the Navier-Stokes solver over a socket) implement
  it; :class:`~aerorl.envs.batch.GliderBatch` and :class:`~aerorl.envs.glider.GliderEnv` use
  nothing else.
- :class:`Plate`: the plate as the task defines it (chord and release speed). The task supplies
  it and both models take it, so the chord and speed are set in one place (``env.task``).
- :class:`PlateList`: N one-plate physics objects seen as one N-plate physics object.
- :func:`make_physics`: the physics of an ``env`` config node, for N plates
  (``env.physics_model``: ``low_order`` reads ``env.physics``, ``cfd`` reads ``env.cfd``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from aerorl.envs.task import GliderTask, TaskConfig, config_dict, task_config
from aerorl.errors import require

__all__ = ["PHYSICS_MODELS", "Physics", "Plate", "PlateList", "cfd_keys", "cfd_physics", "cfd_settings",
           "low_order_physics", "make_physics", "restores_mid_episode"]


@runtime_checkable
class Physics(Protocol):
    """N plates advanced by control steps of ``control_dt`` seconds at commanded pitch rates.

    ``reset(state, idx)`` places plates ``idx`` (default: all) at ``state`` (len(idx), 5);
    ``advance(beta_dot, mask)`` moves the plates where ``mask`` (default: all) by one control step
    at pitch rates ``beta_dot`` (N,) [rad/s], the others stay. Both return the state (N, 5) of all
    plates. ``last_forces`` is the fluid force on each plate over the last step, (N, 2) [N], or
    None for a model that reports none. ``close()`` releases what the model holds (a server).

    A model whose plates carry more state than (N, 5) (the CFD solver's flow) sets the attribute
    ``restores_mid_episode = False``: ``reset(state)`` then restores a plate exactly only at the
    start of an episode (see :func:`restores_mid_episode`), and the trainer checkpoints it there.
    """

    @property
    def control_dt(self) -> float: ...

    @property
    def last_forces(self) -> np.ndarray | None: ...

    def reset(self, state: np.ndarray, idx=None) -> np.ndarray: ...

    def advance(self, beta_dot: np.ndarray, mask=None) -> np.ndarray: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class Plate:
    """The plate as the task defines it: chord c [m] and release speed |U0| [m/s].

    Both physics models take it (``QuasiSteadyPhysics(plate=...)``, ``CfdBatchPhysics(plate=...)``)
    and take their chord (and the solver its reference speed) from it.
    """

    chord: float = TaskConfig.chord
    speed0: float = TaskConfig.speed0

    def __post_init__(self):
        require(isinstance(self.chord, (int, float)) and self.chord > 0, "plate.chord", "a positive length in metres", self.chord)
        require(isinstance(self.speed0, (int, float)) and self.speed0 > 0, "plate.speed0", "a positive speed in m/s",
                self.speed0)

    @classmethod
    def of(cls, task: TaskConfig | GliderTask) -> Plate:
        """The plate of a task (a :class:`TaskConfig` or a :class:`GliderTask`)."""
        cfg = task.cfg if isinstance(task, GliderTask) else task
        return cls(cfg.chord, cfg.speed0)

    def fill(self, params: Mapping, key: str, fields=("chord", "speed0")) -> dict:
        """A model's parameters ``params`` (config node ``key``) with this plate's ``fields``.

        A field the model's parameters already hold must have the plate's value: the task sets
        the plate, and a model node saying otherwise is refused, naming the key.
        """
        out = dict(params)
        for name in fields:
            value = getattr(self, name)
            given = out.setdefault(name, value)
            require(given == value, f"{key}.{name}", f"equal to env.task.{name}={value} (the task sets the plate)", given)
        return out


def restores_mid_episode(physics) -> bool:
    """Whether ``reset(state)`` puts a plate of ``physics`` back exactly where it was in the middle of
    an episode (the low-order model: its state is the plate's state); not for a model that sets
    ``restores_mid_episode = False``."""
    return bool(getattr(physics, "restores_mid_episode", True))


class PlateList:
    """N one-plate physics objects seen as one N-plate :class:`Physics` (plate i is ``plates[i]``)."""

    def __init__(self, plates: list):
        self.plates = list(plates)
        require(len(self.plates) > 0, "plates", "at least one physics object", self.plates)
        self.control_dt = self.plates[0].control_dt
        self.state = np.zeros((len(self.plates), 5))

    def reset(self, state, idx=None) -> np.ndarray:
        idx = range(len(self.plates)) if idx is None else idx
        for j, i in enumerate(idx):
            self.state[i] = self.plates[i].reset(np.asarray(state)[j : j + 1])[0]
        return self.state.copy()

    def advance(self, beta_dot, mask=None) -> np.ndarray:
        for i, p in enumerate(self.plates):
            if mask is None or mask[i]:
                self.state[i] = p.advance(np.asarray(beta_dot)[i : i + 1])[0]
        return self.state.copy()

    @property
    def restores_mid_episode(self) -> bool:
        return all(restores_mid_episode(p) for p in self.plates)

    @property
    def last_forces(self) -> np.ndarray | None:
        forces = [p.last_forces for p in self.plates]
        return None if any(f is None for f in forces) else np.concatenate([np.asarray(f) for f in forces])

    def close(self) -> None:
        for p in self.plates:
            p.close()


# ------------------------------------------------------------------------------------ factories
def low_order_physics(plate: Plate, physics=None, n: int = 1) -> Physics:
    """The quasi-steady model of ``plate`` (``physics``: the ``env.physics`` node of PlateParams fields,
    or a PlateParams), for any number of plates."""
    from aerorl.quasi_steady import PlateParams, QuasiSteadyPhysics

    phys = dataclasses.asdict(physics) if isinstance(physics, PlateParams) else config_dict(physics, "env.physics")
    fields = sorted(f.name for f in dataclasses.fields(PlateParams))
    unknown = sorted(set(phys) - set(fields))
    require(not unknown, "env.physics", f"keys among {fields}", unknown)
    return QuasiSteadyPhysics(phys, plate=plate)


def cfd_keys() -> tuple:
    """The keys of an ``env.cfd`` node: ``solver`` and the fields of :class:`~aerorl.cfd.client.CfdConnection`."""
    from aerorl.cfd.client import CfdConnection

    return ("solver", *(f.name for f in dataclasses.fields(CfdConnection)))


def cfd_settings(plate: Plate, cfd=None) -> tuple[dict, dict]:
    """(solver parameters, connection keyword arguments) of a ``cfd`` node (see :mod:`aerorl.envs.cfd`),
    the solver's chord and speed0 those of ``plate``; checked before anything starts."""
    from aerorl.cfd.solver import CfdParams, retired_params

    cfd = config_dict(cfd, "env.cfd")
    keys = cfd_keys()
    unknown = sorted(set(cfd) - set(keys))
    require(not unknown, "env.cfd", f"keys among {list(keys)}", unknown)
    fields = sorted(f.name for f in dataclasses.fields(CfdParams))
    # settings that left the solver: dropped at the value that remains (a run folder written before), else refused
    solver = retired_params(config_dict(cfd.pop("solver", None), "env.cfd.solver"), "env.cfd.solver.")
    unknown = sorted(set(solver) - set(fields))
    require(not unknown, "env.cfd.solver", f"keys among {fields}", unknown)
    solver = plate.fill(solver, "env.cfd.solver")
    CfdParams(**solver)  # validate here, with the config's key names, before starting anything
    return solver, {k: v for k, v in cfd.items() if v is not None}


def cfd_physics(plate: Plate, cfd=None, n: int = 1) -> Physics:
    """``n`` CFD plates on one connection to one server (protocol version 2): the server advances
    them in one array computation, and each tick is one request and one reply. The server is the
    one at ``env.cfd.host:port``, or one started here (stopped on ``close()``)."""
    from aerorl.cfd.client import CfdBatchPhysics

    solver, conn = cfd_settings(plate, cfd)
    return CfdBatchPhysics(int(n), solver, plate=plate, **conn)


MODELS = {"low_order": (low_order_physics, "physics"), "cfd": (cfd_physics, "cfd")}
PHYSICS_MODELS = tuple(MODELS)


def make_physics(env_cfg, n: int) -> Physics:
    """The physics of ``n`` plates from an ``env`` config node: the plate of ``env.task``, the model
    ``env.physics_model`` (``low_order``, the default, or ``cfd``) with its node (``env.physics`` or
    ``env.cfd``)."""
    env = config_dict(env_cfg, "env")
    model = env.get("physics_model", "low_order")
    require(model in MODELS, "env.physics_model", f"one of {PHYSICS_MODELS}", model)
    factory, node = MODELS[model]
    return factory(Plate.of(task_config(env.get("task"))), env.get(node), n)

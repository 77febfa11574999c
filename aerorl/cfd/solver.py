"""Immersed-boundary projection solver for N free-flying flat plates (2-D, incompressible).

Method (see docs/cfd.md for the derivation): the discrete streamfunction-vorticity ("nullspace")
form of the immersed-boundary projection method of Taira & Colonius (2007) on the nested grids of
Colonius & Taira (2008), written in the frame that translates and rotates with the plate.

* The unknown is the *inertial* vorticity omega (a scalar, the same in every frame), expressed in
  plate-fixed coordinates. Its equation there is
      d omega/dt + div((u - U_g - Omega x r) omega) = nu lap(omega) + curl(f)
  where u = curl(psi), -lap(psi) = omega, psi = 0 far away (fluid at rest at infinity), U_g is
  the plate velocity in the grid axes and Omega its pitch rate. No fictitious frame forces
  appear, and the Lagrange multipliers f are the physical force density the plate exerts on the
  fluid: the fluid force on the plate is F = -rho sum_k f_k ds.
* Time stepping: second-order Adams-Bashforth for advection and, by default, for diffusion too
  (``diffusion="explicit"``; ``"crank_nicolson"`` treats it implicitly), and implicit
  (backward-Euler) no-slip forcing, all diagonal in sine transforms on each level: the time
  steppers of :mod:`aerorl.cfd.stepper`, one per diffusion scheme, in named stages (predictor,
  force solve, corrector).
* No-slip: E u^{n+1} = U_g^{n+1} + Omega x r_k at the markers. The plate never moves on the grid,
  so the map f -> E u(f) is a fixed matrix M, built and LU-factorised once per time step size.
* Free flight (strong coupling): m' (V^{n+1} - V^n)/dt = R F^{n+1} + m' g is solved together with
  the no-slip constraint; eliminating V^{n+1} gives (M + (rho ds dt / m') J J^T) f = rhs, a
  rank-2 update of M, factorised once too: stable for any density ratio.

**Many plates.** A :class:`PlateSolver` advances N plates on identical grids (an ensemble's
training plates and its evaluation plates) in one array computation per time step: every field
has a leading plate axis, the sine transforms, stencils and the force solve act on all plates at
once, and the operators (M and its factorisations, one per step size) are shared. Each plate
keeps its own flow, state, time step (CFL choice) and Adams-Bashforth history; plates that take
the same number of substeps in a control step advance together. A plate advances exactly as it
would alone (tested to 1e-12 in float64).

Fields are stored in ``precision`` (float32 by default: the sine transforms take about half the
time); the force solve, the plate's state and the forces are always float64.

Angles: beta is the plate's pitch (counter-clockwise, from the -x axis, as in the task); the chord
direction is e1 = (cos beta, sin beta). The plate lies in the grid at angle ``plate_angle`` (phi),
so the grid axes are rotated by theta = beta - phi from the inertial axes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import threading
from dataclasses import InitVar, asdict, dataclass

import numpy as np
import scipy.linalg as sla

from aerorl.cfd.body import PlateMarkers, roma_delta  # noqa: F401  (roma_delta: part of the public API)
from aerorl.cfd.grid import NestedGrid
from aerorl.cfd.grids import GRIDS, REFERENCE
from aerorl.cfd.stepper import STEPPERS
from aerorl.errors import ConfigError, require
from aerorl.kinds import Choice, Integer, Number, Positive, check_fields, setting

SOLVER_VERSION = 2  # bump when the discretisation changes: invalidates cached initial flows

# Resource limits of one solver (refused beyond, in the configuration and by the server).
LIMITS = {"nx": 4096, "ny": 4096, "levels": 12, "cells": 1 << 24, "cells_per_chord": 1024,
          "substeps": 1000, "max_substeps": 1000, "plates": 256}


_REF = GRIDS[REFERENCE]

# Settings that left the solver (issue 40: no shipped result depends on them; the validation study
# keeps the results computed with them, each naming the solver commit that produced it): the key,
# the value whose behaviour is the solver's own (each setting's default) and the values that left
# with it. A parameter set written before (a run's config.yaml, a checkpoint, a JSON file, a
# client's hello) that holds the key at that value means what the solver does now: the key is
# dropped (:func:`retired_params`); at a value that left it is refused, naming the last commit that
# runs it (:data:`RETIRED_LAST_COMMIT`).
RETIRED = {"kernel": ("roma3", ("hat",)), "jump_correction": ("none", ("shear",))}
RETIRED_LAST_COMMIT = "516c99b"  # the last commit whose solver has the settings of RETIRED
# what the flow cache's key holds of them (CfdParams.key): the key of every flow stays the one it had
RETIRED_KEY_VALUES = {k: kept for k, (kept, _) in RETIRED.items()}


def retired_check(key: str, value, prefix: str = "cfd.") -> None:
    """Accept a setting of :data:`RETIRED` at the value whose behaviour remains, refuse it (ConfigError
    naming ``prefix + key``, the value and the last commit that runs it) at any other."""
    kept, gone = RETIRED[key]
    if isinstance(value, str) and value == kept:
        return
    said = f"{prefix}{key}={value!r} is not allowed: {key} was removed from the solver, which always runs {key}={kept!r} now"
    if isinstance(value, str) and value in gone:
        raise ConfigError(f"{said}; {key}={value!r} runs at commit {RETIRED_LAST_COMMIT} and before")
    raise ConfigError(f"{said}; only that value is accepted (from parameters written before)")


def retired_params(values: dict, prefix: str = "cfd.") -> dict:
    """``values`` (solver parameters from outside: a configuration, a JSON file, a client's hello)
    without the settings of :data:`RETIRED` at the value whose behaviour remains (a copy); one at
    another value is refused (:func:`retired_check`)."""
    for k in RETIRED:
        if k in values:
            retired_check(k, values[k], prefix)
    return {k: v for k, v in values.items() if k not in RETIRED}


@dataclass
class CfdParams:
    """Physical and numerical parameters of the CFD plate. The grid's defaults are the reference
    grid ``c50_in200`` of :mod:`aerorl.cfd.grids` (c/200 over the plate within c/100 and c/50
    levels, 8 levels of 288 x 144, Crank-Nicolson: the cheapest grid of docs/cfd.md's validation
    within 3% of h -> 0 at 10-60 deg); the training entry points select ``c50`` there.

    Attributes:
        chord [m], speed0 [m/s] (reference speed U0), reynolds (U0 c / nu), fluid_density
        [kg/m^3], span [m] (forces are reported for this span), thickness_ratio (t/c, for the
        mass only: the plate is a zero-thickness line in the flow), density_ratio, gravity
        [m/s^2, towards -y].
        control_dt [s]: one control step; substeps: the fewest time steps per control step.
        cells_per_chord: c / h on the finest level. nx, ny: cells per level.
        levels: nested grids (each doubles the spacing; 8 by default, the coarsest of spacing 0.64c as
            on the 6-level c/50 box, doubling which moves every validated mean by less than 0.4%,
            docs/cfd.md). center_x, center_y: centre of the grids
        relative to mid-chord, in chords (x points downstream at beta = 0).
        plate_angle_deg: angle of the plate in the grid frame (0 for flight; -alpha aligns the
        grid with the free stream for fixed-plate studies).
        warmup_convective: length of the computation of the initial flow, in c / U0.
        markers: ``midpoint`` (one marker at the centre of each of c/h segments) or ``ends``
            (markers from edge to edge); see :mod:`aerorl.cfd.body`.
        ib_retraction: the marker span ends this many cells inside each edge (0 by default; 2
            with ``ends`` is the first-generation solver's setting).
        kernel, jump_correction: accepted at ``roma3`` and ``none`` only, and not kept: settings
            that left the solver (:data:`RETIRED`), so that a parameter set written before still
            builds the same parameters; their other values are refused.
        diffusion: ``explicit`` (AB2, with the diffusion-number limit
            :data:`aerorl.cfd.stepper.MAX_DIFFUSION_NUMBER`) or
            ``crank_nicolson``: the time stepper (:data:`aerorl.cfd.stepper.STEPPERS`).
        precision: ``float32`` or ``float64`` for the vorticity and streamfunction fields.
        max_cfl: a control step uses more than ``substeps`` time steps (up to ``max_substeps``)
            when the Courant number of the flow at its start would exceed this; 0 disables.
    """

    chord: float = setting(0.01, Positive("metres; equal to env.task.chord"))
    speed0: float = setting(10.0, Positive("m/s; equal to env.task.speed0"))
    reynolds: float = setting(300.0, Positive("U0 c / nu"))
    fluid_density: float = setting(1.0, Positive("kg/m^3"))
    span: float = setting(0.01, Positive("metres"))
    thickness_ratio: float = setting(0.02, Positive("t/c"))
    density_ratio: float = setting(30.0, Positive())
    gravity: float = setting(9.806, Number(0.0, what="m/s^2, towards -y"))
    control_dt: float = setting(2e-5, Positive("seconds"))
    substeps: int = setting(3, Integer(1, LIMITS["substeps"], what="solver time steps per control step"))
    cells_per_chord: int = setting(_REF["cells_per_chord"], Integer(4, LIMITS["cells_per_chord"], what="c/h on the finest grid"))
    nx: int = setting(_REF["nx"], Integer(8, LIMITS["nx"], multiple=4, what="cells per grid level"))
    ny: int = setting(_REF["ny"], Integer(8, LIMITS["ny"], multiple=4, what="cells per grid level"))
    levels: int = setting(_REF["levels"], Integer(1, LIMITS["levels"], what="nested grids"))
    center_x: float = setting(_REF["center_x"], Number(what="chords"))
    center_y: float = setting(_REF["center_y"], Number(what="chords"))
    plate_angle_deg: float = setting(0.0, Number(what="degrees"))
    warmup_convective: float = setting(20.0, Number(0.0, 1000.0, what="c/U0"))
    markers: str = setting("midpoint", Choice("midpoint", "ends"))
    ib_retraction: float = setting(0.0, Number(0.0, what="cells, less than c/4"))
    # retired (RETIRED): init-only arguments, no fields (not in asdict, flow_dict or the configuration)
    kernel: InitVar[str | None] = None
    jump_correction: InitVar[str | None] = None
    diffusion: str = setting(_REF["diffusion"], Choice(*STEPPERS))
    precision: str = setting("float32", Choice("float32", "float64"))
    max_cfl: float = setting(0.75, Number(0.0, 1.5, what="a Courant number; 0: always `substeps` time steps per control step"))
    max_substeps: int = setting(_REF["max_substeps"], Integer(1, LIMITS["max_substeps"], what="time steps per control step"))

    def __post_init__(self, kernel, jump_correction):
        p = "cfd."
        for k, v in (("kernel", kernel), ("jump_correction", jump_correction)):
            if v is not None:
                retired_check(k, v, p)
        check_fields(self, p)
        for f in dataclasses.fields(self):  # numbers as floats: the hash of a flow (flow_dict) does not depend on 1 vs 1.0
            if isinstance(f.default, float):
                setattr(self, f.name, float(getattr(self, f.name)))
        cells = (self.nx + 1) * (self.ny + 1) * self.levels
        require(cells <= LIMITS["cells"], p + "nx/ny/levels", f"at most {LIMITS['cells']} grid nodes in all levels", cells)
        require(self.ib_retraction < 0.25 * self.cells_per_chord, p + "ib_retraction", "a distance in [0, c/4) in cells", self.ib_retraction)
        half_w = self.nx / (2 * self.cells_per_chord)
        half_h = self.ny / (2 * self.cells_per_chord)
        require(abs(self.center_x) + 0.5 + 2.0 / self.cells_per_chord < half_w, p + "nx/center_x",
                "a finest grid that contains the plate with a margin of 2 cells", (self.nx, self.center_x))
        require(abs(self.center_y) + 0.5 * abs(math.sin(math.radians(self.plate_angle_deg))) + 2.0 / self.cells_per_chord < half_h,
                p + "ny/center_y", "a finest grid that contains the plate with a margin of 2 cells", (self.ny, self.center_y))

    @property
    def nu(self) -> float:
        return self.speed0 * self.chord / self.reynolds

    @property
    def h(self) -> float:
        return self.chord / self.cells_per_chord

    @property
    def dt(self) -> float:
        return self.control_dt / self.substeps

    @property
    def mass_per_span(self) -> float:
        return self.density_ratio * self.fluid_density * self.chord * self.chord * self.thickness_ratio

    def flow_dict(self) -> dict:
        """The parameters that determine a computed flow (not the plate's mass or the step control)."""
        skip = ("span", "thickness_ratio", "density_ratio", "gravity", "max_cfl", "max_substeps")
        return {k: v for k, v in asdict(self).items() if k not in skip}

    def key(self, extra: dict | None = None) -> str:
        """Hash of everything that determines a computed flow (for the on-disk cache)."""
        d = {**self.flow_dict(), **RETIRED_KEY_VALUES}  # the key of every flow as before the settings left
        d["version"] = SOLVER_VERSION
        if extra:
            d.update(extra)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


class Operators:
    """What all plates on one grid share: the grid, the markers, the time stepper of the diffusion
    scheme, and per time-step size the implicit-diffusion factors, M and the LU factorisations of
    the force system. Thread-safe."""

    def __init__(self, p: CfdParams):
        self.p = p
        c, h = p.chord, p.h
        self.grid = NestedGrid(p.nx, p.ny, h, p.levels, (p.center_x * c, p.center_y * c))
        self.body = PlateMarkers(self.grid, c, math.radians(p.plate_angle_deg), p.markers, p.ib_retraction)
        self.dtype = np.dtype(p.precision)
        self._by_n: dict[int, dict] = {}
        self._lock = threading.RLock()
        self.xs = [x.astype(self.dtype) for x in self.grid.x]
        self.ys = [y.astype(self.dtype) for y in self.grid.y]
        self.stepper = STEPPERS[p.diffusion](self)

    def dt(self, n: int) -> float:
        return self.p.control_dt / n

    def cn(self, n: int):
        """1 / (1 - nu dt / 2 lambda) per level (Crank-Nicolson), in the field precision."""
        ops = self._ops(n)
        if "cn" not in ops:
            a = 0.5 * self.p.nu * self.dt(n)
            ops["cn"] = [(1.0 / (1.0 - a * lam)).astype(self.dtype) for lam in self.grid.lam]
        return ops["cn"]

    def _ops(self, n: int) -> dict:
        with self._lock:
            return self._by_n.setdefault(n, {})

    def add_force_vorticity(self, omega0: np.ndarray, f: np.ndarray, n: int) -> None:
        """omega0 += dt A^-1 curl(E^T f) on the finest level's interior, for multipliers f (N, 2 nb)
        (A: the implicit-diffusion operator; the identity with explicit diffusion)."""
        self.stepper.add_forcing(omega0, self.dt(n) * self.body.curl_of_spread(f), n)

    def unit_responses(self, n: int, streamfunctions: bool = False):
        """(M, Psi): the marker velocity per unit multiplier (float64, 2 nb x 2 nb) and, if
        ``streamfunctions``, the streamfunction on all levels per unit multiplier and unit dt
        (field precision, 2 nb x all nodes; else None). 2 nb multi-level Poisson solves."""
        g, n2 = self.grid, 2 * self.body.nb
        cols, psis = [], []
        for start in range(0, n2, 32):  # unit multipliers, 32 at a time
            e = np.eye(n2)[start:start + 32]
            om = g.zeros((len(e),))
            self.add_force_vorticity(om[0], e, n)
            g.restrict_all(om)
            psi = g.poisson(om)
            cols.append(self.body.velocity(psi[0]))
            if streamfunctions:
                psis.append(np.stack(psi, axis=1).reshape(len(e), -1) / self.dt(n))
        M = np.ascontiguousarray(np.concatenate(cols).T)
        return M, np.concatenate(psis).astype(self.dtype) if streamfunctions else None

    def response_matrix(self, n: int) -> np.ndarray:
        """M: velocity at the markers per unit multiplier (through all levels), float64; the
        stepper says how it depends on the step size."""
        with self._lock:
            ops = self._ops(n)
            if "M" not in ops:
                ops["M"] = self.stepper.response_matrix(n)
            return ops["M"]

    def factor(self, n: int, mass: float | None):
        """LU factors of the force system: fixed motion (mass None) or free flight with mass m' per span."""
        ops = self._ops(n)
        key = ("lu", None if mass is None else float(mass))
        with self._lock:
            if key not in ops:
                M = self.response_matrix(n).copy()
                if mass is not None:
                    nb = self.body.nb
                    k = self.p.fluid_density * self.body.ds * self.dt(n) / mass
                    M[:nb, :nb] += k
                    M[nb:, nb:] += k
                ops[key] = sla.lu_factor(M)
            return ops[key]

    def substeps_for_diffusion(self) -> int:
        """The fewest time steps per control step that the diffusion scheme allows (explicit
        diffusion: its diffusion-number limit on the finest level)."""
        return self.stepper.min_substeps()


_STATE = ("has_prev", "dt_prev", "t", "xy", "vel", "beta", "force", "moment", "rate", "f", "mass", "last_substeps")
_FIELDS = ("omega", "psi", "nl_prev")


class PlateSolver:
    """N flat plates in 2-D incompressible flow on identical grids, prescribed or free to translate.

    State per plate (arrays with a leading plate axis): the vorticity ``omega`` and streamfunction
    ``psi`` on all levels (lists of (N, nx + 1, ny + 1)), the position ``xy`` [m] (N, 2),
    inertial velocity ``vel`` [m/s] (N, 2), pitch ``beta`` [rad] (N,), time ``t`` [s] (N,).
    ``force`` (N, 2) is the fluid force per unit span [N/m] in inertial axes after the last step,
    ``moment`` (N,) its moment about mid-chord per unit span, counter-clockwise; ``mass`` (N,) the
    plate mass per span (``set_mass`` changes one plate's).

    Args:
        params: the grid and physics, shared by all plates (or keyword overrides of CfdParams).
        plates: N.
        operators: an :class:`Operators` of the same parameters to share (built here if None).
    """

    def __init__(self, params: CfdParams | None = None, plates: int = 1, operators: Operators | None = None, **overrides):
        self.p = params if params is not None else CfdParams(**overrides)
        require(not isinstance(plates, bool) and isinstance(plates, int) and 1 <= plates <= LIMITS["plates"],
                "plates", f"an integer in [1, {LIMITS['plates']}]", plates)
        if operators is not None and operators.p.flow_dict() != self.p.flow_dict():
            raise ValueError("operators were built for other flow parameters")
        self.ops = operators or Operators(self.p)
        self.grid, self.body = self.ops.grid, self.ops.body
        self.N = plates
        self.nu = self.p.nu
        self.dtype = self.ops.dtype
        self.timers = None  # a defaultdict(float) here collects the time per stage of a step (aerorl.cfd.stepper)
        self.reset_flow()

    # ------------------------------------------------------------------ state
    def reset_flow(self, idx=None) -> None:
        """Fluid at rest and the plate at the origin moving at (-U0, 0), for plates ``idx`` (default all)."""
        if idx is None:
            g, N = self.grid, self.N
            self.omega = g.zeros((N,), self.dtype)
            self.psi = g.zeros((N,), self.dtype)
            self.nl_prev = [np.zeros((N, g.nx - 1, g.ny - 1), self.dtype) for _ in range(g.levels)]
            self.has_prev = np.zeros(N, bool)
            self.dt_prev = np.full(N, self.p.dt)
            self.t = np.zeros(N)
            self.xy = np.zeros((N, 2))
            self.vel = np.tile([-self.p.speed0, 0.0], (N, 1))
            self.beta = np.zeros(N)
            self.force = np.zeros((N, 2))
            self.moment = np.zeros(N)
            self.rate = np.zeros(N)
            self.f = np.zeros((N, 2 * self.body.nb))
            self.mass = np.full(N, self.p.mass_per_span)
            self.last_substeps = np.zeros(N, int)
            return
        fresh = PlateSolver(self.p, len(np.atleast_1d(idx)), self.ops)
        fresh.mass = self.mass[idx].copy()
        self._put(idx, fresh)

    def set_body(self, xy, vel, beta, idx=None) -> None:
        """Position, inertial velocity and pitch of plates ``idx`` (default all), broadcast."""
        sel = slice(None) if idx is None else idx
        self.xy[sel] = np.asarray(xy, dtype=float)
        self.vel[sel] = np.asarray(vel, dtype=float)
        self.beta[sel] = np.asarray(beta, dtype=float)

    def set_mass(self, mass_per_span, idx=None) -> None:
        self.mass[slice(None) if idx is None else idx] = mass_per_span

    def _take(self, idx) -> "PlateSolver":
        sub = object.__new__(PlateSolver)
        sub.__dict__.update({k: v for k, v in self.__dict__.items() if k not in _STATE + _FIELDS})
        sub.N = len(idx)
        for k in _STATE:
            setattr(sub, k, getattr(self, k)[idx])
        for k in _FIELDS:
            setattr(sub, k, [a[idx] for a in getattr(self, k)])
        return sub

    def _put(self, idx, sub: "PlateSolver") -> None:
        for k in _STATE:
            getattr(self, k)[idx] = getattr(sub, k)
        for k in _FIELDS:
            for a, b in zip(getattr(self, k), getattr(sub, k)):
                a[idx] = b

    def get_flow(self, i: int = 0) -> dict:
        """Plate i's flow (vorticity, AB2 history, time, force) as arrays, e.g. for the initial-flow cache."""
        return {"omega": np.stack([a[i] for a in self.omega]),
                "nl_prev": np.stack([a[i] for a in self.nl_prev]) if self.has_prev[i] else np.zeros(0, self.dtype),
                "t": float(self.t[i]), "force": self.force[i].copy(), "dt_prev": float(self.dt_prev[i])}

    def set_flow(self, flow: dict, idx=None) -> None:
        """Give plates ``idx`` (default all) the flow ``flow`` (as from get_flow); psi is recomputed."""
        idx = np.arange(self.N) if idx is None else np.atleast_1d(idx)
        omega = np.asarray(flow["omega"])
        for k in range(self.grid.levels):
            self.omega[k][idx] = omega[k]
        nl = np.asarray(flow["nl_prev"])
        for k in range(self.grid.levels):
            self.nl_prev[k][idx] = nl[k] if nl.size else 0.0
        self.has_prev[idx] = bool(nl.size)
        psi = self.grid.poisson([w[None] for w in omega.astype(self.dtype)])
        for k in range(self.grid.levels):
            self.psi[k][idx] = psi[k][0]
        if "force" in flow:
            self.force[idx] = np.asarray(flow["force"], dtype=float)
        self.dt_prev[idx] = float(flow.get("dt_prev", self.p.dt))

    def grid_velocity(self) -> np.ndarray:
        """Plate velocities in the grid axes, (N, 2)."""
        th = self.beta - self.body.phi
        c, s = np.cos(th), np.sin(th)
        return np.stack([c * self.vel[:, 0] + s * self.vel[:, 1], -s * self.vel[:, 0] + c * self.vel[:, 1]], axis=1)

    # ------------------------------------------------------------------ time step choice
    def cfl(self, beta_dot, dt: float) -> np.ndarray:
        """Courant numbers (max|u_rel| + max|v_rel|) dt / h of each plate's flow relative to the grid.

        u_rel on the x-edges and v_rel on the y-edges include the base flow -U - Omega x r
        pointwise; the largest value over the levels is returned, (N,).
        """
        rate = np.broadcast_to(np.asarray(beta_dot, dtype=float), (self.N,))
        U = self.grid_velocity()
        g = self.grid
        out = np.zeros(self.N)
        for k in range(g.levels):
            h = g.hs[k]
            u, v = NestedGrid.edge_velocities(self.psi[k], h)
            ux = np.abs(u + (rate[:, None] * (g.y[k][:-1] + 0.5 * h)[None, :] - U[:, :1])[:, None, :]).max(axis=(1, 2))
            vy = np.abs(v - (rate[:, None] * (g.x[k][:-1] + 0.5 * h)[None, :] + U[:, 1:])[:, :, None]).max(axis=(1, 2))
            out = np.maximum(out, (ux + vy) * dt / h)
        return out

    def choose_substeps(self, beta_dot) -> np.ndarray:
        """Time steps per control step for each plate: at least ``substeps`` and what explicit
        diffusion needs, more when the Courant number would exceed ``max_cfl``, at most ``max_substeps``."""
        p = self.p
        base = max(p.substeps, self.ops.substeps_for_diffusion())
        n = np.full(self.N, base)
        if p.max_cfl > 0:
            c = self.cfl(beta_dot, p.control_dt / base)
            c = np.where(np.isfinite(c), c, 0.0)  # a diverged plate is not stepped (the caller's mask)
            n = np.where(c <= p.max_cfl, base, np.ceil(base * np.minimum(c, 1e6) / p.max_cfl)).astype(int)
        return np.minimum(n, max(p.max_substeps, base))

    # ------------------------------------------------------------------ time stepping
    def advance(self, beta_dot, free: bool = True, vel=None, active=None, substeps: int | None = None) -> None:
        """One control step at constant pitch rates ``beta_dot`` (N,) for the plates in ``active``
        (a boolean mask, default all); the others keep their state. Plates translate under the
        fluid force and gravity if ``free``; otherwise they move at ``vel`` (N, 2; default: their
        current velocity). Each plate takes ``choose_substeps``' time steps, or ``substeps`` where
        given. ``last_substeps`` records each plate's time steps (0 if not active)."""
        rate = np.array(np.broadcast_to(np.asarray(beta_dot, dtype=float), (self.N,)))
        active = np.ones(self.N, bool) if active is None else np.asarray(active, bool)
        n_sub = self.choose_substeps(rate) if substeps is None else np.full(self.N, int(substeps))
        target = None
        if not free:
            target = self.vel.copy() if vel is None else np.array(np.broadcast_to(np.asarray(vel, dtype=float), (self.N, 2)))
        for n in np.unique(n_sub[active]):
            idx = np.flatnonzero(active & (n_sub == n))
            whole = len(idx) == self.N
            group = self if whole else self._take(idx)
            for _ in range(int(n)):
                group.substep(rate[idx], None if target is None else target[idx], int(n))
            if not whole:
                self._put(idx, group)
        self.last_substeps = np.where(active, n_sub, 0)

    def substep(self, beta_dot, vel_next=None, n: int | None = None) -> None:
        """One time step control_dt / n (default ``substeps``) of every plate at pitch rates
        ``beta_dot``; free flight unless ``vel_next`` (N, 2) is given (the stages: the grid's
        :class:`aerorl.cfd.stepper.TimeStepper`)."""
        self.ops.stepper.step(self, beta_dot, vel_next, self.p.substeps if n is None else n)

    # ------------------------------------------------------------------ diagnostics
    def coefficients(self, speed: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(cL, cD) of the last forces, (N,) each, for plates moving towards -x (drag +x, lift +y)."""
        q = 0.5 * self.p.fluid_density * (speed or self.p.speed0) ** 2 * self.p.chord
        return self.force[:, 1] / q, self.force[:, 0] / q

    def slip(self) -> np.ndarray:
        """Max |u - u_body| at the markers of each plate (~0 after a step), (N,)."""
        ub = self.body.velocity(self.psi[0])
        U = self.grid_velocity()
        n, om = self.body.nb, self.rate[:, None]
        du = ub[:, :n] - U[:, :1] + om * self.body.by[None, :]
        dv = ub[:, n:] - U[:, 1:] - om * self.body.bx[None, :]
        return np.maximum(np.abs(du).max(axis=1), np.abs(dv).max(axis=1))

    def finite(self) -> np.ndarray:
        """Plates whose state and force are finite and whose speed is below 100 U0, (N,)."""
        ok = np.isfinite(self.vel).all(axis=1) & np.isfinite(self.xy).all(axis=1) & np.isfinite(self.force).all(axis=1)
        ok &= np.isfinite(self.beta)
        with np.errstate(invalid="ignore"):
            ok &= np.hypot(self.vel[:, 0], self.vel[:, 1]) < 100 * self.p.speed0
        return ok

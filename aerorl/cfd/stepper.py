"""Time steppers: one time step dt of N plates' flows and motions, in named stages (docs/cfd.md,
*Time stepping*).

A step takes the vorticity omega^n (and the advection-diffusion terms N^{n-1} of the step before)
to omega^{n+1}:

1. **explicit terms**: N^n = -div(u_rel^n omega^n), plus nu L omega^n when diffusion is explicit.
2. **predictor**: omega* from second-order Adams-Bashforth with variable-step weights,
   dt (w1 N^n + w0 N^{n-1}), w1 = 1 + r/2, w0 = -r/2, r = dt / dt_prev (w1 = 1, w0 = 0 on the
   first step), and the diffusion scheme:
   explicit (AB2): omega* = omega^n + dt (w1 N^n + w0 N^{n-1});
   Crank-Nicolson: (1 - a L) omega* = (1 + a L) omega^n + dt (w1 N^n + w0 N^{n-1}), a = nu dt / 2;
   then its streamfunction psi*, -L psi* = omega* (multi-level Poisson).
3. **force solve**: the multipliers f from no-slip at t^{n+1}, M f = U_b + Omega x r_k - E u*
   (with the free plate's backward Euler eliminated into M: its rank-2 update), and
   omega^{n+1} = omega* + dt A^-1 curl(E^T f) on the finest level, restricted to all levels
   (A = 1 - a L with Crank-Nicolson, the identity with explicit diffusion).
4. **corrector**: psi^{n+1} = psi* + the streamfunction of the forcing's vorticity.
5. **body**: the fluid force and moment from f, the plate's velocity (backward Euler), position
   (trapezoidal), pitch and time.

:data:`STEPPERS` maps the setting ``CfdParams.diffusion`` to its stepper class; an
:class:`~aerorl.cfd.solver.Operators` builds one, and the plates on its grid step with it. A
stepper also answers what its scheme means for the operators: the forcing's vorticity per
multiplier (A^-1), M per step size and the fewest time steps per control step.

When the solver's ``timers`` is a mapping, each stage adds its wall time there under its name.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from time import perf_counter
from typing import NamedTuple

import numpy as np
import scipy.linalg as sla

from aerorl.cfd.grid import NestedGrid, dst2

# The largest diffusion number nu dt / h^2 that explicit (AB2) diffusion may use. The 5-point
# Laplacian's most negative eigenvalue is -8 / h^2 and AB2 is stable on the real axis for
# lambda dt in (-1, 0]: 8 nu dt / h^2 <= 1/2 keeps diffusion at half that limit, leaving the rest
# of AB2's stability region to the advection (whose Courant number ``max_cfl`` bounds).
MAX_DIFFUSION_NUMBER = 1.0 / 16.0

# From this many plates on, the explicit corrector adds the forcing's streamfunction from a
# stored basis (one matrix product for the whole batch, memory-bound: 2 nb x all nodes) instead
# of solving a second multi-level Poisson problem per plate (the two agree to round-off).
BASIS_MIN_PLATES = 4


def advection(om, psi, h, x, y, U1, U2, Om):
    """-div(u_rel omega) at the interior nodes, u_rel = curl(psi) + (-U1 + Om y, -U2 - Om x).

    ``om``, ``psi``: (N, nx + 1, ny + 1); ``U1``, ``U2``, ``Om``: (N,) in the fields' precision.
    Fluxes on the cell faces between nodes: x-flux at (i+1/2, j) with u averaged from its four
    x-edges, omega from its two nodes; likewise in y. Written with few temporaries (the factor
    1/2 of the omega average is folded into the velocity).
    """
    q = 0.125 / h
    sx = psi[:, :-1, :] + psi[:, 1:, :]
    F = sx[:, :, 2:] - sx[:, :, :-2]
    F *= q
    F += (0.5 * (Om[:, None] * y[None, 1:-1] - U1[:, None]))[:, None, :]
    F *= om[:, :-1, 1:-1] + om[:, 1:, 1:-1]
    sy = psi[:, :, :-1] + psi[:, :, 1:]
    G = sy[:, :-2, :] - sy[:, 2:, :]
    G *= q
    G += (0.5 * (-Om[:, None] * x[None, 1:-1] - U2[:, None]))[:, :, None]
    G *= om[:, 1:-1, :-1] + om[:, 1:-1, 1:]
    out = F[:, :-1, :] - F[:, 1:, :]
    out += G[:, :, :-1]
    out -= G[:, :, 1:]
    out *= 1.0 / h
    return out


@contextmanager
def timed(timers, name: str):
    """Add the wall time of the block to ``timers[name]`` if ``timers`` is given (not on an error)."""
    if timers is None:
        yield
        return
    t0 = perf_counter()
    yield
    timers[name] += perf_counter() - t0


class BodyTarget(NamedTuple):
    """The plate at t^{n+1} as the no-slip rows impose it: pitch, cos and sin of the grid axes'
    angle beta - phi, and the velocity V_b (N, 2) that the rows hold."""

    beta: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    V: np.ndarray


class TimeStepper:
    """The stages both diffusion schemes share; a subclass says how diffusion enters.

    Bound to the :class:`~aerorl.cfd.solver.Operators` ``ops`` of one grid (its grid, markers,
    step sizes and force-system factorisations); :meth:`step` advances a
    :class:`~aerorl.cfd.solver.PlateSolver` on that grid.
    """

    diffusion = ""  # the value of CfdParams.diffusion
    EXPLICIT_TERMS = "advection"  # the stages' timer names
    PREDICTOR = "vorticity update"
    POISSON = "poisson (predictor)"
    FORCE_SOLVE = "body: interpolate, force solve, spread"
    CORRECTOR = "corrector (streamfunction of the forcing)"
    BODY = "other"

    def __init__(self, ops):
        self.ops = ops

    # ------------------------------------------------------------------ one time step
    def step(self, s, beta_dot, vel_next, n: int) -> None:
        """One time step control_dt / n of every plate of solver ``s`` at pitch rates ``beta_dot``;
        free flight unless ``vel_next`` (N, 2) is given."""
        dt = self.ops.dt(n)
        Om = np.broadcast_to(np.asarray(beta_dot, dtype=float), (s.N,))
        tm = s.timers
        with timed(tm, self.EXPLICIT_TERMS):
            nl = self.explicit_terms(s, Om)
        with timed(tm, self.PREDICTOR):
            omega = self.predictor(s, nl, dt, n)
        with timed(tm, self.POISSON):
            psi = s.grid.poisson(omega, s.psi)
        with timed(tm, self.FORCE_SOLVE):
            f, target = self.force_solve(s, omega, psi, Om, vel_next, n)
        with timed(tm, self.CORRECTOR):
            s.psi = self.corrector(s, omega, psi, f, n)
        with timed(tm, self.BODY):
            s.omega, s.nl_prev = omega, nl
            s.has_prev = np.ones(s.N, bool)
            s.dt_prev = np.full(s.N, dt)
            self.move_body(s, f, target, Om, vel_next, dt)
        if tm is not None:
            tm["substeps"] += s.N

    # ------------------------------------------------------------------ the stages
    def explicit_terms(self, s, Om) -> list:
        """N^n = -div(u_rel omega^n) on every level's interior, (N, nx - 1, ny - 1) each."""
        g, ops, dtype = s.grid, self.ops, s.dtype
        U = s.grid_velocity()
        U1, U2, Omf = U[:, 0].astype(dtype), U[:, 1].astype(dtype), Om.astype(dtype)
        return [advection(s.omega[k], s.psi[k], g.hs[k], ops.xs[k], ops.ys[k], U1, U2, Omf) for k in range(g.levels)]

    @staticmethod
    def ab2_weights(s, dt: float):
        """dt w1 and dt w0 per plate, (N, 1, 1) in the field precision: w1 = 1 + r/2, w0 = -r/2 with
        r = dt / dt_prev (variable-step AB2); w1 = 1, w0 = 0 for a plate without history."""
        dtype = s.dtype
        r = dt / s.dt_prev
        w1 = np.where(s.has_prev, 1.0 + 0.5 * r, 1.0).astype(dtype)[:, None, None] * dtype.type(dt)
        w0 = np.where(s.has_prev, -0.5 * r, 0.0).astype(dtype)[:, None, None] * dtype.type(dt)
        return w1, w0

    def predictor(self, s, nl: list, dt: float, n: int) -> list:
        """omega* on all levels, without the forcing (the scheme's)."""
        raise NotImplementedError

    def force_solve(self, s, omega: list, psi: list, Om, vel_next, n: int):
        """The multipliers f (N, 2 nb) that give no-slip at t^{n+1}, and omega += dt A^-1 curl(E^T f).

        The body velocity V_b in the rows: ``vel_next`` where prescribed, else V^n + dt g (the
        force term of backward Euler is in M's free-flight factorisation, one per plate mass).
        Returns f and the :class:`BodyTarget`.
        """
        body, ops, p = s.body, self.ops, s.p
        dt = ops.dt(n)
        ustar = body.velocity(psi[0])
        beta_next = s.beta + Om * dt
        th = beta_next - body.phi
        c, sn = np.cos(th), np.sin(th)
        if vel_next is None:
            Vb = s.vel + dt * np.array([0.0, -p.gravity])
        else:
            Vb = np.asarray(vel_next, dtype=float)
        Ub1, Ub2 = c * Vb[:, 0] + sn * Vb[:, 1], -sn * Vb[:, 0] + c * Vb[:, 1]  # R^T V
        rhs = np.concatenate([Ub1[:, None] - Om[:, None] * body.by[None, :], Ub2[:, None] + Om[:, None] * body.bx[None, :]],
                             axis=1) - ustar
        f = np.empty_like(rhs)
        masses = [None] if vel_next is not None else np.unique(s.mass)
        for m in masses:
            rows = slice(None) if m is None or len(masses) == 1 else s.mass == m
            f[rows] = sla.lu_solve(ops.factor(n, m), rhs[rows].T, check_finite=False).T  # a non-finite plate stays its own
        ops.add_force_vorticity(omega[0], f, n)
        s.grid.restrict_all(omega)
        return f, BodyTarget(beta_next, c, sn, Vb)

    def corrector(self, s, omega: list, psi: list, f, n: int) -> list:
        """psi^{n+1}: here a second multi-level Poisson solve of omega^{n+1} (into ``psi``)."""
        return s.grid.poisson(omega, psi)

    @staticmethod
    def move_body(s, f, target: BodyTarget, Om, vel_next, dt: float) -> None:
        """Force F = -rho R sum_k f_k ds and moment of the fluid on each plate; its velocity
        (backward Euler under F and gravity, or ``vel_next``), position (trapezoidal), pitch, time."""
        p, body = s.p, s.body
        c, sn = target.cos, target.sin
        Fg = -p.fluid_density * body.total(f)  # grid axes
        s.force = np.stack([c * Fg[:, 0] - sn * Fg[:, 1], sn * Fg[:, 0] + c * Fg[:, 1]], axis=1)  # R F
        s.moment = -p.fluid_density * body.torque(f)
        s.f = f
        v_old = s.vel.copy()
        if vel_next is None:
            s.vel = s.vel + dt * (s.force / s.mass[:, None] + np.array([0.0, -p.gravity]))
        else:
            s.vel = np.array(target.V, dtype=float)
        s.xy = s.xy + 0.5 * dt * (v_old + s.vel)
        s.beta = target.beta
        s.rate = np.array(Om, dtype=float)
        s.t = s.t + dt

    # ------------------------------------------------------------------ what the scheme means for the operators
    def add_forcing(self, omega0: np.ndarray, src: np.ndarray, n: int) -> None:
        """omega0 += A^-1 src on the finest level, for src = dt curl(E^T f) on the markers' window."""
        raise NotImplementedError

    def response_matrix(self, n: int) -> np.ndarray:
        """M for step size control_dt / n: solved for it (2 nb multi-level Poisson solves)."""
        return self.ops.unit_responses(n)[0]

    def min_substeps(self) -> int:
        """The fewest time steps per control step that the scheme allows."""
        return 1


class ExplicitAB2Stepper(TimeStepper):
    """Diffusion by AB2 with the advection (``diffusion: explicit``): A = I, so the forcing's
    vorticity is dt times a fixed linear map of f, M(dt) = dt M1, and its streamfunction is
    dt Psi f for a stored basis Psi. Stable for nu dt / h^2 <= MAX_DIFFUSION_NUMBER."""

    diffusion = "explicit"
    EXPLICIT_TERMS = "advection and diffusion"

    def __init__(self, ops):
        super().__init__(ops)
        self.M_unit_dt = None  # M / dt, from the first step size solved
        self.psi_basis = None  # Psi: the streamfunction on all levels per unit multiplier and unit dt, (2 nb, all nodes)

    def explicit_terms(self, s, Om) -> list:
        """N^n = -div(u_rel omega^n) + nu L omega^n."""
        nl = super().explicit_terms(s, Om)
        g = s.grid
        for k in range(g.levels):
            nl[k] += s.nu * NestedGrid.laplacian(s.omega[k], g.hs[k])
        return nl

    def predictor(self, s, nl: list, dt: float, n: int) -> list:
        """omega* = omega^n + dt (w1 N^n + w0 N^{n-1}) on every level's interior; the coarse
        levels restricted from the fine ones, the fine levels' boundaries from the coarse ones."""
        g = s.grid
        w1, w0 = self.ab2_weights(s, dt)
        new = g.zeros((s.N,), s.dtype)
        for k in range(g.levels):
            w = new[k][:, 1:-1, 1:-1]
            w[...] = s.omega[k][:, 1:-1, 1:-1]
            w += w1 * nl[k]
            w += w0 * s.nl_prev[k]
        g.restrict_all(new)
        for k in range(g.levels - 2, -1, -1):
            g.set_boundary_from_coarse(new[k], new[k + 1])
        return new

    def corrector(self, s, omega: list, psi: list, f, n: int) -> list:
        """psi^{n+1} = psi* + dt Psi f from BASIS_MIN_PLATES plates on (one matrix product for
        the batch), else the Poisson solve of omega^{n+1}."""
        if s.N < BASIS_MIN_PLATES:
            return super().corrector(s, omega, psi, f, n)
        self.ops.response_matrix(n)  # builds Psi with the first M
        g = s.grid
        d = (f * self.ops.dt(n)).astype(s.dtype) @ self.psi_basis
        d = d.reshape(f.shape[0], g.levels, g.nx + 1, g.ny + 1)
        for k, a in enumerate(psi):
            a += d[:, k]
        return psi

    def add_forcing(self, omega0: np.ndarray, src: np.ndarray, n: int) -> None:
        """omega0 += src (A = I)."""
        i0, i1, j0, j1 = self.ops.body.window
        omega0[:, i0:i1, j0:j1] += src.astype(omega0.dtype, copy=False)

    def response_matrix(self, n: int) -> np.ndarray:
        """M(dt) = dt M1: the first step size's M (and Psi) solved, every other one a scaling of it."""
        ops = self.ops
        if self.M_unit_dt is not None:
            return self.M_unit_dt * ops.dt(n)
        M, self.psi_basis = ops.unit_responses(n, streamfunctions=True)
        self.M_unit_dt = M / ops.dt(n)
        return M

    def min_substeps(self) -> int:
        """The fewest time steps per control step with nu dt / h^2 <= MAX_DIFFUSION_NUMBER on the finest level."""
        p = self.ops.p
        d = p.nu * p.control_dt / p.h ** 2
        return max(1, math.ceil(d / MAX_DIFFUSION_NUMBER - 1e-12))


class CrankNicolsonStepper(TimeStepper):
    """Diffusion by Crank-Nicolson (``diffusion: crank_nicolson``): A = 1 - a L, a = nu dt / 2,
    diagonal in each level's sine transform; M holds A^-1 and is solved per step size."""

    diffusion = "crank_nicolson"
    PREDICTOR = "vorticity update (CN solves)"

    def predictor(self, s, nl: list, dt: float, n: int) -> list:
        """(1 - a L) omega* = (1 + a L) omega^n + dt (w1 N^n + w0 N^{n-1}), level by level from the
        coarsest, each taking omega*'s boundary values from the next coarser one."""
        g = s.grid
        w1, w0 = self.ab2_weights(s, dt)
        new = g.zeros((s.N,), s.dtype)
        a, cn = 0.5 * s.nu * dt, self.ops.cn(n)
        for k in range(g.levels - 1, -1, -1):
            if k < g.levels - 1:
                g.set_boundary_from_coarse(new[k], new[k + 1])
            c = a / (g.hs[k] * g.hs[k])
            rhs = self.explicit_half(s.omega[k], c, s.dtype)
            rhs += w1 * nl[k]
            rhs += w0 * s.nl_prev[k]
            g.add_boundary_term(rhs, new[k], c)  # L omega*'s boundary values, known: to the right-hand side
            new[k][:, 1:-1, 1:-1] = dst2(dst2(rhs) * cn[k])
        g.restrict_all(new)
        return new

    @staticmethod
    def explicit_half(w: np.ndarray, c: float, dtype) -> np.ndarray:
        """(1 + a L) w at the interior nodes, c = a / h^2 (5-point L)."""
        rhs = w[:, 2:, 1:-1] + w[:, :-2, 1:-1]
        rhs += w[:, 1:-1, 2:]
        rhs += w[:, 1:-1, :-2]
        rhs *= dtype.type(c)
        rhs += dtype.type(1.0 - 4.0 * c) * w[:, 1:-1, 1:-1]
        return rhs

    def add_forcing(self, omega0: np.ndarray, src: np.ndarray, n: int) -> None:
        """omega0 += A^-1 src on the finest level (src zero outside the markers' window, A^-1 with
        zero boundary values)."""
        ops = self.ops
        i0, i1, j0, j1 = ops.body.window
        full = np.zeros((src.shape[0], ops.grid.nx - 1, ops.grid.ny - 1), dtype=omega0.dtype)
        full[:, i0 - 1:i1 - 1, j0 - 1:j1 - 1] = src
        cn0 = ops.cn(n)[0].astype(omega0.dtype, copy=False)
        omega0[:, 1:-1, 1:-1] += dst2(dst2(full) * cn0)


# the stepper of each value of CfdParams.diffusion
STEPPERS = {cls.diffusion: cls for cls in (ExplicitAB2Stepper, CrankNicolsonStepper)}

"""Quasi-steady flat-plate flight: lift and drag from the paper's fit of Navier-Stokes data.

Paper Eqs. 2-4, with the angles of its Figure 2 (counter-clockwise, beta measured from -x):

    gamma = atan2(-v, -u)            flight-path angle (0 when flying towards -x)
    alpha = gamma - beta             angle of attack
    cL = 1.3433 sin(2 alpha)         cD = 1.5055 - 1.3509 cos(2 alpha)
    L = 1/2 rho U^2 S cL             D = 1/2 rho U^2 S cD
    m du/dt = D cos(gamma) - L sin(gamma)
    m dv/dt = -m g + D sin(gamma) + L cos(gamma)

With cos(gamma) = -u/U and sin(gamma) = -v/U these become polynomial in (u, v, U) and need no
trigonometric call: du/dt = k U (-cD u + cL v), dv/dt = -g + k U (-cD v - cL u), k = rho S/(2m).
The functions below use arithmetic operators only, so they take Python floats (the fast path of
a single plate) and numpy arrays (a batch of plates) alike.

Time stepping: one physical step of dt first sets beta <- beta + beta_dot dt, then integrates the
translational ODE over dt with that beta held, with the classical 4th-order Runge-Kutta scheme.
A control step spans ``substeps`` physical steps with the pitch rate held.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from aerorl.kinds import Integer, Number, Positive, check_fields, setting

SUBSTEPS_MAX = 1000  # physical steps per control step (the paper: 1, 2, 5); one control step is one uninterruptible call


@dataclass
class PlateParams:
    """Physical parameters of the plate and the fluid. Defaults are the paper's baseline.

    Attributes:
        chord, span, thickness: plate dimensions [m] (paper: 0.01, 0.01, 2e-4).
        fluid_density: d_f [kg/m^3] (paper: 1).
        density_ratio: d_s / d_f (paper: 30; case d^150 uses 150).
        gravity: g [m/s^2], pointing to -y.
        dt: physical time step [s] (paper: 2e-5).
        substeps: physical steps per control step, k (paper: 1; f^1/2 and f^1/5 use 2 and 5).
        cl_amp, cd_mean, cd_amp: the fit of Eq. 3.
    """

    chord: float = setting(0.01, Positive("metres"))
    span: float = setting(0.01, Positive("metres"))
    thickness: float = setting(2e-4, Positive("metres"))
    fluid_density: float = setting(1.0, Positive("kg/m^3"))
    density_ratio: float = setting(30.0, Positive())
    gravity: float = setting(9.806, Number(0.0, what="m/s^2, pointing to -y"))
    dt: float = setting(2e-5, Positive("seconds"))
    substeps: int = setting(1, Integer(1, SUBSTEPS_MAX, what="physical steps per control step"))
    cl_amp: float = setting(1.3433, Number())
    cd_mean: float = setting(1.5055, Number())
    cd_amp: float = setting(1.3509, Number())

    def __post_init__(self):
        check_fields(self, "env.physics.")

    @property
    def mass(self) -> float:
        return self.density_ratio * self.fluid_density * self.chord * self.span * self.thickness

    @property
    def area(self) -> float:
        return self.chord * self.span

    @property
    def control_dt(self) -> float:
        return self.dt * self.substeps


BASELINE = PlateParams()  # the paper's plate


def coefficients(alpha, p: PlateParams = BASELINE):
    """Lift and drag coefficients of Eq. 3 at angle of attack alpha [rad]."""
    return p.cl_amp * np.sin(2 * alpha), p.cd_mean - p.cd_amp * np.cos(2 * alpha)


def derivatives(u, v, cos2b, sin2b, k, g, cl_amp, cd_mean, cd_amp):
    """(du/dt, dv/dt) at velocity (u, v) for a plate at pitch beta given by cos(2b), sin(2b)."""
    u2, v2 = u * u, v * v
    U2 = u2 + v2
    U = U2 ** 0.5
    # cos(2 alpha) and sin(2 alpha), alpha = gamma - beta, with cos(gamma) = -u/U, sin(gamma) = -v/U
    cos2g, sin2g = (u2 - v2) / U2, 2 * u * v / U2
    cos2a = cos2g * cos2b + sin2g * sin2b
    sin2a = sin2g * cos2b - cos2g * sin2b
    cl = cl_amp * sin2a
    cd = cd_mean - cd_amp * cos2a
    kU = k * U
    return kU * (-cd * u + cl * v), -g + kU * (-cd * v - cl * u)


def advance(x, y, u, v, beta, beta_dot, p: PlateParams):
    """One control step (``p.substeps`` physical steps of RK4) of one plate or a batch of plates."""
    k = p.fluid_density * p.area / (2 * p.mass)
    g, dt, h = p.gravity, p.dt, p.dt / 2
    consts = (k, g, p.cl_amp, p.cd_mean, p.cd_amp)
    batch = isinstance(u, np.ndarray)
    cos, sin = (np.cos, np.sin) if batch else (math.cos, math.sin)
    for _ in range(p.substeps):
        beta = beta + beta_dot * dt
        c2b, s2b = cos(2 * beta), sin(2 * beta)
        a1, b1 = derivatives(u, v, c2b, s2b, *consts)
        u2, v2 = u + h * a1, v + h * b1
        a2, b2 = derivatives(u2, v2, c2b, s2b, *consts)
        u3, v3 = u + h * a2, v + h * b2
        a3, b3 = derivatives(u3, v3, c2b, s2b, *consts)
        u4, v4 = u + dt * a3, v + dt * b3
        a4, b4 = derivatives(u4, v4, c2b, s2b, *consts)
        x = x + dt / 6 * (u + 2 * u2 + 2 * u3 + u4)
        y = y + dt / 6 * (v + 2 * v2 + 2 * v3 + v4)
        u = u + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
        v = v + dt / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
    return x, y, u, v, beta


class QuasiSteadyPhysics:
    """The low-order model, a :class:`~aerorl.envs.physics.Physics` of any number of plates.

    ``reset(state)`` places N plates (state of shape (N, 5): x, y, u, v, beta), ``reset(state,
    idx)`` replaces plates ``idx`` only, and ``advance(beta_dot, mask)`` moves the plates (where
    ``mask``) by one control step at pitch rates ``beta_dot`` (shape (N,)). Both return the state
    of all N plates.

    Args:
        params: a :class:`PlateParams`, or a dict of its fields (``overrides`` are added to it).
        plate: the task's :class:`~aerorl.envs.physics.Plate`: its chord is the model's (a
            different ``chord`` in ``params`` is refused, named ``env.physics.chord``).
    """

    last_forces = None  # the model reports no fluid force

    def __init__(self, params: PlateParams | dict | None = None, plate=None, **overrides):
        if isinstance(params, PlateParams) and plate is None and not overrides:
            self.params = params
        else:
            fields = dataclasses.asdict(params) if isinstance(params, PlateParams) else dict(params or {})
            fields.update(overrides)
            if plate is not None:
                fields = plate.fill(fields, "env.physics", ("chord",))
            self.params = PlateParams(**fields)
        self.control_dt = self.params.control_dt
        self.state = None

    def reset(self, state: np.ndarray, idx=None) -> np.ndarray:
        if idx is None or self.state is None:
            self.state = np.array(state, dtype=np.float64, copy=True)
        else:
            self.state[idx] = state
        return self.state.copy()

    def advance(self, beta_dot, mask=None) -> np.ndarray:
        """Advance every plate (or those where ``mask`` is true) by one control step."""
        s = self.state
        beta_dot = np.asarray(beta_dot, dtype=np.float64).reshape(-1)
        if len(s) == 1:  # fast path: Python floats
            new = advance(*s[0].tolist(), float(beta_dot[0]), self.params)
            if mask is None or mask[0]:
                s[0] = new
            return s.copy()
        idx = slice(None) if mask is None else np.flatnonzero(mask)
        new = advance(*(s[idx].T), beta_dot[idx], self.params)
        s[idx] = np.stack(new, axis=1)
        return s.copy()

    def close(self) -> None:
        """Nothing to release."""

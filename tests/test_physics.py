"""Quasi-steady flat-plate physics (paper Section 2.2, Eqs. 2-4, Figure 2).

Every expected number here is computed independently of aerorl.quasi_steady.model: by hand, from
the paper's equations written with explicit trigonometry, or with scipy's DOP853 integrator.
"""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from aerorl.errors import ConfigError
from aerorl.quasi_steady import (
    PlateParams,
    QuasiSteadyPhysics,
    coefficients,
    derivatives,
)

RHO_F, CHORD, SPAN, THICK, RATIO, G = 1.0, 0.01, 0.01, 2e-4, 30.0, 9.806
MASS = RATIO * RHO_F * CHORD * SPAN * THICK  # 6e-7 kg
AREA = CHORD * SPAN  # 1e-4 m^2


def paper_accel(u, v, beta, mass=MASS, area=AREA, rho=RHO_F, g=G):
    """(du/dt, dv/dt) from Eqs. 2-4 with the angles of Figure 2, written with trigonometry."""
    U = math.hypot(u, v)
    gam = math.atan2(-v, -u)
    alpha = gam - beta
    cl = 1.3433 * math.sin(2 * alpha)
    cd = 1.5055 - 1.3509 * math.cos(2 * alpha)
    L = 0.5 * rho * U**2 * area * cl
    D = 0.5 * rho * U**2 * area * cd
    dudt = (D * math.cos(gam) - L * math.sin(gam)) / mass
    dvdt = -g + (D * math.sin(gam) + L * math.cos(gam)) / mass
    return dudt, dvdt


PAPER = PlateParams()  # the paper's plate


def lib_accel(u, v, beta, p=PAPER):
    k = p.fluid_density * p.area / (2 * p.mass)
    return derivatives(u, v, math.cos(2 * beta), math.sin(2 * beta), k, p.gravity, p.cl_amp, p.cd_mean, p.cd_amp)


def test_mass_area_and_defaults():
    p = PlateParams()
    assert p.mass == pytest.approx(6e-7, rel=1e-12)
    assert p.area == pytest.approx(1e-4, rel=1e-12)
    assert p.dt == 2e-5 and p.substeps == 1
    assert p.control_dt == pytest.approx(2e-5)
    assert PlateParams(substeps=5).control_dt == pytest.approx(1e-4)
    assert PlateParams(density_ratio=150).mass == pytest.approx(3e-6, rel=1e-12)
    # k = rho S / (2 m) = 1e-4 / 1.2e-6
    assert p.fluid_density * p.area / (2 * p.mass) == pytest.approx(83.3333333, rel=1e-8)


def test_coefficients_eq3():
    for a in (0.0, 0.3, math.radians(40), -1.0):
        cl, cd = coefficients(a)
        assert cl == pytest.approx(1.3433 * math.sin(2 * a), abs=1e-14)
        assert cd == pytest.approx(1.5055 - 1.3509 * math.cos(2 * a), abs=1e-14)
    # at alpha = 0: no lift, minimum drag 0.1546; at 45 deg: cL = 1.3433, cD = 1.5055
    assert coefficients(0.0) == pytest.approx((0.0, 0.1546))
    assert coefficients(math.pi / 4) == pytest.approx((1.3433, 1.5055))


@pytest.mark.parametrize("u,v,beta", [
    (-10.0, 0.0, 0.0),
    (-10.0, 0.0, -0.1),
    (-8.0, 1.5, -0.3),
    (-7.0, -2.0, 0.2),
    (-3.0, 4.0, 1.0),
    (2.0, -1.0, -0.5),   # flying backwards and down
])
def test_derivatives_match_paper_equations(u, v, beta):
    du, dv = lib_accel(u, v, beta)
    du_ref, dv_ref = paper_accel(u, v, beta)
    assert du == pytest.approx(du_ref, rel=1e-10, abs=1e-9)
    assert dv == pytest.approx(dv_ref, rel=1e-10, abs=1e-9)


def test_level_flight_at_zero_pitch_by_hand():
    # u=-10, v=0, beta=0: gamma=0, alpha=0, cL=0, cD=0.1546; D = 0.5*1*100*1e-4*0.1546 = 7.73e-4 N
    du, dv = lib_accel(-10.0, 0.0, 0.0)
    assert du == pytest.approx(7.73e-4 / 6e-7, rel=1e-9)  # drag decelerates: +x
    assert dv == pytest.approx(-9.806, rel=1e-12)


def test_figure2_sign_negative_beta_gives_lift():
    """Figure 2: beta < 0 (plate nose-up when flying to -x) gives alpha > 0 and upward lift."""
    for beta in (-0.05, -0.2, -0.6):
        du, dv = lib_accel(-10.0, 0.0, beta)
        assert dv > -G
        assert du > 0  # drag still opposes the motion to -x
    du, dv = lib_accel(-10.0, 0.0, 0.2)
    assert dv < -G  # positive beta pushes the plate down


def _reference_episode(actions, substeps):
    """Integrate Eqs. 2-4 with DOP853, beta updated first then held for each physical step."""
    dt = 2e-5

    def rhs(t, z, beta):
        du, dv = paper_accel(z[2], z[3], beta)
        return [z[2], z[3], du, dv]

    z = np.array([0.0, 0.0, -10.0, 0.0])
    beta = 0.0
    out = []
    for a in actions:
        for _ in range(substeps):
            beta = beta + a * 500.0 * dt
            sol = solve_ivp(rhs, (0.0, dt), z, method="DOP853", rtol=1e-11, atol=1e-15, args=(beta,))
            z = sol.y[:, -1]
        out.append(np.r_[z, beta])
    return np.array(out)


@pytest.mark.parametrize("substeps", [1, 5])
def test_rk4_matches_dop853_over_an_episode(substeps):
    rng = np.random.default_rng(12)
    n = 150 if substeps == 1 else 40
    actions = rng.uniform(-1, 1, n)
    phys = QuasiSteadyPhysics(substeps=substeps)
    phys.reset(np.array([[0.0, 0.0, -10.0, 0.0, 0.0]]))
    got = np.array([phys.advance(np.array([a * 500.0]))[0] for a in actions])
    ref = _reference_episode(actions, substeps)
    # positions and velocities to 1e-6 relative (scale: the state's own magnitude)
    for col in range(4):
        scale = np.max(np.abs(ref[:, col]))
        np.testing.assert_allclose(got[:, col], ref[:, col], rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(got[:, 4], ref[:, 4], rtol=1e-12, atol=1e-15)
    assert abs(got[-1, 0]) > 1e-3  # the plate actually travelled


def test_beta_updated_before_the_force_evaluation():
    """One step of pitch rate 500 rad/s: beta = 0.01 rad is already used over that step."""
    p = QuasiSteadyPhysics()
    p.reset([[0.0, 0.0, -10.0, 0.0, 0.0]])
    s = p.advance([500.0])[0]
    assert s[4] == pytest.approx(0.01, rel=1e-12)
    ref = _reference_episode([1.0], 1)[0]
    np.testing.assert_allclose(s[:2], ref[:2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(s[2:4], ref[2:4], rtol=0, atol=1e-8)
    # had beta still been 0 over this step, v would be about -g dt = -2e-4 instead of -4.55e-3
    assert s[3] < -4e-3


def test_batch_path_equals_scalar_path():
    rng = np.random.default_rng(3)
    states = np.c_[rng.uniform(-0.01, 0, 4), rng.uniform(-0.002, 0.002, 4), rng.uniform(-10, -6, 4),
                   rng.uniform(-1, 1, 4), rng.uniform(-0.2, 0.2, 4)]
    rates = rng.uniform(-500, 500, (10, 4))
    batch = QuasiSteadyPhysics(substeps=2)
    batch.reset(states)
    singles = [QuasiSteadyPhysics(substeps=2) for _ in range(4)]
    for i, s in enumerate(singles):
        s.reset(states[i:i + 1])
    for r in rates:
        b = batch.advance(r)
        for i, s in enumerate(singles):
            one = s.advance(r[i:i + 1])
            np.testing.assert_allclose(b[i], one[0], rtol=1e-12, atol=1e-16)


def test_batch_mask_freezes_masked_plates():
    st = np.tile([0.0, 0.0, -10.0, 0.0, 0.0], (3, 1))
    p = QuasiSteadyPhysics()
    p.reset(st)
    out = p.advance([100.0, 100.0, 100.0], mask=np.array([True, False, True]))
    np.testing.assert_array_equal(out[1], st[1])
    assert out[0, 0] < 0 and out[2, 0] < 0
    np.testing.assert_array_equal(out[0], out[2])


def test_reset_copies_the_state():
    st = np.array([[0.0, 0.0, -10.0, 0.0, 0.0]])
    p = QuasiSteadyPhysics()
    p.reset(st)
    p.advance([0.0])
    assert st[0, 0] == 0.0


@pytest.mark.parametrize("key,value", [
    ("density_ratio", -1), ("density_ratio", 0), ("chord", 0.0), ("span", -0.01), ("thickness", 0),
    ("fluid_density", -1.0), ("dt", 0.0), ("gravity", -9.8), ("substeps", 0), ("substeps", 2.5),
    ("density_ratio", float("nan")),
])
def test_bad_plate_params_raise_config_error_naming_key(key, value):
    with pytest.raises(ConfigError, match=key):
        PlateParams(**{key: value})
    with pytest.raises(ConfigError, match=key):
        QuasiSteadyPhysics(**{key: value})

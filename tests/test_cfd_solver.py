"""Physics checks of the immersed-boundary plate solver on coarse grids (the full study: docs/cfd.md)."""

import math
import time

import numpy as np
import pytest

from aerorl.cfd.body import DELTAS
from aerorl.cfd.grid import NestedGrid
from aerorl.cfd.flow_cache import initial_flow
from aerorl.cfd.solver import CfdParams, PlateSolver
from aerorl.errors import ConfigError
from aerorl.quasi_steady import PlateParams, QuasiSteadyPhysics

# coarse grids for CI: c/32 and c/24, finest level about 4c x 2.6c, 4 levels
UNIFORM = {"center_x": 0.75, "diffusion": "explicit", "max_substeps": 24}  # the uniform grids' numerics (the default grid is refined over the plate)
C32 = {"cells_per_chord": 32, "nx": 128, "ny": 84, "levels": 4, **UNIFORM}
C24 = {"cells_per_chord": 24, "nx": 96, "ny": 64, "substeps": 2, "levels": 4, **UNIFORM}


def fit(alpha_deg):
    a = math.radians(alpha_deg)
    return 1.3433 * math.sin(2 * a), 1.5055 - 1.3509 * math.cos(2 * a)


def test_poisson_inverts_the_laplacian_on_every_level():
    g = NestedGrid(32, 24, 0.1, 3)
    rng = np.random.default_rng(0)
    psi_true = g.zeros()
    omega = g.zeros()
    # a field on the coarsest level with psi = 0 on its boundary; finer levels take boundary values from it
    psi_true[2][1:-1, 1:-1] = rng.normal(size=(31, 23))
    omega[2][1:-1, 1:-1] = -NestedGrid.laplacian(psi_true[2], g.hs[2])
    psi = g.poisson(omega)
    np.testing.assert_allclose(psi[2], psi_true[2], atol=1e-10)
    lap = NestedGrid.laplacian(psi[1], g.hs[1])
    np.testing.assert_allclose(-lap, omega[1][1:-1, 1:-1], atol=1e-8)


def test_nested_grids_give_the_free_space_velocity_of_a_vortex():
    """A Gaussian vortex: u_theta = Gamma/(2 pi r) (1 - exp(-r^2/s^2)); psi = 0 is only imposed 16x farther out."""
    g = NestedGrid(64, 64, 0.05, 5)
    gam, s2 = 1.0, 0.3 ** 2
    omega = []
    for k in range(g.levels):
        X, Y = np.meshgrid(g.x[k], g.y[k], indexing="ij")
        omega.append(gam / (math.pi * s2) * np.exp(-(X ** 2 + Y ** 2) / s2))
    psi = g.poisson(omega)
    u, _ = NestedGrid.edge_velocities(psi[0], g.hs[0])
    ye = g.y[0][:-1] + 0.5 * g.hs[0]
    i0 = 32  # x = 0 column
    for j in (40, 50, 60):  # r = 0.425, 0.925, 1.425 (the last one near the finest level's edge)
        r = ye[j]
        exact = -gam / (2 * math.pi * r) * (1 - math.exp(-r * r / s2))  # u = -u_theta at x = 0, y > 0
        assert u[i0, j] == pytest.approx(exact, rel=0.02)


def impulsive_response(cpc: int, **kw) -> tuple[float, float]:
    """First-step ratios to potential flow of a plate started from rest (finest level ~4c x 2.6c):
    the force of a normal acceleration over (pi/4) rho c^2 a, and the moment of an angular
    acceleration over (pi/128) rho c^4 dOmega/dt. With explicit diffusion the first step's
    vorticity comes from the no-slip solve alone, so both are the inviscid impulsive response."""
    p = CfdParams(**{"cells_per_chord": cpc, "nx": 4 * cpc, "ny": int(round(2.6 * cpc / 4)) * 4, "precision": "float64", "levels": 4,
                     **UNIFORM, **kw})
    s = PlateSolver(p, plates=2)
    s.set_body([0, 0], [0, 0], 0.0)
    acc, ang = 1e4, 1e6
    s.substep(np.array([0.0, ang * p.dt]), [[0.0, acc * p.dt], [0.0, 0.0]])  # the grid frame accelerates with the plate
    ma = math.pi / 4 * p.fluid_density * p.chord ** 2 * acc
    inertia = math.pi / 128 * p.fluid_density * p.chord ** 4 * ang
    assert abs(s.force[0, 0]) < 1e-9 * ma  # no force along the chord
    assert np.hypot(*s.force[1]) < 1e-3 * inertia / p.chord  # a pitching symmetric plate feels ~no net force
    return -s.force[0, 1] / ma, -s.moment[1] / inertia


def extrapolate(h, q):
    """Observed order and h -> 0 value of a quantity q on three grids h[0] > h[1] > h[2]."""
    e1, e2 = q[0] - q[1], q[1] - q[2]
    r = h[0] / h[1]
    assert r == pytest.approx(h[1] / h[2])
    order = math.log(e1 / e2) / math.log(r)
    return order, q[2] - e2 / (r ** order - 1)


def test_added_mass_and_inertia_converge_to_potential_flow():
    """Verification (docs/cfd.md, study 3). The regularised delta smears the plate's edges over a few
    h, so the discrete plate responds like a potential-flow plate of an effective length L(h):
    added mass (pi/4) rho L^2, added moment of inertia (pi/128) rho L^4. On c/16, c/24, c/36 both
    give an L(h) that is longer than c, converges at about first order, and extrapolates to the
    chord within 1% (measured: 0.9996 c and 0.997 c)."""
    cpcs = (16, 24, 36)
    rm, ri = zip(*(impulsive_response(n) for n in cpcs))
    for q in (np.sqrt(rm), np.array(ri) ** 0.25):
        assert q[0] > q[1] > q[2] > 1.0
        order, q0 = extrapolate([1 / n for n in cpcs], q)
        assert 0.6 < order < 1.5
        assert q0 == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize("kernel", ["roma3", "hat"])
def test_delta_kernels_keep_the_moment_conditions(kernel):
    """sum_j delta(r - j) = 1 and sum_j (r - j) delta(r - j) = 0 wherever the marker sits in a cell."""
    r = np.linspace(-0.5, 0.5, 41)[:, None] - np.arange(-3, 4)[None, :]
    w = DELTAS[kernel](r)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose((r * w).sum(axis=1), 0.0, atol=1e-12)
    assert np.all(w[np.abs(r) >= {"roma3": 1.5, "hat": 1.0}[kernel]] == 0)


def test_hat_kernel_on_the_flight_grid_is_the_staggered_boundary_condition():
    """Plate on a node line, midpoint markers of spacing h: each marker's normal velocity is exactly
    the one v-edge it sits on (the c/h v-edges crossing the chord, none beyond it), its tangential
    velocity the mean of the four u-edges around it (two columns straddling it, the rows above and
    below the plate); the 3-point kernel spreads both over three rows."""
    p = CfdParams(kernel="hat", **C24)
    body = PlateSolver(p).ops.body
    g = NestedGrid(p.nx, p.ny, p.h, p.levels, (p.center_x * p.chord, p.center_y * p.chord))
    i0, i1, j0, j1 = body.window
    ev = body.Ev.reshape(body.nb, i1 - i0 + 1, j1 - j0)
    eu = body.Eu.reshape(body.nb, i1 - i0, j1 - j0 + 1)
    assert body.nb == 24
    xv = (g.x[0][:-1] + 0.5 * p.h)[i0 - 1:i1]  # v-edge x, columns of the window
    yv = g.y[0][j0:j1]
    for k in range(body.nb):
        (a, b), = np.argwhere(ev[k] > 1e-9)
        assert ev[k, a, b] == pytest.approx(1.0, abs=1e-9)
        assert xv[a] == pytest.approx(body.bx[k], abs=1e-12) and yv[b] == pytest.approx(0.0, abs=1e-12)
        big = np.argwhere(eu[k] > 1e-9)
        assert len(big) == 4 and np.allclose(eu[k][tuple(big.T)], 0.25)
    crossed = np.unique(np.argwhere(ev > 1e-9)[:, 1])
    assert xv[crossed].min() == pytest.approx(-0.5 * p.chord + 0.5 * p.h) and len(crossed) == 24
    roma = PlateSolver(CfdParams(**C24)).ops.body
    r0, r1, s0, s1 = roma.window
    ev_roma = roma.Ev.reshape(roma.nb, r1 - r0 + 1, s1 - s0)
    assert len(np.unique(np.argwhere(ev_roma > 1e-9)[:, 2])) == 3


@pytest.mark.parametrize("kernel", ["roma3", "hat"])
def test_kink_offsets_are_the_normal_distances_of_the_samples(kernel):
    """On the flight grid E samples the tangential velocity on the two u-rows at +-h/2 (weights 1/2):
    m = h/4 for every marker with either kernel; the normal velocity's samples: rows 0, +-h with
    weights 2/3, 1/6, 1/6 (3-point: m = h/6) or row 0 alone (hat: m = 0). At another plate angle
    the offsets are those of the rotated normal, and C acts on the tangential component only."""
    p = CfdParams(kernel=kernel, **C24)
    body = PlateSolver(p).ops.body
    nb, h = body.nb, p.h
    np.testing.assert_allclose(body.kink[:nb], h / 4, rtol=1e-12)
    np.testing.assert_allclose(body.kink[nb:], {"roma3": h / 6, "hat": 0.0}[kernel], atol=1e-12 * h)
    tilted = PlateSolver(CfdParams(kernel=kernel, plate_angle_deg=-30.0, **C24)).ops.body
    C = tilted.jump_matrix(p.nu)
    t, n = np.array([math.cos(tilted.phi), math.sin(tilted.phi)]), np.array([-math.sin(tilted.phi), math.cos(tilted.phi)])
    k = tilted.nb // 2
    f_normal, f_tangential = np.zeros(2 * tilted.nb), np.zeros(2 * tilted.nb)
    f_normal[[k, k + tilted.nb]], f_tangential[[k, k + tilted.nb]] = n, t
    assert np.abs(C @ f_normal).max() < 1e-12 * np.abs(C).max()
    out = C @ f_tangential
    np.testing.assert_allclose([out[k], out[k + tilted.nb]], tilted.kink[[k, k + tilted.nb]] * t / p.nu, rtol=1e-12)
    assert 0 < tilted.kink.min() and tilted.kink.max() < 1.5 * h


@pytest.mark.parametrize("kernel", ["roma3", "hat"])
def test_the_jump_correction_recovers_the_velocity_at_the_plate_from_a_kinked_profile(kernel):
    """A shear flow past the plate (on its node line) with slopes a+ above and a- below, u = U + a y:
    E samples it at +-h/2, E u = U + (h/4)(a+ - a-); with the force the jump condition gives,
    f = -nu (a+ - a-), E u + C f is U, the velocity at the plate itself, to round-off."""
    p = CfdParams(kernel=kernel, precision="float64", **C24)
    s = PlateSolver(p)
    g, body = s.grid, s.ops.body
    U, a_up, a_down = 3.0, -400.0, 250.0
    y = g.y[0][None, :]
    psi0 = np.broadcast_to(U * y + 0.5 * np.where(y > 0, a_up, a_down) * y ** 2, (g.nx + 1, g.ny + 1))[None]
    ub = body.velocity(psi0)
    nb = body.nb
    np.testing.assert_allclose(ub[0, :nb], U + 0.25 * p.h * (a_up - a_down), rtol=1e-10)
    f = np.zeros((1, 2 * nb))
    f[0, :nb] = -p.nu * (a_up - a_down)
    corrected = ub + f @ body.jump_matrix(p.nu).T
    np.testing.assert_allclose(corrected[0, :nb], U, rtol=1e-10)
    np.testing.assert_allclose(corrected[0, nb:], ub[0, nb:], atol=1e-12)


@pytest.mark.parametrize("kernel", ["roma3", "hat"])
@pytest.mark.parametrize("jump", ["none", "shear"])
def test_no_slip_is_enforced_with_either_kernel(kernel, jump):
    p = CfdParams(precision="float64", kernel=kernel, jump_correction=jump, **C24)
    s = PlateSolver(p)
    s.set_body([0, 0], [-10.0, 0.0], 0.3)
    for _ in range(20):
        s.substep(300.0, None)
    assert s.slip()[0] < 1e-9


def test_the_hat_kernel_smears_the_edges_less_and_converges_to_the_same_added_mass():
    """The 2-point kernel blocks the normal flow on the chord's own v-edges only: its effective
    length exceeds the chord by under a third of the 3-point kernel's excess on each grid (measured:
    0.044c against 0.172c at c/16, 0.020c against 0.084c at c/36), and it converges at about first
    order to the chord as well."""
    cpcs = (16, 24, 36)
    hat = np.sqrt([impulsive_response(n, kernel="hat")[0] for n in cpcs])
    roma = np.sqrt([impulsive_response(n)[0] for n in cpcs])
    assert np.all(hat - 1 < 0.33 * (roma - 1)) and hat[0] > hat[1] > hat[2] > 1.0
    order, q0 = extrapolate([1 / n for n in cpcs], hat)
    assert 0.6 < order < 1.5
    assert q0 == pytest.approx(1.0, abs=0.005)


def test_no_slip_is_enforced_in_the_moving_rotating_frame():
    p = CfdParams(precision="float64", **C24)
    s = PlateSolver(p)
    s.set_body([0, 0], [-10.0, 0.0], 0.0)
    for _ in range(20):
        s.substep(300.0, None)
    assert s.slip()[0] < 1e-9


def zero_incidence_drag(cpc: int, **kw) -> tuple[float, float]:
    """(mean cD over 2..4 c/U0, largest |cL|) of a plate started impulsively at U0 along its chord."""
    p = CfdParams(**{"cells_per_chord": cpc, "nx": 4 * cpc, "ny": int(round(2.6 * cpc / 4)) * 4, "precision": "float64", "levels": 4,
                     **UNIFORM, **kw})
    s = PlateSolver(p)
    s.set_body([0, 0], [-10.0, 0.0], 0.0)
    n = int(4 * p.chord / p.speed0 / p.dt)
    cl, cd = np.empty(n), np.empty(n)
    for i in range(n):
        s.advance(0.0, free=False)
        (cl[i],), (cd[i],) = s.coefficients()
    return float(cd[n // 2:].mean()), float(np.abs(cl).max())


def test_zero_incidence_drag_converges_above_blasius_and_there_is_no_lift():
    """alpha = 0: no lift by symmetry (float64: to round-off). The drag is skin friction, whose
    regularised-boundary error is the largest of all forces: it falls monotonically with h on
    c/16, c/24, c/36 (measured 0.262, 0.228, 0.214), and its h -> 0 extrapolation lies between
    Blasius (0.153 at Re = 300) and 1.5x it (measured 0.204, over this short 2..4 c/U0 window)."""
    cd, cl = zip(*(zero_incidence_drag(n) for n in (16, 24, 36)))
    assert max(cl) < 1e-10
    assert cd[0] > cd[1] > cd[2] > 0.153
    _, cd0 = extrapolate([1 / 16, 1 / 24, 1 / 36], cd)
    assert 0.153 < cd0 < 1.5 * 0.153


def test_the_jump_correction_removes_most_of_the_friction_drags_grid_dependence():
    """With no-slip imposed at the plate itself (jump_correction shear) the zero-incidence drag on
    c/16, c/24, c/36 still falls with h, stays above Blasius and below the uncorrected drag of each
    grid, and spreads over less than a third of the uncorrected series' range (measured 0.203,
    0.198, 0.194 against 0.262, 0.228, 0.214): the sample points' offset was most of its O(h) error."""
    grids = (16, 24, 36)
    plain = [zero_incidence_drag(n)[0] for n in grids]
    corrected = [zero_incidence_drag(n, jump_correction="shear")[0] for n in grids]
    assert corrected[0] > corrected[1] > corrected[2] > 0.153
    assert all(c < q for c, q in zip(corrected, plain))
    assert corrected[0] - corrected[2] < (plain[0] - plain[2]) / 3


@pytest.mark.parametrize("alpha", [40])
def test_fixed_plate_mean_forces_against_the_paper_fit(alpha):
    """Validation 1 on a c/32 grid: mean cL, cD over 10..20 c/U0 within 12% of the paper's fit."""
    p = CfdParams(plate_angle_deg=-alpha, **C32)
    s = PlateSolver(p)
    s.set_body([0, 0], [-10.0, 0.0], math.radians(-alpha))
    n = int(20 * p.chord / p.speed0 / p.dt)
    cl, cd = np.empty(n), np.empty(n)
    for i in range(n):
        s.substep(0.0, [[-10.0, 0.0]])
        (cl[i],), (cd[i],) = s.coefficients()
    fl, fd = fit(alpha)
    assert cl[n // 2:].mean() == pytest.approx(fl, rel=0.12)
    assert cd[n // 2:].mean() == pytest.approx(fd, rel=0.12)


def test_heavy_plate_falls_freely_whatever_its_pitch_rate():
    """Density ratio 1e6: the fluid barely acts, so the inertial velocity is V0 - g t (frame transform check).

    The plate starts moving along its chord (an impulsive start normal to it would give it the
    added-mass impulse of the fluid), at pitch 0.3 rad, and pitches at 400 rad/s.
    """
    p = CfdParams(density_ratio=1e6, **C24)
    s = PlateSolver(p)
    v0 = [-math.cos(0.3), -math.sin(0.3)]
    s.set_body([0, 0], v0, 0.3)
    for _ in range(10):
        s.advance(400.0)
    t = s.t[0]
    assert s.vel[0] == pytest.approx([v0[0], v0[1] - p.gravity * t], rel=1e-3)
    assert s.xy[0] == pytest.approx([v0[0] * t, v0[1] * t - 0.5 * p.gravity * t * t], rel=1e-3)
    assert s.beta[0] == pytest.approx(0.3 + 400.0 * t)


@pytest.mark.parametrize("ratio", [30.0, 5.0])
def test_free_flight_is_stable_below_the_added_mass(ratio, tmp_path):
    """Validation 4: 150 control steps of free flight; strong coupling keeps ratio 5 (m' < m_added/7) stable.

    The plate decelerates by drag like the low-order model (the CFD drag is higher, see docs/cfd.md).
    """
    p = CfdParams(density_ratio=ratio, warmup_convective=3.0, **C24)
    assert p.mass_per_span < math.pi / 4 * p.fluid_density * p.chord ** 2
    s = PlateSolver(p)
    flow = initial_flow(s, cache=tmp_path)
    s.reset_flow()
    s.set_flow(flow)
    s.set_body([0, 0], [-10.0, 0.0], 0.0)
    q = QuasiSteadyPhysics(PlateParams(density_ratio=ratio))
    q.reset(np.array([[0, 0, -10.0, 0, 0]]))
    for _ in range(150):
        s.advance(0.0)
        lo = q.advance(np.array([0.0]))[0]
    assert s.finite()[0]
    assert -10.0 < s.vel[0, 0] < 0.0 and abs(s.vel[0, 1]) < 0.5
    lost_cfd, lost_lo = 10.0 + s.vel[0, 0], 10.0 + lo[2]
    assert 0.7 * lost_lo < lost_cfd < 1.6 * lost_lo
    assert s.slip()[0] < 1e-5  # float32 fields


def test_the_initial_flow_keeps_the_courant_limit(tmp_path):
    """The initial flow takes the solver's own time steps per control step: where the fewest steps
    would break the Courant limit (here 1 step of 1e-4 s at c/24, Crank-Nicolson: Courant number
    about 2.4) a fixed step diverges and the initial flow does not; where the limit is not reached
    it is the fixed-step flow exactly."""
    kw = {**C24, "substeps": 1, "diffusion": "crank_nicolson", "control_dt": 1e-4, "warmup_convective": 3.0,
          "precision": "float64"}
    s = PlateSolver(CfdParams(**kw))
    fixed = PlateSolver(s.p, 1, s.ops)
    fixed.set_body([0, 0], [-10.0, 0], 0.0)
    with np.errstate(all="ignore"):
        for _ in range(30):
            fixed.substep(0.0, np.array([[-10.0, 0.0]]), 1)
    assert not np.isfinite(fixed.omega[0]).all()
    flow = initial_flow(s, cache=tmp_path)
    assert np.isfinite(flow["omega"]).all() and flow["t"] == pytest.approx(3e-3)
    capped = PlateSolver(CfdParams(**{**kw, "max_substeps": 1}))  # the limit cannot be kept: refused, not cached
    with np.errstate(all="ignore"), pytest.raises(FloatingPointError, match="initial flow diverged.*cells_per_chord 24"):
        initial_flow(capped, cache=tmp_path / "capped")
    assert not list((tmp_path / "capped").glob("*.npz"))
    calm = PlateSolver(CfdParams(**{**C24, "warmup_convective": 0.5, "precision": "float64"}))
    ref = PlateSolver(calm.p, 1, calm.ops)
    ref.set_body([0, 0], [-10.0, 0], 0.0)
    for _ in range(25 * calm.p.substeps):
        ref.substep(0.0, np.array([[-10.0, 0.0]]), calm.p.substeps)
    np.testing.assert_allclose(initial_flow(calm, cache=tmp_path)["omega"], ref.get_flow(0)["omega"], rtol=0, atol=1e-12)


def test_initial_flow_is_cached_on_disk(tmp_path):
    p = CfdParams(warmup_convective=0.2, **C24)
    s = PlateSolver(p)
    a = initial_flow(s, cache=tmp_path)
    files = list(tmp_path.glob("ibpm_*.npz"))
    assert len(files) == 1
    b = initial_flow(s, cache=tmp_path)  # loaded, not recomputed
    np.testing.assert_array_equal(a["omega"], b["omega"])
    p2 = CfdParams(warmup_convective=0.2, **{**C24, "reynolds": 200.0})
    initial_flow(PlateSolver(p2), cache=tmp_path)
    assert len(list(tmp_path.glob("ibpm_*.npz"))) == 2  # keyed by the physical parameters


@pytest.mark.parametrize("spoil", ["garbage", "nan", "shape", "pickle"])
def test_a_spoilt_initial_flow_file_is_reported_and_recomputed(tmp_path, caplog, spoil):
    """The cache folder is user-settable: a file that is not a valid flow for this grid (not an
    archive, non-finite values, another grid's shapes, an object array) is never used: it is
    logged with its name and the problem, and recomputed in its place."""
    p = CfdParams(warmup_convective=0.2, **C24)
    s = PlateSolver(p)
    good = initial_flow(s, cache=tmp_path)
    (f,) = tmp_path.glob("ibpm_*.npz")
    if spoil == "garbage":
        f.write_bytes(b"PK\x03\x04 not a zip")
    else:
        arrays = dict(np.load(f))
        if spoil == "nan":
            arrays["omega"][0, 5, 5] = np.nan
        elif spoil == "shape":
            arrays["omega"] = arrays["omega"][:, :-1]
        else:
            arrays["omega"] = np.array([object()], dtype=object)
        np.savez(f, **arrays)
    with caplog.at_level("WARNING", logger="aerorl.cfd.flow_cache"):
        again = initial_flow(s, cache=tmp_path)
    assert str(f) in caplog.text and "recomputing" in caplog.text
    np.testing.assert_array_equal(again["omega"], good["omega"])
    assert np.all(np.isfinite(np.load(f)["omega"]))  # replaced by the recomputed flow


def test_the_initial_flow_cache_keeps_the_most_recently_used(tmp_path, monkeypatch):
    from aerorl.cfd import flow_cache

    monkeypatch.setattr(flow_cache, "MAX_ENTRIES", 2)
    s = PlateSolver(CfdParams(warmup_convective=0.05, **C24))
    for beta in (0.0, 0.1):
        initial_flow(s, beta=beta, cache=tmp_path)
    time.sleep(0.01)
    initial_flow(s, beta=0.0, cache=tmp_path)  # used again: now the most recent
    time.sleep(0.01)
    initial_flow(s, beta=0.2, cache=tmp_path)
    def name(beta):
        return f"ibpm_{s.p.key({'vel': [-s.p.speed0, 0.0], 'beta': beta})}.npz"

    assert {f.name for f in tmp_path.glob("ibpm_*.npz")} == {name(0.0), name(0.2)}  # 0.1 was the least recent


@pytest.mark.parametrize("bad", [{"nx": 30}, {"cells_per_chord": 0}, {"reynolds": -1.0}, {"nx": 16, "cells_per_chord": 16},
                                 {"substeps": 0}, {"ib_retraction": 100.0}, {"kernel": "peskin4"},
                                 {"jump_correction": "yes"}])
def test_bad_parameters_are_refused_with_the_key(bad):
    with pytest.raises(ConfigError, match="cfd\\."):
        CfdParams(**bad)


def test_time_step_adapts_to_the_courant_number():
    """At high incidence the edge velocities exceed 2 U0: control steps get more substeps, and the
    variable-step scheme gives the same flow as fixed small steps."""
    kw = dict(plate_angle_deg=-60.0, **C24)
    runs = {}
    for name, extra in (("adaptive", {"max_cfl": 0.3}), ("fixed", {"max_cfl": 0.0, "substeps": 4})):
        s = PlateSolver(CfdParams(**{**kw, **extra}))
        s.set_body([0, 0], [-10.0, 0.0], math.radians(-60.0))
        subs = []
        for _ in range(50):
            s.advance(0.0, free=False)
            subs.append(int(s.last_substeps[0]))
        runs[name] = (tuple(c[0] for c in s.coefficients()), subs)
    (cl_a, cd_a), subs_a = runs["adaptive"]
    (cl_f, cd_f), _ = runs["fixed"]
    assert max(subs_a) > 2 and min(subs_a) >= 2
    assert cl_a == pytest.approx(cl_f, rel=0.03) and cd_a == pytest.approx(cd_f, rel=0.03)


# ------------------------------------------------------------------------------ many plates
C16 = {"cells_per_chord": 16, "nx": 64, "ny": 44, "precision": "float64", "substeps": 1, "max_cfl": 0.36, "levels": 4, **UNIFORM}


def test_a_batch_advances_each_plate_exactly_as_alone(tmp_path):
    """Four plates in one solver, each with its own pitch-rate sequence (so its own CFL choice of
    substeps), one that stops stepping (terminated) and one reset mid-batch, against the same
    plates each alone: identical to 1e-12 (float64) over 150 control steps."""
    p = CfdParams(warmup_convective=0.5, **C16)
    rng = np.random.default_rng(0)
    rates = np.stack([np.zeros(150), 500 * np.sin(0.2 * np.arange(150)), rng.uniform(-500, 500, 150),
                      np.full(150, -300.0)], axis=1)
    stop_at, reset_at = 60, 80
    batch = PlateSolver(p, plates=4)
    flow = initial_flow(batch, cache=tmp_path)
    batch.set_flow(flow)
    batch.set_body([0, 0], [-10.0, 0.0], 0.0)
    mixed = 0
    for k in range(150):
        active = np.ones(4, bool)
        active[2] = k < stop_at
        if k == reset_at:
            batch.set_flow(flow, [3])
            batch.set_body([0, 0], [-10.0, 0.0], 0.0, [3])
            batch.t[3] = 0.0
        batch.advance(rates[k], active=active)
        mixed += len(set(batch.last_substeps[active])) > 1
    assert mixed > 0  # some control steps advanced plates with different numbers of substeps
    for i in range(4):
        alone = PlateSolver(p, plates=1, operators=batch.ops)
        alone.set_flow(flow)
        alone.set_body([0, 0], [-10.0, 0.0], 0.0)
        for k in range(stop_at if i == 2 else 150):
            if i == 3 and k == reset_at:
                alone.set_flow(flow)
                alone.set_body([0, 0], [-10.0, 0.0], 0.0)
                alone.t[0] = 0.0
            alone.advance(rates[k, i : i + 1])
        for name in ("xy", "vel", "beta", "force", "t"):
            a, b = getattr(batch, name)[i], getattr(alone, name)[0]
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max(), err_msg=f"plate {i}: {name}")
        np.testing.assert_allclose(batch.omega[0][i], alone.omega[0][0], rtol=0, atol=1e-12 * np.abs(alone.omega[0]).max())


def test_a_plate_that_diverges_leaves_the_others_untouched():
    """A pitch rate of 1e5 rad/s blows one plate's flow up; the batch flags it (finite() False) and
    steps the others exactly as alone."""
    p = CfdParams(**C16)
    batch = PlateSolver(p, plates=3)
    batch.set_body([0, 0], [-10.0, 0.0], 0.0)
    alone = PlateSolver(p, plates=1, operators=batch.ops)
    alone.set_body([0, 0], [-10.0, 0.0], 0.0)
    ok = np.ones(3, bool)
    with np.errstate(all="ignore"):
        for _ in range(40):
            batch.advance(np.array([200.0, 1e5, 200.0]), active=ok)
            ok &= batch.finite()
            alone.advance(np.array([200.0]))
    assert list(ok) == [True, False, True]
    for i in (0, 2):
        np.testing.assert_allclose(batch.xy[i], alone.xy[0], rtol=1e-12)
        np.testing.assert_allclose(batch.force[i], alone.force[0], rtol=1e-12)


def test_float32_fields_follow_float64_over_an_episode():
    """The fast path (float32 fields; force solve and plate state in float64) against float64:
    over 150 free-flight control steps of a pitching plate the force history stays within 0.5% of
    its RMS and the final position within 5% of the win tolerance (0.01 rho0 = 2e-4 m)."""
    out = {}
    for prec in ("float32", "float64"):
        s = PlateSolver(CfdParams(**{**C16, "precision": prec}))
        s.set_body([0, 0], [-10.0, 0.0], 0.0)
        f = []
        for k in range(150):
            s.advance(400 * math.sin(0.15 * k))
            f.append(s.force[0].copy())
        out[prec] = (np.array(f), s.xy[0].copy())
    (f32, x32), (f64, x64) = out["float32"], out["float64"]
    rms = np.sqrt((f64 ** 2).mean(axis=0))
    assert np.all(np.abs(f32 - f64).max(axis=0) < 0.005 * rms)
    assert np.hypot(*(x32 - x64)) < 0.05 * 2e-4


def test_explicit_force_system_of_any_step_size_is_the_unit_response_scaled():
    """Explicit diffusion: M(dt) = dt M1, so a second step size is a scaling of the first one's
    (no new Poisson solves); it equals M solved afresh for that step size to round-off."""
    from aerorl.cfd.solver import Operators

    p = CfdParams(precision="float64", **C24)
    ops = Operators(p)
    m3 = ops.response_matrix(3).copy()

    def no_solve(*a, **k):
        raise AssertionError("a Poisson solve for a second explicit step size")

    ops.grid.poisson, solve = no_solve, ops.grid.poisson
    m7 = ops.response_matrix(7)
    ops.grid.poisson = solve
    fresh = Operators(p)
    m7_solved = fresh.response_matrix(7)  # the first step size of this set: solved
    np.testing.assert_allclose(m7, m7_solved, rtol=1e-12, atol=1e-12 * np.abs(m7_solved).max())
    np.testing.assert_allclose(m7, m3 * 3 / 7, rtol=1e-12, atol=1e-15)
    cn = Operators(CfdParams(**{**C24, "precision": "float64", "diffusion": "crank_nicolson"}))
    assert not np.allclose(cn.response_matrix(7), cn.response_matrix(3) * 3 / 7, rtol=1e-6)  # CN: its own per step size


@pytest.mark.parametrize("diffusion, explicit_terms, predictor", [("explicit", "advection and diffusion", "vorticity update"),
                                                                  ("crank_nicolson", "advection", "vorticity update (CN solves)")])
def test_a_step_times_the_named_stages_of_its_diffusion_schemes_stepper(diffusion, explicit_terms, predictor):
    """With ``timers`` set, each time step adds the wall time of each of its stepper's stages under
    the names benchmarks/cfd_step.py reports and the plates it stepped under ``substeps``; the
    numbers are the same with and without timers."""
    from collections import defaultdict

    p = CfdParams(**{**C24, "diffusion": diffusion, "precision": "float64"})
    timed, plain = PlateSolver(p, plates=2), PlateSolver(p, plates=2)
    timed.timers = defaultdict(float)
    for s in (timed, plain):
        s.advance([100.0, -200.0], substeps=2)
    stages = {explicit_terms, predictor, "poisson (predictor)", "body: interpolate, force solve, spread",
              "corrector (streamfunction of the forcing)", "other"}
    assert set(timed.timers) == stages | {"substeps"}
    assert timed.timers["substeps"] == 2 * 2
    assert all(timed.timers[k] > 0.0 for k in stages)
    assert np.array_equal(timed.force, plain.force) and np.array_equal(timed.omega[0], plain.omega[0])


def test_validation_report_joins_parts_and_extrapolates_a_first_order_series(tmp_path, monkeypatch):
    """experiments/cfd_validation.py: a forces case computed in parts is joined by angle only when
    whole; the four-grid table extrapolates c/50, c/80, c/128 (here phi = 1 + 2h exactly: order 1,
    h -> 0 = 1) beside the coarser three's reference."""
    import json

    import experiments.cfd_validation as V

    monkeypatch.setattr(V, "OUT", tmp_path)
    (tmp_path / "forces").mkdir()

    def case(cpc, alphas):
        per = {str(a): {q: {"mean": 1 + 2 / cpc, "se": 0.001} for q in ("cL", "cD")} for a in alphas}
        return {"params": {"cells_per_chord": cpc}, "alphas": alphas, "per_alpha": per, "date": "d", "commit": "c",
                "wall_s": 10.0, "ms_per_plate_control_step": 5.0}

    for n, cpc in (("c32_L6", 32), ("c50_L6", 50), ("c80_L6", 80)):
        (tmp_path / "forces" / f"{n}.json").write_text(json.dumps(case(cpc, V.ALPHAS)))
    (tmp_path / "forces" / "c128_L6.a50-60.json").write_text(json.dumps(case(128, [50, 60])))
    assert V.load("forces", "c128_L6") is None  # two angles of seven: not a whole case
    assert sorted(V.part_angles("c128_L6")) == [50, 60]
    rows = [r for r in V.finest_grid_table() if r.startswith("| 50 ") or r.startswith("| 60 ")]
    assert len(rows) == 4
    cells = rows[0].split(" | ")
    assert cells[6] == "1.00" and cells[7] == "1.0000"  # order, h -> 0
    assert cells[9] == f"{100 * 2 / 50:+.1f}%"  # c/50 vs h -> 0
    rest = [a for a in V.ALPHAS if a not in (50, 60)]
    (tmp_path / "forces" / f"c128_L6.a{'-'.join(map(str, rest))}.json").write_text(json.dumps(case(128, rest)))
    whole = V.load("forces", "c128_L6")
    assert whole["alphas"] == V.ALPHAS and whole["wall_s"] == 20.0
    assert V.finest_grid_table() == []  # whole: in the series table instead


def test_validation_local_table_uses_each_angles_reference_and_extrapolates_the_local_family(tmp_path, monkeypatch):
    """experiments/cfd_validation.py: the locally refined grids are measured against c/50-c/128
    where c/128 has the angle and c/32-c/80 elsewhere; the local family (c/50, c50_in100,
    c50_in200: the finest spacing halved twice) is extrapolated on its own (phi = 1 + 2h exactly:
    order 1, h -> 0 = 1)."""
    import json

    import experiments.cfd_validation as V

    monkeypatch.setattr(V, "OUT", tmp_path)
    (tmp_path / "forces").mkdir()

    def case(cpc, alphas, ms=5.0):
        per = {str(a): {q: {"mean": 1 + 2 / cpc, "se": 0.001} for q in ("cL", "cD")} for a in alphas}
        return {"params": {"cells_per_chord": cpc}, "alphas": alphas, "per_alpha": per, "wall_s": 10.0,
                "ms_per_plate_control_step": ms}

    for n, cpc in (("c32_L6", 32), ("c50_L6", 50), ("c80_L6", 80), ("c50_in100", 100), ("c50_in200", 200)):
        (tmp_path / "forces" / f"{n}.json").write_text(json.dumps(case(cpc, V.ALPHAS)))
    (tmp_path / "forces" / "c128_L6.a40.json").write_text(json.dumps(case(128, [40], ms=900.0)))
    table = V.local_table()
    rows = {r.split(" | ")[0][2:] + r.split(" | ")[1]: r.split(" | ") for r in table if r[:3] in ("| 1", "| 4")}
    assert rows["10cL"][2] == "c/32-c/80" and rows["40cL"][2] == "c/50-c/128"
    assert rows["10cL"][3] == "1.0000" and rows["40cL"][3] == "1.0000"  # exact first order: h -> 0 = 1
    assert rows["40cL"][4] == f"{100 * 2 / 50:+.1f}%" and rows["40cL"][6] == f"{100 * 2 / 128:+.1f}%"
    assert rows["10cL"][6] == "-"  # no c/128 at 10 deg
    assert rows["40cL"][8] == f"{100 * 2 / 200:+.1f}%"  # c50_in200
    assert rows["40cL"][9:11] == ["1.00", "1.0000"]  # the local family: order 1, h -> 0 = 1
    assert abs(float(rows["40cL"][11].rstrip(" |%"))) < 0.05
    assert table[-2].split(" | ")[3:8] == ["5", "5", "900", "5", "5"]  # ms per plate control step


def test_validation_treatment_table_sets_each_grid_beside_the_default_boundary_and_extrapolates_its_series(tmp_path, monkeypatch):
    """experiments/cfd_validation.py: a boundary treatment's grids (phi = 1 - 3h exactly) beside the
    default boundary's (phi = 1 + 2h), both against the default's reference (h -> 0 = 1); the
    treatment's own series extrapolates to 1 at order 1; a reference of order outside [0.5, 3]
    puts every distance in brackets."""
    import json

    import experiments.cfd_validation as V

    monkeypatch.setattr(V, "OUT", tmp_path)
    (tmp_path / "forces").mkdir()

    def case(cpc, k, odd=None):
        per = {str(a): {q: {"mean": 1 + k / cpc + (0.05 if a == odd else 0.0), "se": 0.001} for q in ("cL", "cD")}
               for a in V.ALPHAS}
        return {"params": {"cells_per_chord": cpc}, "alphas": V.ALPHAS, "per_alpha": per, "wall_s": 10.0, "ms_per_plate_control_step": 5.0}

    for n, cpc in (("c32_L6", 32), ("c50_L6", 50), ("c80_L6", 80)):
        (tmp_path / "forces" / f"{n}.json").write_text(json.dumps(case(cpc, 2.0)))
        (tmp_path / "forces" / f"{n}_sj.json").write_text(json.dumps(case(cpc, -3.0)))
    table = V.treatment_table("sj")
    rows = {r.split(" | ")[0][2:] + r.split(" | ")[1]: r.split(" | ") for r in table if r[:3] == "| 2"}
    assert rows["20cD"][3] == "1.0000"
    assert rows["20cD"][6:8] == [f"{100 * 2 / 50:+.1f}%", f"{-100 * 3 / 50:+.1f}%"]  # c/50, then c/50 corrected
    assert rows["20cD"][10:12] == ["1.00", "1.0000"] and rows["20cD"][12].rstrip(" |") == "+0.0%"
    assert V.shear_fine_table() == []  # no c/128 part yet
    part = case(128, -3.0)
    part["per_alpha"] = {"40": part["per_alpha"]["40"]}
    (tmp_path / "forces" / "c128_L6_sj.a40.json").write_text(json.dumps({**part, "alphas": [40]}))
    fine = [r.split(" | ") for r in V.shear_fine_table() if r.startswith("| 40 | cD")]
    assert fine[0][2] == "1.0000" and fine[0][5] == f"{1 - 3 / 128:.4f}" and fine[0][6] == "-"  # no default c/128 there
    assert fine[0][7:10] == ["1.00", "1.0000", "+0.0%"]
    (tmp_path / "forces" / "c50_L6.json").write_text(json.dumps(case(50, 2.0, odd=30)))  # 30 deg: not monotone
    rows = {r.split(" | ")[0][2:] + r.split(" | ")[1]: r.split(" | ") for r in V.treatment_table("sj") if r[:3] == "| 3"}
    assert rows["30cL"][4].startswith("(") and rows["30cL"][7].startswith("(")


def _forces_case(cpc, k, alphas=None, odd=None, ms=5.0):
    """A synthetic forces case of experiments/cfd_validation.py: every mean 1 + k h (+0.05 at angle
    ``odd``), its histories over 0.1-35 c/U0 1 + k h (1 + sin t) (cD twice that error)."""
    alphas = alphas or [0, 10, 20, 30, 40, 50, 60]
    t = np.round(np.arange(1, 351) * 0.1, 10)
    per = {str(a): {**{q: {"mean": 1 + k / cpc + (0.05 if a == odd else 0.0), "se": 0.001} for q in ("cL", "cD")},
                    "t": t.tolist(), "cl": (1 + k / cpc * (1 + np.sin(t))).tolist(),
                    "cd": (1 + 2 * k / cpc * (1 + np.sin(t))).tolist()} for a in alphas}
    return {"params": {"cells_per_chord": cpc}, "alphas": alphas, "per_alpha": per, "wall_s": 10.0, "ms_per_plate_control_step": ms}


def test_validation_reference_falls_back_to_the_corrected_series_where_the_default_one_is_not_clean(tmp_path, monkeypatch):
    """experiments/cfd_validation.py: a mean whose c/50-c/128 series is not monotone takes the jump-
    corrected c/50-c/128's h -> 0 when that one is clean (phi = 1 - 3h: exactly 1), and the accuracy
    table counts each grid's means within 3% of the references and names the farthest."""
    import json

    import experiments.cfd_validation as V

    monkeypatch.setattr(V, "OUT", tmp_path)
    (tmp_path / "forces").mkdir()
    write = lambda name, d: (tmp_path / "forces" / f"{name}.json").write_text(json.dumps(d))  # noqa: E731
    for n, cpc in (("c32_L6", 32), ("c80_L6", 80), ("c128_L6", 128)):
        write(n, _forces_case(cpc, 2.0))
    write("c50_L6", _forces_case(50, 2.0, odd=40))  # 40 deg: c/50-c/128 not monotone
    uniform, fine = {n: V.load("forces", n) for n in V.UNIFORM}, V.part_angles("c128_L6")
    ref, label = V.reference(40, "cL", uniform, fine)
    assert label == "c/50-c/128" and not V.clean(ref)  # no corrected series yet: the unclean one, bracketed
    for n, cpc in (("c50_L6_sj", 50), ("c80_L6_sj", 80)):
        write(n, _forces_case(cpc, -3.0))
    write("c128_L6_sj.a40", {**_forces_case(128, -3.0, alphas=[40])})
    ref, label = V.reference(40, "cL", uniform, fine)
    assert label == "c/50-c/128 sj" and V.clean(ref) and abs(ref["extrapolated"] - 1) < 1e-9
    assert V.reference(40, "cL", uniform, fine, corrected=False)[1] == "c/50-c/128"
    assert V.reference(30, "cL", uniform, fine)[1] == "c/50-c/128"  # clean: its own
    write("c50_in200", _forces_case(200, 2.0))
    rows = {r.split(" | ")[0][2:]: r.split(" | ") for r in V.accuracy_table() if r.startswith("| c")}
    assert rows["c50_in200"][1:3] == ["12", "12"] and rows["c50_in200"][3].startswith("+1.0% (")  # 1.01 everywhere
    assert rows["c50_L6"][1:3] == ["12", "0"] and rows["c50_L6"][3] == "+9.0% (40 deg cL)"  # 1.04, and 1.09 at 40 deg
    assert rows["c128_L6"][1:3] == ["12", "12"] and rows["c128_L6_sj"][1:3] == ["2", "2"]  # c/128 sj: its computed angle only


def test_validation_long_table_extrapolates_the_uniform_long_series_and_places_the_default_against_it(tmp_path, monkeypatch):
    """experiments/cfd_validation.py: the long runs (phi = 1 + 2h) of c/32, c/50, c/80 extrapolate to
    1 at order 1; the default grid c50_in200 is +1.0% from it; an angle a grid lacks is '-'."""
    import json

    import experiments.cfd_validation as V

    monkeypatch.setattr(V, "OUT", tmp_path)
    (tmp_path / "forces").mkdir()
    for n, cpc in (("c32_L6", 32), ("c50_L6", 50), ("c80_L6", 80), ("c50_in200", 200)):
        (tmp_path / "forces" / f"{n}.json").write_text(json.dumps(_forces_case(cpc, 2.0)))
        (tmp_path / "forces" / f"{n}_long.a40-50.json").write_text(json.dumps(_forces_case(cpc, 2.0, alphas=[40, 50])))
    (tmp_path / "forces" / "c32_L6_long.a30.json").write_text(json.dumps(_forces_case(32, 2.0, alphas=[30])))
    rows = {r.split(" | ")[0][2:] + r.split(" | ")[1]: r.split(" | ") for r in V.long_table() if r[:3] in ("| 3", "| 4")}
    assert rows["40cD"][-3:-1] == ["1.00", "1.0000"] and rows["40cD"][-1].rstrip(" |") == "+1.0%"
    assert rows["40cD"][-5:-3] == ["-", "-"]  # no c50_in100: no local family
    assert rows["30cL"][4:6] == ["-", "-"] and rows["30cL"][-1].rstrip(" |") == "-"  # c/50 lacks 30 deg


def test_validation_finest_local_table_extrapolates_c100_c200_c400_at_the_computed_angles(tmp_path, monkeypatch):
    """experiments/cfd_validation.py: with c/400 over the plate at one angle, c/100, c/200, c/400
    (phi = 1 + 2h) extrapolate to 1 at order 1 and the default grid is +1.0% from it."""
    import json

    import experiments.cfd_validation as V

    monkeypatch.setattr(V, "OUT", tmp_path)
    (tmp_path / "forces").mkdir()
    assert V.finest_local_table() == []
    for n, cpc in (("c32_L6", 32), ("c50_L6", 50), ("c80_L6", 80), ("c50_in100", 100), ("c50_in200", 200)):
        (tmp_path / "forces" / f"{n}.json").write_text(json.dumps(_forces_case(cpc, 2.0)))
    (tmp_path / "forces" / "c50_in400.a0-10.json").write_text(json.dumps(_forces_case(400, 2.0, alphas=[0, 10])))
    out = V.finest_local_table()
    k = next(i for i, r in enumerate(out) if r.startswith("The force histories"))
    rows = [r.split(" | ") for r in out[:k] if r.startswith("| 10 ")]
    assert len(rows) == 2  # cL and cD at 10 deg
    assert rows[0][5:8] == ["1.00", "1.0000", "+1.0%"]
    assert rows[0][8] == "1.0000 (c/32-c/80)" and rows[0][10] == "+0.5%"
    # the histories' differences halve with h: (1/100 - 1/200) / (1/200 - 1/400) = 2; no lift at 0 deg
    hist = {r.split(" | ")[0][2:]: r.rstrip(" |").split(" | ")[1:] for r in out[k:] if r[:3] in ("| 0", "| 1")}
    rms = np.sqrt(np.mean((1 + np.sin(np.arange(150, 351) * 0.1)) ** 2))
    assert hist["10"] == [f"{0.01 * rms:.4f}", f"{0.005 * rms:.4f}", "2.00", f"{0.02 * rms:.4f}", f"{0.01 * rms:.4f}", "2.00"]
    assert hist["0"][:3] == ["-", "-", "-"] and hist["0"][5] == "2.00"
    shifted = _forces_case(400, 2.0, alphas=[0, 10])
    shifted["per_alpha"]["10"]["t"] = (np.asarray(shifted["per_alpha"]["10"]["t"]) + 0.05).tolist()
    (tmp_path / "forces" / "c50_in400.a0-10.json").write_text(json.dumps(shifted))
    with pytest.raises(ValueError, match="at 10 deg: the three grids' histories are not sampled at the same times"):
        V.finest_local_table()


def test_validation_impulsive_start_in_the_courant_rule_or_in_start_substeps(monkeypatch):
    """experiments/cfd_validation.py: an impulsive start without ``start_substeps`` is one
    ``advance`` (the Courant rule's steps), bit for bit; with it, the first control step is that many
    equal time steps of control_dt / start_substeps; a forces case whose forces turn non-finite
    raises instead of writing means (here the divergence is injected)."""
    import experiments.cfd_validation as V

    p = CfdParams(**C16)
    angles = np.array([10.0, 40.0])
    ref = PlateSolver(p, plates=2)
    ref.set_body([0, 0], [-p.speed0, 0], -np.radians(angles))
    ref.advance(0.0, free=False)
    s = V.impulsive_start(p, angles)
    np.testing.assert_array_equal(np.concatenate(s.coefficients()), np.concatenate(ref.coefficients()))
    np.testing.assert_array_equal(s.last_substeps, ref.last_substeps)

    fine = PlateSolver(p, plates=2)
    fine.set_body([0, 0], [-p.speed0, 0], -np.radians(angles))
    for _ in range(6):
        fine.substep(np.zeros(2), fine.vel.copy(), 6)
    s = V.impulsive_start(p, angles, start_substeps=6)
    np.testing.assert_array_equal(np.concatenate(s.coefficients()), np.concatenate(fine.coefficients()))
    np.testing.assert_array_equal(s.last_substeps, [6, 6])
    assert s.t[0] == pytest.approx(p.control_dt, rel=1e-12)
    assert not np.allclose(np.concatenate(fine.coefficients()), np.concatenate(ref.coefficients()), rtol=1e-6)

    res = V.forces_case({**C16, "t_end": 0.2, "t_start": 0.0, "start_substeps": 6}, alphas=[40])
    assert res["start_substeps"] == 6 and "start_substeps" not in res["params"]

    advance = PlateSolver.advance

    def diverges(self, *args, **kwargs):
        advance(self, *args, **kwargs)
        self.force[:] = np.nan

    monkeypatch.setattr(PlateSolver, "advance", diverges)
    with pytest.raises(RuntimeError, match=r"diverged at alpha \[40\]"):
        V.forces_case({**C16, "t_end": 0.06, "t_start": 0.0}, alphas=[40])


def test_validation_start_table_compares_the_resolved_start_with_the_default_at_its_angles(tmp_path, monkeypatch):
    """experiments/cfd_validation.py: c50_in200_start at one angle against c50_in200 (means
    1 + 2/200 = 1.01 and 1 + 2/400 = 1.005): -0.50%, in SE units (0.001 each) -3.5."""
    import json

    import experiments.cfd_validation as V

    monkeypatch.setattr(V, "OUT", tmp_path)
    (tmp_path / "forces").mkdir()
    (tmp_path / "forces" / "c50_in200.json").write_text(json.dumps(_forces_case(200, 2.0)))
    assert V.start_table() == []
    (tmp_path / "forces" / "c50_in200_start.a40.json").write_text(json.dumps(_forces_case(400, 2.0, alphas=[40])))
    rows = [r.split(" | ") for r in V.start_table() if r.startswith("| 40 ")]
    assert [r[:2] for r in rows] == [["| 40", "cL"], ["| 40", "cD"]]
    assert rows[0][2:] == ["1.0100", "1.0050", "-0.50%", "-3.5 |"]


def test_the_training_grids_initial_flow_ships_with_the_package(tmp_path, monkeypatch):
    """The c50 initial flow of the default physics is in aerorl/cfd/flows under its key (a change of
    the solver's version or of those parameters fails here: regenerate the file), and an empty
    cache takes it without computing anything."""
    from aerorl.cfd import flow_cache
    from aerorl.cfd.grids import GRIDS

    p = CfdParams(**GRIDS["c50"])
    key = p.key({"vel": [-p.speed0, 0.0], "beta": 0.0})
    assert (flow_cache.SHIPPED / f"{flow_cache.PREFIX}{key}.npz").is_file(), "regenerate aerorl/cfd/flows (see its key)"
    solver = PlateSolver(p)
    monkeypatch.setattr(PlateSolver, "advance", lambda *a, **k: pytest.fail("computed a flow that ships"))
    flow = flow_cache.initial_flow(solver, cache=tmp_path)
    assert flow["omega"].shape[0] == p.levels and np.isfinite(flow["omega"]).all() and flow["t"] > 0
    assert list(tmp_path.iterdir()) == []  # read from the package, not copied

"""Physics checks of the immersed-boundary plate solver on coarse grids (the full study: docs/cfd.md)."""

import dataclasses
import math
import time

import numpy as np
import pytest

from aerorl.cfd.body import roma_delta
from aerorl.cfd.grid import NestedGrid
from aerorl.cfd.flow_cache import initial_flow
from aerorl.cfd.solver import RETIRED, CfdParams, PlateSolver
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


def test_the_delta_keeps_the_moment_conditions():
    """sum_j delta(r - j) = 1 and sum_j (r - j) delta(r - j) = 0 wherever the marker sits in a cell."""
    r = np.linspace(-0.5, 0.5, 41)[:, None] - np.arange(-3, 4)[None, :]
    w = roma_delta(r)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose((r * w).sum(axis=1), 0.0, atol=1e-12)
    assert np.all(w[np.abs(r) >= 1.5] == 0)


def test_on_the_flight_grid_the_delta_samples_three_rows_of_normal_and_two_of_tangential_velocity():
    """Plate on a node line, midpoint markers of spacing h: E takes each marker's normal velocity
    from the v-edge rows y = 0, +-h (weights 2/3, 1/6, 1/6) and its tangential velocity from the
    two u-edge rows at +-h/2 (1/2 each)."""
    p = CfdParams(**C24)
    body = PlateSolver(p).ops.body
    i0, i1, j0, j1 = body.window
    ev = body.Ev.reshape(body.nb, i1 - i0 + 1, j1 - j0).sum(axis=1)  # (marker, row)
    eu = body.Eu.reshape(body.nb, i1 - i0, j1 - j0 + 1).sum(axis=1)
    for rows, weights in ((ev, [1 / 6, 2 / 3, 1 / 6]), (eu, [0.5, 0.5])):
        used = np.flatnonzero(rows.max(axis=0) > 1e-12)
        assert len(used) == len(weights) and np.all(np.diff(used) == 1)
        np.testing.assert_allclose(rows[:, used], np.broadcast_to(weights, (body.nb, len(weights))), atol=1e-12)


def test_no_slip_is_enforced_on_a_pitched_plate():
    p = CfdParams(precision="float64", **C24)
    s = PlateSolver(p)
    s.set_body([0, 0], [-10.0, 0.0], 0.3)
    for _ in range(20):
        s.substep(300.0, None)
    assert s.slip()[0] < 1e-9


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


def test_a_retired_setting_at_the_behaviour_that_remains_is_accepted_and_dropped():
    """kernel and jump_correction left the solver (RETIRED): a parameter set written before, with
    them at roma3 and none, builds the same parameters (equal, the same flow_dict, no such field);
    retired_params drops them from a dict (a configuration's, a JSON file's, a client's hello)."""
    from aerorl.cfd.solver import retired_params

    old = {**C24, "kernel": "roma3", "jump_correction": "none"}
    p = CfdParams(**old)
    assert p == CfdParams(**C24) and p.flow_dict() == CfdParams(**C24).flow_dict()
    assert "kernel" not in p.__dict__ and "jump_correction" not in p.flow_dict()
    assert retired_params(old) == C24 and retired_params(C24) == C24
    assert dataclasses.replace(p, substeps=3) == CfdParams(**{**C24, "substeps": 3})


@pytest.mark.parametrize("key, value", [("kernel", "hat"), ("jump_correction", "shear")])
def test_a_retired_setting_at_a_value_that_left_is_refused_naming_the_last_commit_that_runs_it(key, value):
    from aerorl.cfd.solver import RETIRED_LAST_COMMIT, retired_params

    said = (f"cfd.{key}='{value}' is not allowed: {key} was removed from the solver, which always runs "
            f"{key}='{RETIRED[key][0]}' now; {key}='{value}' runs at commit {RETIRED_LAST_COMMIT} and before")
    with pytest.raises(ConfigError) as err:
        CfdParams(**{**C24, key: value})
    assert str(err.value) == said
    with pytest.raises(ConfigError, match=f"^env.cfd.solver.{key}='{value}' is not allowed: .* commit 516c99b"):
        retired_params({key: value}, "env.cfd.solver.")
    with pytest.raises(ConfigError, match=f"^cfd.{key}=None is not allowed: {key} was removed"):
        retired_params({key: None})


def test_the_cache_key_of_a_flow_is_the_one_it_had_before_the_settings_left():
    """CfdParams.key hashes the retired settings at the values that remain: keys computed at commit
    516c99b (the last with kernel and jump_correction), so users' caches and the shipped flow stay valid."""
    from aerorl.cfd.grids import GRIDS

    p = CfdParams(**GRIDS["c50"])
    assert p.key({"vel": [-p.speed0, 0.0], "beta": 0.0}) == "d85c72e754300e02"  # aerorl/cfd/flows/ibpm_d85c72e754300e02.npz
    for kw, keys in (({}, ("58986388213123aa", "6f6026d96b123dce")),
                     ({"markers": "ends", "ib_retraction": 2.0}, ("39c77b4923841c04", "825f7b03986fad40")),
                     ({"precision": "float64", "plate_angle_deg": -30.0}, ("d527b31f6f250fb8", "f2d115732fb40e9a"))):
        p = CfdParams(**C24, **kw)
        assert (p.key(), p.key({"vel": [-p.speed0, 0.0], "beta": 0.2})) == keys, kw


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

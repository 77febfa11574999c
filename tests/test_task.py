"""The glider task: observation (Eq. 5), reward (Eqs. 8-10), episode end, targets (Sections 3.1, 5)."""

import math

import numpy as np
import pytest

from aerorl.envs.task import (
    LOST_BACKWARDS,
    LOST_PASSED,
    RUNNING,
    WON,
    GliderTask,
    TaskConfig,
    eval_points_4,
    eval_points_11,
    eval_set,
    out_of_domain_points,
    random_points_100,
)
from aerorl.errors import ConfigError
from aerorl.quasi_steady import QuasiSteadyPhysics

B = np.array([-0.02, 0.002])
RHO0 = math.hypot(0.02, 0.002)  # |AB| of Task 1


def st(x, y, u=-10.0, v=0.0, beta=0.0):
    return np.array([[x, y, u, v, beta]], dtype=np.float64)


def hand_obs(x, y, u, v, beta, xb, yb, k1, k2=10.0, k3=5.0, sin_beta=False):
    dx, dy = x - xb, y - yb
    rho = math.hypot(dx, dy)
    th = math.atan2(dy, dx)
    rho_dot = (dx * u + dy * v) / rho          # d rho / dt
    v_theta = (dx * v - dy * u) / rho          # rho * d theta / dt
    return [rho / k1, math.sin(th), math.cos(th), rho_dot / k2, v_theta / k3, math.sin(beta) if sin_beta else beta]


@pytest.mark.parametrize("obs_beta", ["beta", "sin"])
def test_observation_eq5_fixed_target(obs_beta):
    task = GliderTask(obs_beta=obs_beta)
    s = (-0.005, 0.001, -9.0, 0.5, -0.3)
    tgt = B[None]
    rho0 = task.rho0(tgt)
    assert rho0[0] == pytest.approx(RHO0, rel=1e-12)  # k1 = |AB|
    obs = task.observe(st(*s), tgt, rho0)
    assert obs.shape == (1, 6) and obs.dtype == np.float32
    ref = hand_obs(*s, *B, k1=RHO0, sin_beta=obs_beta == "sin")
    np.testing.assert_allclose(obs[0], ref, rtol=1e-6, atol=1e-7)


def test_observation_variable_target_k1_is_outer_radius():
    task = GliderTask(target="variable", obs_beta="sin")
    tgt = np.array([[-0.017, -0.0012], [-0.02, 0.0025]])
    rho0 = task.rho0(tgt)
    np.testing.assert_allclose(rho0, [0.021, 0.021], rtol=1e-12)  # 2.1 c
    states = np.array([[-0.004, 0.0005, -9.5, 0.3, 0.1], [-0.011, -0.001, -8.0, -0.7, -0.2]])
    obs = task.observe(states, tgt, rho0)
    for i in range(2):
        ref = hand_obs(*states[i], *tgt[i], k1=0.021, sin_beta=True)
        np.testing.assert_allclose(obs[i], ref, rtol=1e-6, atol=1e-7)


def test_initial_observation_at_A():
    task = GliderTask()
    obs = task.observe(task.initial_state(1), B[None], task.rho0(B[None]))[0]
    th = math.atan2(-0.002, 0.02)
    # rho/k1 = 1; rho_dot = -10 cos(theta) / 10; v_theta = 10 sin(theta) / 5
    np.testing.assert_allclose(obs, [1.0, math.sin(th), math.cos(th), -math.cos(th), 2 * math.sin(th), 0.0],
                               rtol=1e-6, atol=1e-7)


def test_dense_reward_progress():
    task = GliderTask()
    prev, new = st(-0.004, 0.0), st(-0.0042, 0.00005)
    r, code = task.outcome(prev, new, B[None], task.rho0(B[None]))
    d0 = math.hypot(-0.004 + 0.02, 0.0 - 0.002)
    d1 = math.hypot(-0.0042 + 0.02, 0.00005 - 0.002)
    assert code[0] == RUNNING
    assert r[0] == pytest.approx(-100.0 * (d1 - d0) / RHO0, rel=1e-10)
    assert r[0] > 0  # moved closer


def test_custom_weights():
    task = GliderTask(c1=3.0, c2=7.0)
    prev, new = st(-0.0195, 0.0019), st(-0.0199, 0.00199)  # ends within 0.01 rho0 of B
    r, code = task.outcome(prev, new, B[None], task.rho0(B[None]))
    d0, d1 = math.hypot(0.0005, 0.0001), math.hypot(0.0001, 0.00001)
    assert code[0] == WON
    assert r[0] == pytest.approx(-3.0 * (d1 - d0) / RHO0 + 7.0, rel=1e-10)


def test_won_within_tolerance():
    task = GliderTask()
    rho0 = task.rho0(B[None])
    prev = st(-0.0195, 0.002)
    near = st(-0.02 + 0.009 * RHO0, 0.002)      # rho / rho0 = 0.009 <= 0.01
    far = st(-0.02 + 0.011 * RHO0, 0.002)       # rho / rho0 = 0.011
    r, code = task.outcome(prev, near, B[None], rho0)
    assert code[0] == WON
    assert r[0] == pytest.approx(100 * (0.0005 - 0.009 * RHO0) / RHO0 + 10.0, rel=1e-9)
    r, code = task.outcome(prev, far, B[None], rho0)
    assert code[0] == RUNNING
    assert r[0] == pytest.approx(100 * (0.0005 - 0.011 * RHO0) / RHO0, rel=1e-9)
    # the ball wins even on the far side of B (won has priority over passed)
    r, code = task.outcome(prev, st(-0.02 - 0.005 * RHO0, 0.002), B[None], rho0)
    assert code[0] == WON


def test_passing_B_is_lost_with_penalty():
    task = GliderTask()
    rho0 = task.rho0(B[None])
    prev = st(-0.0199, 0.0)
    for x in (-0.02, -0.0201):  # x <= xB  <=>  |theta| >= pi/2
        r, code = task.outcome(prev, st(x, 0.0), B[None], rho0)
        d0, d1 = math.hypot(0.0001, 0.002), math.hypot(x + 0.02, 0.002)
        assert code[0] == LOST_PASSED
        assert r[0] == pytest.approx(-100 * (d1 - d0) / RHO0 - 10.0, rel=1e-9)


def test_flying_backwards_is_lost():
    task = GliderTask()
    rho0 = task.rho0(B[None])
    r, code = task.outcome(st(-0.01, 0.0, u=-0.1), st(-0.01, 0.0, u=0.1), B[None], rho0)
    assert code[0] == LOST_BACKWARDS
    assert r[0] == pytest.approx(-10.0, abs=1e-9)
    task2 = GliderTask(lose_if_backwards=False)
    r, code = task2.outcome(st(-0.01, 0.0, u=-0.1), st(-0.01, 0.0, u=0.1), B[None], rho0)
    assert code[0] == RUNNING and r[0] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("c1", [100.0, 1.0])
def test_constant_dense_reward(c1):
    task = GliderTask(dense_reward="constant", c1=c1)
    rho0 = task.rho0(B[None])
    r, code = task.outcome(st(-0.004, 0.0), st(-0.0042, 0.0001), B[None], rho0)
    assert code[0] == RUNNING and r[0] == pytest.approx(-c1)
    r, code = task.outcome(st(-0.0199, 0.0), st(-0.0201, 0.0), B[None], rho0)
    assert code[0] == LOST_PASSED and r[0] == pytest.approx(-c1 - 10.0)


def test_outcome_is_vectorised_over_plates():
    task = GliderTask()
    tgt = np.tile(B, (3, 1))
    prev = np.array([[-0.01, 0, -10, 0, 0], [-0.0199, 0, -10, 0, 0], [-0.0195, 0.002, -10, 0, 0]], float)
    new = np.array([[-0.0102, 0, -10, 0, 0], [-0.0201, 0, -10, 0, 0], [-0.0199, 0.002, -10, 0, 0]], float)
    r, code = task.outcome(prev, new, tgt, task.rho0(tgt))
    assert code.tolist() == [RUNNING, LOST_PASSED, WON]
    for i in range(3):
        r1, c1 = task.outcome(prev[i:i + 1], new[i:i + 1], tgt[i:i + 1], task.rho0(tgt[i:i + 1]))
        assert r1[0] == pytest.approx(r[i], rel=1e-12) and c1[0] == code[i]


@pytest.mark.parametrize("target_kind", ["fixed", "variable"])
def test_rewards_telescope_over_an_episode(target_kind):
    task = GliderTask(target=target_kind)
    rng = np.random.default_rng(5)
    tgt = task.sample_targets(rng, 1)
    rho0 = task.rho0(tgt)
    phys = QuasiSteadyPhysics()
    s = phys.reset(task.initial_state(1))
    total, code = 0.0, RUNNING
    for _ in range(task.cfg.max_steps):
        prev = s
        s = phys.advance(np.array([rng.uniform(-0.3, 0.1) * 500.0]))
        r, c = task.outcome(prev, s, tgt, rho0)
        total += r[0]
        code = c[0]
        if code != RUNNING:
            break
    rho_start = math.hypot(tgt[0, 0], tgt[0, 1])
    rho_end = math.hypot(s[0, 0] - tgt[0, 0], s[0, 1] - tgt[0, 1])
    sparse = {RUNNING: 0.0, WON: 10.0, LOST_PASSED: -10.0, LOST_BACKWARDS: -10.0}[code]
    assert total == pytest.approx(100.0 * (rho_start - rho_end) / rho0[0] + sparse, rel=1e-9, abs=1e-9)
    if target_kind == "fixed":
        assert rho0[0] == pytest.approx(rho_start)


def test_task2_sampling_in_ring_and_reproducible():
    task = GliderTask(target="variable")
    pts = task.sample_targets(np.random.default_rng(7), 4000)
    assert pts.shape == (4000, 2)
    r = np.hypot(pts[:, 0], pts[:, 1])
    ang = np.degrees(np.arctan2(pts[:, 1], -pts[:, 0]))
    assert r.min() >= 0.015 - 1e-12 and r.max() <= 0.021 + 1e-12
    assert np.all(np.abs(ang) <= 8.0 + 1e-9)
    # it covers the ring, not a corner of it
    assert r.min() < 0.0152 and r.max() > 0.0208 and ang.min() < -7.8 and ang.max() > 7.8
    assert abs(np.mean(ang)) < 0.5 and abs(np.mean(r) - 0.018) < 2e-4  # uniform draws
    again = task.sample_targets(np.random.default_rng(7), 4000)
    np.testing.assert_array_equal(pts, again)
    other = task.sample_targets(np.random.default_rng(8), 4000)
    assert not np.array_equal(pts, other)


def test_fixed_target_sampling_is_B():
    task = GliderTask()
    np.testing.assert_array_equal(task.sample_targets(np.random.default_rng(0), 3), np.tile(B, (3, 1)))


def test_eval4_on_ring_corners():
    pts = eval_points_4()
    corners = [(-r * math.cos(math.radians(p)), r * math.sin(math.radians(p)))
               for r in (0.015, 0.021) for p in (-8.0, 8.0)]
    assert pts.shape == (4, 2)
    for c in corners:
        assert np.min(np.hypot(pts[:, 0] - c[0], pts[:, 1] - c[1])) < 1e-7


def test_eval_set_eval4_by_name():
    task = GliderTask(target="variable")
    np.testing.assert_array_equal(eval_set("eval4", task), eval_points_4())


def test_eval_set_by_name():
    task = GliderTask(target="variable")
    np.testing.assert_array_equal(eval_set("eval11", task), eval_points_11())
    np.testing.assert_array_equal(eval_set("ood", task), out_of_domain_points())
    np.testing.assert_array_equal(eval_set("random100", task), random_points_100(task))


def test_eval11_and_random100():
    pts = eval_points_11()
    r = np.hypot(pts[:, 0], pts[:, 1])
    ang = np.degrees(np.arctan2(pts[:, 1], -pts[:, 0]))
    assert pts.shape == (11, 2) and len({tuple(p) for p in pts.round(9)}) == 11
    assert np.all((r > 0.015 - 1e-9) & (r < 0.021 + 1e-9)) and np.all(np.abs(ang) <= 8 + 1e-9)
    task = GliderTask()
    a, b = random_points_100(task), random_points_100(task)
    np.testing.assert_array_equal(a, b)
    r = np.hypot(a[:, 0], a[:, 1])
    assert a.shape == (100, 2) and np.all((r >= 0.015 - 1e-12) & (r <= 0.021 + 1e-12))


def test_out_of_domain_points_table_b1():
    expected = [[-0.02, 0.004], [-0.02, -0.004], [-0.02, 0.006], [-0.02, -0.006], [-0.02, 0.008], [-0.02, -0.008]]
    np.testing.assert_allclose(out_of_domain_points(), expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(eval_set("fixed", GliderTask()), [B])
    with pytest.raises(ConfigError, match="eval set"):
        eval_set("nope", GliderTask())


@pytest.mark.parametrize("bad", [[0.0, 0.001], [0.01, 0.0], [float("nan"), 0.0], [-0.02, float("inf")],
                                 [-0.02, 0.0, 1.0], [-0.02], [[[-0.02, 0.0]]], [-5.0, 0.0]])
def test_check_target_rejects_bad_points(bad):
    task = GliderTask()
    with pytest.raises(ConfigError, match="my_key"):
        task.check_target(bad, "my_key")


def test_check_target_accepts_points_and_lists():
    task = GliderTask()
    np.testing.assert_array_equal(task.check_target([-0.02, 0.002]), B)
    assert task.check_target([[-0.02, 0.0], [-0.015, 0.001]]).shape == (2, 2)


@pytest.mark.parametrize("bad", [(0.0, 0.0), (0.01, 0.002), (-0.02,), (-0.02, 0.0, 0.0), (float("nan"), 0.0)])
def test_task_config_bad_target_xy(bad):
    with pytest.raises(ConfigError, match="target_xy"):
        TaskConfig(target_xy=bad)


@pytest.mark.parametrize("bad", [(-0.02, float("nan")), (-0.02, float("inf"))])
def test_task_config_non_finite_target_y(bad):
    with pytest.raises(ConfigError, match="target_xy"):
        TaskConfig(target_xy=bad)


@pytest.mark.parametrize("key,value", [("target", "moving"), ("obs_beta", "cos"), ("dense_reward", "sparse"),
                                       ("max_steps", 0), ("won_tolerance", 0.0), ("k3", -1.0), ("speed0", 0.0),
                                       ("ring_half_angle_deg", 90.0), ("pitch_rate_max", 0.0)])
def test_task_config_bad_values(key, value):
    with pytest.raises(ConfigError, match=key):
        TaskConfig(**{key: value})

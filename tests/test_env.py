"""The Gymnasium environments over the low-order model (paper Sections 3.1, 4.1, 4.4, 5)."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.optimize import brentq

import aerorl  # noqa: F401  (registers the ids)
from aerorl.errors import ConfigError
from aerorl.quasi_steady import PlateParams
from aerorl.quasi_steady.model import advance

FIXED, VARIABLE = "aerorl/GliderFixedTarget-v0", "aerorl/GliderVariableTarget-v0"
XB, YB = -0.02, 0.002


def run(env, actions, **reset_kw):
    _, info = env.reset(**reset_kw)
    total, steps, infos = 0.0, 0, [info]
    for a in actions:
        _, r, term, trunc, info = env.step(np.array([a], dtype=np.float32))
        total += r
        steps += 1
        infos.append(info)
        if term or trunc:
            break
    return total, steps, term, trunc, infos


@pytest.mark.parametrize("env_id", [FIXED, VARIABLE])
def test_make_and_check_env(env_id):
    env = gym.make(env_id)
    assert env.observation_space.shape == (6,)
    assert env.action_space.shape == (1,)
    np.testing.assert_array_equal(env.action_space.low, [-1.0])
    np.testing.assert_array_equal(env.action_space.high, [1.0])
    check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for k in ("x", "y", "u", "v", "beta", "won", "lost", "outcome", "target", "time"):
        assert k in info
    assert (info["x"], info["y"], info["u"], info["v"], info["beta"]) == (0.0, 0.0, -10.0, 0.0, 0.0)
    env.close()


def test_zero_action_passes_B_after_about_115_steps():
    """Section 4.1: the uncontrolled plate falls under B and passes it; return ~ 80 (Fig. 9: 80.99)."""
    env = gym.make(FIXED)
    total, steps, term, trunc, infos = run(env, [0.0] * 200, seed=0)
    info = infos[-1]
    assert 110 <= steps <= 120
    assert 78 <= total <= 82
    assert term and not trunc
    assert info["lost"] and not info["won"] and info["outcome"] == "passed"
    assert info["x"] <= XB and info["y"] < YB
    assert info["time"] == pytest.approx(steps * 2e-5)
    # return = 100 (rho0 - rho_T)/rho0 - 10, from the final state by hand
    rho0 = math.hypot(XB, YB)
    rho_t = math.hypot(info["x"] - XB, info["y"] - YB)
    assert total == pytest.approx(100 * (rho0 - rho_t) / rho0 - 10, rel=1e-9)
    # info carries the plate state; with action 0 beta stays 0 and the plate decelerates and sinks
    assert info["beta"] == 0.0 and -10 < info["u"] < 0 and info["v"] < 0
    env.close()


def _y_at_xb(s, n):
    """y - yB where the plate crosses x = xB, for action -s over the first n steps, then 0."""
    p = PlateParams()
    st = (0.0, 0.0, -10.0, 0.0, 0.0)
    for t in range(400):
        new = advance(*st, (-s if t < n else 0.0) * 500.0, p)
        if new[0] <= XB:
            return st[1] + (new[1] - st[1]) * (XB - st[0]) / (new[0] - st[0]) - YB
        st = new
    raise AssertionError("never reached x = xB")


def test_a_path_that_reaches_B_returns_about_110():
    """Section 4.1: 'for a path reaching the vicinity of B ... the number of steps around 115' and
    returns 'close to 110'. Found by a 1-D root search on a pitch-up-then-hold action sequence."""
    n = 20
    s = brentq(lambda s: _y_at_xb(s, n), 0.0, 1.0, xtol=1e-12)
    env = gym.make(FIXED)
    total, steps, term, trunc, infos = run(env, [-s] * n + [0.0] * 300, seed=0)
    info = infos[-1]
    assert info["won"] and not info["lost"] and info["outcome"] == "won"
    assert term and not trunc
    assert 109.0 <= total <= 110.0
    assert 105 <= steps <= 125
    assert math.hypot(info["x"] - XB, info["y"] - YB) <= 0.01 * math.hypot(XB, YB)
    assert info["beta"] == pytest.approx(-s * 500 * 2e-5 * n, rel=1e-6)  # float32 actions
    env.close()


def test_truncation_after_max_steps():
    env = gym.make(FIXED, task={"max_steps": 20})
    env.reset(seed=0)
    for t in range(1, 21):
        _, _, term, trunc, info = env.step(np.zeros(1, np.float32))
        assert not term
        assert trunc == (t == 20)
    assert info["steps"] == 20 and info["outcome"] == "truncated"
    assert info["lost"] and not info["won"]  # paper Section 3.1: reaching the step limit is lost
    env.close()


def test_task2_targets_reproducible_with_seed():
    env = gym.make(VARIABLE)
    targets = []
    for seed in (1, 1, 2):
        _, info = env.reset(seed=seed)
        targets.append(info["target"])
    np.testing.assert_array_equal(targets[0], targets[1])
    assert not np.array_equal(targets[0], targets[2])
    # successive resets draw new targets, all in the ring
    pts = [env.reset()[1]["target"] for _ in range(30)]
    assert len({tuple(p) for p in pts}) == 30
    r = np.hypot(*np.array(pts).T)
    assert np.all((r >= 0.015 - 1e-12) & (r <= 0.021 + 1e-12))
    # the observation uses k1 = 2.1c in Task 2
    obs, info = env.reset(seed=3)
    assert obs[0] == pytest.approx(np.hypot(*info["target"]) / 0.021, rel=1e-6)
    env.close()


@pytest.mark.parametrize("env_id", [FIXED, VARIABLE])
def test_reset_options_target_places_B(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(seed=0, options={"target": [-0.018, -0.001]})
    np.testing.assert_array_equal(info["target"], [-0.018, -0.001])
    k1 = math.hypot(0.018, 0.001) if env_id == FIXED else 0.021
    th = math.atan2(0.001, 0.018)
    np.testing.assert_allclose(obs[:3], [math.hypot(0.018, 0.001) / k1, math.sin(th), math.cos(th)], rtol=1e-6)
    # the fixed B comes back without options
    if env_id == FIXED:
        _, info = env.reset()
        np.testing.assert_array_equal(info["target"], [XB, YB])
    env.close()


@pytest.mark.parametrize("bad", [[0.01, 0.0], [float("nan"), 0.0], [-0.02, 0.0, 0.0]])
def test_reset_options_bad_target(bad):
    env = gym.make(FIXED)
    with pytest.raises(ConfigError, match="target"):
        env.reset(options={"target": bad})


def test_action_noise_changes_trajectory_reproducibly():
    quiet = gym.make(FIXED)
    noisy = gym.make(FIXED, action_noise=0.1)
    actions = [0.0] * 60
    _, _, _, _, a = run(quiet, actions, seed=4)
    _, _, _, _, b = run(noisy, actions, seed=4)
    _, _, _, _, c = run(noisy, actions, seed=4)
    _, _, _, _, d = run(noisy, actions, seed=5)
    ya, yb, yc, yd = ([i["y"] for i in x] for x in (a, b, c, d))
    assert ya != yb
    assert yb == yc
    assert yb != yd
    assert a[-1]["beta"] == 0.0 and b[-1]["beta"] != 0.0
    with pytest.raises(ConfigError, match="action_noise"):
        gym.make(FIXED, action_noise=-0.1)


def test_actions_are_clipped_to_the_box():
    env = gym.make(FIXED)
    env.reset(seed=0)
    _, _, _, _, i1 = env.step(np.array([5.0]))
    env.reset(seed=0)
    _, _, _, _, i2 = env.step(np.array([1.0]))
    assert i1["beta"] == i2["beta"] == pytest.approx(0.01)


def test_heavier_plate_slows_down_less():
    light = gym.make(FIXED)
    heavy = gym.make(FIXED, physics={"density_ratio": 150})
    u = []
    for env in (light, heavy):
        _, _, _, _, infos = run(env, [0.0] * 50, seed=0)
        u.append(infos[-1]["u"])
    assert -10 < u[1] < u[0] < 0  # both decelerate, the light one more (|u| smaller)
    # drag deceleration is 5x smaller for a 5x heavier plate: speed lost is much smaller
    lost_light, lost_heavy = 10 + u[0], 10 + u[1]
    assert lost_light > 0 and lost_heavy > 0
    assert 3.0 < lost_light / lost_heavy < 7.0


def test_substeps_halve_control_steps():
    steps = []
    for k in (1, 2):
        env = gym.make(FIXED, physics={"substeps": k})
        _, n, term, _, infos = run(env, [0.0] * 300, seed=0)
        assert term and infos[-1]["x"] <= XB
        assert infos[-1]["time"] == pytest.approx(n * k * 2e-5)
        steps.append(n)
    assert abs(steps[1] - steps[0] / 2) <= 1.5


def test_bad_physics_option_raises():
    with pytest.raises(ConfigError, match="density_ratio"):
        gym.make(FIXED, physics={"density_ratio": -1})
    with pytest.raises(ConfigError, match="max_steps"):
        gym.make(FIXED, task={"max_steps": 0})


def test_step_before_reset_raises():
    env = gym.make(FIXED).unwrapped
    with pytest.raises(RuntimeError):
        env.step(np.zeros(1))


def test_path_records_the_trajectory():
    env = gym.make(FIXED).unwrapped
    env.reset(seed=0)
    for _ in range(5):
        _, _, _, _, info = env.step(np.zeros(1))
    assert env.path.shape == (6, 5)
    np.testing.assert_array_equal(env.path[0], [0, 0, -10, 0, 0])
    assert env.path[-1, 0] == info["x"]


# ---------------------------------------------------------------------------------------- registered ids
CFD_FIXED, CFD_VARIABLE = "aerorl/GliderFixedTargetCFD-v0", "aerorl/GliderVariableTargetCFD-v0"
TINY_CFD = {"cells_per_chord": 16, "nx": 64, "ny": 32, "levels": 2, "substeps": 1, "warmup_convective": 0.5,
            "center_x": 0.75, "diffusion": "explicit", "max_substeps": 24}


def test_every_id_is_registered_with_the_time_limit():
    ids = sorted(k for k in gym.registry if k.startswith("aerorl/"))
    assert ids == sorted([FIXED, VARIABLE, CFD_FIXED, CFD_VARIABLE])
    for env_id in ids:
        assert gym.spec(env_id).max_episode_steps == 150, env_id


@pytest.mark.parametrize("env_id", [FIXED, VARIABLE])
def test_low_order_ids_truncate_at_the_registered_limit(env_id):
    env = gym.make(env_id, task={"max_steps": 400, "lose_if_backwards": False, "won_tolerance": 1e-9})
    assert isinstance(env, gym.wrappers.TimeLimit) and env.spec.max_episode_steps == 150
    check_env(env.unwrapped)
    env.reset(seed=1, options={"target": [-0.5, 0.0]})  # 50 chords ahead: not reached (nor passed) in 150 steps
    for n in range(1, 151):  # noqa: B007 (n is the step count after the loop)
        _, _, term, trunc, _ = env.step(np.array([-1.0], dtype=np.float32))
        if term or trunc:
            break
    assert (n, term, trunc) == (150, False, True)
    env.close()


def solver_children() -> set:
    """Process ids of this process's children running the solver server (Linux /proc)."""
    import os

    pids = set()
    for d in os.listdir("/proc"):
        try:
            with open(f"/proc/{d}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, ValueError, IndexError):
            continue
        if ppid == os.getpid() and "aerorl.cfd.server" in cmd:
            pids.add(int(d))
    return pids


@pytest.mark.parametrize("env_id, target", [(CFD_FIXED, "fixed"), (CFD_VARIABLE, "variable")])
def test_cfd_ids_make_step_and_close_without_leftover_processes(env_id, target, tmp_path):
    import time

    from aerorl.envs import Physics
    from aerorl.envs.cfd import CfdGliderEnv

    before = solver_children()
    env = gym.make(env_id, cfd={"solver": TINY_CFD, "cache_dir": str(tmp_path)})
    try:
        assert isinstance(env.unwrapped, CfdGliderEnv) and env.unwrapped.task.cfg.target == target
        assert isinstance(env.unwrapped.physics, Physics)
        assert {k: env.unwrapped.physics.params[k] for k in ("chord", "speed0")} == {"chord": 0.01, "speed0": 10.0}  # the task's
        assert env.spec.max_episode_steps == 150
        started = solver_children() - before
        assert started, "the env starts its own solver server"
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        for _ in range(3):
            obs, r, _, _, info = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs) and np.isfinite(r)
        assert info["x"] < 0  # the plate has flown towards -x
        assert info["force"].shape == (2,) and np.isfinite(info["force"]).all()  # the solver's fluid force
        check_env(env.unwrapped)
    finally:
        env.close()
    deadline = time.monotonic() + 10
    while started & solver_children() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert started & solver_children() == set()

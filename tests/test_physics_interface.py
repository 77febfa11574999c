"""The physics interface (aerorl.envs.physics): the protocol, the plate the task supplies to both
models, the plate list, the factories, and the batch's seeding and context manager."""

import gymnasium as gym
import numpy as np
import pytest

import aerorl  # noqa: F401  (registers the environments)
from aerorl.envs import LowOrderGliderEnv, Physics, Plate, PlateList, make_physics
from aerorl.envs.batch import GliderBatch
from aerorl.envs.glider import GliderEnv
from aerorl.envs.physics import cfd_settings
from aerorl.envs.task import GliderTask, TaskConfig
from aerorl.errors import ConfigError
from aerorl.quasi_steady import PlateParams, QuasiSteadyPhysics


class Recorder:
    """A minimal Physics: plates move by their pitch rate times dt in x; records close()."""

    control_dt = 1e-3
    last_forces = None

    def __init__(self):
        self.closed = 0
        self.state = None

    def reset(self, state, idx=None):
        if idx is None or self.state is None:
            self.state = np.array(state, dtype=float)
        else:
            self.state[idx] = state
        return self.state.copy()

    def advance(self, beta_dot, mask=None):
        on = np.ones(len(self.state), bool) if mask is None else np.asarray(mask, bool)
        self.state[on, 0] -= 1e-4
        return self.state.copy()

    def close(self):
        self.closed += 1


def test_both_low_order_forms_and_any_duck_typed_model_are_physics():
    assert isinstance(QuasiSteadyPhysics(), Physics)
    assert isinstance(PlateList([QuasiSteadyPhysics()]), Physics)
    assert isinstance(Recorder(), Physics)
    assert not isinstance(object(), Physics)


def test_an_object_that_is_no_physics_is_refused_naming_the_argument():
    class NoClose:
        control_dt, last_forces = 1e-3, None

        def reset(self, state, idx=None): ...

        def advance(self, beta_dot, mask=None): ...

    with pytest.raises(ConfigError, match="physics='NoClose' .*a Physics"):
        GliderEnv(NoClose())
    with pytest.raises(ConfigError, match="physics"):
        GliderBatch(GliderTask(), NoClose(), 1)


def test_the_plate_list_steps_like_one_batched_model():
    rng = np.random.default_rng(4)
    states = np.c_[np.zeros(3), np.zeros(3), rng.uniform(-10, -8, 3), rng.uniform(-1, 1, 3), rng.uniform(-0.1, 0.1, 3)]
    batch, plates = QuasiSteadyPhysics(substeps=2), PlateList([QuasiSteadyPhysics(substeps=2) for _ in range(3)])
    np.testing.assert_array_equal(batch.reset(states), plates.reset(states))
    mask = np.array([True, False, True])
    for rates in rng.uniform(-500, 500, (5, 3)):
        np.testing.assert_allclose(plates.advance(rates, mask), batch.advance(rates, mask), rtol=1e-12, atol=1e-16)
    assert plates.state[1].tolist() == states[1].tolist()  # the masked plate never moved
    assert plates.last_forces is None  # the low-order model reports no force
    one = np.array([[0.0, 0.0, -9.0, 0.0, 0.0]])
    plates.reset(one, [1])
    np.testing.assert_array_equal(plates.state[1], one[0])


def test_the_task_supplies_the_chord_to_the_low_order_model():
    phys = make_physics({"task": {"chord": 0.02}, "physics": {"density_ratio": 40.0}}, 2)
    assert phys.params.chord == 0.02 and phys.params.density_ratio == 40.0
    assert make_physics({"task": {}, "physics": {"chord": 0.01}}, 1).params.chord == 0.01  # the same value may be repeated
    env = LowOrderGliderEnv(task={"chord": 0.02})
    assert env.physics.params.chord == 0.02 == env.task.cfg.chord
    assert QuasiSteadyPhysics(PlateParams(substeps=3), plate=Plate(0.01, 10.0)).params.substeps == 3


@pytest.mark.parametrize("make", [
    lambda: make_physics({"task": {"chord": 0.02}, "physics": {"chord": 0.01}}, 1),
    lambda: LowOrderGliderEnv(task={"chord": 0.02}, physics={"chord": 0.01}),
    lambda: LowOrderGliderEnv(task={"chord": 0.02}, physics=PlateParams()),
    lambda: gym.make("aerorl/GliderFixedTarget-v0", task={"chord": 0.02}, physics={"chord": 0.03}),
])
def test_a_model_chord_other_than_the_task_s_is_refused_naming_the_key(make):
    with pytest.raises(ConfigError, match=r"env\.physics\.chord=0\.0[13] .*equal to env\.task\.chord=0\.02"):
        make()


def test_the_task_supplies_chord_and_speed_to_the_cfd_solver():
    solver, conn = cfd_settings(Plate(0.02, 8.0), {"solver": {"reynolds": 200.0}, "host": None, "step_timeout": 5})
    assert solver == {"reynolds": 200.0, "chord": 0.02, "speed0": 8.0}
    assert conn == {"step_timeout": 5}  # null settings left to the client's defaults
    for key, value in (("chord", 0.01), ("speed0", 10.0)):
        with pytest.raises(ConfigError, match=rf"env\.cfd\.solver\.{key}=.*equal to env\.task\.{key}"):
            cfd_settings(Plate(0.02, 8.0), {"solver": {key: value}})
    with pytest.raises(ConfigError, match=r"env\.cfd\.solver"):
        cfd_settings(Plate(), {"solver": {"reynold": 200.0}})
    with pytest.raises(ConfigError, match=r"env\.cfd\b"):
        cfd_settings(Plate(), {"hots": "localhost"})


@pytest.mark.parametrize("env_cfg,key", [
    ({"physics_model": "panel"}, "env.physics_model"),
    ({"physics": [1, 2]}, "env.physics"),
    ({"physics": {"chrod": 0.01}}, "env.physics"),
    ({"task": {"speed": 10.0}}, "env.task"),
    ({"task": "fixed"}, "env.task"),
    ({"task": {"chord": -1.0}}, "env.task.chord"),
])
def test_bad_env_nodes_are_refused_naming_the_key(env_cfg, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        make_physics(env_cfg, 1)


def test_plate_refuses_nonsense():
    with pytest.raises(ConfigError, match="plate.chord"):
        Plate(0.0, 10.0)
    with pytest.raises(ConfigError, match="plate.speed0"):
        Plate(0.01, -1.0)
    assert Plate.of(TaskConfig(chord=0.03, speed0=7.0)) == Plate(0.03, 7.0) == Plate.of(GliderTask(TaskConfig(chord=0.03, speed0=7.0)))


def test_each_plate_draws_from_its_own_generator():
    task = GliderTask(TaskConfig(target="variable"))

    def targets_and_noise(seeds):
        b = GliderBatch(task, QuasiSteadyPhysics(), 2, 0.1, [np.random.default_rng(s) for s in seeds])
        b.reset([0, 1])
        b.step(np.zeros((2, 1)), mask=np.array([True, False]))
        return b.targets.copy(), b.state.copy()

    t1, s1 = targets_and_noise([1, 2])
    t2, s2 = targets_and_noise([1, 99])
    np.testing.assert_array_equal(t1[0], t2[0])  # plate 0's target and noisy step depend on rng[0] alone
    np.testing.assert_array_equal(s1[0], s2[0])
    assert not np.array_equal(t1[1], t2[1])
    with pytest.raises(ConfigError, match="rng.*list of 2 Generators"):
        GliderBatch(task, QuasiSteadyPhysics(), 2, 0.0, [np.random.default_rng(0)])


def test_the_batch_is_a_context_manager_closing_its_physics():
    phys = Recorder()
    with GliderBatch(GliderTask(), phys, 3) as batch:
        batch.reset([0, 1, 2])
        batch.step(np.zeros((3, 1)))
        assert phys.closed == 0
    assert phys.closed == 1
    with pytest.raises(RuntimeError), GliderBatch(GliderTask(), phys, 1):
        raise RuntimeError("the body failed")
    assert phys.closed == 2  # closed on an exception too


def test_the_env_reports_the_model_s_forces_when_it_has_them():
    class WithForces(Recorder):
        @property
        def last_forces(self):
            return None if self.state is None else np.full((len(self.state), 2), 0.5)

    env = GliderEnv(WithForces())
    _, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["force"], [0.5, 0.5])
    assert "force" not in LowOrderGliderEnv().reset(seed=0)[1]

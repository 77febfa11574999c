"""The glider task, shared by every physics model.

Berger et al. (2024), Sections 3.1, 4.1 and 5: a flat plate released at A with velocity U0
must reach a target B by controlling only its pitch rate. This module defines everything that is
*not* physics: the observation (Eq. 5), the reward (Eqs. 8-10), the episode end, the target
positions (fixed, ring-shaped domain, evaluation sets). The low-order and the CFD environments
both use it unchanged; they differ only in the physics that advances the plate.

Every function works on batches of plates (arrays with a leading axis of N plates), so a
vectorised environment of many plates uses the same code as the single Gymnasium environment.

The plate state is an array of shape (N, 5) with columns ``x, y, u, v, beta`` (SI units,
beta in radians, counter-clockwise, measured from the -x axis as in the paper's Figure 2).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from aerorl.errors import ConfigError, require  # noqa: F401  (ConfigError re-exported)
from aerorl.kinds import Boolean, Choice, Integer, Number, Pair, Positive, check_fields, setting

X, Y, U, V, BETA = range(5)
STATE_FIELDS = ("x", "y", "u", "v", "beta")

# Outcome codes of a finished step.
RUNNING, WON, LOST_PASSED, LOST_BACKWARDS = 0, 1, 2, 3

MAX_STEPS = 100_000  # the most control steps of an episode (the paper's: 150): one episode is one uninterruptible call


@dataclass
class TaskConfig:
    """Parameters of the task. Defaults are the paper's baseline (Task 1).

    Attributes:
        chord: plate chord c [m]; target positions below are given in metres.
        speed0: release speed |U0| [m/s]; the plate starts at A=(0,0) with velocity (-speed0, 0).
        target: ``"fixed"`` (Task 1) or ``"variable"`` (Task 2, B drawn in a ring at each reset).
        target_xy: B for the fixed task [m]; paper: (-2c, 0.2c).
        ring_r_min, ring_r_max: radial bounds of the Task 2 domain, as multiples of the chord.
        ring_half_angle_deg: half opening of the Task 2 domain about the -x axis [deg].
        pitch_rate_max: beta_dot_0, the pitch rate of a normalised action of 1 [rad/s].
        k3: normaliser of the tangential velocity in the observation [m/s] (paper: 500/100).
        obs_beta: ``"beta"`` (as in the code that produced the paper's tables) or ``"sin"`` (Eq. 5).
        c1, c2: weights of the dense and sparse reward terms (Eq. 8).
        dense_reward: ``"progress"`` (Eq. 9, -delta rho / rho0) or ``"constant"`` (-1 per step,
            case R^-1 of Table 3).
        won_tolerance: the plate has won when rho / rho0 <= won_tolerance.
        max_steps: control steps before truncation.
        lose_if_backwards: terminate (lost) when the plate flies backwards (u > 0).
    """

    chord: float = setting(0.01, Positive("metres"))
    speed0: float = setting(10.0, Positive("m/s"))
    target: str = setting("fixed", Choice("fixed", "variable"))
    target_xy: Sequence[float] = setting((-0.02, 0.002), Pair("metres"))
    ring_r_min: float = setting(1.5, Positive("chords"))
    ring_r_max: float = setting(2.1, Positive("chords"))
    ring_half_angle_deg: float = setting(8.0, Number(0.0, 90.0, hi_open=True, what="degrees"))
    pitch_rate_max: float = setting(500.0, Positive("rad/s"))
    k3: float = setting(5.0, Positive("m/s"))
    obs_beta: str = setting("beta", Choice("beta", "sin"))
    c1: float = setting(100.0, Number(0.0, what="a reward weight"))
    c2: float = setting(10.0, Number(0.0, what="a reward weight"))
    dense_reward: str = setting("progress", Choice("progress", "constant"))
    won_tolerance: float = setting(0.01, Number(0.0, 1.0, lo_open=True, hi_open=True, what="a fraction of rho0"))
    max_steps: int = setting(150, Integer(1, MAX_STEPS, what="control steps"))
    lose_if_backwards: bool = setting(True, Boolean())

    def __post_init__(self):
        p = "env.task."
        check_fields(self, p)
        self.target_xy = tuple(float(v) for v in self.target_xy)
        require(self.target_xy[0] < 0, p + "target_xy", "a point ahead of A, i.e. x < 0 (the plate flies towards -x)", self.target_xy)
        require(self.ring_r_min <= self.ring_r_max, p + "ring_r_min/ring_r_max", "0 < ring_r_min <= ring_r_max (chords)", (self.ring_r_min, self.ring_r_max))


def config_dict(node, key: str) -> dict:
    """A configuration node (an OmegaConf node or a mapping; None: empty) as a plain dict;
    anything else is refused, naming ``key``."""
    if node is None:
        return {}
    try:
        from omegaconf import OmegaConf

        if OmegaConf.is_config(node):
            node = OmegaConf.to_container(node, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    require(isinstance(node, Mapping), key, "a mapping of keys to values", node)
    return dict(node)


def task_config(task=None, target: str | None = None) -> TaskConfig:
    """A :class:`TaskConfig` from one, or from the ``env.task`` node (a mapping of its fields; None:
    the defaults); ``target`` (``"fixed"`` or ``"variable"``) replaces the task's."""
    if isinstance(task, TaskConfig):
        fields = dict(task.__dict__)
    else:
        fields = config_dict(task, "env.task")
        unknown = sorted(set(fields) - set(TaskConfig.__dataclass_fields__))
        require(not unknown, "env.task", f"keys among {sorted(TaskConfig.__dataclass_fields__)}", unknown)
    if target is not None:
        fields["target"] = target
    return TaskConfig(**fields)


def make_task(env_cfg) -> GliderTask:
    """The shared task from an ``env`` config node (its ``task`` mapping of TaskConfig fields)."""
    return GliderTask(task_config(config_dict(env_cfg, "env").get("task")))


class GliderTask:
    """Observation, reward, termination and targets of the glider benchmark, over N plates."""

    obs_dim = 6
    act_dim = 1

    def __init__(self, config: TaskConfig | None = None, **overrides):
        self.cfg = config if config is not None else TaskConfig(**overrides)
        c = self.cfg
        self.start_xy = np.zeros(2)
        self.start_velocity = np.array([-c.speed0, 0.0])
        self.k2 = c.speed0
        self.ring_outer = c.ring_r_max * c.chord

    # ----------------------------------------------------------------------------- targets
    def check_target(self, target, key: str = "target") -> np.ndarray:
        """Validate target positions (shape (2,) or (N, 2)); raise naming ``key`` if nonsensical."""
        t = np.asarray(target, dtype=np.float64)
        require(t.shape[-1:] == (2,) and t.ndim in (1, 2), key, "a point [x, y] in metres or a list of them", target)
        require(bool(np.all(np.isfinite(t))), key, "finite coordinates", target)
        pts = t.reshape(-1, 2)
        require(bool(np.all(pts[:, 0] < 0)), key, "points ahead of A = (0, 0), i.e. x < 0 (the plate flies towards -x)", target)
        require(bool(np.all(np.hypot(pts[:, 0], pts[:, 1]) < 100 * self.cfg.chord)), key, "points within 100 chords of A", target)
        return t

    def default_target(self) -> np.ndarray:
        return np.array(self.cfg.target_xy, dtype=np.float64)

    def sample_targets(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Targets for ``n`` resets: the fixed B, or uniform draws in the ring (Task 2).

        Task 2 draws the distance A-B uniformly in [r_min, r_max] chords and the angle uniformly
        in [-half_angle, +half_angle] about the -x axis.
        """
        c = self.cfg
        if c.target == "fixed":
            return np.tile(self.default_target(), (n, 1))
        r = rng.uniform(c.ring_r_min, c.ring_r_max, size=n) * c.chord
        phi = np.deg2rad(rng.uniform(-c.ring_half_angle_deg, c.ring_half_angle_deg, size=n))
        return np.stack([-r * np.cos(phi), r * np.sin(phi)], axis=1)

    def rho0(self, targets: np.ndarray) -> np.ndarray:
        """The normaliser k1 = rho0: |AB| for a fixed target, the ring's outer radius for Task 2."""
        targets = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
        if self.cfg.target == "variable":
            return np.full(len(targets), self.ring_outer)
        return np.hypot(targets[:, 0] - self.start_xy[0], targets[:, 1] - self.start_xy[1])

    # ----------------------------------------------------------------------------- state
    def initial_state(self, n: int) -> np.ndarray:
        """State (N, 5) of plates released at A with velocity U0 and beta = 0."""
        s = np.zeros((n, 5))
        s[:, X], s[:, Y] = self.start_xy
        s[:, U], s[:, V] = self.start_velocity
        return s

    @staticmethod
    def polar(state: np.ndarray, targets: np.ndarray):
        """Polar coordinates of the plates about B: rho, theta, rho_dot, v_theta."""
        dx = state[:, X] - targets[:, 0]
        dy = state[:, Y] - targets[:, 1]
        rho = np.hypot(dx, dy)
        theta = np.arctan2(dy, dx)
        cos_t, sin_t = np.cos(theta), np.sin(theta)
        u, v = state[:, U], state[:, V]
        rho_dot = u * cos_t + v * sin_t
        v_theta = -u * sin_t + v * cos_t
        return rho, sin_t, cos_t, rho_dot, v_theta

    def observe(self, state: np.ndarray, targets: np.ndarray, rho0: np.ndarray) -> np.ndarray:
        """Eq. 5: (rho/k1, sin theta, cos theta, rho_dot/k2, v_theta/k3, beta or sin beta)."""
        rho, sin_t, cos_t, rho_dot, v_theta = self.polar(state, targets)
        beta = state[:, BETA] if self.cfg.obs_beta == "beta" else np.sin(state[:, BETA])
        obs = np.stack([rho / rho0, sin_t, cos_t, rho_dot / self.k2, v_theta / self.cfg.k3, beta], axis=1)
        return obs.astype(np.float32)

    def within_tolerance(self, rho: np.ndarray, rho0: np.ndarray) -> np.ndarray:
        """The win test: rho / rho0 <= won_tolerance (rho: distance to B, rho0: :meth:`rho0`)."""
        return rho / rho0 <= self.cfg.won_tolerance

    def reached(self, xy: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Whether plates at positions ``xy`` (N, 2) have reached their targets (N, 2)."""
        xy, targets = np.asarray(xy, dtype=np.float64).reshape(-1, 2), np.asarray(targets, dtype=np.float64).reshape(-1, 2)
        rho = np.hypot(xy[:, 0] - targets[:, 0], xy[:, 1] - targets[:, 1])
        return self.within_tolerance(rho, self.rho0(targets))

    def outcome(self, prev_state, state, targets, rho0):
        """Reward (Eqs. 8-10) and outcome code of the transition prev_state -> state.

        Outcome: WON when rho/rho0 <= tolerance; else LOST_PASSED when cos(theta) <= 0 (the plate
        went past B); else LOST_BACKWARDS when u > 0 (if enabled); else RUNNING. The sparse term
        is +1 on WON and -1 on either LOST outcome. Truncation is the caller's business.
        """
        c = self.cfg
        rho_prev = np.hypot(prev_state[:, X] - targets[:, 0], prev_state[:, Y] - targets[:, 1])
        dx = state[:, X] - targets[:, 0]
        rho = np.hypot(dx, state[:, Y] - targets[:, 1])
        code = np.full(len(state), RUNNING, dtype=np.int8)
        won = self.within_tolerance(rho, rho0)
        passed = ~won & (dx <= 0)  # cos(theta) <= 0  <=>  x - xB <= 0
        code[passed] = LOST_PASSED
        if c.lose_if_backwards:
            code[~won & ~passed & (state[:, U] > 0)] = LOST_BACKWARDS
        code[won] = WON
        dense = -(rho - rho_prev) / rho0 if c.dense_reward == "progress" else -np.ones(len(state))
        sparse = np.where(code == WON, 1.0, np.where(code == RUNNING, 0.0, -1.0))
        reward = c.c1 * dense + c.c2 * sparse
        return reward, code


# --------------------------------------------------------------------------------- evaluation sets
def eval_points_4(chord: float = 0.01) -> np.ndarray:
    """The paper's 4-point evaluation set (Figure 17b): the corners of the ring, in metres
    (given for c = 0.01 m; scaled with the chord)."""
    return chord / 0.01 * np.array([
        [-0.0148540, -0.0020876],
        [-0.0207956, -0.0029226],
        [-0.0148540, 0.0020876],
        [-0.0207956, 0.0029226],
    ])


def ring_point(r_chords: float, phi_deg: float, chord: float = 0.01) -> list:
    """A point at r chords from A, phi degrees above the -x axis."""
    phi = math.radians(phi_deg)
    return [-r_chords * chord * math.cos(phi), r_chords * chord * math.sin(phi)]


def eval_points_11(chord: float = 0.01) -> np.ndarray:
    """Our 11-point evaluation set covering the Task 2 ring (documented in docs/benchmark.md).

    A 3 x 3 polar grid (r in {1.5, 1.8, 2.1} chords, phi in {-8, 0, +8} deg) plus the two
    mid-radius points r in {1.65, 1.95} chords on the axis (phi = 0).
    """
    pts = [ring_point(r, p, chord) for r in (1.5, 1.8, 2.1) for p in (-8.0, 0.0, 8.0)]
    pts += [ring_point(1.65, 0.0, chord), ring_point(1.95, 0.0, chord)]
    return np.array(pts)


def random_points_100(task: GliderTask, seed: int = 2024) -> np.ndarray:
    """The fixed, seeded set of 100 random targets in the Task 2 ring used for final tests."""
    ring = GliderTask(TaskConfig(**{**task.cfg.__dict__, "target": "variable"}))
    return ring.sample_targets(np.random.default_rng(seed), 100)


def out_of_domain_points(chord: float = 0.01) -> np.ndarray:
    """Table B1: x = -2c, y in {+0.4c, -0.4c, +0.6c, -0.6c, +0.8c, -0.8c} (the table's order)."""
    return np.array([[-2 * chord, f * chord] for f in (0.4, -0.4, 0.6, -0.6, 0.8, -0.8)])


EVAL_SETS = {"eval4": eval_points_4, "eval11": eval_points_11, "ood": out_of_domain_points}


def eval_set(name: str, task: GliderTask) -> np.ndarray:
    """Named target set: 'fixed' (B of Task 1), 'eval4', 'eval11', 'random100', 'ood'."""
    if name == "fixed":
        return task.default_target()[None, :]
    if name == "random100":
        return random_points_100(task)
    require(name in EVAL_SETS, "eval set", "one of fixed, eval4, eval11, random100, ood", name)
    return EVAL_SETS[name](task.cfg.chord)

"""Our solver's flow around a test episode: a policy flown on the CFD solver in this process, its
vorticity taken at chosen control steps (the paper's Figure A1).

The solver server (aerorl.cfd.server, docs/cfd_protocol.md) sends states and forces, never a
field. :class:`SolverPhysics` is the same solver driven here as a server session drives it: at a
reset each plate gets the converged flow of its steady motion (aerorl.cfd.flow_cache, the initial
flow cache and the one shipped for the training grid), then one free-flight ``advance`` per
control step. It is a :class:`~aerorl.envs.physics.Physics`, so the task's own batch and the
training's own deterministic rollout fly it, and its fields can be read between control steps.
:func:`replay_fields` flies a trial's tested policy (``policy.pt``) on its own task and physics,
on a named grid, and keeps the vorticity of every level at the chosen instants.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from aerorl import run_format as rf
from aerorl.cfd.grids import TRAINING
from aerorl.errors import require

# the paper's Figure A1: t = 0, 0.00078, 0.0017 and 0.00234 s of a SAC test episode (Appendix A)
FIGURE_A1_TIMES = (0.0, 0.00078, 0.0017, 0.00234)


class SolverPhysics:
    """N plates on an in-process :class:`~aerorl.cfd.solver.PlateSolver`, as a
    :class:`~aerorl.envs.physics.Physics` (states (N, 5), forces [N] for the span).

    Args:
        params: :class:`~aerorl.cfd.solver.CfdParams` fields (e.g. from aerorl.envs.physics.cfd_settings).
        plates: N.
        cache_dir: the initial-flow cache (default $AERORL_CFD_CACHE or ~/.cache/aerorl/cfd).
    """

    restores_mid_episode = False  # a reset restarts the flow, as on a server

    def __init__(self, params: dict, plates: int = 1, cache_dir=None):
        from aerorl.cfd.solver import CfdParams, PlateSolver

        require(isinstance(plates, int) and not isinstance(plates, bool) and plates >= 1, "plates",
                "a positive number of plates", plates)
        self.solver = PlateSolver(CfdParams(**dict(params)), plates)
        self.n = plates
        self.cache_dir = cache_dir
        self.running = np.zeros(plates, bool)
        self.last_forces = np.full((plates, 2), np.nan)

    @property
    def control_dt(self) -> float:
        return float(self.solver.p.control_dt)

    def state(self) -> np.ndarray:
        s = self.solver
        return np.column_stack([s.xy, s.vel, s.beta])

    def reset(self, state, idx=None) -> np.ndarray:
        """Plates ``idx`` (default all) at ``state`` (len(idx), 5), each in the converged flow of its
        steady motion (x, y placed after the flow: it depends on u, v and beta only)."""
        from aerorl.cfd.flow_cache import initial_flow

        plates = list(range(self.n)) if idx is None else [int(i) for i in np.atleast_1d(idx)]
        st = np.asarray(state, dtype=float).reshape(-1, 5)
        require(len(st) == len(plates) and bool(np.isfinite(st).all()), "state",
                f"{len(plates)} finite rows of (x, y, u, v, beta)", st.shape)
        s = self.solver
        for i, (x, y, u, v, beta) in zip(plates, st):
            flow = initial_flow(s, vel=[u, v], beta=beta, cache=self.cache_dir)
            s.reset_flow([i])
            s.set_flow(flow, [i])
            s.set_body([x, y], [u, v], beta, [i])
            s.set_mass(s.p.mass_per_span, [i])
            s.t[i] = 0.0
        self.running[plates] = True
        self.last_forces[plates] = s.force[plates] * s.p.span
        return self.state()

    def advance(self, beta_dot, mask=None) -> np.ndarray:
        """One control step of the plates in ``mask`` (default all) at pitch rates ``beta_dot`` (N,)."""
        rate = np.asarray(beta_dot, dtype=float).reshape(-1)
        go = np.ones(self.n, bool) if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
        require(rate.size == self.n and go.size == self.n, "beta_dot, mask", f"{self.n} values each", (rate.size, go.size))
        require(bool(self.running[go].all()), "plates", "reset before they are stepped", np.flatnonzero(go & ~self.running))
        s = self.solver
        with np.errstate(all="ignore"):
            s.advance(np.where(go, rate, 0.0), free=True, active=go)
        bad = go & ~s.finite()
        if bad.any():
            self.running[bad] = False
            raise FloatingPointError(f"the flow solution of plate(s) {np.flatnonzero(bad).tolist()} diverged at t = "
                                     f"{float(s.t[bad][0]):.6g} s; reset them")
        self.last_forces[go] = s.force[go] * s.p.span
        return self.state()

    def vorticity(self, i: int = 0) -> list[np.ndarray]:
        """Plate i's vorticity [1/s] on every level (finest first), (nx + 1, ny + 1) each, grid axes."""
        return [np.array(w[i], dtype=np.float32) for w in self.solver.omega]

    def close(self) -> None:
        self.running[:] = False

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def want_steps(times, control_dt: float) -> list[int]:
    """The control steps nearest to ``times`` [s] (sorted, distinct)."""
    require(all(t >= 0 for t in times), "times", "instants >= 0 s", list(times))
    return sorted({int(round(t / control_dt)) for t in times})


def replay_fields(trial_dir, grid: str = TRAINING, times=FIGURE_A1_TIMES, solver: dict | None = None,
                  cache_dir=None) -> dict:
    """Fly the tested policy of the finished CFD trial ``trial_dir`` (its policy.pt, its run's
    config.yaml: task and physics) once, deterministically, to its Task 1 target on the solver in this
    process, on the named grid ``grid`` (experiments.transfer.SOLVERS; ``solver``: CfdParams fields
    over it, e.g. a tiny grid in a test), and keep the vorticity of every level at the control steps
    nearest to ``times`` (an instant past the episode's end: its last step, once).

    Returns a dict: the grid's node coordinates per level (``x``, ``y`` [m], the grid frame: origin
    at mid-chord, rotated by beta - plate_angle from the inertial axes), ``snapshots`` (step, time,
    xy, beta, omega per level), the path (states), actions, won, return, target; the check against
    the trial's archived test episode (archived_check: its control steps, the largest gap [m]);
    ``cpu_s``: this process's CPU time for it."""
    from aerorl.envs.batch import GliderBatch
    from aerorl.envs.physics import Plate, cfd_settings
    from aerorl.envs.task import config_dict, eval_set, task_config
    from aerorl.training.rollout import Rollout
    from experiments.transfer import cfd_config, load_members

    trial_dir = Path(trial_dir)
    cfg_file = rf.config_path(trial_dir)
    if cfg_file is None or not (trial_dir / rf.POLICY).is_file():
        raise FileNotFoundError(f"{trial_dir} is not a finished trial (needs {rf.POLICY} and its run's {rf.CONFIG})")
    cpu0 = time.process_time()
    cfg = cfd_config(rf.read_config(cfg_file), grid)
    for k, v in (solver or {}).items():
        cfg.env.cfd.solver[k] = v
    res = rf.read_results(trial_dir / rf.RESULTS) if (trial_dir / rf.RESULTS).is_file() else {}
    task, agent = load_members(cfg, [trial_dir])
    env = config_dict(cfg.env, "env")
    params, conn = cfd_settings(Plate.of(task_config(env["task"])), env["cfd"])
    target = task.check_target(eval_set("fixed", task), "fixed").reshape(-1, 2)[:1]
    physics = SolverPhysics(params, 1, cache_dir if cache_dir is not None else conn.get("cache_dir"))
    steps = want_steps(times, physics.control_dt)
    shots = []

    def grab(k: int) -> None:
        s = physics.solver
        shots.append({"step": k, "time": k * physics.control_dt, "xy": s.xy[0].copy(), "beta": float(s.beta[0]),
                      "omega": physics.vorticity(0)})

    with GliderBatch(task, physics, 1, 0.0, [np.random.default_rng(0)]) as batch:
        roll = Rollout(batch, 1, record=True)
        roll.start(np.arange(1), target)
        k = 0
        if k in steps:
            grab(k)
        while roll.active.any():
            roll.step(agent)
            k += 1
            if k in steps:
                grab(k)
        if any(w > k for w in steps) and (not shots or shots[-1]["step"] != k):
            grab(k)
    g = physics.solver.grid
    path = np.asarray(roll.paths[0])
    return {"trial": str(trial_dir), "member_seed": res.get("member_seed"), "agent": str(cfg.agent.name), "grid": grid,
            "solver_settings": dict(params), "control_dt": physics.control_dt, "chord": float(params["chord"]),
            "speed0": float(params["speed0"]), "plate_angle": float(physics.solver.body.phi),
            "x": [np.asarray(x) for x in g.x], "y": [np.asarray(y) for y in g.y], "snapshots": shots, "path": path,
            "actions": np.asarray(roll.actions[0]), "won": bool(roll.won()[0]), "return": float(roll.ret[0]),
            "target": target[0], **archived_check(trial_dir, path), "cpu_s": time.process_time() - cpu0}


def archived_check(trial_dir: Path, path: np.ndarray) -> dict:
    """The trial's archived test episode on its fixed target against ``path``: its control steps and
    the largest distance [m] between the two at the same control step (over the steps both have);
    None and nan where the trial has no archived trajectory."""
    f = Path(trial_dir) / rf.TEST_TRAJECTORY
    eps = rf.read_test_trajectories(f).get("fixed") if f.is_file() else None
    if not eps:
        return {"archived_steps": None, "archived_gap": float("nan")}
    ref = np.asarray(eps[0]["xy"])
    n = min(len(ref), len(path))
    return {"archived_steps": int(len(ref) - 1), "archived_gap": float(np.hypot(*(ref[:n] - np.asarray(path)[:n, :2]).T).max())}


def summary(snap: dict) -> dict:
    """What a replay's JSON record keeps (no field): its trial, grid, instants, verdict and check."""
    keep = ("trial", "member_seed", "agent", "grid", "control_dt", "won", "return", "archived_steps", "archived_gap",
            "cpu_s")
    out = {k: snap[k] for k in keep}
    out["steps"] = [s["step"] for s in snap["snapshots"]]
    out["times_s"] = [s["time"] for s in snap["snapshots"]]
    out["episode_steps"] = int(len(snap["path"]) - 1)
    return out

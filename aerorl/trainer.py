"""The training protocol of the paper, for one run or an ensemble of E independent members.

Protocol (Berger et al. 2024, Sections 4.1-4.2 and 5): each member trains for ``episodes``
episodes; the first ``warmup_episodes`` use uniform random actions and no gradient step; after
that, one gradient step follows each environment step. After every training episode the
deterministic policy is evaluated (Task 1: one episode on B; Task 2: one episode per point of the
evaluation set, mean return). At the end the policy is tested: the final policy (Task 1) or the
best policy by evaluation score (Task 2), on every configured test set.

Members advance in lock-step, one control step per tick. A training member makes one
environment step, stores one transition and (past warm-up) one gradient step. When its episode
ends, a copy of its policy at that instant (a *snapshot*) is evaluated on separate evaluation
plates, one step per tick, while the member goes on training; should the member end its next
episode before that evaluation is over, it waits (no step, no update) until it is. Training never
depends on evaluation results, so every number is the same as with the sequential protocol
(train, evaluate, train, ...); only the wall time is shorter. With E > 1 the members are
independent learners batched in the same tensors (see :mod:`aerorl.agents`).
"""

from __future__ import annotations

import copy
import json
import os
import shutil
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from aerorl import run_format as rf
from aerorl.agents import AGENTS
from aerorl.buffers import ReplayBuffer
from aerorl.envs import make_physics, make_task
from aerorl.envs.batch import GliderBatch
from aerorl.envs.task import WON, eval_set
from aerorl.errors import ConfigError, require
from aerorl.tensorfile import load_tensors

# member phases: training; waiting for its evaluation slot; all episodes trained (evaluations may
# still run); finished.
TRAIN, WAIT, TRAINED, DONE = 0, 1, 2, 3
CHECKPOINT = rf.CHECKPOINT
TRAINING_PATHS = rf.TRAINING_PATHS


class CheckpointOnSignal:
    """While a run trains, SIGTERM or SIGINT (a scheduler's or a shell's kill, Ctrl-C) first lets the
    tick in progress end and a checkpoint be written, then acts as it would have (``pass_on``).

    Only in the main thread, and not for a signal that is ignored (nor when ``enabled`` is false:
    no checkpoints). The first signal restores the handlers found, so a second one acts at once.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, enabled: bool = True):
        self.enabled = enabled
        self.received = None
        self._found = {}

    def __enter__(self):
        if self.enabled and threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                if signal.getsignal(s) not in (signal.SIG_IGN, None):
                    self._found[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame):
        self.received = signum
        self._restore()

    def _restore(self):
        for s, h in self._found.items():
            signal.signal(s, h)
        self._found = {}

    def pass_on(self):
        """Deliver the signal received to the handler it was meant for (SIGTERM's default ends the process)."""
        signum, self.received = self.received, None
        signal.raise_signal(signum)

    def __exit__(self, *exc):
        self._restore()


def member_seed(seed: int, member: int) -> int:
    """Member i of a run seeded s initialises its networks as a single run seeded s + i."""
    return int(seed) + int(member)


def agent_kwargs(cfg) -> dict:
    a = dict(cfg.agent)
    a.pop("name", None)
    a["hidden_sizes"] = list(a["hidden_sizes"])
    a["members"] = int(cfg.members)
    a["device"] = str(cfg.device)
    return a


def key_settings(cfg) -> dict:
    """The settings of a run that the paper's tables vary (recorded in results.json)."""
    env = cfg.env
    if env.get("physics_model", "low_order") == "cfd":  # the solver's own parameters
        density, substeps = env.cfd.solver.density_ratio, 1
    else:
        density, substeps = env.physics.density_ratio, env.physics.substeps
    return {"hidden_sizes": list(cfg.agent.hidden_sizes), "batch_size": int(cfg.agent.batch_size),
            "buffer_capacity": int(cfg.buffer.capacity), "warmup_episodes": int(cfg.warmup_episodes),
            "c1": float(env.task.c1), "c2": float(env.task.c2), "dense_reward": str(env.task.dense_reward),
            "density_ratio": float(density), "substeps": int(substeps),
            "action_noise": float(env.action_noise), "target": str(env.task.target)}


def validate(cfg) -> None:
    """Fail before training on bad input, naming the key (as typed) and what is allowed: the checks
    of :mod:`aerorl.config_schema`, one per kind of key."""
    from aerorl.config_schema import validate as check_config

    check_config(cfg)


def test_policy(agent, task, env_cfg, test_sets: dict, rng) -> dict:
    """Deterministic episodes of each of the agent's E members on every target of every test set.

    ``rng``: the action-noise Generator, or a list of E * Tmax of them (member e, target j uses
    ``rng[e * Tmax + j]``, Tmax the largest set), so that no member's noise depends on another.

    Returns, per set: targets (T, 2), return (E, T), won (E, T), paths and actions (lists of
    E*T per-episode arrays, member-major).
    """
    out = {}
    E = agent.members
    for name, targets in test_sets.items():
        T = len(targets)
        plate_rng = rng
        if isinstance(rng, (list, tuple)):  # one generator per (member, target): rng[e * Tmax + j]
            t_max = len(rng) // E
            plate_rng = [rng[e * t_max + j] for e in range(E) for j in range(T)]
        env = GliderBatch(task, make_physics(env_cfg, E * T), E * T, float(env_cfg.action_noise), plate_rng)
        obs = env.reset(np.arange(E * T), np.tile(targets, (E, 1)))
        active = np.ones(E * T, dtype=bool)
        ret = np.zeros(E * T)
        code = np.zeros(E * T, dtype=np.int8)
        paths, actions = [[env.state[i].copy()] for i in range(E * T)], [[] for _ in range(E * T)]
        while active.any():
            with torch.no_grad():
                o = torch.as_tensor(obs, device=agent.device).view(E, T, -1)
                a = agent.policy(o, deterministic=True).view(E * T, -1).cpu().numpy()
            obs, r, term, trunc, c = env.step(a, active)
            ret += r * active
            for i in np.flatnonzero(active):
                paths[i].append(env.state[i].copy())
                actions[i].append(float(a[i, 0]))
            fin = active & (term | trunc)
            code[fin] = c[fin]
            active &= ~fin
        env.close()
        out[name] = {"targets": targets, "return": ret.reshape(E, T), "won": (code == WON).reshape(E, T),
                     "paths": paths, "actions": actions}
    return out


class TrainingRecorder:
    """Every training episode of one member, step by step (``record_training=true``): what the
    paper's Figures 8b and 9 draw. Rows: the plate state (x, y, u, v, beta) before each control
    step with the normalised action then taken (before noise), and the final state (action NaN)."""

    COLUMNS = rf.TRAINING_PATH_COLUMNS

    def __init__(self):
        self.episodes, self.targets, self.rows = [], [], []

    def step(self, state, action: float) -> None:
        self.rows.append([*state, action])

    def end(self, state, target) -> None:
        self.step(state, float("nan"))
        self.episodes.append(np.array(self.rows, dtype=np.float32))
        self.targets.append(np.asarray(target, dtype=np.float64).copy())
        self.rows = []

    def arrays(self) -> dict:
        """``paths`` (rows, 6) of every ended episode, ``lengths`` (rows per episode), ``targets``
        (episodes, 2), ``current``: the rows of the episode in progress."""
        w = len(self.COLUMNS)
        return {"paths": np.concatenate(self.episodes) if self.episodes else np.zeros((0, w), np.float32),
                "lengths": np.array([len(p) for p in self.episodes], dtype=np.int64),
                "targets": np.array(self.targets, dtype=np.float64).reshape(-1, 2),
                "current": np.array(self.rows, dtype=np.float32).reshape(-1, w), "columns": np.array(self.COLUMNS)}

    def save(self, path) -> None:
        np.savez_compressed(path, **self.arrays())

    def load(self, path) -> None:
        with np.load(path, allow_pickle=False) as f:
            self.episodes = np.split(f["paths"], np.cumsum(f["lengths"])[:-1]) if len(f["lengths"]) else []
            self.targets = list(f["targets"])
            self.rows = [list(r) for r in f["current"]]


def load_training_paths(path) -> tuple[list, np.ndarray]:
    """A ``training_paths.npz``: (one array (rows, 6) per training episode, targets (episodes, 2))."""
    rec = TrainingRecorder()
    rec.load(path)
    return rec.episodes, np.array(rec.targets).reshape(-1, 2)


@dataclass
class Episode:
    """Running statistics of one member's current training episode."""

    ret: float = 0.0
    length: int = 0


class Trainer:
    """Trains ``cfg.members`` members of ``cfg.agent`` on ``cfg.env`` and writes every output.

    ``run_dir`` receives, for a single run (or ``member_XX/`` per member of an ensemble):
    ``results.json``, ``eval.csv``, TensorBoard events, ``policy.pt``, ``test_trajectory.csv``,
    ``run.png`` (and, for member 0 with ``record_training``, ``training_paths.npz`` and
    ``training.png``); and, at the top, ``config.yaml`` and ``checkpoint/``.
    """

    def __init__(self, cfg, run_dir, progress: bool | None = None):
        from omegaconf import OmegaConf

        validate(cfg)
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.progress = cfg.progress if progress is None else progress
        if cfg.threads:
            torch.set_num_threads(int(cfg.threads))
        E = self.E = int(cfg.members)
        self.task = make_task(cfg.env)
        self.eval_targets = self.task.check_target(eval_set(cfg.env.eval_set, self.task), "env.eval_set").reshape(-1, 2)
        self.test_sets = {name: self.task.check_target(eval_set(name, self.task), f"env.test_sets[{name}]").reshape(-1, 2)
                          for name in cfg.env.test_sets}
        K = self.K = len(self.eval_targets)
        seed = int(cfg.seed)
        # numpy streams, one per member (and per evaluation plate), so that no member's draws depend
        # on another's: warm-up actions, Task 2 targets, action noise.
        member_seqs = [np.random.SeedSequence([seed, e]) for e in range(E)]
        streams = [s.spawn(3) for s in member_seqs]
        self.rng = [np.random.default_rng(st[0]) for st in streams]
        rng_train = [np.random.default_rng(st[1]) for st in streams]
        rng_eval = [np.random.default_rng(q) for st in streams for q in st[2].spawn(K)]
        self.rng_test = [np.random.default_rng(q) for e in range(E) for q in np.random.SeedSequence([seed, e, 1]).spawn(
            max(len(t) for t in self.test_sets.values()))]
        noise = float(cfg.env.action_noise)
        self.train_env = GliderBatch(self.task, make_physics(cfg.env, E), E, noise, rng_train)
        self.eval_env = GliderBatch(self.task, make_physics(cfg.env, E * K), E * K, noise, rng_eval)
        algo = AGENTS[cfg.agent.name]
        self.agent = algo(self.task.obs_dim, self.task.act_dim, seed=seed, **agent_kwargs(cfg))
        self._init_members(seed)
        self.buffer = ReplayBuffer(int(cfg.buffer.capacity), self.task.obs_dim, self.task.act_dim, E,
                                   cfg.device, generator=self.agent.generator)
        # per-member counters
        self.episode = np.zeros(E, dtype=np.int64)  # completed training episodes
        self.phase = np.full(E, TRAIN)
        self.env_steps = np.zeros(E, dtype=np.int64)
        self.cur = [Episode() for _ in range(E)]
        self.eval_return = np.zeros((E, K))
        self.eval_code = np.zeros((E, K), dtype=np.int8)
        self.eval_active = np.zeros(E * K, dtype=bool)
        self.eval_busy = np.zeros(E, dtype=bool)
        self.eval_obs = self.eval_env.observe()  # the eval plates' observations, from their last step or reset
        self.eval_of = [None] * E  # statistics of the training episode being evaluated
        self.pending = [None] * E  # statistics of an ended episode waiting for the evaluation slot
        self.eval_actor = copy.deepcopy(self.agent.actor)  # per-member snapshots under evaluation
        for p in self.eval_actor.parameters():
            p.requires_grad_(False)
        self.history = [[] for _ in range(E)]  # rows: episode, steps, train_return, train_length, eval_return, eval_won
        self.best = [(-np.inf, -1, None) for _ in range(E)]  # (score, episode, actor state)
        self.recorder = TrainingRecorder() if cfg.get("record_training", False) else None  # member 0's episodes
        self.elapsed = 0.0
        self._sums, self._counts = {}, {}
        self._writers = None
        self._checkpointed = 0  # evaluations of the slowest member at the last checkpoint
        OmegaConf.save(cfg, self.run_dir / rf.CONFIG, resolve=True)

    def _init_members(self, seed: int) -> None:
        """Member i's networks are drawn from a generator seeded with member_seed(seed, i)."""
        if self.E == 1:
            return
        for e in range(self.E):
            other = type(self.agent)(self.task.obs_dim, self.task.act_dim, seed=member_seed(seed, e),
                                     **{**agent_kwargs(self.cfg), "members": 1})
            with torch.no_grad():
                for mine, theirs in ((self.agent.actor, other.actor), (self.agent.critic, other.critic)):
                    for p, q in zip(mine.parameters(), theirs.parameters()):
                        p[e * (p.shape[0] // self.E):(e + 1) * (p.shape[0] // self.E)].copy_(q)
        for online, target in self.agent.target_pairs():
            target.load_state_dict(online.state_dict())

    # ------------------------------------------------------------------ paths and logs
    def member_dir(self, e: int) -> Path:
        d = rf.member_dir(self.run_dir, e, self.E)
        d.mkdir(parents=True, exist_ok=True)
        return d

    def writer(self, e: int):
        if self._writers is None:
            from torch.utils.tensorboard import SummaryWriter

            def purge(i):  # events logged after the checkpoint are dropped on a resume
                return int(self.eval_of[i]["steps"] if self.eval_of[i] is not None else self.env_steps[i]) or None

            self._writers = [SummaryWriter(str(self.member_dir(i) / rf.TENSORBOARD), purge_step=purge(i)) for i in range(self.E)]
        return self._writers[e]

    def _accumulate(self, metrics: dict, mask: np.ndarray) -> None:
        """Add this step's metrics of the members in ``mask`` (NaN entries: not applicable, skipped)."""
        m = torch.as_tensor(mask, device=self.agent.device)
        for k, v in metrics.items():
            if k not in self._sums:
                self._sums[k] = torch.zeros(self.E, device=self.agent.device)
                self._counts[k] = torch.zeros(self.E, device=self.agent.device)
            ok = m & torch.isfinite(v)
            self._sums[k] += torch.where(ok, v.detach(), 0.0)
            self._counts[k] += ok

    def _pop_metrics(self, e: int) -> dict:
        out = {}
        for k, s in self._sums.items():
            if self._counts[k][e] > 0:
                out[k] = float(s[e]) / float(self._counts[k][e])
            s[e] = 0.0
            self._counts[k][e] = 0
        return out

    # ------------------------------------------------------------------ main loop
    def run(self, on_checkpoint=None) -> list[dict]:
        """Train every member to the end (resuming from a checkpoint if one exists), test, write."""
        done = [self.member_dir(e) / rf.RESULTS for e in range(self.E)]
        if all(p.exists() for p in done):
            return [rf.read_results(p) for p in done]
        resumed = self.load_checkpoint()
        if not resumed:
            self.obs = self.train_env.reset(np.arange(self.E))
        bar = self._progress_bar()
        t0 = time.perf_counter() - self.elapsed
        cfg, E = self.cfg, self.E
        B = int(cfg.agent.batch_size)
        warmup = int(cfg.warmup_episodes)
        ckpt_every = int(cfg.checkpoint_every)
        with CheckpointOnSignal(enabled=ckpt_every > 0) as stop:
            while np.any(self.phase != DONE):
                self._checkpoint_due = False
                training = self.phase == TRAIN
                if training.any() or E > 1:  # E > 1: every tick draws the same random numbers (see _train_tick)
                    self._train_tick(training, warmup, B)
                if self.eval_busy.any():
                    self._eval_tick()
                    for e in np.flatnonzero(self.eval_busy):
                        if not self.eval_active[e * self.K:(e + 1) * self.K].any():
                            self._finish_eval(e, time.perf_counter() - t0, bar, ckpt_every)
                killed = stop.received is not None
                if self._checkpoint_due or killed:  # at the end of a tick, so that a resume continues exactly
                    self.elapsed = time.perf_counter() - t0
                    self.save_checkpoint()
                    if on_checkpoint is not None:
                        on_checkpoint(self)
                    if killed:
                        stop.pass_on()
        self.elapsed = time.perf_counter() - t0
        if bar is not None:
            bar.close()
        if ckpt_every:
            self.save_checkpoint()
        results = self.finish()
        if self._writers:
            for w in self._writers:
                w.close()
        return results

    def _train_tick(self, training: np.ndarray, warmup: int, B: int) -> None:
        E = self.E
        warm = self.episode < warmup
        with torch.no_grad():
            o = torch.as_tensor(self.obs, device=self.agent.device).view(E, 1, -1)
            a = self.agent.policy(o, deterministic=False).view(E, -1).cpu().numpy()
        for e in np.flatnonzero(warm & training):
            a[e] = self.rng[e].uniform(-1.0, 1.0, size=a.shape[1])
        mask = None if training.all() else training
        if self.recorder is not None and training[0]:
            self.recorder.step(self.train_env.state[0], float(a[0, 0]))
        obs2, r, term, trunc, _ = self.train_env.step(a, mask)
        if self.recorder is not None and training[0] and (term[0] or trunc[0]):
            self.recorder.end(self.train_env.state[0], self.train_env.targets[0])
        self.buffer.add(self.obs, a, r, obs2, term, mask)
        learn = training & ~warm
        if E > 1:
            # Members are independent: each tick makes the same calls, hence the same random draws
            # and the same arithmetic, whatever the other members do; a member not learning now is
            # masked out (its parameters, moments and targets stay bit-identical).
            self._accumulate(self.agent.update(self.buffer.sample(B), torch.as_tensor(learn, device=self.agent.device)), learn)
        elif learn[0]:
            self._accumulate(self.agent.update(self.buffer.sample(B)), learn)
        self.env_steps += training
        for e in np.flatnonzero(training):
            self.cur[e].ret += float(r[e])
            self.cur[e].length += 1
        self.obs = obs2
        for e in np.flatnonzero(training & (term | trunc)):
            self._end_episode(e)

    def _end_episode(self, e: int) -> None:
        """Member e ended a training episode: evaluate a snapshot of its policy, go on training."""
        c = self.cur[e]
        stats = {"episode": int(self.episode[e]), "steps": int(self.env_steps[e]), "return": c.ret,
                 "length": c.length, "metrics": self._pop_metrics(e)}
        self.cur[e] = Episode()
        self.episode[e] += 1
        trained = self.episode[e] >= int(self.cfg.episodes)
        if not trained:
            self.obs[e] = self.train_env.reset([e])[0]
        if self.eval_busy[e]:
            self.pending[e] = stats
            self.phase[e] = WAIT
        else:
            self._start_eval(e, stats)
            self.phase[e] = TRAINED if trained else TRAIN

    def _start_eval(self, e: int, stats: dict) -> None:
        with torch.no_grad():
            for p, q in zip(self.eval_actor.parameters(), self.agent.actor.parameters()):
                k = p.shape[0] // self.E
                p[e * k:(e + 1) * k].copy_(q[e * k:(e + 1) * k])
        sl = np.arange(e * self.K, (e + 1) * self.K)
        self.eval_obs[sl] = self.eval_env.reset(sl, self.eval_targets)
        self.eval_active[sl] = True
        self.eval_busy[e] = True
        self.eval_of[e] = stats
        self.eval_return[e] = 0.0
        self.eval_code[e] = 0

    def _eval_tick(self) -> None:
        E, K = self.E, self.K
        agent = self.agent
        with torch.no_grad():
            o = torch.as_tensor(self.eval_obs, device=agent.device).view(E, K, -1)
            online, agent.actor = agent.actor, self.eval_actor  # act with the snapshots
            try:
                a = agent.policy(o, deterministic=True).view(E * K, -1).cpu().numpy()
            finally:
                agent.actor = online
        act = self.eval_active.copy()
        self.eval_obs, r, term, trunc, code = self.eval_env.step(a, act)
        self.eval_return += (r * act).reshape(E, K)
        fin = act & (term | trunc)
        self.eval_code.reshape(-1)[fin] = code[fin]
        self.eval_active[fin] = False

    def _finish_eval(self, e: int, wall: float, bar, ckpt_every: int) -> None:
        stats = self.eval_of[e]
        ep = stats["episode"]
        score = float(self.eval_return[e].mean())
        won = float(np.mean(self.eval_code[e] == WON))
        self.history[e].append([ep, stats["steps"], stats["return"], stats["length"], score, won])
        if score > self.best[e][0]:
            self.best[e] = (score, ep, self.agent.actor_state(e, self.eval_actor))
        w = self.writer(e)
        step = stats["steps"]
        w.add_scalar(rf.TB_TRAIN_RETURN, stats["return"], step)
        w.add_scalar(rf.TB_TRAIN_LENGTH, stats["length"], step)
        w.add_scalar(rf.TB_EVAL_RETURN, score, step)
        w.add_scalar(rf.TB_EVAL_WON, won, step)
        for k, v in stats["metrics"].items():
            w.add_scalar(rf.TENSORBOARD_NAMES.get(k, k), v, step)
        w.add_scalar(rf.TB_STEPS_PER_SECOND, float(self.env_steps.sum()) / max(wall, 1e-9) / self.E, step)
        self.eval_busy[e] = False
        self.eval_of[e] = None
        if self.phase[e] == WAIT:
            self._start_eval(e, self.pending[e])
            self.pending[e] = None
            self.phase[e] = TRAINED if self.episode[e] >= int(self.cfg.episodes) else TRAIN
        elif self.phase[e] == TRAINED:
            self.phase[e] = DONE
        if e == 0 and bar is not None:
            bar.update(1)
            bar.set_postfix(eval_return=f"{score:.1f}", won="yes" if won == 1.0 else "no")
        # checkpoint each time the slowest member has completed another ckpt_every evaluations
        slowest = min(len(h) for h in self.history)
        if ckpt_every and slowest % ckpt_every == 0 and slowest > self._checkpointed and np.any(self.phase != DONE):
            self._checkpointed = slowest
            self._checkpoint_due = True

    def _progress_bar(self):
        if not self.progress:
            return None
        from tqdm import tqdm

        return tqdm(total=int(self.cfg.episodes), initial=int(self.episode[0]), desc=f"{self.cfg.agent.name} seed {self.cfg.seed}",
                    unit="ep", dynamic_ncols=True)

    # ------------------------------------------------------------------ final test and outputs
    def test_policies(self) -> dict:
        return test_policy(self.agent, self.task, self.cfg.env, self.test_sets, self.rng_test)

    def finish(self) -> list[dict]:
        final_actor = {k: v.clone() for k, v in self.agent.actor.state_dict().items()}
        use_best = bool(self.cfg.env.test_best_policy)
        if use_best:
            for e in range(self.E):
                if self.best[e][2] is not None:
                    self.agent.load_actor_state(e, self.best[e][2])
        tests = self.test_policies()
        from aerorl.plots import run_figure

        results = []
        for e in range(self.E):
            d = self.member_dir(e)
            torch.save({"actor": self.agent.actor_state(e), "algo": self.cfg.agent.name,
                        "policy": "best" if use_best else "final",
                        "episode": self.best[e][1] if use_best else int(self.cfg.episodes) - 1}, d / rf.POLICY)
            self._write_history(e)
            per_set = {}
            for name, t in tests.items():
                per_set[name] = {"won": int(t["won"][e].sum()), "total": int(t["won"].shape[1]),
                                 "won_each": [bool(w) for w in t["won"][e]],
                                 "all_won": bool(t["won"][e].all()), "mean_return": float(t["return"][e].mean()),
                                 "returns": [float(x) for x in t["return"][e]]}
            primary = list(tests)[0]
            res = {
                "won": per_set[primary]["all_won"], "test_return": per_set[primary]["mean_return"],
                "test_set": primary, "tests": per_set,
                "steps": int(self.env_steps[e]), "episodes": int(self.episode[e]), "wall_time": self.elapsed,
                "seed": int(self.cfg.seed), "member": e, "member_seed": member_seed(self.cfg.seed, e), "members": self.E,
                "agent": self.cfg.agent.name, "env": self.cfg.env.name, "tested_policy": "best" if use_best else "final",
                "best_episode": int(self.best[e][1]), "best_eval_return": float(self.best[e][0]),
                "settings": self._key_settings(),
            }
            rf.write_results(d / rf.RESULTS, res)
            self._write_trajectories(e, tests)
            t = tests[primary]
            T = t["won"].shape[1]
            h = np.array(self.history[e]) if self.history[e] else np.zeros((0, 6))
            run_figure(d / rf.RUN_FIGURE, [np.array(t["paths"][e * T + j]) for j in range(T)], t["targets"], h[:, 1], h[:, 4],
                       f"{self.cfg.agent.name} seed {res['member_seed']}: {'WON' if res['won'] else 'LOST'} "
                       f"(test return {res['test_return']:.2f})", self.task.cfg.chord,
                       tolerance=self.task.cfg.won_tolerance * float(self.task.rho0(t["targets"][:1])[0]), won=t["won"][e])
            results.append(res)
        if self.recorder is not None:
            self._write_training_record(tests[primary], results[0])
        with torch.no_grad():
            for k, v in self.agent.actor.state_dict().items():
                v.copy_(final_actor[k])
        return results

    def _write_training_record(self, test: dict, res: dict) -> None:
        """Member 0's recorded training episodes and their figure (the paper's Figures 8 and 9)."""
        from aerorl.plots import training_figure

        d = self.member_dir(0)
        self.recorder.save(d / TRAINING_PATHS)
        h = np.array(self.history[0]) if self.history[0] else np.zeros((0, 6))
        training_figure(d / rf.TRAINING_FIGURE, self.recorder.episodes, self.recorder.targets, h[:, 2], h[:, 4],
                        np.array(test["paths"][0]), test["actions"][0], test["targets"][0], res["test_return"],
                        f"{self.cfg.agent.name} seed {res['member_seed']}", self.task.cfg.chord)

    def _key_settings(self) -> dict:
        return {**key_settings(self.cfg), "device": str(self.cfg.device)}

    def _write_history(self, e: int) -> None:
        rf.write_eval(self.member_dir(e) / rf.EVAL, self.history[e])

    def _write_trajectories(self, e: int, tests: dict) -> None:
        rf.write_test_trajectories(self.member_dir(e) / rf.TEST_TRAJECTORY, tests, e)

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self) -> None:
        """Everything needed to continue exactly: agent, optimisers, buffer, RNG states, counters."""
        tmp = self.run_dir / (CHECKPOINT + ".tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        torch.save({"agent": self.agent.state_dict(), "best": [b[2] for b in self.best],
                    "eval_actor": self.eval_actor.state_dict()}, tmp / "agent.pt")
        self.buffer.save(tmp / "buffer.npz")
        arrays = {f"train_{k}": v for k, v in self.train_env.get_state().items()}
        arrays.update({f"eval_{k}": v for k, v in self.eval_env.get_state().items()})
        arrays.update(obs=self.obs, episode=self.episode, phase=self.phase, env_steps=self.env_steps,
                      eval_return=self.eval_return, eval_code=self.eval_code, eval_active=self.eval_active,
                      eval_busy=self.eval_busy,
                      cur_ret=np.array([c.ret for c in self.cur]), cur_len=np.array([c.length for c in self.cur]),
                      counts=np.stack([self._counts[k].cpu().numpy() for k in sorted(self._counts)]) if self._counts else np.zeros((0, self.E)))
        sums = {k: self._sums[k].cpu() for k in sorted(self._sums)}
        torch.save(sums, tmp / "metrics.pt")
        np.savez(tmp / "trainer.npz", **arrays)
        if self.recorder is not None:
            self.recorder.save(tmp / TRAINING_PATHS)
        meta = {"rng": {n: g.bit_generator.state for n, g in self._rngs().items()}, "elapsed": self.elapsed,
                "checkpointed": self._checkpointed, "history": self.history, "best": [[b[0], b[1]] for b in self.best],
                "eval_of": self.eval_of, "pending": self.pending, "config": self._run_config(),
                }
        (tmp / "trainer.json").write_text(json.dumps(meta))
        final = self.run_dir / CHECKPOINT
        old = self.run_dir / (CHECKPOINT + ".old")
        if final.exists():
            shutil.rmtree(old, ignore_errors=True)
            os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
        for e in range(self.E):
            self._write_history(e)

    def _run_config(self) -> dict:
        """The configuration that determines a run's numbers (what a resume must match)."""
        from omegaconf import OmegaConf

        c = OmegaConf.to_container(self.cfg, resolve=True)
        for k in ("progress", "threads", "checkpoint_every"):
            c.pop(k, None)
        if not c.get("record_training", False):  # as in checkpoints written before the key existed
            c.pop("record_training", None)
        return c

    def _rngs(self) -> dict:
        named = {}
        for group, gens in (("train", self.train_env.rng), ("eval", self.eval_env.rng), ("trainer", self.rng),
                            ("test", self.rng_test)):
            named.update({f"{group}{i}": g for i, g in enumerate(gens)})
        return named

    def load_checkpoint(self) -> bool:
        d = self.run_dir / CHECKPOINT
        if not d.exists():
            d = self.run_dir / (CHECKPOINT + ".old")
            if not d.exists():
                return False
        meta = json.loads((d / "trainer.json").read_text())
        if meta.get("config") != self._run_config():
            raise ConfigError(f"{self.run_dir} holds a checkpoint of another configuration; resume it with the "
                              f"same settings (see {self.run_dir / 'config.yaml'}) or use a new run directory")
        ck = load_tensors(d / "agent.pt", map_location=self.agent.device)
        self.agent.load_state_dict(ck["agent"])
        self.buffer.load(d / "buffer.npz")
        for n, g in self._rngs().items():
            g.bit_generator.state = meta["rng"][n]
        with np.load(d / "trainer.npz", allow_pickle=False) as f:
            a = {k: f[k] for k in f.files}
        self.train_env.set_state({k[6:]: a[k] for k in a if k.startswith("train_")})
        self.eval_env.set_state({k[5:]: a[k] for k in a if k.startswith("eval_")})
        self.eval_obs = self.eval_env.observe()
        self.obs, self.episode, self.phase, self.env_steps = a["obs"], a["episode"], a["phase"], a["env_steps"]
        self.eval_return, self.eval_code, self.eval_active = a["eval_return"], a["eval_code"], a["eval_active"]
        self.eval_busy = a["eval_busy"]
        self.eval_actor.load_state_dict(ck["eval_actor"])
        self.eval_of, self.pending = meta["eval_of"], meta["pending"]
        self.cur = [Episode(float(r), int(n)) for r, n in zip(a["cur_ret"], a["cur_len"])]
        sums = load_tensors(d / "metrics.pt")
        self._sums = {k: v.to(self.agent.device) for k, v in sums.items()}
        self._counts = {k: torch.as_tensor(a["counts"][i], device=self.agent.device, dtype=torch.float32)
                        for i, k in enumerate(sorted(sums))}
        self.elapsed, self._checkpointed = meta["elapsed"], meta["checkpointed"]
        self.history = meta["history"]
        self.best = [(s, ep, st) for (s, ep), st in zip(meta["best"], ck["best"])]
        if self.recorder is not None:
            self.recorder.load(d / TRAINING_PATHS)
        return True

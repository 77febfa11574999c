"""The training loop of the paper's protocol, for one run or an ensemble of E independent members.

Protocol (Berger et al. 2024, Sections 4.1-4.2 and 5): each member trains for ``episodes``
episodes; the first ``warmup_episodes`` use uniform random actions and no gradient step; after
that, one gradient step follows each environment step. After every training episode the
deterministic policy is evaluated (Task 1: one episode on B; Task 2: one episode per point of the
evaluation set, mean return; see :mod:`aerorl.training.evaluator`). At the end the policy is
tested: the final policy (Task 1) or the best policy by evaluation score (Task 2), on every
configured test set.

Members advance in lock-step, one control step per tick. A training member makes one
environment step, stores one transition and (past warm-up) one gradient step. When its episode
ends, a snapshot of its policy is evaluated while the member goes on training. Training never
depends on evaluation results, so every number is the same as with the sequential protocol
(train, evaluate, train, ...); only the wall time is shorter. With E > 1 the members are
independent learners batched in the same tensors (see :mod:`aerorl.agents`).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

from aerorl import run_format as rf
from aerorl.agents import AGENTS
from aerorl.buffers import ReplayBuffer
from aerorl.envs import make_physics, make_task
from aerorl.envs.batch import GliderBatch
from aerorl.envs.physics import restores_mid_episode
from aerorl.envs.task import eval_set
from aerorl.errors import ConfigError
from aerorl.training import checkpoint, initialization
from aerorl.training.evaluator import DONE, TRAIN, SnapshotEvaluator
from aerorl.training.observer import notify
from aerorl.training.progress import ProgressBar, TickMeter
from aerorl.training.recorder import TrainingRecorder
from aerorl.training.records import EvalRecords
from aerorl.training.rollout import test_policy
from aerorl.training.report import job_label, log, summary, to_log_files
from aerorl.training.settings import TrainConfig, agent_kwargs, key_settings, run_config
from aerorl.training.signals import CheckpointOnSignal
from aerorl.training.tblog import TensorBoard, flat_hparams
from aerorl.training.tick import Members, tick


def resume_config(cfg) -> dict:
    """What a checkpoint records of its run's configuration and a resume compares: run_config with
    every absent key at its default (aerorl.config_schema.with_defaults), so that a checkpoint written
    before conf/ named a key (it was the dataclass's alone) still matches."""
    from omegaconf import OmegaConf

    from aerorl.config_schema import with_defaults

    return run_config(with_defaults(OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else dict(cfg)))


class Trainer:
    """Trains ``cfg.members`` members of ``cfg.agent`` on ``cfg.env`` and writes every output.

    ``run_dir`` receives, for a single run (or ``member_XX/`` per member of an ensemble):
    ``results.json``, ``eval.csv``, TensorBoard events, ``policy.pt``, ``test_trajectory.csv``,
    ``run.png`` (and, for member 0 with ``record_training``, ``training_paths.npz`` and
    ``training.png``); and, at the top, ``config.yaml`` and ``checkpoint/`` (see
    :mod:`aerorl.run_format`).
    """

    def __init__(self, cfg, run_dir, progress: bool | None = None):
        from aerorl.config_schema import validate  # the one check of a configuration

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
        if cfg.env.get("physics_model", "low_order") == "cfd":  # which grid, its accuracy and cost: one line, first
            from omegaconf import OmegaConf

            from aerorl.cfd.grids import describe, grid_name

            log.info(describe(grid_name(OmegaConf.to_container(cfg.env.cfd.solver, resolve=True)))
                     + f"; training plates on one solver server, evaluation plates on another ({E} + {E * K}); the "
                       "first reset on a grid computes its initial flow (about 30 s of a core on c50, 3.5 min on "
                       "c50_in200) and caches it")
        self.train_env = GliderBatch(self.task, make_physics(cfg.env, E), E, noise, rng_train)
        eval_env = GliderBatch(self.task, make_physics(cfg.env, E * K), E * K, noise, rng_eval)
        self.agent = AGENTS[cfg.agent.name](self.task.obs_dim, self.task.act_dim, seed=seed, **agent_kwargs(cfg))
        self.agent.seed_members(seed)
        self.buffer = ReplayBuffer(int(cfg.buffer.capacity), self.task.obs_dim, self.task.act_dim, E,
                                   cfg.device, generator=self.agent.generator)
        self.evaluator = SnapshotEvaluator(self.agent, eval_env, self.eval_targets)
        # per-member counters; the training plates' observations (reset when the run starts) and episodes
        self.members = Members(E, self.agent.device)
        self.members.obs = self.train_env.observe()
        self.episode = np.zeros(E, dtype=np.int64)  # completed training episodes
        self.env_steps = np.zeros(E, dtype=np.int64)
        self.records = EvalRecords(E)  # the rows of each member's eval.csv and its best policy
        self.recorder = TrainingRecorder() if cfg.get("record_training", False) else None  # member 0's episodes
        # A plate whose physics cannot be put back mid-episode (the CFD solver's flow) is checkpointed
        # only where no plate is mid-episode: a member that ends episode k * checkpoint_every is held
        # (reset, not stepped) until every member has and every evaluation is over; then the
        # checkpoint, then all go on. The uninterrupted run holds at the same points, so a run
        # stopped at any moment and resumed from its last checkpoint gives the same numbers.
        self.barrier = 0 if restores_mid_episode(self.train_env.physics) else int(cfg.checkpoint_every)
        self.held = np.zeros(E, dtype=bool)
        every = int(cfg.get("tb_loss_every", TrainConfig.tb_loss_every))  # TensorBoard only: not in a checkpoint
        self.tensorboard = TensorBoard([rf.member_dir(self.run_dir, e, E) / rf.TENSORBOARD for e in range(E)],
                                       self._purge_step, every, self.agent.device)
        self.observers = [self.tensorboard]  # and the progress bar, made when the run starts
        self.job = ""  # "job k/N" in a Hydra multirun (set when the run starts)
        self.bar: ProgressBar | None = None
        self.elapsed = 0.0
        self._checkpointed = 0  # evaluations of the slowest member at the last checkpoint

    @property
    def phase(self) -> np.ndarray:
        """Each member's phase (see :mod:`aerorl.training.evaluator`)."""
        return self.evaluator.phase

    @property
    def eval_env(self) -> GliderBatch:
        return self.evaluator.env

    # ------------------------------------------------------------------ paths and logs
    def member_dir(self, e: int) -> Path:
        d = rf.member_dir(self.run_dir, e, self.E)
        d.mkdir(parents=True, exist_ok=True)
        return d

    def _purge_step(self, e: int) -> int | None:
        """Member e's TensorBoard events from this step on are dropped when its writer opens: on a
        resume, those logged after the checkpoint (from the episode whose evaluation was running)."""
        of = self.evaluator.of[e]
        return int(of["steps"] if of is not None else self.env_steps[e]) or None

    # ------------------------------------------------------------------ main loop
    def run(self, on_checkpoint=None) -> list[dict]:
        """Train every member to the end (resuming from a checkpoint if one exists), test, write;
        the training and evaluation plates (on the CFD: their solver servers) are closed after."""
        try:
            return self._run(on_checkpoint)
        finally:
            self.close()

    def close(self) -> None:
        """Close the plates' physics (a CFD server this trainer started stops) and the observers (TensorBoard)."""
        for env in (self.train_env, self.evaluator.env):
            env.close()
        notify(self.observers, "close")

    def _run(self, on_checkpoint=None) -> list[dict]:
        from omegaconf import OmegaConf

        done = [self.member_dir(e) / rf.RESULTS for e in range(self.E)]
        if all(p.exists() for p in done):
            print(f"{self.run_dir} is finished (results.json of every member): skipped, nothing trained", file=sys.stderr)
            return [rf.read_results(p) for p in done]
        resumed = self.load_checkpoint()  # before anything is written: a refused checkpoint changes nothing
        if not resumed and self.cfg.get(initialization.KEY):
            files = initialization.initialize(self.agent, self.cfg)
            log.info(f"{len(files)} members start from the networks of {self.cfg[initialization.KEY]}")
        OmegaConf.save(self.cfg, self.run_dir / rf.CONFIG, resolve=True)
        if not resumed:
            self.members.obs = self.train_env.reset(np.arange(self.E))
        for e in range(self.E):  # now: a resumed run's writers drop the events logged after its checkpoint
            self.tensorboard.writer(e)
            if not resumed:
                self.tensorboard.text(e, OmegaConf.to_yaml(self.cfg, resolve=True))
        self.job = job_label()
        if self.job:
            log.info(f"{self.job}: {self.cfg.agent.name} seed {self.cfg.seed}" + (f", {self.E} members" if self.E > 1 else "")
                     + f" in {self.run_dir}" + (" (resumed)" if resumed else ""))
        bar = self.bar = self._progress_bar()
        if bar is not None:
            self.observers.append(bar)
            if self.barrier:  # CFD: progress inside episodes
                self.observers.append(TickMeter(bar, self))
        t0 = time.perf_counter() - self.elapsed
        cfg, E = self.cfg, self.E
        B = int(cfg.agent.batch_size)
        warmup = int(cfg.warmup_episodes)
        ckpt_every = int(cfg.checkpoint_every)
        ev = self.evaluator
        with CheckpointOnSignal(enabled=ckpt_every > 0) as stop:
            while np.any(self.phase != DONE):
                notify(self.observers, "ticked")
                self._checkpoint_due = False
                training = (self.phase == TRAIN) & ~self.held
                if training.any() or E > 1:  # E > 1: every tick draws the same random numbers (see _train_tick)
                    self._train_tick(training, warmup, B)
                if ev.busy.any():
                    for e in ev.tick():
                        self._finish_eval(e, time.perf_counter() - t0, ckpt_every)
                if self.held.all() and not ev.busy.any():  # every member held, no evaluation: no plate is mid-episode
                    self.held[:] = False
                    self._checkpoint_due = True
                killed = stop.received is not None
                # at the end of a tick, so that a resume continues exactly; a held run keeps its last one
                if self._checkpoint_due or (killed and not self.barrier):
                    self.elapsed = time.perf_counter() - t0
                    self.save_checkpoint()
                    if on_checkpoint is not None:
                        on_checkpoint(self)
                if killed:
                    self._say_stopped(stop.received)
                    stop.pass_on()
        self.elapsed = time.perf_counter() - t0
        if bar is not None:
            self.observers.remove(bar)
            bar.close()
        if ckpt_every:
            self.save_checkpoint()
        results = self.finish()
        self._log_summary(results)
        return results

    def _say_stopped(self, signum) -> None:
        """Where a stopped run's checkpoint is (a held CFD run: its last one, taken where no plate was mid-episode)."""
        import signal

        name = signal.Signals(signum).name if signum else "a signal"
        ck = self.run_dir / rf.CHECKPOINT
        where = (f"its checkpoint of {self.records.slowest()} episodes per member is {ck}" if not self.barrier
                 else f"it resumes from its last checkpoint, {ck}, taken where no plate was mid-episode" if ck.is_dir()
                 else "it has no checkpoint yet: a resume starts it again")
        print(f"stopped by {name}: {where} (continue: aerorl-train resume={self.run_dir})", file=sys.stderr, flush=True)

    def _log_summary(self, results: list[dict]) -> None:
        """The summary that ``python -m aerorl.train`` prints, also into the job's log file."""
        import logging

        if any(isinstance(h, logging.FileHandler) for h in logging.getLogger().handlers):
            to_log_files(summary(results) + f"\noutputs in {self.run_dir}")

    def _train_tick(self, training: np.ndarray, warmup: int, B: int) -> None:
        """One tick (:func:`aerorl.training.tick.tick`) of the members in ``training``; the members in
        their first ``warmup`` episodes act at random and make no gradient step."""
        rec = self.recorder if self.recorder is not None and training[0] else None
        r, term, trunc, learn, m = tick(self.agent, self.buffer, self.members, self.train_env, B, training=training,
                                        explore=self.episode < warmup, rng=self.rng, lockstep=self.E > 1,
                                        before_step=None if rec is None else
                                        lambda a: rec.step(self.train_env.state[0], float(a[0, 0])))
        if rec is not None and (term[0] or trunc[0]):
            rec.end(self.train_env.state[0], self.train_env.targets[0])
        self.env_steps += training
        if m is not None:
            notify(self.observers, "updated", m, learn, self.env_steps)
        for e in np.flatnonzero(training & (term | trunc)):
            self._end_episode(e)

    def _trained(self, e: int) -> bool:
        return bool(self.episode[e] >= int(self.cfg.episodes))

    def _end_episode(self, e: int) -> None:
        """Member e ended a training episode: evaluate a snapshot of its policy, go on training."""
        stats = {"episode": int(self.episode[e]), "steps": int(self.env_steps[e]), **self.members.end_episode(e)}
        self.episode[e] += 1
        trained = self._trained(e)
        if not trained:
            self.members.obs[e] = self.train_env.reset([e])[0]
        self.evaluator.episode_ended(e, stats, trained)
        if self.barrier and not trained and self.episode[e] % self.barrier == 0:
            self.held[e] = True

    def _finish_eval(self, e: int, wall: float, ckpt_every: int) -> None:
        stats, score, won = self.evaluator.result(e)
        self.records.add(e, stats, score, won, lambda: self.agent.actor_state(e, self.evaluator.snapshot))
        self.evaluator.release(e, self._trained(e))
        # the training episode is logged with its evaluation: a resume drops the events from the
        # episode whose evaluation was running at the checkpoint (see _purge_step) and logs both again
        step = stats["steps"]
        notify(self.observers, "episode", e, stats)
        notify(self.observers, "evaluation", e, step, score, won)
        notify(self.observers, "speed", e, step, float(self.env_steps.sum()) / max(wall, 1e-9) / self.E)
        # checkpoint each time the slowest member has completed another ckpt_every evaluations
        slowest = self.records.slowest()
        if not self.barrier and ckpt_every and slowest % ckpt_every == 0 and slowest > self._checkpointed \
                and np.any(self.phase != DONE):
            self._checkpointed = slowest
            self._checkpoint_due = True

    def _progress_bar(self) -> ProgressBar | None:
        """The bar of the run's evaluations (an ensemble's: every member's), with the members' last
        evaluations before this process (a resumed run)."""
        if not self.progress:
            return None
        desc = f"{self.job + ' ' if self.job else ''}{self.cfg.agent.name} seed {self.cfg.seed}"
        last = self.records.last()
        if self.E == 1:
            return ProgressBar(int(self.cfg.episodes), int(self.episode[0]), desc, "ep", 1, last)
        return ProgressBar(int(self.cfg.episodes) * self.E, sum(len(h) for h in self.records.history), f"{desc} ({self.E} members)",
                           "ep", self.E, last)

    # ------------------------------------------------------------------ final test and outputs
    def test_policies(self) -> dict:
        return test_policy(self.agent, self.task, self.cfg.env, self.test_sets, self.rng_test)

    def finish(self) -> list[dict]:
        final_actor = {k: v.clone() for k, v in self.agent.actor.state_dict().items()}
        for e in range(self.E):  # the final networks, from which init_from=<this run> starts another
            rf.write_networks(self.member_dir(e) / rf.NETWORKS, self.cfg.agent.name, int(self.episode[e]),
                              self.agent.member_networks(e))
        use_best = bool(self.cfg.env.test_best_policy)
        if use_best:
            for e in range(self.E):
                if self.records.best[e][2] is not None:
                    self.agent.load_actor_state(e, self.records.best[e][2])
        tests = self.test_policies()
        from aerorl.plots import RunFigure

        results = []
        with RunFigure() as figure:  # one matplotlib figure draws every member's run.png
            for e in range(self.E):
                d = self.member_dir(e)
                rf.write_policy(d / rf.POLICY, self.agent.actor_state(e), self.cfg.agent.name, "best" if use_best else "final",
                                self.records.best[e][1] if use_best else int(self.cfg.episodes) - 1)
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
                    "seed": int(self.cfg.seed), "member": e, "member_seed": self.agent.member_seed(self.cfg.seed, e),
                    "members": self.E, "agent": self.cfg.agent.name, "env": self.cfg.env.name,
                    "tested_policy": "best" if use_best else "final",
                    "best_episode": int(self.records.best[e][1]), "best_eval_return": float(self.records.best[e][0]),
                    "settings": self._key_settings(),
                }
                if self.tensorboard.opened():
                    self.tensorboard.hparams(e, self._hparams(res), {"won": float(res["won"]), "test_return": res["test_return"],
                                "best_eval_return": res["best_eval_return"]}, int(self.env_steps[e]))
                rf.write_test_trajectories(d / rf.TEST_TRAJECTORY, tests, e)
                t = tests[primary]
                T = t["won"].shape[1]
                h = self.records.rows(e)
                figure.save(d / rf.RUN_FIGURE, [np.array(t["paths"][e * T + j]) for j in range(T)], t["targets"], h[:, 1], h[:, 4],
                            f"{self.cfg.agent.name} seed {res['member_seed']}: {'WON' if res['won'] else 'LOST'} "
                            f"(test return {res['test_return']:.2f})", self.task.cfg.chord,
                            tolerance=self.task.cfg.won_tolerance * float(self.task.rho0(t["targets"][:1])[0]), won=t["won"][e])
                results.append(res)
        if self.recorder is not None:
            self._write_training_record(tests[primary], results[0])
        for e, res in enumerate(results):  # last: results.json marks a finished run (a kill before it resumes)
            rf.write_results(self.member_dir(e) / rf.RESULTS, res)
        with torch.no_grad():
            for k, v in self.agent.actor.state_dict().items():
                v.copy_(final_actor[k])
        return results

    def _write_training_record(self, test: dict, res: dict) -> None:
        """Member 0's recorded training episodes and their figure (the paper's Figures 8 and 9)."""
        from aerorl.plots import training_figure

        d = self.member_dir(0)
        self.recorder.save(d / rf.TRAINING_PATHS)
        h = self.records.rows(0)
        training_figure(d / rf.TRAINING_FIGURE, self.recorder.episodes, self.recorder.targets, h[:, 2], h[:, 4],
                        np.array(test["paths"][0]), test["actions"][0], test["targets"][0], res["test_return"],
                        f"{self.cfg.agent.name} seed {res['member_seed']}", self.task.cfg.chord)

    def _hparams(self, res: dict) -> dict:
        """What TensorBoard's HParams tab compares runs by: the agent and its options, the seeds,
        the environment and the settings of results.json."""
        from omegaconf import OmegaConf

        agent = {k: v for k, v in flat_hparams(OmegaConf.to_container(self.cfg.agent, resolve=True)).items() if k != "name"}
        return {"agent": self.cfg.agent.name, "seed": int(self.cfg.seed), "member_seed": res["member_seed"],
                "members": self.E, "env": str(self.cfg.env.name), "episodes": int(self.cfg.episodes),
                **{f"agent.{k}": v for k, v in agent.items()}, **flat_hparams(res["settings"])}

    def _key_settings(self) -> dict:
        return {**key_settings(self.cfg), "device": str(self.cfg.device)}

    def _write_history(self, e: int) -> None:
        rf.write_eval(self.member_dir(e) / rf.EVAL, self.records.history[e])

    # ------------------------------------------------------------------ checkpoints
    def _parts(self) -> tuple[dict, tuple]:
        """The parts whose state a checkpoint composes: by name (each one's ``state_dict()`` under
        its name) and those whose keys sit at the top (where checkpoints have always had them)."""
        named = {"agent": self.agent, "train_env": self.train_env, "evaluator": self.evaluator}
        if self.recorder is not None:
            named["recorder"] = self.recorder
        return named, (self.members, self.records)

    def state_dict(self) -> dict:
        """Everything needed to continue exactly: this loop's counters and RNG states, and the state
        of each part (:meth:`_parts`); the replay buffer's rings are written by the buffer itself
        (see :mod:`aerorl.training.checkpoint`)."""
        named, flat = self._parts()
        state = {"config": self._run_config(), "elapsed": self.elapsed, "checkpointed": self._checkpointed,
                 "rng": {"trainer": [g.bit_generator.state for g in self.rng], "test": [g.bit_generator.state for g in self.rng_test]},
                 "episode": self.episode, "env_steps": self.env_steps}
        for part in flat:
            state.update(part.state_dict())
        return {**state, **{name: part.state_dict() for name, part in named.items()}}

    def load_state_dict(self, state: dict) -> None:
        named, flat = self._parts()
        for name, part in named.items():
            part.load_state_dict(state[name])
        for part in flat:
            part.load_state_dict(state)
        for g, s in zip(self.rng, state["rng"]["trainer"], strict=True):
            g.bit_generator.state = s
        for g, s in zip(self.rng_test, state["rng"]["test"], strict=True):
            g.bit_generator.state = s
        self.episode, self.env_steps = state["episode"].copy(), state["env_steps"].copy()
        self.elapsed, self._checkpointed = float(state["elapsed"]), int(state["checkpointed"])
        if not 0 <= self.elapsed < float("inf"):  # it becomes results.json's wall_time: JSON has no Infinity or NaN
            raise ValueError(f"elapsed={self.elapsed!r} is not a finite number of seconds >= 0")

    def save_checkpoint(self) -> None:
        """Write RUN_DIR/checkpoint/ (atomically replacing the last one) and each member's eval.csv."""
        checkpoint.save(self.run_dir, self.state_dict(), self.buffer)
        for e in range(self.E):
            self._write_history(e)

    def _run_config(self) -> dict:
        return resume_config(self.cfg)

    def load_checkpoint(self) -> bool:
        """Continue from the run directory's checkpoint, if it has one; every file is checked first
        (manifest checksums, structure, ranges) and a refused one raises FileFormatError naming it."""
        d = checkpoint.find(self.run_dir)
        if d is None:
            return False
        plain = checkpoint.read_meta(d)
        saved = plain.get("config")
        mine = self._run_config()
        theirs = resume_config(saved) if isinstance(saved, dict) else None
        if isinstance(saved, dict) and "checkpoint_every" not in saved:  # written when it was free on every resume
            mine.pop("checkpoint_every", None)
            theirs.pop("checkpoint_every", None)
        if theirs is None or theirs != mine:
            raise ConfigError(f"{self.run_dir} holds a checkpoint of another configuration; resume it with the "
                              f"same settings (see {self.run_dir / rf.CONFIG}) or use a new run directory")
        checkpoint.restore(d, plain, self, self.buffer, self.agent.device, "a checkpoint of this run")
        return True

"""A study's runs as jobs: where each run's directory is, the commands that train them, and running
those commands so that a signal stops every run at a checkpoint: one after another (:func:`execute`),
or as jobs in parallel slots with a deadline (:func:`run_jobs`).

:mod:`experiments.reproduce` (the study's tables) and :mod:`experiments.transfer` (the transfer
study) both plan and run their trainings with these; neither imports the other's internals.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

from aerorl import run_format as rf
from aerorl.errors import FileFormatError
from experiments.paper import CFD_JOB_MEMBERS, CFD_OVERRIDES, CONF_DIR, ROOT


@dataclass
class Command:
    """One Hydra multirun: presets x agents (x seeds for single runs); or one job (``job``: its run
    directory, an ensemble of ``seeds`` trained for ``episodes``): a CFD row's, a fine-tuning cell's."""
    presets: list
    agents: list
    seeds: list | None  # None: an ensemble of `members` seeds in each job
    argv: list = field(default_factory=list)
    job: Path | None = None
    episodes: int = 0  # a job's training episodes

    def shell(self) -> str:
        return " ".join(shlex.quote(a) for a in self.argv)

    @property
    def jobs(self) -> int:
        return len(self.presets) * len(self.agents) * (len(self.seeds) if self.seeds is not None else 1)


def is_cfd(preset: str) -> bool:
    return preset in CFD_OVERRIDES


def run_dir(root, preset: str, agent: str, seed: int | None = None) -> Path:
    d = Path(root) / preset / agent
    return d if seed is None else d / f"seed_{seed}"


def cfd_jobs(preset: str, seeds: int) -> list[tuple[int, int]]:
    """The jobs of a CFD row: (first seed, last seed) of each, CFD_JOB_MEMBERS[preset] seeds a job."""
    k = CFD_JOB_MEMBERS[preset]
    return [(s, min(s + k, seeds) - 1) for s in range(0, seeds, k)]


def job_dir(root, preset: str, agent: str, first: int, last: int) -> Path:
    """ROOT/PRESET/AGENT/seeds_A-B: one job of a CFD row (an ensemble of seeds A..B, member_XX/ inside)."""
    return run_dir(root, preset, agent) / f"seeds_{first}-{last}"


def expected_results(root, preset: str, agent: str, seeds: int, single: bool) -> dict:
    """{seed: path of its results.json} of one (preset, agent) in the study layout."""
    if is_cfd(preset):
        out = {}
        for a, b in cfd_jobs(preset, seeds):
            d = job_dir(root, preset, agent, a, b)
            out.update({s: rf.member_dir(d, s - a, b - a + 1) / rf.RESULTS for s in range(a, b + 1)})
        return out
    if single:
        return {s: run_dir(root, preset, agent, s) / rf.RESULTS for s in range(seeds)}
    d = run_dir(root, preset, agent)
    if seeds == 1:
        return {0: d / rf.RESULTS}
    return {s: rf.member_dir(d, s, seeds) / rf.RESULTS for s in range(seeds)}


def preset_value(preset: str, key: str) -> int:
    """A top-level setting of a preset (conf/experiment/PRESET.yaml), else its default (aerorl.training.settings.TrainConfig)."""
    from omegaconf import OmegaConf

    from aerorl.training.settings import TrainConfig

    base = int(getattr(TrainConfig, key))
    f = CONF_DIR / "experiment" / f"{preset}.yaml"
    if f.exists():
        return int(OmegaConf.load(f).get(key, base))
    return base


def preset_warmup(preset: str) -> int:
    return preset_value(preset, "warmup_episodes")


def short_warmup(warmup: int, episodes: int) -> int | None:
    """The warm-up of a run shortened to ``episodes`` when the preset's ``warmup`` leaves no episode past
    it (lowered to episodes - 1), else None (the preset's stands)."""
    return min(warmup, max(episodes - 1, 0)) if warmup >= episodes else None


def episodes_done(results: Path) -> int:
    """Evaluated episodes of the run whose results.json would be ``results`` (lines of its eval.csv)."""
    f = results.with_name(rf.EVAL)
    if not f.exists():
        return 0
    with open(f, "rb") as fh:
        return max(sum(1 for _ in fh) - 1, 0)


FORWARDED = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGINT", "SIGHUP") if hasattr(signal, n))
GROUP_WAIT_S = 60.0  # after a forwarded signal, how long to wait for the group's processes to end


def run_forwarding_signals(argv) -> tuple[int, int | None]:
    """Run ``argv`` in a process group of its own and pass SIGTERM, SIGINT (Ctrl-C) or SIGHUP, should
    this process get one, to that whole group once (every trainer in it, in local parallel workers
    too, checkpoints and stops; see aerorl.trainer.CheckpointOnSignal). Returns (exit status, the
    signal received or None)."""
    proc = subprocess.Popen(argv, cwd=ROOT, start_new_session=True)
    got = []

    def forward(signum, frame):
        got.append(signum)
        try:
            os.killpg(proc.pid, signum)
        except ProcessLookupError:
            pass

    found = {s: signal.signal(s, forward) for s in FORWARDED}
    try:
        rc = proc.wait()
        deadline = time.monotonic() + GROUP_WAIT_S
        while got and time.monotonic() < deadline:  # the workers may still be writing their checkpoints
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.2)
    finally:
        for s, h in found.items():
            signal.signal(s, h)
    return rc, (got[0] if got else None)


def execute(cmds, dry_run: bool = False, log=print) -> int:
    """Run the commands one after another (each a multirun its launcher parallelises); returns
    the number of failed commands. A signal (kill, Ctrl-C) stops every run at a checkpoint and
    exits with 128 + its number: rerun the same command to resume."""
    failed = 0
    for i, c in enumerate(cmds):
        log(f"[{i + 1}/{len(cmds)}] {c.jobs} job(s): {c.shell()}")
        if dry_run:
            continue
        t0 = time.time()
        rc, signum = run_forwarding_signals(c.argv)
        log(f"[{i + 1}/{len(cmds)}] exit {rc} after {time.time() - t0:.0f} s")
        if signum is not None:
            log(f"stopped by {signal.Signals(signum).name}, passed on to the runs started here (local runs checkpoint and "
                "stop; jobs already queued on a cluster go on); rerun the same command to resume")
            raise SystemExit(128 + signum)
        failed += rc != 0
    return failed


# ------------------------------------------------------------------ jobs in slots, with a deadline
def parse_duration(text: str) -> float:
    """Seconds of ``2.3h``, ``90m``, ``5400s`` or ``5400`` (ValueError otherwise)."""
    t = str(text).strip().lower()
    scale = {"h": 3600.0, "m": 60.0, "s": 1.0}.get(t[-1:], None)
    try:
        value = float(t[:-1] if scale else t)
    except ValueError:
        value = math.nan
    if not (value > 0 and value < 1e7):
        raise ValueError(f"{text!r}: a positive duration such as 2.3h, 90m or 5400s")
    return value * (scale or 1.0)


def duration_arg(text: str) -> float:
    """:func:`parse_duration` as an argparse type (``--stop-after``): a usage error otherwise."""
    import argparse

    try:
        return parse_duration(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def job_progress(cmd: Command) -> float:
    """The fraction of a job's training episodes already done (its members' eval.csv; a resumed
    job continues from its last checkpoint, at most checkpoint_every episodes earlier)."""
    n = len(cmd.seeds)
    done = [episodes_done(rf.member_dir(cmd.job, e, n) / rf.RESULTS) for e in range(n)]
    return min(min(done) / cmd.episodes, 1.0) if cmd.episodes else 0.0


def run_jobs(cmds: list[Command], slots: int, deadline: float | None, projected, dry_run: bool = False, on_done=None,
             log=print) -> int:
    """Run jobs (Commands with a ``job`` directory and its ``seeds``), ``slots`` at a time (each on a
    core of its own where the machine has as many), in order. With ``deadline`` (a time.time()
    instant) a job starts only if its projected time, ``projected(cmd)`` seconds, ends before then;
    at the deadline the running jobs are stopped (SIGTERM: each keeps its last checkpoint, taken
    where no plate is mid-episode) and what is left is said. ``on_done(cmd)`` after each job that
    finished. Returns the number of failed jobs."""
    todo, running, failed, stopped, skipped = list(cmds), {}, 0, [], []
    got = []
    pin = (os.cpu_count() or 1) >= slots and hasattr(os, "sched_setaffinity")

    def forward(signum, frame):
        got.append(signum)
        for _c, proc, _ in running.values():
            try:
                os.killpg(proc.pid, signum)
            except ProcessLookupError:
                pass

    found = {sg: signal.signal(sg, forward) for sg in FORWARDED} if not dry_run else {}
    clock = [time.time()] * slots  # dry run: when each slot would be free
    try:
        while (todo or running) and not got:
            for slot in sorted((i for i in range(slots) if i not in running), key=lambda i: clock[i]):
                if not todo:
                    break
                c = todo[0]
                need = projected(c)
                now = clock[slot] if dry_run else time.time()
                if deadline is not None and now + need > deadline:  # this one and (in order) every later one wait
                    log(f"not started: {c.agents[0]} seeds {c.seeds[0]}-{c.seeds[-1]} and the {len(todo) - 1} job(s) after "
                        f"it: projected {need / 3600:.2f} h, {max(deadline - now, 0) / 3600:.2f} h left")
                    skipped += todo
                    todo = []
                    break
                todo.pop(0)
                log(f"[slot {slot}] {c.agents[0]} seeds {c.seeds[0]}-{c.seeds[-1]} (projected {need / 3600:.2f} h): "
                    f"{c.shell()}")
                if dry_run:
                    clock[slot] += need
                    continue
                pre = (lambda s=slot: os.sched_setaffinity(0, {s})) if pin else None
                write_job_provenance(c, log)
                proc = subprocess.Popen(c.argv, cwd=ROOT, start_new_session=True, preexec_fn=pre)
                running[slot] = (c, proc, time.time())
            if dry_run:
                continue
            if deadline is not None and time.time() >= deadline and running:
                log("deadline reached: stopping the running jobs at their last checkpoint")
                for c, proc, _ in running.values():
                    os.killpg(proc.pid, signal.SIGTERM)
                    stopped.append(c)
                for _c, proc, _ in running.values():
                    proc.wait()
                running = {}
                break
            for slot, (c, proc, t0) in list(running.items()):
                rc = proc.poll()
                if rc is None:
                    continue
                del running[slot]
                log(f"[slot {slot}] {c.agents[0]} seeds {c.seeds[0]}-{c.seeds[-1]}: exit {rc} after {time.time() - t0:.0f} s")
                failed += rc != 0
                if rc == 0 and on_done is not None:
                    on_done(c)
            time.sleep(0.5 if running else 0)
        for _c, proc, _ in running.values():  # a signal: the jobs stop (at their last checkpoint)
            proc.wait()
    finally:
        for sg, h in found.items():
            signal.signal(sg, h)
    left = stopped + skipped + todo + [c for c, _, _ in running.values() if c not in stopped]
    if left:
        log(f"left for a later command: {len(left)} job(s) "
            f"({', '.join(f'{c.agents[0]} {c.seeds[0]}-{c.seeds[-1]}' for c in left)}); rerun the same command to go on")
    if got:
        raise SystemExit(128 + got[0])
    return failed


def write_job_provenance(c: Command, log=print) -> None:
    """RUN_DIR/provenance.json of a job about to start (or to resume: the earlier starts are kept, also
    those of other machines, carried with the checkpoint). A file there that is not a job's provenance
    is kept beside it as provenance.json.unreadable, said in the log, and the job starts a new record."""
    from experiments.archive import JOB_PROVENANCE, job_provenance

    c.job.mkdir(parents=True, exist_ok=True)
    f = c.job / JOB_PROVENANCE
    starts = []
    if f.exists():
        try:
            starts = rf.read_json_object(f, "a job's provenance").get("starts", [])
            if not isinstance(starts, list) or not all(isinstance(s, dict) for s in starts):
                raise FileFormatError(f, "not a job's provenance: its 'starts' is not a list of mappings")
        except FileFormatError as err:
            kept = f.with_name(f.name + ".unreadable")
            f.replace(kept)
            log(f"{err}; kept as {kept}, and the job's earlier starts are not in its new provenance")
            starts = []
    prov = job_provenance(c.seeds, c.job)
    f.write_text(json.dumps({**prov, "starts": [*starts, {k: prov[k] for k in ("commit", "cpu", "cpu_family", "started", "uncommitted")}]},
                            indent=1) + "\n")

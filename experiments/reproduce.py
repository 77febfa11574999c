"""Reproduce the study of Berger et al. (2024): train every row of a table, then aggregate.

    python -m experiments.reproduce table2                # 9 presets x DDPG/TD3/SAC x 20 seeds
    python -m experiments.reproduce all --launcher joblib --jobs 2
    python -m experiments.reproduce table4 --cfd --launcher submitit   # + the CFD row, on SLURM
    python -m experiments.reproduce table2 --seeds 2 --episodes 3 --presets baseline,rb_500 --root /tmp/s
    python -m experiments.reproduce table2 --analyse-only --root runs/baseline_e20
    python -m experiments.reproduce all --dry-run         # print the commands
    python -m experiments.reproduce all --status          # what is finished, how far the rest got
    python -m experiments.reproduce transfer [--stages ...] # low-order to CFD transfer (--help: its stages)

Every run goes to a deterministic directory: ROOT/PRESET/AGENT (an ensemble: members=SEEDS, one
process, member_XX/ inside) or ROOT/PRESET/AGENT/seed_S (--single, and the CFD rows: one process
per seed). Presets shared between tables (baseline in Tables 2-4; Table B1 is the ood test of
the Table 5 runs) are trained once. A rerun skips every (preset, agent, seed) whose
results.json exists and resumes the others from their checkpoints (aerorl.trainer). Commands
are Hydra multiruns of ``python -m aerorl.train``: presets and agents with the same pending
seeds go into one command, so a parallel launcher (joblib, SLURM) gets all of them at once.

The default ROOT is runs/study; with --seeds or --episodes it is runs/study_s{SEEDS}_e{EPISODES}
so that short runs never mix with full ones. ``--archive`` keeps the finished cells, small, in the
repository (docs/results/study/archive, experiments/archive.py) and restores them into ROOT, so
that a study survives the loss of its machine: ``python -m experiments.reproduce all --archive``.
It carries the small checkpoints of unfinished runs too (the CFD trials; ``--carry-limit``): run
``... --cfd --status --archive`` before the machine goes, commit the archive, and the next machine resumes them.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from aerorl import run_format as rf
from experiments.archive import CARRY_LIMIT_MB, DEFAULT_ARCHIVE
from experiments.paper import (AGENTS, ALL_TABLES, CFD_EPISODES, CFD_OVERRIDES, CFD_TABLES, CONF_DIR, ROOT,
                               table_presets)

LAUNCHERS = {
    "local": [],                                       # Hydra's basic launcher: jobs one after another
    "joblib": ["hydra/launcher=joblib_study"],         # conf/hydra/launcher/joblib_study.yaml
    "submitit": ["hydra/launcher=slurm"],              # conf/hydra/launcher/slurm.yaml (SLURM)
    "submitit_local": ["hydra/launcher=submitit_local"],  # submitit's local executor (tests, one machine)
}
DEFAULT_SEEDS = 20


@dataclass
class Command:
    """One Hydra multirun: presets x agents (x seeds for single runs)."""
    presets: list
    agents: list
    seeds: list | None  # None: an ensemble of `members` seeds in each job
    argv: list = field(default_factory=list)

    def shell(self) -> str:
        return " ".join(shlex.quote(a) for a in self.argv)

    @property
    def jobs(self) -> int:
        return len(self.presets) * len(self.agents) * (len(self.seeds) if self.seeds is not None else 1)


def default_root(seeds: int, episodes: int | None) -> Path:
    if seeds == DEFAULT_SEEDS and episodes is None:
        return ROOT / "runs" / "study"
    return ROOT / "runs" / f"study_s{seeds}_e{episodes if episodes is not None else 'paper'}"


def is_cfd(preset: str) -> bool:
    return preset in CFD_OVERRIDES


def run_dir(root, preset: str, agent: str, seed: int | None = None) -> Path:
    d = Path(root) / preset / agent
    return d if seed is None else d / f"seed_{seed}"


def expected_results(root, preset: str, agent: str, seeds: int, single: bool) -> dict:
    """{seed: path of its results.json} of one (preset, agent) in the study layout."""
    if single or is_cfd(preset):
        return {s: run_dir(root, preset, agent, s) / rf.RESULTS for s in range(seeds)}
    d = run_dir(root, preset, agent)
    if seeds == 1:
        return {0: d / rf.RESULTS}
    return {s: rf.member_dir(d, s, seeds) / rf.RESULTS for s in range(seeds)}


def pending(root, preset, agent, seeds, single) -> list[int]:
    return [s for s, p in expected_results(root, preset, agent, seeds, single).items() if not p.exists()]


def preset_value(preset: str, key: str) -> int:
    """A top-level setting of a preset (conf/experiment/PRESET.yaml), else of conf/config.yaml."""
    from omegaconf import OmegaConf

    base = int(OmegaConf.load(CONF_DIR / "config.yaml")[key])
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


def status(tables, root, seeds: int = DEFAULT_SEEDS, single: bool = False, episodes: int | None = None,
           cfd: bool = False, presets=None, agents=AGENTS) -> list[dict]:
    """Progress of every (preset, agent) of the tables under ``root``: finished trials, and the
    episodes reached by the unfinished ones (read from their eval.csv; a killed run resumes from
    its last checkpoint, up to checkpoint_every episodes earlier)."""
    rows = []
    for p in study_presets(tables, cfd, presets):
        sgl = single or is_cfd(p)
        total = episodes if episodes is not None else (CFD_EPISODES if is_cfd(p) else preset_value(p, "episodes"))
        for a in agents:
            res = expected_results(root, p, a, seeds, sgl)
            done = [f for f in res.values() if f.exists()]
            todo = [f for f in res.values() if not f.exists()]
            reached = [episodes_done(f) for f in todo]
            walls = [json.loads(f.read_text()).get("wall_time") for f in done]
            walls = [w for w in walls if w is not None]
            rows.append({"preset": p, "agent": a, "finished": len(done), "trials": len(res), "episodes": total,
                         "started": sum(1 for r in reached if r > 0),
                         "reached": min([r for r in reached if r > 0], default=0) if todo else total,
                         "wall_time": max(walls) if walls else None})
    return rows


def format_status(rows, root) -> str:
    lines = [f"study under {root}:", f"{'preset':12s} {'agent':5s} {'finished':>9s}  progress of the others"]
    for r in rows:
        if r["finished"] == r["trials"]:
            wall = f" ({r['wall_time'] / 60:.0f} min)" if r["wall_time"] else ""
            prog = "done" + wall
        elif r["started"]:
            prog = f"{r['started']} started, slowest at episode {r['reached']}/{r['episodes']}"
        else:
            prog = "not started"
        lines.append(f"{r['preset']:12s} {r['agent']:5s} {r['finished']:>4d}/{r['trials']:<4d}  {prog}")
    fin = sum(r["finished"] for r in rows)
    tot = sum(r["trials"] for r in rows)
    lines.append(f"{fin}/{tot} trials finished; {sum(r['finished'] == r['trials'] for r in rows)}/{len(rows)} (preset, agent) rows complete")
    return "\n".join(lines)


def study_presets(tables, cfd: bool = False, only=None) -> list[str]:
    presets = []
    for t in tables:
        for p in table_presets(t, cfd):
            if p not in presets and (not only or p in only):
                presets.append(p)
    if only:
        unknown = [p for p in only if p not in presets]
        if unknown:
            raise SystemExit(f"--presets {','.join(unknown)}: not rows of {', '.join(tables)}"
                             + ("" if cfd else " (CFD rows need --cfd)"))
    return presets


def cells(tables, root, seeds: int = DEFAULT_SEEDS, single: bool = False, cfd: bool = False, presets=None,
          agents=AGENTS) -> dict:
    """{(preset, agent): (its directory, [the results.json of each of its trials])} (experiments.archive)."""
    return {(p, a): (run_dir(root, p, a), list(expected_results(root, p, a, seeds, single or is_cfd(p)).values()))
            for p in study_presets(tables, cfd, presets) for a in agents}


def plan(tables, root, seeds: int = DEFAULT_SEEDS, single: bool = False, episodes: int | None = None,
         cfd: bool = False, launcher: str = "local", jobs: int | None = None, presets=None, agents=AGENTS,
         extra=(), python: str = sys.executable) -> list[Command]:
    """The commands that train every unfinished (preset, agent, seed) of the tables."""
    root = Path(root).resolve()
    groups: dict = {}
    for p in study_presets(tables, cfd, presets):
        sgl = single or is_cfd(p)
        warm = None
        if episodes is not None:
            warm = short_warmup(preset_warmup(p), episodes)
        for a in agents:
            todo = pending(root, p, a, seeds, sgl)
            if not todo:
                continue
            seed_key = tuple(todo) if sgl else None
            key = (is_cfd(p), p if is_cfd(p) else None, sgl, seed_key, warm)
            groups.setdefault(key, {}).setdefault(p, []).append(a)
    cmds = []
    for (cfd_row, _, sgl, seed_key, warm), by_preset in groups.items():
        # presets with the same pending agents share a command
        by_agents: dict = {}
        for p, ags in by_preset.items():
            by_agents.setdefault(tuple(ags), []).append(p)
        for ags, ps in by_agents.items():
            argv = [python, "-m", "aerorl.train", "-m"]
            if cfd_row:
                (p,) = ps
                argv += CFD_OVERRIDES[p] + [f"episodes={episodes if episodes is not None else CFD_EPISODES}"]
                if warm is not None:
                    argv += [f"warmup_episodes={warm}"]
                subdir = f"{p}/${{agent.name}}/seed_${{seed}}"
            else:
                argv += [f"+experiment={','.join(ps)}"]
                if episodes is not None:
                    argv += [f"episodes={episodes}"]
                if warm is not None:
                    argv += [f"warmup_episodes={warm}"]
                subdir = "${hydra:runtime.choices.experiment}/${agent.name}" + ("/seed_${seed}" if sgl else "")
            argv += [f"agent={','.join(ags)}"]
            if sgl:
                argv += ["members=1", f"seed={','.join(map(str, seed_key))}"]
            else:
                argv += [f"members={seeds}", "seed=0"]
            argv += ["progress=false", f"hydra.sweep.dir={root}", f"hydra.sweep.subdir={subdir}"]
            argv += LAUNCHERS[launcher]
            if jobs is not None and launcher == "joblib":
                argv += [f"hydra.launcher.n_jobs={jobs}"]
            argv += list(extra)
            cmds.append(Command(ps, list(ags), list(seed_key) if sgl else None, argv))
    return cmds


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


def _archive(archive, study_cells, carry_limit: float) -> None:
    from experiments.archive import archive_finished, carry

    for f in archive_finished(archive, study_cells):
        print(f"archived {f}")
    if carry_limit > 0:
        for f in carry(archive, study_cells, carry_limit):
            print(f"carried (a run of an unfinished cell: its checkpoint, or its results once finished): {f}")


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["transfer"]:  # the transfer study has its own stages (experiments/transfer.py)
        from experiments.transfer import reproduce

        return reproduce(argv[1:])
    ap = argparse.ArgumentParser(prog="python -m experiments.reproduce", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("table", choices=list(ALL_TABLES) + ["all", "transfer"],
                    help="a table, all of them, or transfer (the transfer study: 'transfer --help')")
    ap.add_argument("--seeds", type=int, default=DEFAULT_SEEDS, help="trials per preset and agent (default 20)")
    ap.add_argument("--episodes", type=int, default=None, help="override the episodes of every run (tiny runs)")
    ap.add_argument("--root", type=Path, default=None, help="study directory (default runs/study[_sN_eE])")
    ap.add_argument("--single", action="store_true", help="one process per seed (Hydra multirun over seeds)")
    ap.add_argument("--cfd", action="store_true", help="also the Navier-Stokes rows (Table 4 CFD, Table 5 Bvar^CFD)")
    ap.add_argument("--launcher", choices=list(LAUNCHERS), default="local")
    ap.add_argument("--jobs", type=int, default=None, help="parallel jobs of the joblib launcher")
    ap.add_argument("--presets", default=None, help="comma-separated subset of the table's presets")
    ap.add_argument("--agents", default=",".join(AGENTS), help="comma-separated subset of ddpg,td3,sac")
    ap.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    ap.add_argument("--status", action="store_true", help="print what is finished and how far the rest got, run nothing")
    ap.add_argument("--analyse-only", action="store_true", help="aggregate the runs under --root, train nothing")
    ap.add_argument("--no-analyse", action="store_true", help="train, do not aggregate")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--pdf", action="store_true", help="also write every figure as PDF beside its PNG")
    ap.add_argument("--keep-rows", action="store_true",
                    help="cells without runs under ROOT keep their row of the table already in --out (marked †)")
    ap.add_argument("--out", type=Path, default=None, help="tables and figures (default ROOT/results)")
    ap.add_argument("--archive", type=Path, nargs="?", const=DEFAULT_ARCHIVE, default=None, metavar="DIR",
                    help="restore the finished cells archived in DIR (default docs/results/study/archive) before "
                         "anything else, and archive every finished cell there after (experiments/archive.py)")
    ap.add_argument("--carry-limit", type=float, default=None, metavar="MB",
                    help="with --archive: also carry the checkpoints of unfinished runs up to MB each into "
                         "DIR/unfinished and restore them into a lost root (default 16: the CFD trials; 0: none)")
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                    help="extra Hydra override for every command (repeatable), e.g. hydra.launcher.partition=cpu")
    args = ap.parse_args(argv)
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    if args.carry_limit is not None and (args.carry_limit < 0 or args.archive is None):
        ap.error(f"--carry-limit {args.carry_limit:g}: needs --archive and a size >= 0 MB")
    tables = list(ALL_TABLES) if args.table == "all" else [args.table]
    if args.pdf:
        from experiments import figures

        figures.PDF = True
    root = (args.root or default_root(args.seeds, args.episodes)).resolve()
    presets = args.presets.split(",") if args.presets else None
    agents = [a for a in args.agents.split(",") if a]
    bad = [a for a in agents if a not in AGENTS]
    if bad:
        ap.error(f"--agents: unknown {bad}")
    study_cells = cells(tables, root, args.seeds, args.single, args.cfd, presets, agents)
    carry_limit = CARRY_LIMIT_MB if args.carry_limit is None else args.carry_limit
    if args.archive is not None:
        from experiments.archive import restore, restore_unfinished

        back = restore(args.archive, study_cells)
        if back:
            print(f"restored {len(back)} finished cell(s) from {args.archive}: " + ", ".join(f"{p}/{a}" for p, a in back))
        if carry_limit > 0:
            for d in restore_unfinished(args.archive, study_cells):
                print(f"restored the checkpoint of an unfinished run: {d} (it resumes from there)")
        _archive(args.archive, study_cells, carry_limit)  # cells finished by an earlier, killed command
    if args.status:
        print(format_status(status(tables, root, args.seeds, args.single, args.episodes, args.cfd, presets, agents), root))
        return 0
    failed = 0
    if not args.analyse_only:
        cmds = plan(tables, root, args.seeds, args.single, args.episodes, args.cfd, args.launcher, args.jobs,
                    presets, agents, args.override)
        if not cmds:
            print(f"nothing to run: every run of {args.table} under {root} is finished")
        failed = execute(cmds, args.dry_run)
    if args.archive is not None and not args.dry_run:
        _archive(args.archive, study_cells, carry_limit)
    if args.dry_run or args.no_analyse:
        return 1 if failed else 0
    from experiments.report import analyse

    out = args.out or root / "results"
    rows_by_table = {}
    for t in tables:
        ps = None
        if presets:
            ps = [p for p in table_presets(t, args.cfd) if p in presets]
            if not ps:
                continue
        elif args.cfd or t in CFD_TABLES:
            ps = table_presets(t, True)  # CFD rows appear (as 'not run') even without --cfd
        res = analyse(t, [root], out, ps, figures=not args.no_figures, keep=args.keep_rows)
        rows_by_table[t] = res["rows"]
        ran = [r for r in res["rows"] if r["n"]]
        print(f"{t}: {len(ran)}/{len(res['rows'])} rows with runs ({res['trials']} trials under {root}); "
              f"flagged {sum(bool(r['flag']) for r in ran)}; {out / (t + '.md')}")
    if args.table == "all" and not presets:
        from experiments.report import analyse_summary

        analyse_summary([root], out, table_rows_by_name=rows_by_table)  # with the rows kept (--keep-rows)
        print(f"summary of Tables 2-4: {out / 'summary.md'}")
    if args.archive is not None:
        from experiments.report import provenance_table
        from experiments.runs import collect

        print(f"provenance of the archived cells: {provenance_table(args.archive, study_cells, collect(root), out)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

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
import sys
import time
from pathlib import Path

from aerorl import run_format as rf
from experiments.archive import CARRY_LIMIT_MB, DEFAULT_ARCHIVE
from experiments.jobs import (FORWARDED, GROUP_WAIT_S, Command, cfd_jobs, duration_arg, episodes_done, execute,  # noqa: F401
                             expected_results, is_cfd, job_dir, job_progress, parse_duration, preset_value,
                             preset_warmup, run_dir, run_forwarding_signals, run_jobs, short_warmup)
from experiments.paper import (AGENTS, ALL_TABLES, CFD_EPISODES, CFD_JOB_MEMBERS, CFD_OVERRIDES, CFD_TABLES,
                               CFD_TRIAL_CORE_H, ROOT, table_presets)

LAUNCHERS = {
    "local": [],                                       # Hydra's basic launcher: jobs one after another
    "joblib": ["hydra/launcher=joblib_study"],         # conf/hydra/launcher/joblib_study.yaml
    "submitit": ["hydra/launcher=slurm"],              # conf/hydra/launcher/slurm.yaml (SLURM)
    "submitit_local": ["hydra/launcher=submitit_local"],  # submitit's local executor (tests, one machine)
}
DEFAULT_SEEDS = 20


def default_root(seeds: int, episodes: int | None) -> Path:
    if seeds == DEFAULT_SEEDS and episodes is None:
        return ROOT / "runs" / "study"
    return ROOT / "runs" / f"study_s{seeds}_e{episodes if episodes is not None else 'paper'}"


def pending(root, preset, agent, seeds, single) -> list[int]:
    return [s for s, p in expected_results(root, preset, agent, seeds, single).items() if not p.exists()]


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
        if is_cfd(p):
            continue  # its jobs, below
        sgl = single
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
    return cmds + cfd_plan(tables, root, seeds, episodes, cfd, presets, agents, extra, python)


def cfd_plan(tables, root, seeds: int = DEFAULT_SEEDS, episodes: int | None = None, cfd: bool = False, presets=None,
             agents=AGENTS, extra=(), python: str = sys.executable) -> list[Command]:
    """One command per unfinished job of each CFD row (see CFD_JOB_MEMBERS), in (seed, agent) order:
    the first seeds of every agent before the next ones."""
    root = Path(root).resolve()
    cmds = []
    for p in study_presets(tables, cfd, presets):
        if not is_cfd(p):
            continue
        n_ep = episodes if episodes is not None else CFD_EPISODES
        warm = short_warmup(preset_warmup(p), episodes) if episodes is not None else None
        for a, b in cfd_jobs(p, seeds):
            for agent in [x for x in AGENTS if x in agents]:
                d = job_dir(root, p, agent, a, b)
                if all(rf.member_dir(d, s - a, b - a + 1).joinpath(rf.RESULTS).exists() for s in range(a, b + 1)):
                    continue
                argv = [python, "-m", "aerorl.train", *CFD_OVERRIDES[p], f"episodes={n_ep}"]
                argv += [f"warmup_episodes={warm}"] if warm is not None else []
                argv += [f"agent={agent}", f"members={b - a + 1}", f"seed={a}", "progress=false", f"hydra.run.dir={d}",
                         *extra]
                cmds.append(Command([p], [agent], list(range(a, b + 1)), argv, job=d, episodes=n_ep))
    return cmds


def trial_core_hours(root, preset: str) -> tuple[float, str]:
    """(core-hours of one trial of a CFD row, where the figure comes from): the median over the
    finished jobs under ``root`` of their wall time over their members (one job: one core), else the
    planning figure CFD_TRIAL_CORE_H (benchmarks/results/cfd_job_size.md)."""
    per = []
    for d in sorted(Path(root, preset).glob("*/seeds_*")):
        res = sorted(d.glob(f"{rf.MEMBER_PREFIX}*/{rf.RESULTS}")) or sorted(d.glob(rf.RESULTS))
        walls = [json.loads(f.read_text()).get("wall_time") for f in res]
        if res and all(isinstance(w, (int, float)) for w in walls) and len(res) == _members_of(d):
            per.append(max(walls) / len(res) / 3600)
    if per:
        per.sort()
        return per[len(per) // 2], f"median of {len(per)} finished job(s) here"
    return CFD_TRIAL_CORE_H[preset], "planning figure of experiments/paper.py"


def _members_of(job: Path) -> int:
    a, b = job.name.removeprefix("seeds_").split("-")
    return int(b) - int(a) + 1


def execute_jobs(cmds: list[Command], slots: int = 1, deadline: float | None = None, root=None, dry_run: bool = False,
                 on_done=None, log=print) -> int:
    """The jobs of the CFD rows through :func:`experiments.jobs.run_jobs`, each projected at its
    trials' core-hours (:func:`trial_core_hours` under ``root``) times the part of it left."""
    def projected(c: Command) -> float:
        core_h, _ = trial_core_hours(root, c.presets[0]) if root is not None else (CFD_TRIAL_CORE_H[c.presets[0]], "")
        return 3600 * core_h * len(c.seeds) * (1.0 - job_progress(c))

    return run_jobs(cmds, slots, deadline, projected, dry_run, on_done, log)


def cfd_status(tables, root, seeds: int = DEFAULT_SEEDS, episodes: int | None = None, presets=None,
               agents=AGENTS) -> str:
    """Each CFD row's finished trials per agent and the projected core-hours to go (trial_core_hours
    times each unfinished job's trials and the part of it left)."""
    lines = []
    for p in study_presets(tables, True, presets):
        if not is_cfd(p):
            continue
        core_h, source = trial_core_hours(root, p)
        res = {a: expected_results(root, p, a, seeds, False) for a in agents}
        done = {a: sum(f.exists() for f in r.values()) for a, r in res.items()}
        todo = cfd_plan(tables, root, seeds, episodes, True, [p], agents)
        left = sum(core_h * len(c.seeds) * (1.0 - job_progress(c)) for c in todo)
        lines.append(f"{p} (jobs of {CFD_JOB_MEMBERS[p]} seeds): " + ", ".join(f"{a} {done[a]}/{seeds}" for a in agents)
                     + f" finished; {len(todo)} job(s) to go, projected {left:.1f} core-hours "
                       f"({core_h:.2f} per trial: {source})")
    return "\n".join(lines)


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
        from experiments.transfer_page import study_page

        return reproduce(argv[1:], pages=(study_page,))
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
    ap.add_argument("--stop-after", type=duration_arg, default=None, metavar="DURATION",
                    help="CFD rows: start only the jobs projected to end within DURATION (2.3h, 90m, 5400s), stop "
                         "the running ones at their last checkpoint then, and say what is left")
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
        if args.cfd:
            print(cfd_status(tables, root, args.seeds, args.episodes, presets, agents))
        return 0
    failed = 0
    try:
        if not args.analyse_only:
            cmds = plan(tables, root, args.seeds, args.single, args.episodes, args.cfd, args.launcher, args.jobs,
                        presets, agents, args.override)
            if not cmds:
                print(f"nothing to run: every run of {args.table} under {root} is finished")
            jobs = [c for c in cmds if c.job is not None]
            failed = execute([c for c in cmds if c.job is None], args.dry_run)
            if jobs:
                deadline = None if args.stop_after is None else time.time() + args.stop_after
                done = (lambda c: _archive(args.archive, study_cells, carry_limit)) if args.archive is not None else None
                failed += execute_jobs(jobs, args.jobs or 1, deadline, root, args.dry_run, on_done=done)
    finally:  # also when a signal stops the jobs (SystemExit): what they kept is archived and carried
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

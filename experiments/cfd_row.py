"""Table 4's CFD row (issue 38): its report, the re-test of its policies on the reference grid, its figures.

    python -m experiments.cfd_row report [--archive DIR | --root DIR] [--baseline DIR] [--out DIR] [--no-figures]
    python -m experiments.cfd_row retest-plan [--archive DIR] [--out DIR]
    python -m experiments.cfd_row vorticity [--archive DIR | --root DIR] [--seed S] [--grid c50] [--out DIR]

The row's trials are read from the study's archive (default docs/results/study/archive): the cell
``cfd/AGENT.tar.xz`` once an agent's 20 trials have finished, before that the finished jobs carried
in ``unfinished/cfd/AGENT/seeds_A-B.tar.xz`` (experiments.transfer.archived_cell_files); or, with
``--root``, from a study root's finished runs (ROOT/cfd/AGENT/seeds_A-B/member_XX/results.json, read
only). A trial counts for the row if it is Task 1 on the CFD, 500 episodes, on the training grid
``c50`` (its results.json) and its job's provenance.json names the row's solver generation
(ROW_SOLVER); every other trial found is listed with the reason it is left out (the
first-generation trials, archived apart in archive_solver1/, have no job provenance). An agent
with fewer than 20 trials is reported as such ("4/20 trials"), never padded.

``report`` writes OUT/cfd_row.md and OUT/cfd_row.json (default OUT: docs/results/cfd_row), per
agent: trials finished, won on the training grid beside the paper's CFD row with Fisher's exact
test (experiments.tables.compare_with_paper), test returns (median [IQR]), won after 10, 25, 50,
100 and 500 CFD episodes (the deterministic evaluation after exactly that many training episodes,
as docs/results/transfer/fine_tune.md counts it: experiments.transfer.budget_record) and the first
win within as many, won when re-tested on the reference grid c50_in200 (where that re-test has
been run); the sample-efficiency test named in docs/study.md (steps to the first win, CFD against
the low-order Baseline row, two-sided Mann-Whitney U at 5%, trials without a win within 500
episodes reported apart and left out); the cost (core-hours per trial and per row from the jobs'
wall times, beside the paper's "1,200 times" a low-order trial and our low-order trial's); which
grid, solver generation, commit and CPU each job used; and the figures: Figure 14 (test
trajectories, actions and action PDFs of the row over the Baseline's, per agent), the per-episode
fraction of winning evaluations, Figure A1 where ``vorticity`` has drawn it. Into the default OUT, it
also rewrites the row's paragraph in docs/results.md (its generated section: ``summary`` of
cfd_row.json; experiments.results_doc).

``retest-plan`` lays out the re-test on c50_in200 as jobs, one per agent (every archived final
policy of the agent flies one deterministic episode, all of them batched on one solver: the
transfer study's ``retest``, experiments/transfer.py), with each job's state (to run, done, stale:
trials archived since), its projected time and its command; results go to OUT/retest/.

``vorticity`` flies one SAC trial's final policy once on our solver in this process (grid c50, its
shipped initial flow: about 10 s of a core) and draws its vorticity at the four instants of the
paper's Figure A1 (experiments.cfd_fields).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from aerorl import run_format as rf  # noqa: E402
from aerorl.cfd.grids import ACCURACY, REFERENCE, TRAINING  # noqa: E402
from aerorl.errors import ConfigError, FileFormatError  # noqa: E402
from experiments import stats  # noqa: E402
from experiments.archive import DEFAULT_ARCHIVE, JOB_PROVENANCE  # noqa: E402
from experiments.paper import AGENTS, CFD_EPISODES, load_paper  # noqa: E402
from experiments.results_doc import RESULTS_MD, paragraph, series, splice  # noqa: E402

ROW, TABLE, METRIC, BASELINE = "cfd", "table4", "won", "baseline"
SEEDS = 20  # trials per agent (experiments.reproduce.DEFAULT_SEEDS)
ROW_SOLVER = 2  # the solver generation the row trains on (aerorl.cfd.solver.SOLVER_VERSION of the campaign)
BUDGETS = (10, 25, 50, 100, 500)  # CFD training episodes
HORIZON = CFD_EPISODES  # the sample-efficiency test cuts both rows here
OUT = ROOT / "docs" / "results" / "cfd_row"
RETEST_GRID = REFERENCE
# the reference grid's initial flow, computed once per machine (docs/cfd.md: 184 s), and its cost per
# plate control step with 20 plates batched (aerorl.cfd.grids.ACCURACY): the re-test's projection
REFERENCE_INITIAL_FLOW_S = 184.0
PAPER_COST = {"ratio": 1200, "where": "Section 4.4, Variations in the dynamics model",
              "quote": "A trial with the low-order model lasts less than an hour on a single computing core. With the CFD "
                       "environment, the total computational cost required to perform a trial (RL training and sample "
                       "collection) is 1,200 times larger."}
SAMPLE_CLAIM = ("Finally, in the case of CFD, whatever the algorithm, reliability stays high and sample efficiency is "
                "slightly higher, compared to the *Baseline*.")


# ============================================================================ the trials
def archive_folder(path, what: str) -> Path:
    """``path``, an existing folder; FileNotFoundError / NotADirectoryError naming it otherwise."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such folder ({what})")
    if not path.is_dir():
        raise NotADirectoryError(f"{path}: a file, not a folder ({what})")
    return path


def row_source(archive, root) -> tuple[Path | None, Path | None]:
    """(archive, root): exactly one of them, an existing folder (errors naming it otherwise)."""
    if (archive is None) == (root is None):
        raise ConfigError("the row's trials come from an archive folder or a study root: give one of them")
    if archive is not None:
        return archive_folder(archive, f"the study's archive, holding {ROW}/AGENT.tar.xz or unfinished/{ROW}/AGENT/"), None
    return None, archive_folder(root, f"a study root, holding {ROW}/AGENT/seeds_A-B/")


@dataclass
class Cells:
    """The trials of one row found per agent: those that count, those left out with the reason,
    the provenance of each job (None: the job has none), the files they were read from, and the
    files that could not be read."""
    trials: dict = field(default_factory=dict)
    left_out: dict = field(default_factory=dict)
    jobs: dict = field(default_factory=dict)
    sources: dict = field(default_factory=dict)
    unreadable: list = field(default_factory=list)


def job_of(trial_dir: Path) -> Path:
    """The job directory (seeds_A-B) of a trial directory: its parent, or itself for a one-seed job."""
    from experiments.transfer import job_seeds

    trial_dir = Path(trial_dir)
    return trial_dir if job_seeds(trial_dir.name) else trial_dir.parent


def job_provenance(job: Path) -> dict | None:
    f = Path(job) / JOB_PROVENANCE
    return rf.read_json_object(f, "a CFD job's provenance") if f.is_file() else None


def left_out_reason(t, prov: dict | None, agent: str) -> str | None:
    """Why trial ``t`` (an experiments.runs.Trial) is not a trial of the row; None if it is one."""
    settings = t.res.get("settings", {})
    if t.agent != agent:
        return f"a {t.agent} trial among {agent}'s"
    if t.res.get("env") != "cfd" or settings.get("target", "fixed") != "fixed":
        return f"env {t.res.get('env')!r}, target {settings.get('target')!r}: not Task 1 on the CFD"
    if t.episodes != CFD_EPISODES:
        return f"{t.episodes} training episodes, not {CFD_EPISODES}"
    if settings.get("cfd_grid") != TRAINING:
        return f"grid {settings.get('cfd_grid') or 'not recorded'}, not the training grid {TRAINING}"
    if prov is None:
        return "no job provenance: solver generation unknown (a first-generation trial, or one trained outside the study's jobs)"
    if prov.get("solver_version") != ROW_SOLVER:
        return f"solver version {prov.get('solver_version')!r}, not the row's {ROW_SOLVER}"
    return None


def _collect(d: Path, unreadable: list) -> list:
    from experiments.runs import collect

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trials = collect(d)
    unreadable += [str(w.message) for w in caught]
    return trials


@contextlib.contextmanager
def opened(preset: str, archive=None, root=None, agents=AGENTS, check=True):
    """The trials of ``preset`` per agent (a :class:`Cells`), from the archive folder ``archive``
    (unpacked in a temporary folder for the ``with`` block) or the study root ``root`` (read where
    they are). ``check``: keep only the row's trials (left_out_reason), list the others."""
    from experiments.transfer import archived_cell_files, unpacked

    cells = Cells()
    with contextlib.ExitStack() as stack:
        for a in agents:
            if root is not None:
                d = Path(root) / preset / a
                d, files = (d, [d]) if d.is_dir() else (None, [])
            elif archived_cell_files(archive, preset, a):
                d, files = stack.enter_context(unpacked(f"{preset}/{a}", archive))
            else:
                d, files = None, []
            cells.sources[a] = [Path(f) for f in files]
            cells.trials[a], cells.left_out[a], cells.jobs[a] = [], [], {}
            for t in _collect(d, cells.unreadable) if d is not None else []:
                job = job_of(t.dir)
                if job.name not in cells.jobs[a]:
                    cells.jobs[a][job.name] = job_provenance(job)
                why = left_out_reason(t, cells.jobs[a][job.name], a) if check else None
                if why is None:
                    cells.trials[a].append(t)
                else:
                    cells.left_out[a].append((t, why))
            cells.trials[a].sort(key=lambda t: t.seed)
        yield cells


# ============================================================================ the statistics
def _quartiles(v) -> dict | None:
    v = np.asarray([x for x in v if x is not None and math.isfinite(x)], dtype=float)
    if not len(v):
        return None
    q1, med, q3 = np.percentile(v, [25, 50, 75])
    return {"median": float(med), "q1": float(q1), "q3": float(q3), "n": int(len(v))}


def retest_of(agent: str, trials, out: Path) -> dict | None:
    """The re-test on the reference grid of an agent's trials (OUT/retest/cfd.AGENT.c50_in200.json,
    written by ``python -m experiments.transfer retest``), matched to the row's trials by member
    seed and by the verdict and return of their own final test; None if it has not been run."""
    from experiments.report import _rel
    from experiments.transfer import RETEST_DIR, result_path

    f = result_path(f"{ROW}/{agent}", RETEST_GRID, out, RETEST_DIR)
    if not f.is_file():
        return None
    data = rf.read_json_object(f, "a re-test record")
    by_seed = {r.get("member_seed"): r for r in data.get("trials", [])}
    per = {}
    for t in trials:
        r = by_seed.get(t.seed)
        if (r is not None and bool(r.get("low_order_won")) == t.won
                and math.isclose(float(r.get("low_order_return", math.nan)), t.test_return, rel_tol=0, abs_tol=1e-9)):
            per[t.seed] = bool(r["cfd_won"])
    won = sum(per.values())
    lo, hi = stats.wilson(won, len(per))
    return {"file": _rel(f), "grid": data.get("solver"), "tested": len(per), "won": won, "ci": [lo, hi] if per else None,
            "untested": len(trials) - len(per), "per_seed": per,
            "lost_there": sum(1 for t in trials if t.seed in per and t.won and not per[t.seed]),
            "won_there": sum(1 for t in trials if t.seed in per and not t.won and per[t.seed]),
            "commit": data.get("commit"), "cpu": data.get("cpu"), "date": data.get("date"), "wall_s": data.get("wall_s")}


def agent_record(agent: str, trials, paper: dict, out: Path = OUT) -> dict:
    """One agent's line of the row: trials finished, won with its Wilson interval beside the paper's
    (compare_with_paper: Fisher's and Boschloo's p, the flag), test returns, won after each budget,
    first win within each budget, the re-test; and per trial what the tables below show."""
    from experiments.runs import EVAL_WON
    from experiments.tables import compare_with_paper
    from experiments.transfer import budget_record

    n = len(trials)
    k = int(sum(t.won for t in trials))
    pk, pn = paper.get((TABLE, ROW, agent, METRIC), (None, None))
    rec = {"agent": agent, "finished": n, "of": SEEDS, "complete": n >= SEEDS, "n": n, "won": k if n else None,
           "paper_won": pk, "paper_of": pn, "ci": list(stats.wilson(k, n)) if n else None}
    compare_with_paper(rec)
    rec["test_return"] = _quartiles([t.test_return for t in trials])
    rec["retest"] = retest_of(agent, trials, out)
    if not n:
        return {**rec, "episodes": None, "won_after": {}, "first_win_by": {}, "won_fraction": [], "trials": []}
    b = budget_record([t.dir for t in trials], BUDGETS)
    eps, steps = b["episodes_to_first_win"], b["steps_to_first_win"]
    last = [bool(t.history[b["episodes"] - 1, EVAL_WON] >= 1.0) for t in trials]
    rec.update(episodes=b["episodes"], won_after=b["won_after"], won_fraction=b["won_fraction"],
               first_win_by={str(x): sum(e is not None and e <= x for e in eps) for x in BUDGETS if x <= b["episodes"]},
               final_eval_differs=sum(w != t.won for w, t in zip(last, trials)))
    rec["trials"] = [{"seed": t.seed, "job": job_of(t.dir).name, "won": t.won, "test_return": t.test_return,
                      "first_win_episode": e, "first_win_steps": s, "steps": t.steps, "wall_time_s": t.wall_time,
                      "grid": t.res.get("settings", {}).get("cfd_grid"),
                      "retest_won": (rec["retest"] or {}).get("per_seed", {}).get(t.seed)}
                     for t, e, s in zip(trials, eps, steps)]
    return rec


def first_wins(trials, horizon: int = HORIZON) -> dict:
    """Steps (training control steps) to the first winning evaluation of each trial whose first win
    came within ``horizon`` training episodes, and how many trials had none by then."""
    from experiments.transfer import budget_record

    if not trials:
        return {"n": 0, "within": [], "none_within": 0, "later": 0}
    b = budget_record([t.dir for t in trials], ())
    eps, steps = b["episodes_to_first_win"], b["steps_to_first_win"]
    within = [s for s, e in zip(steps, eps) if e is not None and e <= horizon]
    return {"n": len(trials), "within": within, "none_within": len(trials) - len(within),
            "later": sum(1 for e in eps if e is not None and e > horizon), "quartiles": _quartiles(within)}


def sample_efficiency(row: dict, baseline: dict, horizon: int = HORIZON) -> dict:
    """docs/study.md's test, per agent: steps to the first win of the row's trials (``row``:
    {agent: trials}) against the Baseline's, both cut at ``horizon`` episodes; a two-sided
    Mann-Whitney U test (stats.mann_whitney) over the trials that won within it, the others
    counted apart; significant at stats.ALPHA; P(CFD sooner) = P(X < Y) + ties / 2."""
    out = {}
    for a in AGENTS:
        cf, lo = first_wins(row.get(a, []), horizon), first_wins(baseline.get(a, []), horizon)
        mw = stats.mann_whitney(cf["within"], lo["within"])
        out[a] = {"cfd": cf, "baseline": lo, "test": mw,
                  "significant": bool(mw["p"] < stats.ALPHA) if math.isfinite(mw["p"]) else None}
    return {"horizon": horizon, "alpha": stats.ALPHA, "claim": SAMPLE_CLAIM, "agents": out}


def job_costs(cells: Cells) -> list[dict]:
    """Per job of the row's trials: its members, the wall time of its process (the longest of its
    members' results.json; a job runs on one core, its two solver servers in its own process group),
    core-hours per trial (wall / members), and what its provenance records."""
    from experiments.transfer import job_seeds

    out = []
    for a in AGENTS:
        jobs: dict = {}
        for t in cells.trials.get(a, []):
            jobs.setdefault(job_of(t.dir).name, []).append(t)
        for name, ts in sorted(jobs.items(), key=lambda kv: job_seeds(kv[0]) or (0, 0)):
            seeds = job_seeds(name)
            members = seeds[1] - seeds[0] + 1 if seeds else len(ts)
            walls = [t.wall_time for t in ts if math.isfinite(t.wall_time)]
            wall = max(walls) if walls else float("nan")
            prov = cells.jobs[a].get(name) or {}
            out.append({"agent": a, "job": name, "members": members, "trials": len(ts), "wall_s": wall,
                        "core_h_per_trial": wall / members / 3600, "grid": sorted({t.res["settings"].get("cfd_grid") for t in ts}),
                        "solver_version": prov.get("solver_version"), "commit": prov.get("commit"), "cpu": prov.get("cpu"),
                        "torch": prov.get("torch"), "uncommitted": prov.get("uncommitted"),
                        "starts": len(prov.get("starts", [])) or None})
    return out


def cost(cells: Cells, baseline: dict) -> dict:
    """Core-hours per trial (the median over the row's jobs) and per row (spent: the jobs' wall times;
    projected: 3 x SEEDS trials at the median), beside our low-order trial's (a Baseline cell: one
    ensemble process of its 20 members, wall time / members) and the paper's ratio."""
    jobs = job_costs(cells)
    per = [j["core_h_per_trial"] for j in jobs if math.isfinite(j["core_h_per_trial"])]
    counted = sum(len(v) for v in cells.trials.values())
    med = float(np.median(per)) if per else float("nan")
    lo_cells = []
    for a, ts in baseline.items():
        walls = [t.wall_time for t in ts if math.isfinite(t.wall_time)]
        members = max((int(t.res.get("members", 1)) for t in ts), default=0)
        if walls and members:
            lo_cells.append({"agent": a, "wall_s": max(walls), "members": members,
                             "core_h_per_trial": max(walls) / members / 3600})
    lo = float(np.median([c["core_h_per_trial"] for c in lo_cells])) if lo_cells else float("nan")
    return {"jobs": jobs, "trials": counted, "core_h_per_trial": _quartiles(per),
            "core_h_spent": float(sum(j["wall_s"] for j in jobs if math.isfinite(j["wall_s"])) / 3600),
            "core_h_row_projected": med * 3 * SEEDS, "core_h_to_go": med * max(3 * SEEDS - counted, 0),
            "low_order": lo_cells, "low_order_core_h_per_trial": lo, "ratio": med / lo if lo > 0 else float("nan"),
            "paper": PAPER_COST}


def retest_plan(cells: Cells, archive: Path | None, out: Path = OUT) -> list[dict]:
    """The re-test on the reference grid as jobs, one per agent with archived trials: every final
    policy flies one deterministic episode, all of them batched on one solver. Each job: its
    state (to run; done; stale: rerun with --force), its projected time, its command, where its
    result goes (``archive`` None: the trials are in a study root, to be archived first)."""
    from experiments.report import _rel
    from experiments.transfer import RETEST_DIR, result_path

    ms = ACCURACY[RETEST_GRID]["ms_per_plate_step"]
    plan = []
    for a in AGENTS:
        ts = cells.trials.get(a, []) + [t for t, _ in cells.left_out.get(a, [])]
        if not ts:
            continue
        rt = retest_of(a, cells.trials.get(a, []), out)
        steps = float(np.mean([len(tr["xy"]) - 1 for t in ts for tr in t.trajectories().get("fixed", [])[:1]] or [118]))
        if rt is None:
            state = "to run"
        elif rt["untested"]:
            state = f"stale: {rt['untested']} trial(s) of the row not in it (rerun with --force)"
        else:
            state = "done"
        if archive is None:  # a study root: the re-test reads the archive
            cmd = f"archive the row's finished jobs first: python -m experiments.reproduce table4 --cfd --presets {ROW} --status --archive"
        else:
            cmd = (f"nice -n 19 python -m experiments.transfer retest {ROW}/{a} --solver {RETEST_GRID} "
                   f"--archive {_rel(archive)} --out {_rel(out)}" + (" --force" if state.startswith("stale") else ""))
        plan.append({"agent": a, "policies": len(ts), "state": state, "episode_steps": steps,
                     "projected_s": len(ts) * steps * ms / 1000 + REFERENCE_INITIAL_FLOW_S,
                     "result": _rel(result_path(f"{ROW}/{a}", RETEST_GRID, out, RETEST_DIR)), "command": cmd})
    return plan


# ============================================================================ the report
def _f(v, fmt="{:.2f}") -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else fmt.format(v)


def _q(q, scale=1.0, fmt="{:.2f}") -> str:
    return "-" if not q else f"{fmt.format(q['median'] / scale)} [{fmt.format(q['q1'] / scale)}, {fmt.format(q['q3'] / scale)}]"


def _count(k, n, ci=None) -> str:
    if not n:
        return "-"
    return f"{k}/{n}" + (f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else "")


def markdown(rep: dict) -> str:
    """OUT/cfd_row.md from the report's record."""
    agents = rep["agents"]
    incomplete = [a for a in AGENTS if not agents[a]["complete"]]
    lines = ["# Table 4, CFD row: ours beside Berger et al. (2024) (generated by `python -m experiments.cfd_row report`)", ""]
    if incomplete:
        lines += ["**Incomplete row: " + ", ".join(f"{a} {agents[a]['finished']}/{SEEDS} trials" for a in AGENTS)
                  + ".** Counts are over the finished trials only; nothing is padded.", ""]
    lines += [f"Trials: {rep['source']}. Counted: Task 1, {CFD_EPISODES} episodes, trained on the training grid "
              f"`{TRAINING}`, solver generation {ROW_SOLVER} (each job's provenance.json); the first-generation trials "
              "(archive_solver1/) are not. Won: the final policy's deterministic test on B on the training grid. "
              "Paper: its CFD row (DDPG 20/20, TD3 18/20, SAC 17/20); **!**: two-sided Fisher exact test p < 0.05 "
              "(the test named before computing, docs/study.md). Won after N: the deterministic evaluation on B after "
              "exactly N CFD training episodes (docs/results/transfer/fine_tune.md's count); first win by N: some "
              "evaluation of the first N won. Re-tested: the final policy flown once on the reference grid "
              f"`{RETEST_GRID}`. 95% Wilson intervals in brackets.", "",
              "| agent | trials | won on c50 | paper | ! | Fisher p | Boschloo p | test return, median [IQR] | "
              f"won on {RETEST_GRID} (re-test) |", "|---|---|---|---|---|---|---|---|---|"]
    for a in AGENTS:
        r = agents[a]
        rt = r["retest"]
        rt_txt = "not run" if rt is None else (_count(rt["won"], rt["tested"], rt["ci"])
                                                + (f" ({rt['untested']} not re-tested)" if rt["untested"] else ""))
        lines.append(f"| {a} | {r['finished']}/{SEEDS}{'' if r['complete'] else ' (incomplete)'} | "
                     f"{_count(r['won'], r['n'], r['ci'])} | {r['paper_won']}/{r['paper_of']} | {'**!**' if r['flag'] else ''} | "
                     f"{_f(r['fisher_p'], '{:.3f}')} | {_f(r['boschloo_p'], '{:.3f}')} | {_q(r['test_return'])} | {rt_txt} |")
    lines += ["", "| agent | trials | " + " | ".join(f"won after {b}" for b in BUDGETS) + " | "
              + " | ".join(f"first win by {b}" for b in BUDGETS) + " |", "|---|---|" + "---|" * (2 * len(BUDGETS))]
    for a in AGENTS:
        r = agents[a]
        n = r["n"]
        lines.append(f"| {a} | {n} | " + " | ".join(_count(r["won_after"].get(str(b)), n) if str(b) in r["won_after"] else "-"
                                                   for b in BUDGETS) + " | "
                     + " | ".join(_count(r["first_win_by"][str(b)], n) if str(b) in r["first_win_by"] else "-"
                                  for b in BUDGETS) + " |")
    differ = {a: agents[a].get("final_eval_differs") for a in AGENTS if agents[a].get("final_eval_differs")}
    lines += ["", "The evaluation after the last episode and the final test fly the same final policy; their verdicts "
              + ("differ for " + ", ".join(f"{a} {k}" for a, k in differ.items()) + " trial(s)." if differ
                 else "agree for every trial.")]
    lines += _retest_lines(rep) + _sample_lines(rep["sample_efficiency"]) + _cost_lines(rep["cost"]) + _job_lines(rep)
    if rep["figures"]:
        lines += ["", "## Figures", ""] + [f"![{cap}]({path})" for path, cap in rep["figures"]]
    return "\n".join(lines) + "\n"


COMMAND = "python -m experiments.cfd_row report"  # the command that writes docs/results.md's section on the row


def summary(rec: dict) -> str:
    """docs/results.md's paragraph on the row (its generated section, experiments.results_doc), from the
    record that ``report`` writes to OUT/cfd_row.json: trials so far, won on the training grid beside the
    paper with Fisher's p, the re-test's verdicts, the sample-efficiency test, the cost per trial."""
    ag, grid, ref = rec["agents"], rec["grid"], rec["retest_grid"]
    run = [a for a in AGENTS if ag[a]["n"]]
    if not run:
        return paragraph(f"No trial of the row has finished yet (0 of its {len(AGENTS) * rec['seeds']}).")
    n = sum(ag[a]["n"] for a in AGENTS)
    named = (lambda a: "") if len(run) == len(AGENTS) else (lambda a: f"{a.upper()} ")  # noqa: E731
    won = series([f"{a.upper()} " + ("wins " if i == 0 else "") + (f"{ag[a]['won']}/{ag[a]['n']}" if ag[a]["n"] else "none yet")
                   for i, a in enumerate(AGENTS)])
    flagged = [a.upper() for a in run if ag[a]["flag"]]
    text = ((f"The row, all {n} trials" if all(ag[a]["complete"] for a in AGENTS)
             else f"So far, {n} of its {len(AGENTS) * rec['seeds']} trials")
            + f": {won} on {grid} (the paper " + ", ".join(f"{named(a)}{ag[a]['paper_won']}/{ag[a]['paper_of']}" for a in run)
            + "; Fisher p " + ", ".join(f"{named(a)}{_f(ag[a]['fisher_p'], '{:.3f}')}" for a in run)
            + (f": {series(flagged)} below the paper at 5%" if flagged else "") + ")")
    rts = {a: ag[a]["retest"] for a in run}
    if all(rt is None for rt in rts.values()):
        text += f", not re-tested on {ref} yet"
    elif all(rt and not rt["untested"] and not rt["lost_there"] and not rt["won_there"] for rt in rts.values()):
        text += f", and every verdict stands when re-tested on {ref}"
    else:
        text += f"; re-tested on {ref}: " + series([
            f"{a.upper()} not yet" if rt is None else
            f"{a.upper()} {rt['won']}/{rt['tested']}" + (f" ({rt['untested']} not re-tested)" if rt["untested"] else "")
            for a, rt in rts.items()])
    se = rec["sample_efficiency"]["agents"]
    differ = [a.upper() for a in run if se[a]["significant"]]
    text += ("; the steps to the first win " + (f"differ from the Baseline's for {series(differ)}" if differ
                                                 else "do not differ from the Baseline's")
             + " (Mann-Whitney p " + ", ".join(f"{named(a)}{_f(se[a]['test']['p'], '{:.2f}')}" for a in run) + ")")
    c = rec["cost"]
    q = c["core_h_per_trial"]
    if q:
        text += (f"; a trial costs {q['median']:.2f} core-hours (median of {q['n']} job{'s' if q['n'] != 1 else ''}), "
                 f"as much as {_f(c['ratio'], '{:,.0f}')} low-order trials (the paper: {c['paper']['ratio']:,})")
    return paragraph(text + ".")


def _retest_lines(rep: dict) -> list:
    lines = ["", f"## Re-test on the reference grid {RETEST_GRID}", "",
             "One job per agent: every archived final policy of the agent flies one deterministic episode on "
             f"`{RETEST_GRID}`, all batched on one solver (`experiments.transfer retest`). Projected: policies x steps "
             f"x {ACCURACY[RETEST_GRID]['ms_per_plate_step']:g} ms per plate control step (20 plates batched, "
             f"aerorl.cfd.grids.ACCURACY) + {REFERENCE_INITIAL_FLOW_S:.0f} s for the grid's initial flow (once per machine).",
             "", "| agent | policies | state | projected | result | command |", "|---|---|---|---|---|---|"]
    for j in rep["retest_plan"]:
        lines.append(f"| {j['agent']} | {j['policies']} | {j['state']} | {j['projected_s'] / 60:.0f} min | `{j['result']}` | "
                     f"`{j['command']}` |")
    if not rep["retest_plan"]:
        lines.append("| - | 0 | nothing archived yet | - | - | - |")
    for a in AGENTS:
        rt = rep["agents"][a]["retest"]
        if rt:
            lines.append(f"\n{a}: re-tested {rt['tested']} ({rt['date']}, commit {rt['commit']}, {rt['cpu']}, "
                         f"{_f(rt['wall_s'], '{:.0f}')} s): won on c50 but lost on {RETEST_GRID}: {rt['lost_there']}; "
                         f"lost on c50 but won on {RETEST_GRID}: {rt['won_there']}.")
    return lines


def _sample_lines(se: dict) -> list:
    lines = ["", "## Sample efficiency: CFD against the Baseline (the test named in docs/study.md)", "",
             f"The paper: \"{se['claim']}\" Tested, as named before computing: per agent, training control steps "
             "(collected samples) at the end of the first episode whose evaluation won, the CFD row against the "
             f"low-order Baseline row, both cut at {se['horizon']} episodes; two-sided Mann-Whitney U test at "
             f"{se['alpha']:g} (`scipy.stats.mannwhitneyu`, its default method, named); **trials with no win within "
             f"{se['horizon']} episodes are counted apart and left out of the test**. P(CFD sooner) = 1 - U / (n m), "
             "ties 1/2. Steps in thousands, median [IQR].", "",
             "| agent | CFD: won within | CFD steps to first win [k] | no win | Baseline: won within | "
             f"Baseline steps [k] | no win (of them won after {se['horizon']}) | U | p | method | P(CFD sooner) | "
             "significant |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for a, r in se["agents"].items():
        cf, lo, mw = r["cfd"], r["baseline"], r["test"]
        lines.append(f"| {a} | {len(cf['within'])}/{cf['n']} | {_q(cf.get('quartiles'), 1000, '{:.1f}')} | {cf['none_within']} | "
                     f"{len(lo['within'])}/{lo['n']} | {_q(lo.get('quartiles'), 1000, '{:.1f}')} | {lo['none_within']} "
                     f"({lo['later']}) | {_f(mw['U'], '{:.1f}')} | {_f(mw['p'], '{:.3f}')} | {mw['method'] or '-'} | "
                     f"{_f(mw['p_less'], '{:.2f}')} | {'-' if r['significant'] is None else ('yes' if r['significant'] else 'no')} |")
    return lines


def _cost_lines(c: dict) -> list:
    q = c["core_h_per_trial"]
    lines = ["", "## Cost", "",
             f"The paper ({c['paper']['where']}): \"{c['paper']['quote']}\"", "",
             "Ours, from the jobs' wall times (results.json; a job of K seeds is one process on one core, its two "
             "solver servers included, so a trial costs wall / K; work lost to a stop after the last checkpoint is "
             "not counted) and, for the low-order trial, from the archived Baseline cells (one ensemble process of "
             "20 members: wall / 20).", "",
             "| | core-hours |", "|---|---|",
             f"| CFD trial, median [IQR] over {q['n'] if q else 0} job(s) | {_q(q, 1.0, '{:.2f}')} |",
             f"| CFD row: spent on the {c['trials']} trial(s) counted | {_f(c['core_h_spent'], '{:.1f}')} |",
             f"| CFD row: projected for {3 * SEEDS} trials at the median / still to go | "
             f"{_f(c['core_h_row_projected'], '{:.1f}')} / {_f(c['core_h_to_go'], '{:.1f}')} |",
             f"| low-order trial (Baseline, ensemble of 20) | {_f(c['low_order_core_h_per_trial'], '{:.4f}')} |",
             f"| ratio CFD / low-order trial (the paper: {c['paper']['ratio']:,}) | {_f(c['ratio'], '{:,.0f}')} |"]
    return lines


def _job_lines(rep: dict) -> list:
    lines = ["", "## Which grid and solver each trial used (jobs)", "",
             "From each job's provenance.json: commit, CPU, torch and uncommitted files are its last start's; "
             "starts counts the starts it records. A job carried to a fresh machine before its checkpoint carried "
             "its provenance.json with it (commit 2b232e5 and earlier) records only the starts from its last "
             "restore on.", "",
             "| agent | job | trials | grid | solver version | commit | CPU | torch | starts | uncommitted files | "
             "wall [h] | core-h per trial |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for j in rep["cost"]["jobs"]:
        unc = j["uncommitted"]
        unc = "-" if unc is None else ("none" if not unc else ", ".join(unc) if isinstance(unc, list) else str(unc))
        lines.append(f"| {j['agent']} | {j['job']} | {j['trials']}/{j['members']} | {', '.join(map(str, j['grid']))} | "
                     f"{j['solver_version']} | {j['commit']} | {j['cpu']} | {j['torch']} | {j['starts'] or '-'} | {unc} | "
                     f"{_f(j['wall_s'] / 3600, '{:.2f}')} | {_f(j['core_h_per_trial'], '{:.2f}')} |")
    out = [(a, x) for a in AGENTS for x in rep["left_out"].get(a, [])]
    if out or rep["unreadable"]:
        lines += ["", "Not counted:", ""] + [f"- {a} seed {x['seed']} ({x['dir']}): {x['reason']}" for a, x in out]
        lines += [f"- unreadable: {u}" for u in rep["unreadable"]]
    return lines


def report(archive=None, root=None, baseline=DEFAULT_ARCHIVE, out: Path = OUT, figures: bool = True) -> dict:
    """Write OUT/cfd_row.md and OUT/cfd_row.json (and, with ``figures``, OUT/img/*.png) from the
    row's trials (archive folder ``archive`` or study root ``root``) and the Baseline cells archived
    in the folder ``baseline``; returns the record."""
    from experiments.report import _rel

    archive, root = row_source(archive, root)
    baseline = archive_folder(baseline, f"an archive holding {BASELINE}/AGENT.tar.xz")
    out = Path(out)
    paper = load_paper()
    with opened(ROW, archive, root) as cells, opened(BASELINE, baseline, check=False) as base:
        agents = {a: agent_record(a, cells.trials[a], paper, out) for a in AGENTS}
        files = [_rel(f) for a in AGENTS for f in cells.sources[a]]
        rep = {"row": ROW, "table": TABLE, "grid": TRAINING, "retest_grid": RETEST_GRID, "row_solver": ROW_SOLVER,
               "seeds": SEEDS, "source": ", ".join(f"`{f}`" for f in files) or f"none yet under `{_rel(archive or root)}`",
               "source_files": files, "baseline_files": [_rel(f) for a in AGENTS for f in base.sources[a]],
               "agents": agents, "sample_efficiency": sample_efficiency(cells.trials, base.trials),
               "cost": cost(cells, base.trials), "retest_plan": retest_plan(cells, archive, out),
               "left_out": {a: [{"seed": t.seed, "dir": _rel_trial(t.dir), "reason": why} for t, why in cells.left_out[a]]
                            for a in AGENTS},
               "unreadable": cells.unreadable + base.unreadable, "figures": []}
        if figures:
            rep["figures"] = draw(cells, base, agents, out)
    rep["figures"] += [(f"img/{p.name}", "Figure A1: vorticity snapshots of a SAC test episode of the row, on our solver")
                       for p in sorted((out / "img").glob("cfd_row_vorticity_*.png"))]
    out.mkdir(parents=True, exist_ok=True)
    (out / "cfd_row.md").write_text(markdown(rep))
    record = json.dumps(_plain(rep), indent=1, allow_nan=True) + "\n"
    (out / "cfd_row.json").write_text(record)
    if out.resolve() == OUT.resolve():  # the row's own report: its paragraph in docs/results.md follows it
        splice(COMMAND, summary(json.loads(record)), RESULTS_MD)
    return rep


def _rel_trial(d: Path) -> str:
    """A trial's place inside its cell (JOB/member_XX), not the temporary folder it was unpacked in."""
    d = Path(d)
    return "/".join(d.parts[-2:]) if d.name.startswith(rf.MEMBER_PREFIX) else d.name


def _plain(o):
    """The record as JSON: tuples as lists, numpy numbers as Python ones, non-finite floats as null."""
    if isinstance(o, dict):
        return {str(k): _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def draw(cells: Cells, base: Cells, agents: dict, out: Path) -> list:
    """The row's figures in OUT/img: Figure 14 (the row over the Baseline, per agent) and the
    fraction of winning evaluations per episode; [(relative path, caption)]."""
    from experiments import figures as F
    from experiments.transfer import _won_fraction_figure, budget_record

    img = Path(out) / "img"
    made = []
    row = [t for a in AGENTS for t in cells.trials[a]]
    lo = [t for a in AGENTS for t in base.trials[a]]
    p = F.beside({"CFD": row, "Baseline": lo}, img / "cfd_row_policies")
    if p is not None:
        made.append((f"img/{p.name}", "Figure 14: test trajectories, actions and action PDFs of the CFD row (colour) "
                                      "over the Baseline's (grey), per agent"))
    records = [(ROW, a, agents[a]) for a in AGENTS if agents[a]["n"]]
    records += [(BASELINE, a, budget_record([t.dir for t in base.trials[a]], ())) for a in AGENTS if base.trials[a]]
    if records:
        dest = img / "cfd_row_won_fraction.png"
        _won_fraction_figure(records, dest, f"training episodes ({ROW}: on our CFD; {BASELINE}: on the low-order model)")
        made.append((f"img/{dest.name}", "fraction of the trials whose evaluation on B wins, per training episode"))
    return made


# ============================================================================ Figure A1
def vorticity(archive=None, root=None, seed: int | None = None, grid: str = TRAINING, out: Path = OUT,
              agent: str = "sac") -> dict:
    """Fly one of the row's ``agent`` trials (``seed``, default the first that won) once on our solver
    in this process, on ``grid``, and draw its vorticity at the paper's Figure A1 instants into
    OUT/img/cfd_row_vorticity_AGENT_seedS.png; OUT/vorticity_AGENT_seedS.json records the replay
    (its check against the archived test trajectory, its CPU time). Returns that record."""
    from experiments import figures as F
    from experiments.cfd_fields import replay_fields, summary

    archive, root = row_source(archive, root)
    with opened(ROW, archive, root, [agent]) as cells:
        ts = cells.trials[agent]
        pick = [t for t in ts if t.seed == seed] if seed is not None else ([t for t in ts if t.won] or ts)[:1]
        if not pick:
            raise FileNotFoundError(f"no {agent} trial of the row" + (f" with seed {seed}" if seed is not None else "")
                                    + f" in {archive or root}")
        t = pick[0]
        if not (t.dir / rf.POLICY).is_file():
            raise FileNotFoundError(f"{ROW}/{agent}/{_rel_trial(t.dir)} in {', '.join(map(str, cells.sources[agent]))} holds "
                                    f"no {rf.POLICY}: nothing to fly")
        snap = replay_fields(t.dir, grid)
    rec = {**summary(snap), "trial": f"{ROW}/{agent}/{_rel_trial(t.dir)}", "seed": t.seed}
    snap["title"] = (f"CFD row, {agent} seed {t.seed}: test episode on our solver ({grid}), "
                     f"{'won' if snap['won'] else 'lost'}, return {snap['return']:.2f}")
    stem = Path(out) / "img" / f"cfd_row_vorticity_{agent}_seed{t.seed}"
    F.vorticity(snap, stem)
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / f"vorticity_{agent}_seed{t.seed}.json").write_text(json.dumps(_plain(rec), indent=1) + "\n")
    return rec


# ============================================================================ command line
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.cfd_row", description=__doc__.splitlines()[0],
                                 epilog=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="action", required=True)

    def source(p):
        g = p.add_mutually_exclusive_group()
        g.add_argument("--archive", type=Path, default=None,
                       help=f"the study's archive folder (default {DEFAULT_ARCHIVE.relative_to(ROOT)})")
        g.add_argument("--root", type=Path, default=None, help="a study root (its finished runs, read only)")
        p.add_argument("--out", type=Path, default=OUT, help=f"default {OUT.relative_to(ROOT)}")

    r = sub.add_parser("report", help="OUT/cfd_row.md and .json, and the figures")
    source(r)
    r.add_argument("--baseline", type=Path, default=DEFAULT_ARCHIVE,
                   help="the archive folder holding baseline/AGENT.tar.xz (the low-order Baseline row)")
    r.add_argument("--no-figures", action="store_true")
    p = sub.add_parser("retest-plan", help="the re-test on the reference grid as jobs, with their commands")
    source(p)
    v = sub.add_parser("vorticity", help="Figure A1 from one SAC trial flown on our solver in this process")
    source(v)
    v.add_argument("--seed", type=int, default=None, help="the trial's seed (default: the first that won)")
    v.add_argument("--grid", default=TRAINING, choices=[TRAINING, REFERENCE])
    a = ap.parse_args(argv)
    if a.archive is None and a.root is None:
        a.archive = DEFAULT_ARCHIVE
    try:
        if a.action == "report":
            rep = report(a.archive, a.root, a.baseline, a.out, not a.no_figures)
            print(f"written: {a.out / 'cfd_row.md'}, {a.out / 'cfd_row.json'}"
                  + (f" and the row's section of {RESULTS_MD}" if a.out.resolve() == OUT.resolve() else ""))
            print(", ".join(f"{x} {rep['agents'][x]['finished']}/{SEEDS} trials, won {rep['agents'][x]['won']}"
                            for x in AGENTS))
        elif a.action == "retest-plan":
            archive, root = row_source(a.archive, a.root)
            with opened(ROW, archive, root) as cells:
                plan = retest_plan(cells, archive, a.out)
            for j in plan:
                print(f"{j['agent']}: {j['policies']} policies, {j['state']}, projected {j['projected_s'] / 60:.0f} min; "
                      f"result {j['result']}\n  {j['command']}")
            if not plan:
                print(f"nothing to re-test: no trial of the row in {archive or root}")
        else:
            rec = vorticity(a.archive, a.root, a.seed, a.grid, a.out)
            print(f"written: {a.out / 'img'}/cfd_row_vorticity_{rec['agent']}_seed{rec['seed']}.png ({rec['cpu_s']:.0f} s of CPU; "
                  f"largest gap from the archived test trajectory {rec['archived_gap']:.2e} m)")
    except (OSError, FileFormatError, ConfigError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

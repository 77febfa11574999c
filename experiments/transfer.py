"""Low-order to CFD transfer: zero-shot and fine-tuning of low-order policies on the CFD (docs/results.md).

    python -m experiments.reproduce transfer [--stages ...]    # the whole study, restartable (reproduce below)
    python -m experiments.transfer archive-source RUN_DIR PRESET/AGENT [--commit C]
    python -m experiments.transfer zero-shot CELL [CELL ...] [--solver NAME] [--archive DIR]
    python -m experiments.transfer report

``archive-source`` packs a finished low-order ensemble run (e.g. ``python -m aerorl.train -m
+experiment=baseline agent=ddpg,td3,sac members=20 seed=0 ...``) into
``docs/results/transfer/source/PRESET/AGENT.tar.xz`` with its provenance, as the study archives
its cells (experiments/archive.py), policies and final networks included.

CELL is an archived study cell ``PRESET/AGENT`` (``baseline/sac``, ``c2_1000/sac``, ...) whose
trials hold ``policy.pt``. Every trial's tested policy (Task 1: the final one) flies Task 1 once,
deterministically, on the CFD solver, all the cell's trials as the plates of one batched solver,
with the cell's own task settings (reward weights, tolerance); the physics is ``env=cfd``'s
with the solver settings of ``--solver``:

* ``c50``: the training grid, ``c50_in200``: the reference grid (:mod:`aerorl.cfd.grids`);
* ``gen1``: the first-generation solver's settings (``markers: ends``, ``ib_retraction: 2``,
  Crank-Nicolson, float64, 4 levels of c/50), whose forces sit on the paper's fit (the solver the
  first CFD trials ran on);
* ``gen1_box6``: the same boundary and scheme on the training grid's 6-level box.

Each (cell, solver) writes ``docs/results/transfer/zero_shot/PRESET.AGENT.SOLVER.json`` when it
finishes (rerunning skips it; ``--force`` recomputes): per trial the low-order verdict and return
(the archived results.json), the CFD verdict, return, final distance to B and both trajectories;
provenance (commit, CPU, date, wall time, the solver settings). A Task 2 test (``--task2 SET``)
flies its targets in chunks (aerorl.training.rollout.CFD_TEST_PLATES plates at most); each finished chunk is kept in
``docs/results/transfer/unfinished/zero_shot_task2/`` until the test is whole, so ``--stop-after
DURATION`` stops it between chunks and the same command goes on, here or on another machine once
that folder is committed. A trajectory's closest approach
to B is the distance from B to the path between control steps (linear between them): an episode
ends at the first control step inside the tolerance, so the end point alone says little of the margin. ``report`` writes
``docs/results/transfer/zero_shot.md`` from those files alone, and ``fine_tune.md`` from the archived
fine-tuning cells (``docs/results/transfer/fine_tune/LABEL/AGENT.tar.xz``, written by the study's
``tune`` and ``fine-tune`` stages: see :func:`reproduce`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from aerorl import run_format as rf  # noqa: E402
from aerorl.cfd.grids import GRIDS, REFERENCE, TRAINING  # noqa: E402
from aerorl.errors import ConfigError, FileFormatError  # noqa: E402
from experiments import stats  # noqa: E402
from experiments.archive import cell_archive, machine_provenance, unpack  # noqa: E402
from experiments.figures import CHORD  # noqa: E402
from experiments.paper import AGENTS as AGENT_NAMES  # noqa: E402

OUT = ROOT / "docs" / "results" / "transfer"
RUNS = ROOT / "runs" / "transfer"  # the study's run folder (experiments.reproduce transfer --root's default)
# what an unfinished test keeps (a Task 2 zero-shot test's finished chunks), committed beside the results so
# that it resumes on another machine, as the study's carried checkpoints are (experiments.archive.UNFINISHED)
UNFINISHED = OUT / "unfinished"
# the low-order cells retrained with their policies and networks (the study's archive of Tables
# 2-4 predates policy.pt): the transfer study's sources, archived like the study's cells
ARCHIVE = OUT / "source"
GEN1 = {"markers": "ends", "ib_retraction": 2.0, "diffusion": "crank_nicolson", "precision": "float64"}
# solver settings by name: the named grids of aerorl.cfd.grids, and the first generation's boundary
# and scheme on the training grid's 4-level (gen1) and 6-level (gen1_box6) box
SOLVERS = {**{name: dict(keys) for name, keys in GRIDS.items()},
           "gen1": {**GRIDS[TRAINING], **GEN1, "levels": 4}, "gen1_box6": {**GRIDS[TRAINING], **GEN1}}


# the test trajectories a source keeps (B, read by the zero-shot figures, and the 4 evaluation
# points); random100's, eval11's and ood's (90% of a Task 2 cell's archive) stay in results.json as
# verdicts and returns only
SOURCE_TRAJECTORY_SETS = ("fixed", "eval4")


def compact_source(dest: Path, keep=SOURCE_TRAJECTORY_SETS) -> bool:
    """Rewrite the archived source ``dest`` with only the ``keep`` sets' rows in each trial's
    test_trajectory.csv (every other file as it is); whether anything was dropped."""
    from experiments.archive import compact_trajectories

    return compact_trajectories(dest, keep, targets=False)


def archive_source(run_dir: Path, cell: str, commit: str | None = None, archive: Path = ARCHIVE) -> Path:
    """Pack the finished ensemble run ``run_dir`` as the transfer source ``cell`` (PRESET/AGENT)."""
    from omegaconf import OmegaConf

    from experiments.archive import pack, write_provenance

    preset, agent = cell.split("/")
    cfg = OmegaConf.load(run_dir / rf.CONFIG)
    members = int(cfg.members)
    results = [rf.member_dir(run_dir, e, members) / rf.RESULTS for e in range(members)]
    missing = [str(p) for p in results if not p.is_file()]
    if missing or str(cfg.agent.name) != agent:
        raise FileNotFoundError(f"{run_dir} is not a finished {agent} run ({len(missing)} results.json missing)")
    no_networks = [e for e in range(members) if not (rf.member_dir(run_dir, e, members) / rf.NETWORKS).is_file()]
    if no_networks:
        raise FileNotFoundError(f"{run_dir}: members {no_networks} hold no {rf.NETWORKS}")
    dest = cell_archive(archive, preset, agent)
    dest.parent.mkdir(parents=True, exist_ok=True)
    pack(run_dir, results, dest)
    compact_source(dest)
    machine = machine_provenance()
    if commit:
        machine["commit"] = commit
    write_provenance(archive, preset, agent, results, machine)
    return dest


ZERO_SHOT_DIR = "zero_shot"  # OUT/zero_shot: low-order policies flown on the CFD
RETEST_DIR = "retest"  # OUT/retest: CFD-trained policies re-tested on another grid


def result_path(cell: str, solver: str, out: Path = OUT, folder: str = ZERO_SHOT_DIR) -> Path:
    preset, agent = cell.split("/")
    return Path(out) / folder / f"{preset}.{agent}.{solver}.json"


def cfd_config(cell_cfg, solver: str):
    """The cell's configuration with the CFD physics of ``env=cfd`` (solver settings of
    ``solver``) in place of its low-order physics; the cell's task (and its test on B) kept. A cell
    trained on the CFD keeps its own environment (its physics, its task) but the solver settings
    ``solver`` names (its grid, for a re-test on another grid) and the server: this machine's
    (aerorl.training.settings.take_user_keys, as ``python -m aerorl.evaluate`` does), never the cell's."""
    from omegaconf import OmegaConf, open_dict

    cfg = OmegaConf.merge(cell_cfg, {})
    if cell_cfg.env.get("physics_model", "low_order") == "cfd":
        from aerorl.training.settings import take_user_keys

        take_user_keys(cfg, {})
    else:
        from aerorl.train import compose_config

        env = compose_config(["env=cfd"]).env
        env.task = cell_cfg.env.task
        cfg.env = env
    with open_dict(cfg):  # a composed configuration is a struct
        cfg.env.test_sets = ["fixed"]
        for k, v in SOLVERS[solver].items():
            cfg.env.cfd.solver[k] = v
        cfg.device = "cpu"
    return cfg


def load_members(cfg, trials: list[Path]):
    """An agent of len(trials) members, member e holding trial e's tested policy (policy.pt)."""
    from aerorl.agents import AGENTS
    from aerorl.envs import make_task
    from aerorl.evaluate import load_policy
    from aerorl.training import agent_kwargs

    cfg.members = len(trials)
    task = make_task(cfg.env)
    agent = AGENTS[cfg.agent.name](task.obs_dim, task.act_dim, seed=int(cfg.seed), **agent_kwargs(cfg))
    for e, d in enumerate(trials):
        load_policy(d / rf.POLICY, agent, e)
    return task, agent


JOB_DIR = re.compile(r"seeds_(\d+)-(\d+)")  # a CFD row's job: ROOT/PRESET/AGENT/seeds_A-B (experiments.reproduce.job_dir)


def job_seeds(name: str) -> tuple[int, int] | None:
    """(A, B) of a job directory's name ``seeds_A-B``, else None."""
    m = JOB_DIR.fullmatch(name)
    return (int(m[1]), int(m[2])) if m and int(m[1]) <= int(m[2]) else None


def _archive_names(src: Path) -> set[str]:
    import tarfile

    try:
        with tarfile.open(src, "r:*") as tar:
            return set(tar.getnames())
    except (tarfile.TarError, EOFError, OSError) as err:
        raise FileFormatError(src, f"not a readable archive ({type(err).__name__}: {err})") from None


def archived_cell_files(archive: Path, preset: str, agent: str) -> list[tuple[Path, str]]:
    """The archive files of a cell's finished trials, each with the folder under the cell it unpacks
    into: the cell's own archive (every trial finished), else, for a CFD row still being trained in
    jobs of a few seeds, the finished jobs carried in ARCHIVE/unfinished/PRESET/AGENT/seeds_A-B.tar.xz
    (those holding every member's results.json, not a carried checkpoint), in seed order."""
    from experiments.archive import UNFINISHED

    whole = cell_archive(archive, preset, agent)
    if whole.is_file():
        return [(whole, "")]
    folder = Path(archive) / UNFINISHED / preset / agent
    jobs = []
    for f in sorted(folder.glob("seeds_*.tar.xz")):
        seeds = job_seeds(f.name.removesuffix(".tar.xz"))
        if seeds is None:
            continue
        k = seeds[1] - seeds[0] + 1
        names = _archive_names(f)
        if all((rf.member_dir(Path(""), e, k) / rf.RESULTS).as_posix() in names for e in range(k)):
            jobs.append((seeds, f))
    return [(f, f.name.removesuffix(".tar.xz")) for _, f in sorted(jobs)]


def cell_trials(cell: Path):
    """(configuration, trial directories) of an unpacked cell: an ensemble's (config.yaml at the top,
    member_XX/ below) or a CFD row's jobs' (seeds_A-B/config.yaml each, the finished members below,
    jobs in seed order: the configuration is the first job's with members = all of them; every job's
    must be the same but for seed and members, for its policies to fly as one batch; a solver
    setting that left the configuration since, at the value that remains, is no difference:
    aerorl.config_schema.without_retired)."""
    from omegaconf import OmegaConf

    from aerorl.config_schema import without_retired

    cell = Path(cell)
    if (cell / rf.CONFIG).is_file():
        cfg = rf.read_config(cell / rf.CONFIG)
        members = int(cfg.members)
        return cfg, [rf.member_dir(cell, e, members) for e in range(members)]
    jobs = sorted((d for d in cell.iterdir() if d.is_dir() and job_seeds(d.name)), key=lambda d: job_seeds(d.name))
    if not jobs:
        raise FileNotFoundError(f"{cell} holds neither {rf.CONFIG} nor jobs seeds_A-B/{rf.CONFIG}")

    def run_of(c):
        return without_retired({k: v for k, v in OmegaConf.to_container(c, resolve=False).items() if k not in ("seed", "members")})

    first, trials = None, []
    for job in jobs:
        cfg = rf.read_config(job / rf.CONFIG)
        if first is None:
            first = cfg
        elif run_of(cfg) != run_of(first):
            raise ConfigError(f"{job / rf.CONFIG}: its configuration differs from {jobs[0].name}'s in more than seed and "
                              "members; one batch of policies needs one configuration")
        k = int(cfg.members)
        trials += [d for d in (rf.member_dir(job, e, k) for e in range(k)) if (d / rf.RESULTS).is_file()]
    cfg = OmegaConf.merge(first, {"members": len(trials)})
    return cfg, trials


@contextlib.contextmanager
def unpacked(cell: str, archive: Path):
    """The archived cell ``cell`` (PRESET/AGENT: its archive, or a CFD row's finished jobs, see
    archived_cell_files) unpacked in a temporary directory for the ``with`` block: (that directory,
    the archive files it came from)."""
    from experiments.archive import UNFINISHED

    preset, agent_name = cell.split("/")
    files = archived_cell_files(archive, preset, agent_name)
    if not files:
        raise FileNotFoundError(f"no archived cell {cell}: {cell_archive(archive, preset, agent_name)} does not exist, "
                                f"nor a finished job of it in {Path(archive) / UNFINISHED / preset / agent_name}")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for f, sub in files:
            unpack(f, d / sub)
        yield d, [f for f, _ in files]


@contextlib.contextmanager
def unpacked_cell(cell: str, archive: Path):
    """(its configuration, its trial directories) of the archived cell ``cell`` (PRESET/AGENT),
    unpacked in a temporary directory for the ``with`` block (unpacked, cell_trials)."""
    with unpacked(cell, archive) as (d, _):
        yield cell_trials(d)


def zero_shot(cell: str, solver: str, archive: Path = ARCHIVE, log=print) -> dict:
    """Test every trial of archived cell ``cell`` on CFD Task 1 (see the module's doc)."""
    from omegaconf import OmegaConf

    from aerorl.envs.task import eval_set
    from aerorl.training import test_policy

    with unpacked(cell, archive) as (d, files):
        cell_cfg, trials = cell_trials(d)
        members = len(trials)
        missing = [t for t in trials if not (t / rf.POLICY).is_file()]
        if missing:
            raise FileNotFoundError(f"{', '.join(map(str, files))}: {len(missing)} of {members} trials hold no {rf.POLICY} "
                                    "(archived before policies were; retrain the cell to test it)")
        lo = [rf.read_results(t / rf.RESULTS) for t in trials]
        cfg = cfd_config(cell_cfg, solver)
        task, agent = load_members(cfg, trials)
        targets = task.check_target(eval_set("fixed", task), "fixed").reshape(-1, 2)
        lo_paths = final_test_paths(trials)
        machine = machine_provenance()  # the code that flies them: at the start
        log(f"{cell}: {members} policies on the CFD ({solver} solver), one batched solver")
        t0 = time.perf_counter()
        test = test_policy(agent, task, cfg.env, {"fixed": targets}, np.random.default_rng(0))["fixed"]
        wall = time.perf_counter() - t0
    tol = float(task.cfg.won_tolerance * task.rho0(targets[:1])[0])
    rows = []
    for e in range(members):
        path = np.asarray(test["paths"][e])
        on_b = lo[e].get("tests", {}).get("fixed") or {"all_won": lo[e]["won"], "mean_return": lo[e]["test_return"]}
        rows.append({"member_seed": lo[e]["member_seed"], "low_order_won": bool(on_b["all_won"]),  # its own test on B
                     "low_order_return": float(on_b["mean_return"]), "cfd_won": bool(test["won"][e, 0]),
                     "cfd_return": float(test["return"][e, 0]),
                     "cfd_distance_to_B": float(np.hypot(*(path[-1, :2] - targets[0]))), "cfd_steps": int(len(path) - 1),
                     "cfd_closest_to_B": closest_approach(path[:, :2], targets[0]),
                     "cfd_path": np.round(path[:, :2], 7).tolist(), "low_order_path": lo_paths[e]})
    solver_cfg = OmegaConf.to_container(cfg.env.cfd.solver, resolve=True)
    return {"cell": cell, "solver": solver, "solver_settings": solver_cfg, "tolerance": tol, "target": targets[0].tolist(),
            "trials": rows, "commit": machine["commit"], "cpu": machine["cpu"],
            "date": time.strftime("%Y-%m-%d"), "wall_s": round(wall, 1)}


# ------------------------------------------------------------------ Task 2 (targets in the ring), zero-shot
TASK2_SETS = ("eval4", "ood", "random100")  # Table 5's evaluation points and random targets, Table B1's points
RETEST_TASK2 = "retest_task2"  # OUT/retest_task2: fine-tuned Task 2 cells re-tested on their 4 evaluation points
TASK2_CELLS = ("bvar_lo",)


def task2_path(cell: str, solver: str, test_set: str, out: Path = OUT, folder: str = "zero_shot_task2") -> Path:
    """OUT/FOLDER/PRESET.AGENT.SOLVER.SET.json: a Task 2 test's result (zero-shot; retest_task2: a
    fine-tuned cell's re-test)."""
    preset, agent = cell.split("/")
    return Path(out) / folder / f"{preset}.{agent}.{solver}.{test_set}.json"


def zero_shot_task2(cell: str, solver: str, test_set: str, archive: Path = ARCHIVE, log=print,
                    partial: Path | None = None, deadline: float | None = None) -> dict | None:
    """Every trial's tested policy (Task 2: the best one) of archived cell ``cell`` on CFD Task 2's
    targets of ``test_set`` (the low-order run's own test set, point for point), one deterministic
    episode each, all trials batched, in chunks of consecutive targets (as
    aerorl.training.rollout.test_policy chunks them: CFD_TEST_PLATES plates at most, each chunk on a
    solver of its own). Per trial: the low-order and the CFD verdict and return on each target, the
    CFD final distances and closest approaches; the CFD paths of the small sets (not of random100:
    2,000 paths).

    ``partial``: a file keeping each finished chunk (task2_partial_path; a rerun flies only the
    chunks it lacks, so a large set may take several working periods: every chunk is flown as it
    would be in one go). ``deadline`` (time.time()): start a chunk only if a chunk's time (the last
    one's; before the first, the mean of those kept) still fits before it; stopped early, the
    chunks so far stay in ``partial`` and None is returned."""
    from omegaconf import OmegaConf

    from aerorl.envs.task import eval_set
    from aerorl.training import test_policy
    from aerorl.training.rollout import test_plates_cap

    if test_set not in TASK2_SETS:
        raise ConfigError(f"test set {test_set!r} is not allowed: one of {', '.join(TASK2_SETS)}")
    with unpacked_cell(cell, archive) as (cell_cfg, trials):
        if str(cell_cfg.env.task.target) != "variable":
            raise ConfigError(f"{cell} is not a Task 2 cell (env.task.target={cell_cfg.env.task.target})")
        members = len(trials)
        lo = [rf.read_results(t / rf.RESULTS) for t in trials]
        cfg = cfd_config(cell_cfg, solver)
        task, agent = load_members(cfg, trials)
        targets = task.check_target(eval_set(test_set, task), test_set).reshape(-1, 2)
        T = len(targets)
        chunk = max(1, min(T, test_plates_cap(cfg.env) // members))
        keep_paths = test_set != "random100"
        key = {"cell": cell, "solver": solver, "test_set": test_set, "members": members, "chunk": chunk,
               "targets": np.asarray(targets).tolist()}
        done = _read_partial(partial, key)
        machine = machine_provenance()  # the code that flies them: at the start
        part = {"commit": machine["commit"], "cpu": machine["cpu"], "date": time.strftime("%Y-%m-%d"), "wall_s": 0.0,
                "chunks": []}
        todo = [j0 for j0 in range(0, T, chunk) if str(j0) not in done["chunks"]]
        log(f"{cell}: {members} policies x {T} {test_set} targets on the CFD ({solver}), {len(todo)} of "
            f"{-(-T // chunk)} chunks of {chunk} targets to fly")
        flown = [(q["wall_s"], len(q["chunks"])) for q in done["parts"] if q.get("chunks")]
        last = sum(w for w, _ in flown) / sum(k for _, k in flown) if flown else None  # a chunk's time, so far
        for j0 in todo:
            if deadline is not None and last is not None and time.time() + last > deadline:
                log(f"{cell} {test_set}: stopped before the deadline, {len(done['chunks'])} of {-(-T // chunk)} chunks "
                    f"kept in {partial}; rerun the same command to go on")
                return None
            js = np.arange(j0, min(j0 + chunk, T))
            t0 = time.perf_counter()
            test = test_policy(agent, task, cfg.env, {test_set: targets[js]}, np.random.default_rng(0))[test_set]
            last = time.perf_counter() - t0
            paths = [[np.asarray(test["paths"][e * len(js) + k])[:, :2] for k in range(len(js))] for e in range(members)]
            done["chunks"][str(j0)] = {
                "won": test["won"].tolist(), "returns": test["return"].tolist(),
                "distance": [[float(np.hypot(*(p[-1] - targets[j]))) for p, j in zip(pe, js)] for pe in paths],
                "closest": [[closest_approach(p, targets[j]) for p, j in zip(pe, js)] for pe in paths],
                "paths": [[np.round(p, 7).tolist() for p in pe] for pe in paths] if keep_paths else None}
            part["wall_s"] += last
            part["chunks"].append(int(j0))
            if partial is not None:
                _write_partial(partial, key, done, part)
            log(f"{cell} {test_set}: targets {j0}-{js[-1]} flown in {last:.0f} s ({len(done['chunks'])} of "
                f"{-(-T // chunk)} chunks)")
        parts = done["parts"] + ([part] if part["chunks"] else [])
    starts = sorted(int(j) for j in done["chunks"])

    def cat(k, e):  # member e's values of key k over every target, in target order
        return [v for j0 in starts for v in done["chunks"][str(j0)][k][e]]

    rows = []
    for e in range(members):
        lo_set = lo[e].get("tests", {}).get(test_set, {})
        row = {"member_seed": lo[e]["member_seed"], "low_order_won": [bool(w) for w in lo_set.get("won_each", [])],
               "low_order_returns": [float(r) for r in lo_set.get("returns", [])],
               "cfd_won": [bool(w) for w in cat("won", e)], "cfd_returns": [float(r) for r in cat("returns", e)],
               "cfd_distance_to_B": cat("distance", e), "cfd_closest_to_B": cat("closest", e)}
        if keep_paths:
            row["cfd_paths"] = cat("paths", e)
        rows.append(row)
    return {"cell": cell, "solver": solver, "test_set": test_set, "targets": targets.tolist(),
            "solver_settings": OmegaConf.to_container(cfg.env.cfd.solver, resolve=True),
            "tolerances": [float(x) for x in task.cfg.won_tolerance * task.rho0(targets)], "trials": rows,
            "commit": "+".join(dict.fromkeys(p["commit"] for p in parts)),
            "cpu": "+".join(dict.fromkeys(p["cpu"] for p in parts)), "date": parts[-1]["date"],
            "wall_s": round(sum(p["wall_s"] for p in parts), 1), "parts": parts}


def task2_partial_path(cell: str, solver: str, test_set: str, folder: Path = UNFINISHED) -> Path:
    """Where a Task 2 zero-shot test keeps its finished chunks until it is whole (deleted then)."""
    preset, agent = cell.split("/")
    return Path(folder) / "zero_shot_task2" / f"{preset}.{agent}.{solver}.{test_set}.partial.json"


def _read_partial(path: Path | None, key: dict) -> dict:
    """The chunks kept in ``path`` for the test ``key`` names ({"chunks": {first target: record}, "parts":
    [provenance of each working period]}); none when there is no file. FileFormatError naming the file
    when it is unreadable or kept for another test (other targets, members or chunks: delete it)."""
    if path is None or not Path(path).is_file():
        return {"chunks": {}, "parts": []}
    got = rf.read_json_object(path, "a Task 2 zero-shot test's finished chunks")
    differ = [k for k, v in key.items() if got.get(k) != v]
    if differ:
        raise FileFormatError(path, f"kept for another test ({', '.join(differ)} differ): delete it to start over")
    if not isinstance(got.get("chunks"), dict) or not isinstance(got.get("parts"), list):
        raise FileFormatError(path, "not a Task 2 zero-shot test's finished chunks (no 'chunks' mapping or 'parts' list)")
    return {"chunks": got["chunks"], "parts": got["parts"]}


def _write_json(f: Path, data: dict) -> Path:
    """``data`` as compact JSON in ``f``, written whole or not at all (beside it, then renamed)."""
    f = Path(f)
    f.parent.mkdir(parents=True, exist_ok=True)
    tmp = f.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, separators=(",", ":")) + "\n")
    os.replace(tmp, f)
    return f


def _write_partial(path: Path, key: dict, done: dict, part: dict) -> None:
    _write_json(path, {**key, "chunks": done["chunks"], "parts": [*done["parts"], part]})


def save_task2(data: dict, out: Path = OUT, folder: str = "zero_shot_task2") -> Path:
    return _write_json(task2_path(data["cell"], data["solver"], data["test_set"], out, folder), data)


def task2_metrics(r: dict, paper: dict) -> list:
    """One Task 2 zero-shot result file (zero_shot_task2/*.json) in the paper's metrics: eval4 and
    random100 count a trial that reaches every target of the set (Table 5's won_eval, won_random100),
    ood each of Table B1's points (won_ood_LABEL); per metric the trials, won on the low-order model
    and on the CFD, the paper's Bvar^CFD count (experiments.paper.load_paper's, or None) with
    Fisher's p, and the targets reached over all trials."""
    from experiments.paper import OOD_LABELS

    t = r["trials"]
    n = len(t)
    agent = r["cell"].split("/")[1]
    metrics = ([(f"won_ood_{lb}", [j]) for j, lb in enumerate(OOD_LABELS)] if r["test_set"] == "ood" else
               [("won_eval" if r["test_set"] == "eval4" else "won_random100", list(range(len(r["targets"]))))])
    out = []
    for metric, js in metrics:
        cf = sum(all(x["cfd_won"][j] for j in js) for x in t)
        ref = paper.get(("tableB1" if metric.startswith("won_ood") else "table5", "bvar_cfd", agent, metric))
        out.append({"metric": metric, "n": n, "cfd_won": cf, "paper": ref,
                    "low_order_won": sum(bool(x["low_order_won"]) and all(x["low_order_won"][j] for j in js) for x in t),
                    "fisher_p": stats.fisher_p(cf, n, ref[0], ref[1]) if ref else None,
                    "reached": sum(bool(x["cfd_won"][j]) for x in t for j in js), "targets": n * len(js)})
    return out


def task2_report(out: Path = OUT) -> str:
    """docs/results/transfer/zero_shot_task2.md: Bvar^LO's policies on CFD Task 2, counted as the
    paper's Table 5 (won_eval: every eval4 point; won_random100: every one of the 100) and Table B1
    (each ood point), beside the paper's Bvar^CFD rows (trained on its CFD) with Fisher's test."""
    from experiments.paper import load_paper

    out = Path(out)
    paper = load_paper()
    lines = ["# Bvar^LO policies on CFD Task 2, zero-shot (generated by `python -m experiments.transfer report`)", "",
             "Each trial's tested low-order Task 2 policy (its best) flies each target of a test set once, "
             "deterministically, on the CFD. Won counts (95% Wilson intervals) in the paper's metrics: eval4 and "
             "random100, a trial that reaches every target of the set (Table 5); ood, each of Table B1's points. "
             "Paper: its Bvar^CFD row, trained on its CFD (Fisher's exact test, two-sided).", "",
             "| cell | CFD grid | metric | won on the low-order model | won on the CFD | paper's Bvar^CFD | Fisher p | "
             "targets reached on the CFD (all trials) | commit | CPU | date | wall |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for f in sorted((out / "zero_shot_task2").glob("*.json")):
        r = json.loads(f.read_text())
        for m in task2_metrics(r, paper):
            n, cf, ref = m["n"], m["cfd_won"], m["paper"]
            ci = stats.wilson(cf, n)
            ref_txt = f"{ref[0]}/{ref[1]}" if ref else "-"
            p_txt = f"{m['fisher_p']:.3f}" if ref else "-"
            lines.append(f"| {r['cell']} | {r['solver']} | {m['metric']} | {m['low_order_won']}/{n} | {cf}/{n} "
                         f"[{ci[0]:.2f}, {ci[1]:.2f}] | {ref_txt} | {p_txt} | {m['reached']}/{m['targets']} | {r['commit']} | "
                         f"{r['cpu']} | {r['date']} | {r['wall_s']:.0f} s |")
    text = "\n".join(lines) + "\n"
    (out / "zero_shot_task2.md").write_text(text)
    return text


def final_test_paths(trials: list[Path]) -> list:
    """Each trial's archived test trajectory on B (x, y) (its test_trajectory.csv: a low-order
    source's, or a CFD run's), or None."""
    out = []
    for t in trials:
        f = t / rf.TEST_TRAJECTORY
        if not f.is_file():
            out.append(None)
            continue
        eps = rf.read_test_trajectories(f).get("fixed")
        out.append(np.asarray(eps[0]["xy"]).tolist() if eps else None)
    return out


def save(cell: str, solver: str, data: dict, out: Path = OUT, folder: str = ZERO_SHOT_DIR) -> Path:
    return _write_json(result_path(cell, solver, out, folder), data)


def closest_approach(path, target) -> float:
    """Distance [m] from ``target`` (2,) to the polyline ``path`` (n, 2): the closest point of each
    segment between consecutive control steps (the plate moves about 0.02c per step)."""
    p = np.asarray(path, dtype=float).reshape(-1, 2)
    b = np.asarray(target, dtype=float).reshape(2)
    if len(p) == 1:
        return float(np.hypot(*(p[0] - b)))
    a, d = p[:-1], np.diff(p, axis=0)
    n2 = (d * d).sum(axis=1)
    t = np.clip(np.divide(((b - a) * d).sum(axis=1), n2, out=np.zeros_like(n2), where=n2 > 0), 0.0, 1.0)
    return float(np.hypot(*(a + t[:, None] * d - b).T).min())


def path_gap(trial: dict) -> float:
    """Largest distance [m] between the low-order and the CFD path of one policy at the same control step."""
    lo, cf = trial.get("low_order_path"), trial.get("cfd_path")
    if not lo or not cf:
        return float("nan")
    n = min(len(lo), len(cf))
    return float(np.hypot(*(np.asarray(lo[:n]) - np.asarray(cf[:n])).T).max())


def figure(results: list[dict], dest: Path) -> None:
    """Low-order (dashed) against CFD (solid) test trajectories of every policy of a cell, per solver."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5.2 * len(results), 3.6), squeeze=False)
    for ax, r in zip(axes[0], results):
        for t in r["trials"]:
            col = "tab:blue" if t["cfd_won"] else "tab:red"
            if t["low_order_path"]:
                lo = np.asarray(t["low_order_path"]) / CHORD
                ax.plot(lo[:, 0], lo[:, 1], "--", color="0.6", lw=0.7)
            cf = np.asarray(t["cfd_path"]) / CHORD
            ax.plot(cf[:, 0], cf[:, 1], "-", color=col, lw=0.8)
        ax.plot([r["target"][0] / CHORD], [r["target"][1] / CHORD], "k*", ms=9)
        ax.set_title(f"{r['cell']} on the {r['solver']} CFD solver (dashed: low-order)", fontsize=8)
        ax.set_xlabel("x / c")
        ax.set_ylabel("y / c")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    dest.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(dest, dpi=110)
    plt.close(fig)


RETEST = (RETEST_DIR, "# CFD-trained policies re-tested on another grid (generated by `python -m experiments.transfer report`)",
          "Each trial's tested policy (fine-tuned or trained on the training grid c50) flies CFD Task 1 once more, "
          "deterministically, on the grid named. 'won where it trained': its own final test.", "where it trained",
          "retest.md")
ZERO_SHOT = (ZERO_SHOT_DIR, "# Low-order policies on the CFD, zero-shot (generated by `python -m experiments.transfer report`)",
             "Each trial's tested low-order policy flies CFD Task 1 once, deterministically.", "on the low-order model",
             "zero_shot.md")


def flight_summary(r: dict) -> dict:
    """The counts and margins of one zero-shot or re-test result file (zero_shot/*.json, retest/*.json):
    trials, won before (on the low-order model, or where the policy trained) and on the CFD, CFD
    winners among the earlier winners and their mean absolute return change, the misses' final
    distance to B [c], the CFD winners' closest approach to B as a fraction of the tolerance, the
    median largest gap between the two paths [c]."""
    t = r["trials"]
    both = [x for x in t if x["low_order_won"]]
    return {"n": len(t), "low_order_won": sum(bool(x["low_order_won"]) for x in t),
            "cfd_won": sum(bool(x["cfd_won"]) for x in t), "both": len(both), "kept": sum(bool(x["cfd_won"]) for x in both),
            "return_change": float(np.mean([abs(x["cfd_return"] - x["low_order_return"]) for x in both])) if both else float("nan"),
            "miss_c": sorted(x["cfd_distance_to_B"] / CHORD for x in t if not x["cfd_won"]),
            "closest": [closest_approach(x["cfd_path"], r["target"]) / r["tolerance"] for x in t if x["cfd_won"]],
            "path_gap_c": float(np.nanmedian([path_gap(x) for x in t])) / CHORD if t else float("nan")}


def spread(v, fmt: str = "{:.2f}") -> str:
    """median [min, max] of ``v``, or '-' when it is empty."""
    v = [x for x in v if x is not None]
    return f"{fmt.format(np.median(v))} [{fmt.format(min(v))}, {fmt.format(max(v))}]" if v else "-"


def report(out: Path = OUT, kind: tuple = ZERO_SHOT) -> str:
    out = Path(out)
    folder, title, what, source, page = kind
    files = sorted((out / folder).glob("*.json"))
    lines = [title, "",
             what + " Won counts with "
             "95% Wilson intervals; misses: final distance to B in chords; winners' margin: their closest approach "
             "to B (between control steps) as a fraction of the tolerance, median [min, max].", "",
             f"| cell | CFD solver | won {source} | won on the CFD | CFD won among those won {source} | "
             f"mean absolute return change (won {source}) | misses' distance to B [c] | winners' closest approach "
             "/ tolerance | largest path gap between the two, median [c] | commit | CPU | date | wall |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    results = [json.loads(f.read_text()) for f in files]
    for r in results:
        z = flight_summary(r)
        n, lo, cf = z["n"], z["low_order_won"], z["cfd_won"]
        miss_txt = ", ".join(f"{m:.3f}" for m in z["miss_c"]) if z["miss_c"] else "-"
        lo_ci, cf_ci = stats.wilson(lo, n), stats.wilson(cf, n)
        lines.append(f"| {r['cell']} | {r['solver']} | {lo}/{n} [{lo_ci[0]:.2f}, {lo_ci[1]:.2f}] | {cf}/{n} "
                     f"[{cf_ci[0]:.2f}, {cf_ci[1]:.2f}] | {z['kept']}/{z['both']} | {z['return_change']:.3f} | {miss_txt} | "
                     f"{spread(z['closest'])} | {z['path_gap_c']:.3f} | {r['commit']} | "
                     f"{r['cpu']} | {r['date']} | {r['wall_s']:.0f} s |")
    for cell in sorted({r["cell"] for r in results}):
        res = [r for r in results if r["cell"] == cell]
        dest = out / "img" / f"{folder}_{cell.replace('/', '_')}.png"
        figure(res, dest)
        lines.append(f"\n![{cell}: test trajectories ({source}: dashed)](img/{dest.name})")
    text = "\n".join(lines) + "\n"
    if files or folder == ZERO_SHOT_DIR:
        (out / page).write_text(text)
    return text


# ------------------------------------------------------------------ the study: experiments.reproduce transfer
# The low-order runs the CFD runs start from: label -> (preset, seed, members). ``tune``: the
# tuning seeds 100-104 on which the fine-tuning recipe is fixed before the 20-seed runs.
SOURCES = {"baseline": ("baseline", 0, 20), "tune": ("baseline", 100, 5), "bvar_lo": ("bvar_lo", 0, 20)}


@dataclass(frozen=True)
class FineTuning:
    """A fine-tuning setting of the study: the source label it starts from (SOURCES), its preset
    (conf/experiment/PRESET.yaml: the recipe and the task), the CFD training episodes it is reported
    after (one run of the largest gives the others: an evaluation after each episode), and how many
    members one job trains (None: every member of the source in one process)."""

    source: str
    preset: str
    budgets: tuple
    job_members: int | None = None
    task: int = 1  # 1: target B; 2: targets in the ring (re-tested on B and the 4 evaluation points)


BUDGETS = (10, 25, 50)  # Task 1's CFD training episodes
TASK2_BUDGETS = (10, 25, 50, 100)  # Task 2's: at most 100 CFD episodes
# label -> its setting. Task 1 (transfer.yaml): the tuning seeds, then the 20 Baseline seeds. Task 2
# (transfer_task2.yaml: the same recipe on CFD Task 2 with the 4-point evaluation): 20 Bvar^LO seeds,
# 5 a job (a 20-member cell is 6-7 h of a core; a job of 5 ends within a working period)
FINE_TUNE = {"tune": FineTuning("tune", "transfer", BUDGETS), "baseline": FineTuning("baseline", "transfer", BUDGETS),
             "bvar_lo": FineTuning("bvar_lo", "transfer_task2", TASK2_BUDGETS, job_members=5, task=2)}
ZERO_SHOT_CELLS = ("baseline",)  # Task 1 zero-shot (Task 2's: python -m experiments.transfer zero-shot --task2)
ZERO_SHOT_SOLVERS = (TRAINING, REFERENCE)
STAGES = ("sources", "zero-shot", "tune", "fine-tune", "fine-tune-task2", "report")
STAGE_LABEL = {"tune": "tune", "fine-tune": "baseline", "fine-tune-task2": "bvar_lo"}  # fine-tuning stage -> its FINE_TUNE label


def setting_of(name: str) -> FineTuning:
    """The FineTuning of a fine-tuning cell's label, with or without its variant (tune-base: tune's)."""
    return FINE_TUNE[name.split("-")[0]]


def is_task2_fine_tuning(label: str) -> bool:
    """Whether ``label`` names a fine-tuning setting of Task 2 (bvar_lo, bvar_lo-VARIANT)."""
    return label.split("-")[0] in FINE_TUNE and setting_of(label).task == 2


def _cells(base: Path, labels, agents, members_of) -> dict:
    """{(label, agent): (base/label/agent, [results.json of each member])}: the study's ensemble layout."""
    from experiments.jobs import expected_results, run_dir

    return {(lb, a): (run_dir(base, lb, a), list(expected_results(base, lb, a, members_of(lb), False).values()))
            for lb in labels for a in agents}


def source_cells(root: Path, agents=AGENT_NAMES, labels=tuple(SOURCES)) -> dict:
    """{(label, agent): (run directory, [results.json of each member])} of the low-order sources."""
    return _cells(Path(root) / "source", labels, agents, lambda lb: SOURCES[lb][2])


def fine_tune_label(label: str, variant: str | None) -> str:
    return label if not variant else f"{label}-{variant}"


def fine_tune_jobs(label: str) -> list[tuple[int, int]] | None:
    """(first seed, last seed) of each job of a fine-tuning setting trained in jobs, in seed order; None
    for one trained as a whole ensemble."""
    ft = FINE_TUNE[label]
    if ft.job_members is None:
        return None
    _, seed, members = SOURCES[ft.source]
    return [(s, min(s + ft.job_members, seed + members) - 1) for s in range(seed, seed + members, ft.job_members)]


def fine_tune_cells(root: Path, label: str, agents=AGENT_NAMES, variant: str | None = None) -> dict:
    """{(label[-variant], agent): (run directory, [results.json of each member])} of a fine-tuning
    setting: an ensemble ROOT/fine_tune/NAME/AGENT/member_XX, or, trained in jobs,
    ROOT/fine_tune/NAME/AGENT/seeds_A-B/member_XX (the CFD row's layout)."""
    from experiments.jobs import job_dir

    name, jobs = fine_tune_label(label, variant), fine_tune_jobs(label)
    base = Path(root) / "fine_tune"
    if jobs is None:
        return _cells(base, [name], agents, lambda _: SOURCES[FINE_TUNE[label].source][2])
    return {(name, a): (base / name / a, [rf.member_dir(job_dir(base, name, a, f, last), s - f, last - f + 1) / rf.RESULTS
                                         for f, last in jobs for s in range(f, last + 1)]) for a in agents}


def _short_run(episodes: int | None, warmup: int) -> list[str]:
    """Overrides of a run shortened to ``episodes`` (the warm-up lowered to fit, as the study does)."""
    from experiments.jobs import short_warmup

    if episodes is None:
        return []
    warm = short_warmup(warmup, episodes)
    return [f"episodes={episodes}"] + ([f"warmup_episodes={warm}"] if warm is not None else [])


def _done(cells: dict, key, archive: Path | None) -> bool:
    """Whether a cell's run is finished here, or archived in ``archive`` (restored before it runs)."""
    return all(p.exists() for p in cells[key][1]) or (archive is not None and cell_archive(archive, *key).exists())


def source_commands(root: Path, agents=AGENT_NAMES, labels=tuple(SOURCES), episodes: int | None = None,
                    extra=(), archive: Path | None = None, python: str = sys.executable) -> list:
    """One Hydra multirun per source label, over its agents whose run is neither finished nor archived."""
    from experiments.jobs import Command, preset_warmup

    cmds = []
    cells = source_cells(root, agents, labels)
    for lb in labels:
        preset, seed, members = SOURCES[lb]
        todo = [a for a in agents if not _done(cells, (lb, a), archive)]
        if not todo:
            continue
        argv = [python, "-m", "aerorl.train", "-m", f"+experiment={preset}", f"agent={','.join(todo)}",
                f"members={members}", f"seed={seed}", *_short_run(episodes, preset_warmup(preset)), "progress=false",
                f"hydra.sweep.dir={Path(root).resolve() / 'source' / lb}", "hydra.sweep.subdir=${agent.name}", *extra]
        cmds.append(Command([lb], todo, None, argv))
    return cmds


def fine_tune_commands(root: Path, label: str, agents=AGENT_NAMES, episodes: int | None = None,
                       variant: str | None = None, extra=(), out: Path | None = None,
                       python: str = sys.executable) -> list:
    """The jobs of fine-tuning setting ``label`` for each agent whose cell is not finished (nor
    archived in out/fine_tune) and whose source is finished (or archived in out/source): an ensemble
    of the source's seeds in ROOT/fine_tune/LABEL[-VARIANT]/AGENT, or, for a setting trained in jobs,
    one ensemble per unfinished job in .../AGENT/seeds_A-B (in (job, agent) order, as the CFD row's);
    each member starts from the source member of its seed."""
    from experiments.jobs import Command, job_dir, preset_value

    ft = FINE_TUNE[label]
    src_label = ft.source
    _, seed, members = SOURCES[src_label]
    sources = source_cells(root, agents, (src_label,))
    cells = fine_tune_cells(root, label, agents, variant)
    name = fine_tune_label(label, variant)
    arch = {k: None if out is None else Path(out) / k for k in ("source", "fine_tune")}
    todo = [a for a in agents if not _done(cells, (name, a), arch["fine_tune"])
            and _done(sources, (src_label, a), arch["source"])]
    src = Path(root).resolve() / "source" / src_label
    n_episodes = preset_value(ft.preset, "episodes") if episodes is None else int(episodes)
    base = Path(root).resolve() / "fine_tune"
    jobs = fine_tune_jobs(label)
    cmds = []
    for first, last in jobs or [(seed, seed + members - 1)]:
        for agent in todo:
            run = base / name / agent if jobs is None else job_dir(base, name, agent, first, last)
            k = last - first + 1
            if all((rf.member_dir(run, e, k) / rf.RESULTS).exists() for e in range(k)):
                continue
            argv = [python, "-m", "aerorl.train", f"+experiment={ft.preset}", f"agent={agent}", f"members={k}",
                    f"seed={first}", f"init_from={src}/${{agent.name}}", *_short_run(episodes, 0), "progress=false",
                    f"hydra.run.dir={run}", *extra]
            cmds.append(Command([name], [agent], list(range(first, last + 1)), argv, job=run, episodes=n_episodes))
    return cmds


def member_episode_seconds(root: Path, out: Path = OUT, preset: str = "transfer") -> tuple[float, str]:
    """(seconds of a core per member and CFD training episode of fine-tuning with ``preset``, its
    evaluation included; where the figure comes from): the median over that preset's finished
    fine-tuning runs under ROOT/fine_tune (their results.json: wall time over members and episodes;
    a job's or the whole ensemble's) and its cells archived in OUT/fine_tune (their provenance's wall
    time, that of their longest run, over that run's members and the preset's episodes); with
    neither, the planning figure of the CFD row of the same task per trial over its episodes."""
    from experiments.jobs import preset_value
    from experiments.paper import CFD_EPISODES, CFD_TRIAL_CORE_H

    def ours(label: str) -> bool:
        with contextlib.suppress(KeyError):
            return setting_of(label).preset == preset
        return False

    per = {}  # (label, agent, run) -> seconds per member and episode; a run here counts before its archived cell
    for pattern in (f"fine_tune/*/*/{rf.MEMBER_PREFIX}00/{rf.RESULTS}", f"fine_tune/*/*/seeds_*/{rf.MEMBER_PREFIX}00/{rf.RESULTS}"):
        for f in sorted(Path(root).glob(pattern)):
            rel = f.relative_to(Path(root) / "fine_tune").parts
            if not ours(rel[0]):
                continue
            with contextlib.suppress(OSError, ValueError, KeyError, TypeError, ZeroDivisionError):
                r = json.loads(f.read_text())
                per[rel[:-2]] = float(r["wall_time"]) / (int(r["members"]) * int(r["episodes"]))
    episodes = preset_value(preset, "episodes")
    for f in sorted(Path(out).glob("fine_tune/*/*.provenance.json")):
        label, agent = f.parent.name, f.name.removesuffix(".provenance.json")
        if not ours(label) or any(k[:2] == (label, agent) for k in per):
            continue
        with contextlib.suppress(OSError, ValueError, KeyError, TypeError, ZeroDivisionError):
            ft = setting_of(label)
            members = ft.job_members or SOURCES[ft.source][2]
            per[(label, agent)] = float(json.loads(f.read_text())["wall_time_s"]) / (members * episodes)
    if per:
        xs = sorted(per.values())
        return xs[len(xs) // 2], f"median of {len(xs)} finished fine-tuning run(s) of {preset}"
    row, name = ("bvar_cfd", "Bvar^CFD") if preset == FINE_TUNE["bvar_lo"].preset else ("cfd", "CFD")
    return 3600 * CFD_TRIAL_CORE_H[row] / CFD_EPISODES, f"the {name} row's planning figure per trial and episode"


def budget_record(run_dirs: list, budgets=BUDGETS) -> dict:
    """The fine-tuning statistics of one cell from its members' eval.csv: won after each budget (the
    deterministic evaluation after exactly that many CFD training episodes reached every target it
    flies, B on Task 1, the 4 evaluation points on Task 2; Task 1's final test is that episode), CFD training steps to the first winning evaluation and its training episodes (1 for
    the evaluation after the first episode), and the per-episode won fraction."""
    evals = [rf.read_eval(Path(d) / rf.EVAL) for d in run_dirs]
    n_ep = min(len(ev["episode"]) for ev in evals)
    won = np.array([ev["eval_won"][:n_ep] >= 1.0 for ev in evals])  # every evaluation target reached
    first, first_ep = [], []
    for ev in evals:
        hit = np.flatnonzero(ev["eval_won"] >= 1.0)
        first.append(int(ev["steps"][hit[0]]) if hit.size else None)
        first_ep.append(int(hit[0]) + 1 if hit.size else None)
    return {"members": len(evals), "episodes": int(n_ep),
            "won_after": {str(b): int(won[:, b - 1].sum()) for b in budgets if b <= n_ep},
            "steps_to_first_win": first, "episodes_to_first_win": first_ep,
            "won_fraction": won.mean(axis=0).round(4).tolist()}


def fine_tune_records(out: Path = OUT, budgets=None) -> list:
    """[(label, agent, record)] of the fine-tuning cells archived in out/fine_tune (LABEL/AGENT.tar.xz),
    in file order: each its budget_record (over ``budgets``, default its setting's), its members' final
    test paths on B (``final_test_paths``) and verdicts (``final_won``), and its provenance."""
    from experiments.archive import read_provenance

    arch = Path(out) / "fine_tune"
    records = []
    for f in sorted(arch.glob("*/*.tar.xz")):
        label, agent = f.parent.name, f.name.removesuffix(".tar.xz")
        with tempfile.TemporaryDirectory() as tmp:
            unpack(f, Path(tmp))
            dirs = sorted({p.parent for p in Path(tmp).rglob(rf.EVAL)})
            rec = budget_record(dirs, setting_of(label).budgets if budgets is None else budgets)
            rec["final_test_paths"] = final_test_paths(dirs)
            rec["final_won"] = [bool(rf.read_results(d / rf.RESULTS)["won"]) for d in dirs]
        rec["provenance"] = read_provenance(arch, label, agent)
        records.append((label, agent, rec))
    return records


def fine_tune_report(out: Path = OUT) -> str:
    """docs/results/transfer/fine_tune.md from the archived fine-tuning cells (out/fine_tune) alone: a
    table per task (its budgets), the won fraction per CFD training episode."""
    out = Path(out)
    arch = out / "fine_tune"
    records = fine_tune_records(out)
    if not records:
        return f"no fine-tuning cell archived in {arch} yet (stages tune, fine-tune and fine-tune-task2)"
    lines = ["# Low-order to CFD fine-tuning (generated by `python -m experiments.reproduce transfer`)", "",
             "Each member starts from its low-order networks (init_from) and trains on CFD Task 1. Won after b "
             "episodes: the deterministic evaluation on B after exactly b CFD training episodes (95% Wilson "
             "intervals); one CFD evaluation episode is spent per training episode. Steps: CFD training control "
             "steps to the first winning evaluation, median [min, max] over the members that won one."]
    for task, budgets in ((1, BUDGETS), (2, TASK2_BUDGETS)):
        rows = [(lb, a, r) for lb, a, r in records if setting_of(lb).task == task]
        if not rows:
            continue
        if task == 2:
            lines += ["", "## Task 2", "", "From the Bvar^LO networks, on CFD Task 2: won after b episodes, the "
                      "evaluation after exactly b CFD training episodes reached all 4 evaluation points (Table 5's "
                      "won_eval); four CFD evaluation episodes are spent per training episode."]
        lines += ["", "| setting | agent | members | " + " | ".join(f"won after {b}" for b in budgets)
                  + " | steps to first win | commit | CPU | date |", "|---|---|---|" + "---|" * len(budgets) + "---|---|---|---|"]
        for label, agent, rec in rows:
            prov = rec["provenance"]
            cells = []
            for b in budgets:
                k = rec["won_after"].get(str(b))
                lo, hi = stats.wilson(k, rec["members"]) if k is not None else (float("nan"), float("nan"))
                cells.append("-" if k is None else f"{k}/{rec['members']} [{lo:.2f}, {hi:.2f}]")
            wins = [x for x in rec["steps_to_first_win"] if x is not None]
            steps = f"{int(np.median(wins))} [{min(wins)}, {max(wins)}] ({len(wins)})" if wins else "-"
            lines.append(f"| {label} | {agent} | {rec['members']} | " + " | ".join(cells)
                         + f" | {steps} | {prov['commit']} | {prov['cpu']} | {prov['date']} |")
    dest = out / "img" / "fine_tune_won_fraction.png"
    _won_fraction_figure(records, dest)
    lines.append(f"\n![fraction of members whose evaluation on B wins, per CFD training episode](img/{dest.name})")
    text = "\n".join(lines) + "\n"
    (out / "fine_tune.md").write_text(text)
    return text


def _won_fraction_figure(records, dest: Path, xlabel: str = "CFD training episodes") -> None:
    """The fraction of each record's members whose evaluation on B wins, per training episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for label, agent, rec in records:
        ax.plot(np.arange(1, rec["episodes"] + 1), rec["won_fraction"], label=f"{label}/{agent}")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("fraction of members winning on B")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    dest.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(dest, dpi=110)
    plt.close(fig)


def study_status(root: Path, out: Path, agents=AGENT_NAMES, variant: str | None = None) -> str:
    """What of the transfer study is finished under ``root`` and archived in ``out``."""
    from experiments.jobs import episodes_done

    lines = [f"transfer study under {root} (results in {out}):"]
    for (lb, a), (_, res) in source_cells(root, agents).items():
        done = sum(p.exists() for p in res)
        state = "archived" if cell_archive(out / "source", lb, a).exists() else f"{done}/{len(res)} members finished"
        lines.append(f"  source {lb}/{a}: {state}")
    for lb in ZERO_SHOT_CELLS:
        for a in agents:
            got = [sv for sv in ZERO_SHOT_SOLVERS if result_path(f"{lb}/{a}", sv, out).exists()]
            lines.append(f"  zero-shot {lb}/{a}: {len(got)}/{len(ZERO_SHOT_SOLVERS)} solvers done"
                         + (f" ({', '.join(got)})" if got else ""))
    for lb in FINE_TUNE:
        for (name, a), (_, res) in fine_tune_cells(root, lb, agents, variant).items():
            if cell_archive(out / "fine_tune", name, a).exists():
                state = "archived"
            else:
                state = f"{sum(p.exists() for p in res)}/{len(res)} members finished, " \
                        f"slowest at episode {min(episodes_done(p) for p in res)}"
            lines.append(f"  fine-tune {name}/{a}: {state}")
        shown = fine_tune_label(lb, variant)
        for d in sorted((out / "fine_tune").glob(f"{lb}-*")):  # the label's other variants, archived
            if d.is_dir() and d.name != shown:
                got = [a for a in agents if cell_archive(out / "fine_tune", d.name, a).exists()]
                lines.append(f"  fine-tune {d.name} (variant {d.name.removeprefix(lb + '-')}): archived "
                             f"{', '.join(got) or 'none'} of {', '.join(agents)}")
    return "\n".join(lines)


def reproduce(argv=None, pages=()) -> int:
    """``python -m experiments.reproduce transfer``: every stage of the transfer study, restartable.
    ``pages``: callables of the results folder writing further pages at the report stage (the study's
    one page, experiments.transfer_page, which reads this module and the CFD row's: it is handed in
    from above, never imported here)."""
    from experiments.archive import archive_finished, carry, restore, restore_unfinished
    from experiments.jobs import duration_arg, execute, job_progress, run_jobs

    ap = argparse.ArgumentParser(prog="python -m experiments.reproduce transfer", description=REPRODUCE_DOC,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stages", default=",".join(STAGES), help=f"comma-separated subset of {', '.join(STAGES)}")
    ap.add_argument("--agents", default=",".join(AGENT_NAMES))
    ap.add_argument("--sources", default=",".join(SOURCES), help=f"stage sources: a subset of {', '.join(SOURCES)}")
    ap.add_argument("--episodes", type=int, default=None, help="override the episodes of every run (tiny runs)")
    ap.add_argument("--root", type=Path, default=None, help="run directory (default runs/transfer[_eE])")
    ap.add_argument("--out", type=Path, default=None,
                    help="archive, tables and figures (default docs/results/transfer; with --episodes ROOT/results)")
    ap.add_argument("--variant", default=None, help="name of a fine-tuning variant (its runs: fine_tune/LABEL-VARIANT)")
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                    help="extra Hydra override of the fine-tuning runs (repeatable), e.g. agent.actor_lr=1e-4")
    ap.add_argument("--jobs", type=int, default=1, metavar="N",
                    help="fine-tuning stages: run N agents' jobs at a time, each on a core of its own (default 1)")
    ap.add_argument("--stop-after", type=duration_arg, default=None, metavar="DURATION",
                    help="fine-tuning stages: start only the jobs projected to end within DURATION (2.3h, 90m, 5400s) "
                         "of this command's start, stop the running ones at their last checkpoint then, and say what is left")
    ap.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    ap.add_argument("--status", action="store_true", help="print what is finished, run nothing")
    a = ap.parse_args(argv)
    t_start = time.time()
    if a.jobs < 1:
        ap.error(f"--jobs {a.jobs}: at least 1")
    deadline = None if a.stop_after is None else t_start + a.stop_after
    stages = [x for x in a.stages.split(",") if x]
    agents = [x for x in a.agents.split(",") if x]
    labels = [x for x in a.sources.split(",") if x]
    for what, got, allowed in (("--stages", stages, STAGES), ("--agents", agents, AGENT_NAMES),
                               ("--sources", labels, tuple(SOURCES))):
        bad = [x for x in got if x not in allowed]
        if bad or not got:
            ap.error(f"{what} {','.join(bad) or '(empty)'}: each one of {', '.join(allowed)}")
    if a.episodes is not None and a.episodes < 1:
        ap.error(f"--episodes {a.episodes}: at least 1")
    if a.variant is not None and not a.variant.replace("_", "").isalnum():
        ap.error(f"--variant {a.variant!r}: letters, digits and _ only (it names a directory)")
    root = (a.root or (RUNS if a.episodes is None else RUNS.with_name(f"transfer_e{a.episodes}"))).resolve()
    out = (a.out or (OUT if a.episodes is None else root / "results")).resolve()
    if a.status:
        print(study_status(root, out, agents, a.variant))
        return 0
    failed = 0
    srcs = source_cells(root, agents, labels)
    needed = [*labels, *(FINE_TUNE[STAGE_LABEL[st]].source for st in STAGE_LABEL if st in stages)]
    if not a.dry_run:  # archived sources need no training and serve init_from
        restore(out / "source", source_cells(root, agents, tuple(dict.fromkeys(needed))))
    if "sources" in stages:
        failed += execute(source_commands(root, agents, labels, a.episodes, archive=out / "source"), a.dry_run)
        if not a.dry_run:
            for f in archive_finished(out / "source", srcs):
                compact_source(f)
                print(f"archived {f}")
    if "zero-shot" in stages and not a.dry_run:
        for lb in ZERO_SHOT_CELLS:
            for ag in agents:
                cell = f"{lb}/{ag}"
                if not cell_archive(out / "source", lb, ag).exists():
                    print(f"zero-shot {cell}: its source is not archived yet (stage sources)")
                    continue
                for sv in ZERO_SHOT_SOLVERS:
                    if not result_path(cell, sv, out).exists():
                        print(f"written: {save(cell, sv, zero_shot(cell, sv, out / 'source'), out)}")
    for lb, label in STAGE_LABEL.items():
        if lb not in stages:
            continue
        ft = FINE_TUNE[label]
        cells = fine_tune_cells(root, label, agents, a.variant)
        if not a.dry_run:
            restore(out / "fine_tune", cells)
            if ft.job_members is not None:  # a lost machine: the jobs resume from their carried checkpoints
                for d in restore_unfinished(out / "fine_tune", cells):
                    print(f"restored the checkpoint of an unfinished job: {d} (it resumes from there)")
        cmds = fine_tune_commands(root, label, agents, a.episodes, a.variant, a.override, out)
        waiting = [ag for ag in agents if not _done(source_cells(root, [ag], (ft.source,)), (ft.source, ag), out / "source")]
        if waiting:
            print(f"{lb} {','.join(waiting)}: waits for its source {ft.source} (stage sources)")
        per_episode, source = member_episode_seconds(root, out, ft.preset)
        if cmds:
            print(f"{lb}: {len(cmds)} job(s), projected at {per_episode:.1f} s of a core per member and CFD episode ({source})")

        def projected(c, s=per_episode):
            return s * len(c.seeds) * c.episodes * (1.0 - job_progress(c))

        def archive_done(c=None, cells=cells, jobs=ft.job_members is not None):
            for f in archive_finished(out / "fine_tune", cells):
                print(f"archived {f}")
            if jobs:  # finished jobs of an unfinished cell, and the checkpoints of stopped ones
                for f in carry(out / "fine_tune", cells):
                    print(f"carried (a job of an unfinished cell: its checkpoint, or its results once finished): {f}")

        try:
            failed += run_jobs(cmds, a.jobs, deadline, projected, a.dry_run, on_done=None if a.dry_run else archive_done)
        finally:  # also when a signal stops the jobs (SystemExit)
            if not a.dry_run:
                archive_done()
    if "report" in stages and not a.dry_run:
        report(out)
        report(out, RETEST)
        task2_report(out)
        print(fine_tune_report(out))
        for page in pages:
            print(page(out))
    return 1 if failed else 0


REPRODUCE_DOC = """The transfer study (docs/results.md), every stage restartable: rerun the same command to go on.

stages:
  sources    train the low-order runs the CFD runs start from (experiments.transfer.SOURCES: baseline,
             seeds 0-19; tune, seeds 100-104; bvar_lo, seeds 0-19), each an ensemble in one process,
             archived with their policies and networks in OUT/source (an archived one is restored, not retrained)
  zero-shot  every baseline policy on CFD Task 1, on the training grid c50 and the reference grid c50_in200
             (OUT/zero_shot/*.json; Bvar^LO on CFD Task 2 waits for the CFD row's measured cost)
  tune       fine-tune on CFD Task 1 from the tuning seeds' networks (+experiment=transfer; --variant and
             --override name and set a variant of the recipe), archived in OUT/fine_tune/tune[-VARIANT]
  fine-tune  the same recipe from the 20 baseline seeds (OUT/fine_tune/baseline[-VARIANT])
  fine-tune-task2
             the same recipe on CFD Task 2 (+experiment=transfer_task2: 100 episodes, the 4-point
             evaluation) from the 20 Bvar^LO seeds, in jobs of 5 seeds (ROOT/fine_tune/bvar_lo/AGENT/
             seeds_A-B), each finished job carried in OUT/fine_tune/unfinished and the cell archived
             whole once its 4 jobs finished; a stopped job's checkpoint is carried too, so it resumes
             on another machine
             (re-test: python -m experiments.transfer retest bvar_lo/AGENT flies B and the 4 evaluation
             points on c50_in200: OUT/retest, OUT/retest_task2)
  report     OUT/transfer.md (the study on one page, beside the CFD row from scratch: experiments.transfer_page),
             OUT/zero_shot.md, retest.md, zero_shot_task2.md and fine_tune.md with their figures, from the
             archives alone

    python -m experiments.reproduce transfer                       # everything
    python -m experiments.reproduce transfer --stages tune --variant lr1e4 --override agent.actor_lr=1e-4
    python -m experiments.reproduce transfer --stages fine-tune --jobs 2 --stop-after 2.5h   # one agent per core
    python -m experiments.reproduce transfer --status
"""

def main(argv=None) -> int:
    from experiments.jobs import duration_arg

    ap = argparse.ArgumentParser(prog="python -m experiments.transfer", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="action", required=True)
    s = sub.add_parser("archive-source", help="archive a finished low-order ensemble run as a transfer source")
    s.add_argument("run_dir", type=Path)
    s.add_argument("cell", help="PRESET/AGENT, e.g. baseline/ddpg")
    s.add_argument("--commit", default=None, help="the commit the run trained with (default: the checkout's)")
    z = sub.add_parser("zero-shot", help="test archived low-order cells on CFD Task 1 (or Task 2: --task2)")
    z.add_argument("cells", nargs="+", help="archived cells PRESET/AGENT, e.g. baseline/sac")
    z.add_argument("--task2", choices=TASK2_SETS, action="append", metavar="SET",
                   help=f"a Task 2 cell (bvar_lo/AGENT) on CFD Task 2's targets of SET (repeatable: {', '.join(TASK2_SETS)})")
    z.add_argument("--solver", choices=sorted(SOLVERS), action="append", help="CFD solver settings (repeatable; default: both)")
    z.add_argument("--archive", type=Path, default=ARCHIVE)
    z.add_argument("--force", action="store_true", help="recompute results that exist")
    z.add_argument("--stop-after", type=duration_arg, default=None, metavar="DURATION",
                   help="Task 2: start a chunk of targets only if it is projected to end within DURATION (2h, 90m) of "
                        "this command's start (the last chunk's time); the chunks flown are kept (--unfinished) and a rerun "
                        "flies the rest. Exit status 3 when stopped so")
    z.add_argument("--unfinished", type=Path, default=UNFINISHED,
                   help="Task 2: where the finished chunks of a test wait until it is whole (default "
                        "docs/results/transfer/unfinished: commit it, and the test resumes on another machine)")
    rt = sub.add_parser("retest", help="re-test the policies of archived CFD-trained cells (fine-tuned: LABEL/AGENT) on a grid")
    rt.add_argument("cells", nargs="+", help="archived cells LABEL/AGENT, e.g. tune-base/sac")
    rt.add_argument("--solver", choices=sorted(SOLVERS), default=REFERENCE)
    rt.add_argument("--archive", type=Path, default=OUT / "fine_tune")
    rt.add_argument("--out", type=Path, default=OUT, help="results (OUT/retest/*.json) and OUT/retest.md")
    rt.add_argument("--force", action="store_true", help="recompute results that exist")
    sub.add_parser("report", help="write docs/results/transfer/zero_shot.md and fine_tune.md from the result files")
    a = ap.parse_args(argv)
    t_start = time.time()
    if a.action == "archive-source":
        try:
            print(f"written: {archive_source(a.run_dir, a.cell, a.commit)}")
        except FileNotFoundError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        return 0
    if a.action == "retest":
        try:
            for cell in a.cells:
                on_b = result_path(cell, a.solver, a.out, RETEST_DIR)
                if on_b.exists() and not a.force:
                    print(f"{cell} on {a.solver}: done ({on_b})")
                else:
                    print(f"written: {save(cell, a.solver, zero_shot(cell, a.solver, a.archive), a.out, RETEST_DIR)}", flush=True)
                if not is_task2_fine_tuning(cell.split("/")[0]):
                    continue
                eval4 = task2_path(cell, a.solver, "eval4", a.out, RETEST_TASK2)  # Task 2: also its 4 evaluation points
                if eval4.exists() and not a.force:
                    print(f"{cell} on eval4 on {a.solver}: done ({eval4})")
                else:
                    got = zero_shot_task2(cell, a.solver, "eval4", a.archive)
                    print(f"written: {save_task2(got, a.out, RETEST_TASK2)}", flush=True)
        except (FileNotFoundError, FileFormatError, ConfigError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        print(report(a.out, RETEST))
        return 0
    if a.action == "zero-shot":
        for cell in a.cells:
            if cell.count("/") != 1:
                ap.error(f"cell {cell!r}: PRESET/AGENT, e.g. baseline/sac")
        try:
            for solver in (a.solver or list(ZERO_SHOT_SOLVERS)) if a.task2 else []:
                for test_set in a.task2:
                    for cell in a.cells:
                        if task2_path(cell, solver, test_set).exists() and not a.force:
                            print(f"{cell} on {test_set} on the {solver} solver: done ({task2_path(cell, solver, test_set)})")
                            continue
                        partial = task2_partial_path(cell, solver, test_set, a.unfinished)
                        if a.force:
                            partial.unlink(missing_ok=True)
                        deadline = None if a.stop_after is None else t_start + a.stop_after
                        got = zero_shot_task2(cell, solver, test_set, a.archive, partial=partial, deadline=deadline)
                        if got is None:
                            return 3
                        print(f"written: {save_task2(got)}", flush=True)
                        partial.unlink(missing_ok=True)
            for solver in (a.solver or list(ZERO_SHOT_SOLVERS)) if not a.task2 else []:
                for cell in a.cells:
                    if result_path(cell, solver).exists() and not a.force:
                        print(f"{cell} on the {solver} solver: done ({result_path(cell, solver)})")
                        continue
                    print(f"written: {save(cell, solver, zero_shot(cell, solver, a.archive))}")
        except (FileNotFoundError, FileFormatError, ConfigError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    print(report())
    print(report(OUT, RETEST))
    print(fine_tune_report())
    print(task2_report())
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Low-order to CFD transfer, zero-shot: archived low-order policies tested on the CFD (docs/results.md).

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
with the cell's own task settings (reward weights, tolerance); the physics is ``conf/env/cfd.yaml``'s
with the solver settings of ``--solver``:

* ``default``: the solver's defaults (docs/cfd.md);
* ``gen1``: the first-generation solver's settings (``markers: ends``, ``ib_retraction: 2``,
  Crank-Nicolson, float64, 4 levels), whose forces sit on the paper's fit (the solver the first
  CFD trials ran on);
* ``gen1_box6``: the same boundary and scheme on the default 6-level box.

Each (cell, solver) writes ``docs/results/transfer/zero_shot/PRESET.AGENT.SOLVER.json`` when it
finishes (rerunning skips it; ``--force`` recomputes): per trial the low-order verdict and return
(the archived results.json), the CFD verdict, return, final distance to B and both trajectories;
provenance (commit, CPU, date, wall time, the solver settings). ``report`` writes
``docs/results/transfer/zero_shot.md`` from those files alone.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from aerorl import run_format as rf  # noqa: E402
from aerorl.errors import ConfigError, FileFormatError  # noqa: E402
from experiments import stats  # noqa: E402
from experiments.archive import cell_archive, machine_provenance, unpack  # noqa: E402

OUT = ROOT / "docs" / "results" / "transfer"
# the low-order cells retrained with their policies and networks (the study's archive of Tables
# 2-4 predates policy.pt): the transfer study's sources, archived like the study's cells
ARCHIVE = OUT / "source"
GEN1 = {"markers": "ends", "ib_retraction": 2.0, "diffusion": "crank_nicolson", "precision": "float64"}
SOLVERS = {"default": {}, "gen1": {**GEN1, "levels": 4}, "gen1_box6": GEN1}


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
    machine = machine_provenance()
    if commit:
        machine["commit"] = commit
    write_provenance(archive, preset, agent, results, machine)
    return dest


def result_path(cell: str, solver: str) -> Path:
    preset, agent = cell.split("/")
    return OUT / "zero_shot" / f"{preset}.{agent}.{solver}.json"


def cfd_config(cell_cfg, solver: str):
    """The cell's configuration with the CFD physics of conf/env/cfd.yaml (solver settings of
    ``solver``) in place of its low-order physics; the cell's task (and its test on B) kept."""
    from omegaconf import OmegaConf

    from aerorl.train import CONF_DIR

    env = OmegaConf.load(Path(CONF_DIR) / "env" / "cfd.yaml")
    env.task = cell_cfg.env.task
    env.test_sets = ["fixed"]
    for k, v in SOLVERS[solver].items():
        env.cfd.solver[k] = v
    cfg = OmegaConf.merge(cell_cfg, {})
    cfg.env = env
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


def zero_shot(cell: str, solver: str, archive: Path = ARCHIVE, log=print) -> dict:
    """Test every trial of archived cell ``cell`` on CFD Task 1 (see the module's doc)."""
    from omegaconf import OmegaConf

    from aerorl.envs.task import eval_set
    from aerorl.training import test_policy

    preset, agent_name = cell.split("/")
    src = cell_archive(archive, preset, agent_name)
    if not src.is_file():
        raise FileNotFoundError(f"no archived cell {cell}: {src} does not exist")
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        unpack(src, d)
        cell_cfg = OmegaConf.load(d / rf.CONFIG)
        members = int(cell_cfg.members)
        trials = [rf.member_dir(d, e, members) for e in range(members)]
        missing = [t for t in trials if not (t / rf.POLICY).is_file()]
        if missing:
            raise FileNotFoundError(f"{src}: {len(missing)} of {members} trials hold no {rf.POLICY} (archived before "
                                    "policies were; retrain the cell to test it)")
        lo = [rf.read_results(t / rf.RESULTS) for t in trials]
        cfg = cfd_config(cell_cfg, solver)
        task, agent = load_members(cfg, trials)
        targets = task.check_target(eval_set("fixed", task), "fixed").reshape(-1, 2)
        lo_paths = _low_order_paths(trials)
        log(f"{cell}: {members} policies on the CFD ({solver} solver), one batched solver")
        t0 = time.perf_counter()
        test = test_policy(agent, task, cfg.env, {"fixed": targets}, np.random.default_rng(0))["fixed"]
        wall = time.perf_counter() - t0
    tol = float(task.cfg.won_tolerance * task.rho0(targets[:1])[0])
    rows = []
    for e in range(members):
        path = np.asarray(test["paths"][e])
        rows.append({"member_seed": lo[e]["member_seed"], "low_order_won": bool(lo[e]["won"]),
                     "low_order_return": float(lo[e]["test_return"]), "cfd_won": bool(test["won"][e, 0]),
                     "cfd_return": float(test["return"][e, 0]),
                     "cfd_distance_to_B": float(np.hypot(*(path[-1, :2] - targets[0]))), "cfd_steps": int(len(path) - 1),
                     "cfd_path": np.round(path[:, :2], 7).tolist(), "low_order_path": lo_paths[e]})
    solver_cfg = OmegaConf.to_container(cfg.env.cfd.solver, resolve=True)
    machine = machine_provenance()
    return {"cell": cell, "solver": solver, "solver_settings": solver_cfg, "tolerance": tol, "target": targets[0].tolist(),
            "trials": rows, "commit": machine["commit"], "cpu": machine["cpu"],
            "date": time.strftime("%Y-%m-%d"), "wall_s": round(wall, 1)}


def _low_order_paths(trials: list[Path]) -> list:
    """Each trial's archived low-order test trajectory on B (x, y), or None."""
    out = []
    for t in trials:
        f = t / rf.TEST_TRAJECTORY
        if not f.is_file():
            out.append(None)
            continue
        eps = rf.read_test_trajectories(f).get("fixed")
        out.append(np.asarray(eps[0]["xy"]).tolist() if eps else None)
    return out


def save(cell: str, solver: str, data: dict) -> Path:
    f = result_path(cell, solver)
    f.parent.mkdir(parents=True, exist_ok=True)
    tmp = f.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, separators=(",", ":")) + "\n")
    os.replace(tmp, f)
    return f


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
                lo = np.asarray(t["low_order_path"]) / 0.01
                ax.plot(lo[:, 0], lo[:, 1], "--", color="0.6", lw=0.7)
            cf = np.asarray(t["cfd_path"]) / 0.01
            ax.plot(cf[:, 0], cf[:, 1], "-", color=col, lw=0.8)
        ax.plot([r["target"][0] / 0.01], [r["target"][1] / 0.01], "k*", ms=9)
        ax.set_title(f"{r['cell']} on the {r['solver']} CFD solver (dashed: low-order)", fontsize=8)
        ax.set_xlabel("x / c")
        ax.set_ylabel("y / c")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    dest.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(dest, dpi=110)
    plt.close(fig)


def report() -> str:
    files = sorted((OUT / "zero_shot").glob("*.json"))
    lines = ["# Low-order policies on the CFD, zero-shot (generated by `python -m experiments.transfer report`)", "",
             "Each trial's tested low-order policy flies CFD Task 1 once, deterministically. Won counts with "
             "95% Wilson intervals; misses: final distance to B in chords.", "",
             "| cell | CFD solver | won on the low-order model | won on the CFD | CFD won among low-order winners | "
             "mean absolute return change (low-order winners) | misses' distance to B [c] | largest low-order/CFD path gap, "
             "median [c] | commit | CPU | date | wall |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    results = [json.loads(f.read_text()) for f in files]
    for r in results:
        t = r["trials"]
        n = len(t)
        lo = sum(x["low_order_won"] for x in t)
        cf = sum(x["cfd_won"] for x in t)
        both = [x for x in t if x["low_order_won"]]
        kept = sum(x["cfd_won"] for x in both)
        dret = np.mean([abs(x["cfd_return"] - x["low_order_return"]) for x in both]) if both else float("nan")
        chord = 0.01
        miss = sorted(x["cfd_distance_to_B"] / chord for x in t if not x["cfd_won"])
        miss_txt = ", ".join(f"{m:.3f}" for m in miss) if miss else "-"
        lo_ci, cf_ci = stats.wilson(lo, n), stats.wilson(cf, n)
        lines.append(f"| {r['cell']} | {r['solver']} | {lo}/{n} [{lo_ci[0]:.2f}, {lo_ci[1]:.2f}] | {cf}/{n} "
                     f"[{cf_ci[0]:.2f}, {cf_ci[1]:.2f}] | {kept}/{len(both)} | {dret:.3f} | {miss_txt} | "
                     f"{np.nanmedian([path_gap(x) for x in t]) / chord:.3f} | {r['commit']} | "
                     f"{r['cpu']} | {r['date']} | {r['wall_s']:.0f} s |")
    for cell in sorted({r["cell"] for r in results}):
        res = [r for r in results if r["cell"] == cell]
        dest = OUT / "img" / f"zero_shot_{cell.replace('/', '_')}.png"
        figure(res, dest)
        lines.append(f"\n![{cell}: low-order and CFD test trajectories](img/{dest.name})")
    text = "\n".join(lines) + "\n"
    (OUT / "zero_shot.md").write_text(text)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.transfer", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="action", required=True)
    s = sub.add_parser("archive-source", help="archive a finished low-order ensemble run as a transfer source")
    s.add_argument("run_dir", type=Path)
    s.add_argument("cell", help="PRESET/AGENT, e.g. baseline/ddpg")
    s.add_argument("--commit", default=None, help="the commit the run trained with (default: the checkout's)")
    z = sub.add_parser("zero-shot", help="test archived low-order cells on CFD Task 1")
    z.add_argument("cells", nargs="+", help="archived cells PRESET/AGENT, e.g. baseline/sac")
    z.add_argument("--solver", choices=sorted(SOLVERS), action="append", help="CFD solver settings (repeatable; default: both)")
    z.add_argument("--archive", type=Path, default=ARCHIVE)
    z.add_argument("--force", action="store_true", help="recompute results that exist")
    sub.add_parser("report", help="write docs/results/transfer/zero_shot.md from the result files")
    a = ap.parse_args(argv)
    if a.action == "archive-source":
        try:
            print(f"written: {archive_source(a.run_dir, a.cell, a.commit)}")
        except FileNotFoundError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        return 0
    if a.action == "zero-shot":
        for cell in a.cells:
            if cell.count("/") != 1:
                ap.error(f"cell {cell!r}: PRESET/AGENT, e.g. baseline/sac")
        try:
            for solver in a.solver or ["gen1", "default", "gen1_box6"]:
                for cell in a.cells:
                    if result_path(cell, solver).exists() and not a.force:
                        print(f"{cell} on the {solver} solver: done ({result_path(cell, solver)})")
                        continue
                    print(f"written: {save(cell, solver, zero_shot(cell, solver, a.archive))}")
        except (FileNotFoundError, FileFormatError, ConfigError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    print(report())
    return 0


if __name__ == "__main__":
    sys.exit(main())

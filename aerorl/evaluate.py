"""Reload a run's policy and test it: ``python -m aerorl.evaluate RUN_DIR [--set NAME ...]``.

RUN_DIR is a single run's directory (or one ``member_XX`` directory of an ensemble run). The
tested policy (``policy.pt``: the final one for Task 1, the best one for Task 2) is run
deterministically on the run's test sets (or on the named sets: fixed, eval4, eval11,
random100, ood); won/lost and the returns are printed and ``test.png`` is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from aerorl import run_format as rf
from aerorl.agents import AGENTS
from aerorl.errors import FileFormatError
from aerorl.envs import make_task
from aerorl.envs.task import eval_set
from aerorl.plots import run_figure
from aerorl.tensorfile import load_tensors, require_keys
from aerorl.training import agent_kwargs, test_policy


def load_run(run_dir: Path):
    from omegaconf import OmegaConf

    cfg_file = rf.config_path(run_dir)
    if cfg_file is None or not (run_dir / rf.POLICY).exists():
        raise FileNotFoundError(f"{run_dir} is not a finished run directory (needs {rf.CONFIG} and {rf.POLICY})")
    cfg = OmegaConf.load(cfg_file)
    cfg.members = 1
    cfg.device = "cpu"
    task = make_task(cfg.env)
    agent = AGENTS[cfg.agent.name](task.obs_dim, task.act_dim, seed=int(cfg.seed), **agent_kwargs(cfg))
    policy = load_tensors(run_dir / rf.POLICY)
    require_keys(policy, ("actor",), run_dir / rf.POLICY)
    agent.load_actor_state(0, policy["actor"])
    return cfg, task, agent, policy


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m aerorl.evaluate", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--set", action="append", dest="sets", help="test set name (repeatable); default: the run's test sets")
    ap.add_argument("--seed", type=int, default=0, help="seed of the action noise, if the env has any")
    ap.add_argument("--out", type=Path, default=None, help="figure path (default RUN_DIR/test.png)")
    args = ap.parse_args(argv)
    try:
        cfg, task, agent, policy = load_run(args.run_dir)
    except (FileNotFoundError, KeyError, FileFormatError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    names = args.sets or list(cfg.env.test_sets)
    sets = {n: task.check_target(eval_set(n, task), f"--set {n}").reshape(-1, 2) for n in names}
    tests = test_policy(agent, task, cfg.env, sets, np.random.default_rng(args.seed))
    print(f"{cfg.agent.name} ({policy.get('policy', 'final')} policy of {args.run_dir}):")
    for n, t in tests.items():
        won, ret = t["won"][0], t["return"][0]
        verdict = "WON" if won.all() else "LOST"
        print(f"  {verdict}  {n}: {int(won.sum())}/{len(won)} targets reached, mean return {ret.mean():.2f}")
    first = tests[names[0]]
    T = len(first["targets"])
    out = args.out or args.run_dir / rf.TEST_FIGURE
    try:
        hist = rf.read_eval(args.run_dir / rf.EVAL) if (args.run_dir / rf.EVAL).exists() else None
    except FileFormatError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    run_figure(out, [np.array(p) for p in first["paths"][:T]], first["targets"], hist["steps"] if hist else [],
               hist["eval_return"] if hist else [], f"{cfg.agent.name}: {names[0]} {'WON' if first['won'][0].all() else 'LOST'}",
               task.cfg.chord, tolerance=task.cfg.won_tolerance * float(task.rho0(first["targets"][:1])[0]), won=first["won"][0])
    print(f"figure: {out}")
    return 0 if all(t["won"][0].all() for t in tests.values()) else 1


if __name__ == "__main__":
    sys.exit(main())

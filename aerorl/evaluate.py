"""Reload a run's policy and test it: ``python -m aerorl.evaluate RUN_DIR [--set NAME ...]``.

RUN_DIR is a single run's directory, one ``member_XX`` directory of an ensemble run, or an
ensemble run's top directory (then every member is evaluated in turn, each figure in its member
directory, and a last line counts the members that won). The tested policy (``policy.pt``: the final one for Task 1, the best one for Task 2) is run
deterministically on the run's test sets (or on the named sets: fixed, eval4, eval11,
random100, ood); won/lost and the returns are printed and ``test.png`` is written. A CFD run's
solver is a local server, or the one of ``--cfd-host``/``--cfd-port``: never the address in the run
directory's configuration (a run folder received from someone else cannot send ``$AERORL_CFD_TOKEN``
elsewhere).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from aerorl import run_format as rf
from aerorl.agents import AGENTS
from aerorl.cfd.client import CfdServerError
from aerorl.errors import ConfigError, FileFormatError
from aerorl.envs import make_task
from aerorl.envs.task import eval_set
from aerorl.plots import run_figure
from aerorl.training import agent_kwargs, test_policy
from aerorl.training.settings import take_user_keys


def load_run(run_dir: Path, cfd_server: dict | None = None):
    """(config, task, agent, policy) of a finished run directory. ``cfd_server``: the user's
    ``env.cfd.host``/``port`` (dotted keys; default none: a local server), which replace the run's
    own (a run folder does not choose where the CFD token goes; see USER_KEYS)."""
    from omegaconf import open_dict

    from aerorl.config_schema import validate

    cfg_file = rf.config_path(run_dir)
    if cfg_file is None or not (run_dir / rf.POLICY).exists():
        raise FileNotFoundError(f"{run_dir} is not a finished run directory (needs {rf.CONFIG} and {rf.POLICY}, "
                                f"or {rf.MEMBER_PREFIX}XX/ directories holding them)")
    cfg = rf.read_config(cfg_file)
    try:
        with open_dict(cfg):
            cfg.members = 1
            cfg.device = "cpu"
        validate(cfg, buffer=False)  # as saved by a training run: names a bad key; the networks must fit in memory
        with open_dict(cfg):
            note = take_user_keys(cfg, cfd_server or {})
    except ConfigError as err:
        raise ConfigError(f"{cfg_file} does not describe a run this aerorl can evaluate: {err}") from None
    except Exception as err:  # noqa: BLE001 - a configuration received from someone else (a key of the wrong type, ...)
        raise FileFormatError(cfg_file, f"not a run configuration ({type(err).__name__}: {str(err)[:300]})") from None
    if note:
        print(note + " (--cfd-host H --cfd-port P connects to a running server)", file=sys.stderr)
    task = make_task(cfg.env)
    agent = AGENTS[cfg.agent.name](task.obs_dim, task.act_dim, seed=int(cfg.seed), **agent_kwargs(cfg))
    policy = load_policy(run_dir / rf.POLICY, agent, 0)
    return cfg, task, agent, policy


def load_policy(path: Path, agent, member: int) -> dict:
    """Read the policy file ``path`` (:func:`aerorl.run_format.read_policy`) into member ``member``
    of ``agent``; the file's contents. FileFormatError naming the file if its actor does not fit the
    agent or is not finite."""
    policy = rf.read_policy(path)
    actor = policy["actor"]
    want = {k: tuple(v.shape[1:]) for k, v in agent.actor.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in actor.items()}
    if got != want:
        raise FileFormatError(path, f"its actor does not match the run's configuration: {got} instead of {want}")
    agent.load_actor_state(member, actor)
    return policy


def member_dirs(run_dir: Path) -> list[Path]:
    """The member directories of an ensemble run's top directory (none for any other directory)."""
    if (run_dir / rf.POLICY).exists():
        return []
    return sorted(d for d in run_dir.glob(rf.MEMBER_PREFIX + "[0-9]*") if d.is_dir() and (d / rf.POLICY).exists())


def evaluate_run(run_dir: Path, sets, seed: int, out: Path | None, label: str = "", cfd_server: dict | None = None) -> bool:
    """Test the policy of one run (or member) directory, print its verdicts, write its figure;
    whether every set was won. Raises FileNotFoundError, KeyError or FileFormatError on bad input."""
    cfg, task, agent, policy = load_run(run_dir, cfd_server)
    names = sets or list(cfg.env.test_sets)
    sets_xy = {n: task.check_target(eval_set(n, task), f"--set {n}").reshape(-1, 2) for n in names}
    hist = rf.read_eval(run_dir / rf.EVAL) if (run_dir / rf.EVAL).exists() else None
    tests = test_policy(agent, task, cfg.env, sets_xy, np.random.default_rng(seed))
    print(f"{label}{cfg.agent.name} ({policy.get('policy', 'final')} policy of {run_dir}):")
    for n, t in tests.items():
        won, ret = t["won"][0], t["return"][0]
        verdict = "WON" if won.all() else "LOST"
        print(f"  {verdict}  {n}: {int(won.sum())}/{len(won)} targets reached, mean return {ret.mean():.2f}")
    first = tests[names[0]]
    T = len(first["targets"])
    out = out or run_dir / rf.TEST_FIGURE
    run_figure(out, [np.array(p) for p in first["paths"][:T]], first["targets"], hist["steps"] if hist else [],
               hist["eval_return"] if hist else [], f"{cfg.agent.name}: {names[0]} {'WON' if first['won'][0].all() else 'LOST'}",
               task.cfg.chord, tolerance=task.cfg.won_tolerance * float(task.rho0(first["targets"][:1])[0]), won=first["won"][0])
    print(f"figure: {out}")
    return all(t["won"][0].all() for t in tests.values())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m aerorl.evaluate", description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--set", action="append", dest="sets", help="test set name (repeatable); default: the run's test sets")
    ap.add_argument("--seed", type=int, default=0, help="seed of the action noise, if the env has any")
    ap.add_argument("--out", type=Path, default=None,
                    help="figure path (default RUN_DIR/test.png); for an ensemble's top directory, a folder "
                         "receiving member_XX.png (default: each member's directory)")
    ap.add_argument("--cfd-host", default=None, help="a CFD run's solver: connect to the server at this address "
                    "(default: start a local one; the run directory's own env.cfd.host is never used)")
    ap.add_argument("--cfd-port", type=int, default=None, help="the port of --cfd-host")
    args = ap.parse_args(argv)
    if (args.cfd_host is None) != (args.cfd_port is None):
        ap.error("--cfd-host and --cfd-port go together")
    server = {"env.cfd.host": args.cfd_host, "env.cfd.port": args.cfd_port}
    members = member_dirs(args.run_dir)
    try:
        if not members:
            return 0 if evaluate_run(args.run_dir, args.sets, args.seed, args.out, cfd_server=server) else 1
        if args.out is not None:
            args.out.mkdir(parents=True, exist_ok=True)
        won = []
        for i, d in enumerate(members):
            out = None if args.out is None else args.out / f"{d.name}.png"
            won.append(evaluate_run(d, args.sets, args.seed, out, label=f"[{d.name}, {i + 1}/{len(members)}] ", cfd_server=server))
    except (OSError, KeyError, FileFormatError, ConfigError, CfdServerError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"ensemble of {len(members)} members in {args.run_dir}: {sum(won)}/{len(members)} won every test set")
    return 0 if all(won) else 1


if __name__ == "__main__":
    sys.exit(main())

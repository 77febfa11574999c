"""How often does each trained policy reach B under action noise? The sigma rows of Table 4 test one
noisy episode per trial, so a trial's won/lost is a draw; this re-tests every member of an ensemble
run on many noisy episodes of its fixed target, in three noise modes:

- ``trained``: the run's own noise (std ``env.action_noise * pitch_rate_max``, added to the pitch
  rate after the policy's action is clipped, as in training and test);
- ``clipped``: the same noise, the noisy pitch rate clipped back into [-pitch_rate_max, pitch_rate_max];
- ``none``: no noise (every episode is the same, so its win fraction is 0 or 1).

``python -m experiments.noise_robustness RUN_DIR [RUN_DIR ...] [--episodes 200]`` prints, per run,
each member's win fraction per mode and their sum (the expected won/20 of a single noisy test).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from aerorl.envs import make_physics
from aerorl.envs.batch import GliderBatch
from aerorl.envs.task import eval_set
from aerorl.evaluate import load_run
from aerorl.training.rollout import Rollout

MODES = ("trained", "clipped", "none")


def clip_pitch_rate(physics, bound: float):
    """Make ``physics.advance`` clip the pitch rate it is given into [-bound, bound] (the ``clipped`` mode)."""
    advance = physics.advance
    physics.advance = lambda beta_dot, mask=None: advance(np.clip(beta_dot, -bound, bound), mask)
    return physics


def win_fractions(run_dir: Path, episodes: int, modes=MODES, seed: int = 0) -> list[float]:
    """Per mode, the fraction of ``episodes`` episodes on the run's first test target that reach B
    (the run's policy loaded once)."""
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise ValueError(f"mode: one of {MODES}, got {bad}")
    cfg, task, agent, _ = load_run(run_dir)
    target = eval_set(str(cfg.env.test_sets[0]), task).reshape(-1, 2)[:1]
    return [_fraction(cfg, task, agent, target, episodes, m, seed) for m in modes]


def win_fraction(run_dir: Path, episodes: int, mode: str, seed: int = 0) -> float:
    """Fraction of ``episodes`` episodes on the run's first test target that reach B, in one mode."""
    return win_fractions(run_dir, episodes, [mode], seed)[0]


def _fraction(cfg, task, agent, target, episodes: int, mode: str, seed: int) -> float:
    noise = 0.0 if mode == "none" else float(cfg.env.action_noise)
    physics = make_physics(cfg.env, episodes)
    if mode == "clipped":
        clip_pitch_rate(physics, task.cfg.pitch_rate_max)
    env = GliderBatch(task, physics, episodes, noise, np.random.default_rng(seed))
    rollout = Rollout(env, members=1)
    rollout.start(np.arange(episodes), np.repeat(target, episodes, axis=0))
    rollout.run(agent)
    env.close()
    return float(np.mean(rollout.won()))


def members(run_dir: Path) -> list[Path]:
    """The member directories of an ensemble run (or the run itself)."""
    found = sorted(p for p in run_dir.glob("member_*") if (p / "policy.pt").exists())
    return found or [run_dir]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.noise_robustness", description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="+", help="ensemble run directories (e.g. runs/study/sigma_020/td3)")
    ap.add_argument("--episodes", type=int, default=200, help="noisy episodes per member and mode (default 200)")
    ap.add_argument("--modes", default=",".join(MODES), help=f"comma-separated, of {MODES}")
    args = ap.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    bad = [m for m in modes if m not in MODES]
    if bad or args.episodes < 1:
        print(f"error: --modes takes {MODES} (got {bad}); --episodes >= 1 (got {args.episodes})", file=sys.stderr)
        return 2
    for run in args.runs:
        ms = members(run)
        fr = np.array([win_fractions(m, args.episodes, modes, seed=i) for i, m in enumerate(ms)])
        print(f"{run}: win fraction over {args.episodes} episodes per member ({' / '.join(modes)})")
        for m, f in zip(ms, fr):
            print(f"  {m.name}: " + " / ".join(f"{v:.3f}" for v in f))
        print("  expected won/%d: " % len(ms) + " / ".join(f"{v:.1f}" for v in fr.sum(axis=0)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

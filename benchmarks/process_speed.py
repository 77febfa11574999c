"""Whole training processes: ``python -m aerorl.train`` with an E-member ensemble against one Stable-Baselines3 process.

    python benchmarks/process_speed.py [--agent sac] [--members 20] [--episodes 60] [--repeats 3]

What is measured: the wall time of each process from its start to its exit, so that everything a
user waits for counts: Python's start-up and imports, composing the configuration, the training
episodes with one deterministic evaluation episode after each, checkpoints, TensorBoard, and, for
ours, the final test of every member and its outputs (results.json, policy.pt, networks.pt, the
members' run.png figures). Both run with one thread (``threads=1``; OMP_NUM_THREADS=1 for both).

- ours: ``python -m aerorl.train agent=AGENT members=E episodes=N threads=1 progress=false seed=REP``
  with conf/'s defaults otherwise (the paper's settings, as in benchmarks/train_speed.py).
- peer: a process that imports stable-baselines3, trains the same agent for N episodes with the
  settings of benchmarks/train_speed.py (``learn_sb3``: an evaluation episode after each training
  episode) and then plays one deterministic test episode.

Reported per repeat and as medians (repeats interleaved, ours first): environment steps of training
per second of process wall time (ours: summed over the E members, from their results.json; the
peer: its ``num_timesteps``), and the ratio ours / peer of the same repeat; the same ratio per
second of CPU time (user + system: on a shared machine it moves less with the load than wall time
does; with one thread each the two agree on a quiet one); and the ratio of training episodes per
second (E N against N episodes). Written to benchmarks/results/process_speed.md.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

from train_speed import publish, sb3_version  # noqa: E402

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


def cpu_of_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed(cmd: list, cwd: Path) -> tuple[float, float]:
    """(wall, CPU) seconds of ``cmd`` from its start to its exit (CPU: user + system of it and the
    children it waited for); its output is shown only if it fails."""
    c0, t0 = cpu_of_children(), time.perf_counter()
    p = subprocess.run(cmd, cwd=cwd, env=ENV, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t0, cpu_of_children() - c0
    if p.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({p.returncode}):\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return wall, cpu


def run_ours(agent: str, members: int, episodes: int, seed: int) -> tuple[float, float, int, float]:
    """(wall s, CPU s, training steps summed over the members, the training loop's s: results.json's
    wall_time) of one ``python -m aerorl.train`` process."""
    with tempfile.TemporaryDirectory(prefix="aerorl_process_") as d:
        run = Path(d) / "run"
        wall, cpu = timed([sys.executable, "-m", "aerorl.train", f"agent={agent}", f"members={members}", f"episodes={episodes}",
                      "threads=1", "progress=false", f"seed={seed}", f"hydra.run.dir={run}"], ROOT)
        files = sorted(run.glob("member_*/results.json")) or [run / "results.json"]
        res = [json.loads(f.read_text()) for f in files]
        if len(res) != members:
            sys.exit(f"{run}: {len(res)} results.json for {members} members")
        return wall, cpu, int(sum(r["steps"] for r in res)), max(float(r["wall_time"]) for r in res)


def run_peer(agent: str, episodes: int, seed: int) -> tuple[float, float, int, float]:
    """(wall s, CPU s, training steps, seconds in ``learn``) of one stable-baselines3 process (this
    file with --peer-process)."""
    with tempfile.TemporaryDirectory(prefix="aerorl_process_") as d:
        out = Path(d) / "steps.json"
        wall, cpu = timed([sys.executable, str(Path(__file__).resolve()), "--peer-process", agent, "--episodes", str(episodes),
                      "--seed", str(seed), "--steps-file", str(out)], ROOT)
        got = json.loads(out.read_text())
        return wall, cpu, int(got["steps"]), float(got["learn_s"])


def peer_process(agent: str, episodes: int, seed: int, steps_file: str) -> None:
    """The peer's whole job: train (evaluating after each episode), then one deterministic test episode."""
    import gymnasium as gym
    import torch

    import aerorl  # noqa: F401  (registers the Gymnasium ids)
    from train_speed import learn_sb3

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    model, _ = learn_sb3(agent, episodes, seed)
    learn_s = time.perf_counter() - t0
    env = gym.make("aerorl/GliderFixedTarget-v0")
    obs, _ = env.reset(seed=seed + 20_000)
    done = False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, term, trunc, _ = env.step(action)
        done = term or trunc
    Path(steps_file).write_text(json.dumps({"steps": int(model.num_timesteps), "learn_s": learn_s}))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agent", default="sac", choices=["sac", "td3", "ddpg"])
    ap.add_argument("--members", type=int, default=20, help="ensemble size of ours (default 20)")
    ap.add_argument("--episodes", type=int, default=60, help="training episodes of every process (default 60)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "process_speed.md"))
    ap.add_argument("--peer-process", choices=["sac", "td3", "ddpg"], help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--steps-file", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.peer_process:
        peer_process(args.peer_process, args.episodes, args.seed, args.steps_file)
        return
    if args.members < 1 or args.episodes < 10 or args.repeats < 1:
        ap.error("--members >= 1, --episodes >= 10 and --repeats >= 1")
    version = sb3_version()
    if version is None:
        ap.error("stable-baselines3 is not installed (pip install stable-baselines3): it is the peer of this benchmark")

    rows, loops = [], []  # (ours wall, ours CPU, ours steps, peer wall, peer CPU, peer steps); (ours loop, peer learn)
    t_start = time.perf_counter()
    for rep in range(args.repeats):
        *ours, ours_loop = run_ours(args.agent, args.members, args.episodes, rep)
        print(f"rep {rep}: ours E={args.members}: {ours[0]:.1f} s ({ours[1]:.1f} s CPU, training loop {ours_loop:.1f} s), "
              f"{ours[2]:,} member-steps", flush=True)
        *peer, peer_learn = run_peer(args.agent, args.episodes, rep)
        print(f"rep {rep}: SB3: {peer[0]:.1f} s ({peer[1]:.1f} s CPU, learn {peer_learn:.1f} s), {peer[2]:,} steps", flush=True)
        rows.append((*ours, *peer))
        loops.append((ours_loop, peer_learn))
    elapsed = time.perf_counter() - t_start

    E, N = args.members, args.episodes
    # per repeat: ours / peer of training steps per second of wall time, of CPU time, and of episodes per wall second
    ratios = [((os_ / ow) / (ps / pw), (os_ / oc) / (ps / pc), (E * N / ow) / (N / pw)) for ow, oc, os_, pw, pc, ps in rows]
    lines = ["| repeat | ours wall (CPU) [s] | ours member-steps | SB3 wall (CPU) [s] | SB3 steps "
             "| steps/s ours / SB3, wall | the same, CPU time | episodes/s ours / SB3, wall |", "|" + "---|" * 8]
    for rep, ((ow, oc, os_, pw, pc, ps), r) in enumerate(zip(rows, ratios)):
        lines.append(f"| {rep} | {ow:.1f} ({oc:.1f}) | {os_:,} | {pw:.1f} ({pc:.1f}) | {ps:,} | {r[0]:.2f}x | {r[1]:.2f}x | {r[2]:.2f}x |")
    med = statistics.median
    lines.append(f"| median | {med(r[0] for r in rows):.1f} ({med(r[1] for r in rows):.1f}) | "
                 f"| {med(r[3] for r in rows):.1f} ({med(r[4] for r in rows):.1f}) | "
                 f"| **{med(r[0] for r in ratios):.2f}x** | {med(r[1] for r in ratios):.2f}x | {med(r[2] for r in ratios):.2f}x |")
    ow, pw = med(r[0] for r in rows), med(r[3] for r in rows)
    ol, pl = med(x[0] for x in loops), med(x[1] for x in loops)
    lines += ["", "Where a process's wall time goes (medians):", "",
              "| process | training | the rest (start-up, final test, outputs) |", "|---|---|---|", f"| ours | {ol:.1f} s ({100 * ol / ow:.0f}%; the training loop, results.json's wall_time) "
              f"| {ow - ol:.1f} s ({100 * (ow - ol) / ow:.0f}%) |",
              f"| SB3 | {pl:.1f} s ({100 * pl / pw:.0f}%; learn()) | {pw - pl:.1f} s ({100 * (pw - pl) / pw:.0f}%) |"]
    table = "\n".join(lines)
    settings = (f"{N} training episodes per process, one thread each, {args.repeats} repeats interleaved (median); "
                f"process wall time from start to exit; total benchmark time {elapsed:.0f} s")
    publish(f"Whole training processes: {args.agent.upper()} E={E} against one stable-baselines3 process",
            "process_speed.py", argv, f"stable-baselines3 {version}", settings, table, args.out)


if __name__ == "__main__":
    main()

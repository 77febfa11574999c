"""Training speed, evaluation included: aerorl's trainer (E = 1 and an E-member ensemble) vs Stable-Baselines3.

    python benchmarks/train_speed.py [--threads 1 2] [--agents sac td3 ddpg] [--members 1 20]
                                     [--hidden 32,32 128,128,128] [--peer | --no-peer] [--episodes N] [--repeats R]

What is measured (all in this one process, repeats interleaved so that load drift on a shared
machine hits every contender alike):

- ours, E = 1: ``aerorl.trainer.Trainer`` on a Hydra compose of ``conf/`` (the paper's settings:
  SAC/TD3/DDPG, MLP [32, 32], batch 64, Adam 1e-3, buffer 500k, 8 warm-up episodes, one gradient
  step per environment step, one deterministic evaluation episode after every training episode).
  Steady state: environment steps per second of wall time from the first gradient step after
  warm-up to the end of the training loop (after the last evaluation), so evaluation episodes,
  TensorBoard logging and all per-tick overheads of the trainer are included; checkpoints, the
  final test and the plots are not.
- ours, E > 1 (``--members``): the same trainer with E members; aggregate member steps per second
  (sum over members) over the window in which every member is past warm-up and none has finished.
- peer: stable-baselines3 SAC/TD3/DDPG on ``gymnasium.make("aerorl/GliderFixedTarget-v0")`` with
  the same settings (net_arch [32, 32], batch 64, lr 1e-3, gamma 0.99, tau 0.005, buffer 500k,
  train_freq 1, gradient_steps 1, learning_starts 900 ~ 8 episodes; SAC ent_coef "auto" with target
  entropy -1; TD3 policy noise 0.2 clip 0.5 delay 2; TD3/DDPG NormalActionNoise(0, 0.05)) and an
  evaluation callback that plays one deterministic episode on a separate env at the end of every
  training episode. Same window (first episode end with learning on, to the last episode end).
  The peer is optional (``pip install stable-baselines3``); without it, it is skipped with a message.

- ``--hidden``: ours with other network sizes (the hidden layers of actor and critics, as Table 2's
  NN^{LxN} rows); every size is a row of its own, interleaved with the others in each repeat, and
  its steps/s is also given relative to the first size of the list (the peer keeps [32, 32]).

Reported: medians over the repeats (and the range), ratios within the same run (median over repeats
of ours / peer of the same repeat), per torch thread count. The table is printed and written to
``benchmarks/results/train_speed.md`` with the machine and the date.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import aerorl  # noqa: E402, F401  (registers the Gymnasium ids)

WARMUP_EPISODES = 8
LEARNING_STARTS = 900  # SB3: ~ 8 episodes of the glider task


# ----------------------------------------------------------------------------------------- ours
def compose(agent: str, members: int, episodes: int, threads: int, seed: int, hidden: tuple | None = None):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir

    from aerorl.config_schema import register_configs

    register_configs()  # the dataclasses' defaults, which conf/ selects
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return hydra_compose("config", overrides=[
            f"agent={agent}", f"members={members}", f"episodes={episodes}", f"warmup_episodes={WARMUP_EPISODES}",
            "checkpoint_every=0", "progress=false", f"threads={threads}", f"seed={seed}", "device=cpu"]
            + ([f"agent.hidden_sizes=[{','.join(map(str, hidden))}]"] if hidden else []))


def run_ours(agent: str, members: int, episodes: int, threads: int, seed: int, hidden: tuple | None = None) -> float:
    """Steady-state member steps per second of the trainer (aggregate over members), evaluation included.

    The window opens at the first gradient step at which every member is past warm-up and closes
    at the first gradient step at which a member has finished its episodes (or, E = 1, when the
    training loop ends, after the last evaluation). Only the agent's public ``update`` and the
    trainer's ``episode``/``env_steps`` counters are looked at.
    """
    from aerorl.trainer import Trainer

    cfg = compose(agent, members, episodes, threads, seed, hidden)
    with tempfile.TemporaryDirectory(prefix="aerorl_bench_") as d:
        tr = Trainer(cfg, d, progress=False)
        marks = {}
        update = tr.agent.update

        def mark(key):
            if key not in marks:
                marks[key] = (time.perf_counter(), int(np.sum(tr.env_steps)))

        def timed_update(batch, mask=None):
            if np.min(tr.episode) >= WARMUP_EPISODES:
                mark("start")
            if np.max(tr.episode) >= episodes:
                mark("end")
            return update(batch, mask)

        def finish():
            mark("end")
            return []  # the final test, plots and outputs are not part of the training loop

        tr.agent.update = timed_update
        tr.finish = finish
        tr.run()
    (t0, s0), (t1, s1) = marks["start"], marks["end"]
    return (s1 - s0) / (t1 - t0)


# ----------------------------------------------------------------------------------------- peer
def sb3_version() -> str | None:
    try:
        import stable_baselines3
    except ImportError:
        return None
    return stable_baselines3.__version__


def run_sb3(agent: str, episodes: int, seed: int) -> float:
    """Steady-state steps per second of stable-baselines3 with a per-episode deterministic evaluation."""
    cb = learn_sb3(agent, episodes, seed)[1]
    (t0, s0), (t1, s1) = cb.marks["start"], cb.marks["end"]
    return (s1 - s0) / (t1 - t0)


def learn_sb3(agent: str, episodes: int, seed: int):
    """stable-baselines3's ``agent`` trained for ``episodes`` episodes with the settings above, one
    deterministic evaluation episode after each; returns the model and the callback (its ``marks``:
    (time, steps) at the first evaluation after warm-up and at the last)."""
    import gymnasium as gym
    from stable_baselines3 import DDPG, SAC, TD3
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise

    env = gym.make("aerorl/GliderFixedTarget-v0")
    eval_env = gym.make("aerorl/GliderFixedTarget-v0")
    act_dim = env.action_space.shape[0]
    common = dict(learning_rate=1e-3, buffer_size=500_000, learning_starts=LEARNING_STARTS, batch_size=64,
                  tau=0.005, gamma=0.99, train_freq=1, gradient_steps=1, policy_kwargs=dict(net_arch=[32, 32]),
                  device="cpu", seed=seed, verbose=0)
    noise = NormalActionNoise(np.zeros(act_dim), 0.05 * np.ones(act_dim))
    if agent == "sac":
        model = SAC("MlpPolicy", env, ent_coef="auto", target_entropy=-float(act_dim), **common)
    elif agent == "td3":
        model = TD3("MlpPolicy", env, action_noise=noise, policy_delay=2, target_policy_noise=0.2,
                    target_noise_clip=0.5, **common)
    else:
        model = DDPG("MlpPolicy", env, action_noise=noise, **common)

    class EvalEveryEpisode(BaseCallback):
        """One deterministic episode on a separate env whenever a training episode ends."""

        def __init__(self):
            super().__init__()
            self.episodes, self.marks = 0, {}

        def _on_step(self) -> bool:
            if not self.locals["dones"][0]:
                return True
            obs, _ = eval_env.reset(seed=seed + 10_000 + self.episodes)
            done = False
            while not done:
                action, _ = self.model.predict(obs, deterministic=True)
                obs, _, term, trunc, _ = eval_env.step(action)
                done = term or trunc
            self.episodes += 1
            now = time.perf_counter()
            if "start" not in self.marks and self.episodes >= WARMUP_EPISODES and self.num_timesteps > LEARNING_STARTS:
                self.marks["start"] = (now, self.num_timesteps)
            if self.episodes >= episodes:
                self.marks["end"] = (now, self.num_timesteps)
                return False
            return True

    cb = EvalEveryEpisode()
    model.learn(total_timesteps=10**9, callback=cb)
    env.close()
    eval_env.close()
    return model, cb


# ----------------------------------------------------------------------------------------- report
def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} logical CPUs, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}, torch {torch.__version__}")


def fmt(xs: list[float]) -> str:
    if not xs:
        return "-"
    return f"{statistics.median(xs):,.0f} ({min(xs):,.0f}-{max(xs):,.0f})"


def ratio(xs: list[float]) -> str:
    return f"{statistics.median(xs):.2f}x" if xs else "-"


def publish(title: str, script: str, argv, peer: str, settings: str, table: str, out) -> None:
    """Print the table and write the report (markdown: the title, date, machine, peer, command and
    settings, then the table) to ``out``."""
    now = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    args = " ".join(sys.argv[1:] if argv is None else argv)
    md = (f"# {title}\n\n- date: {now}\n- machine: {machine()}\n- peer: {peer}\n"
          f"- command: `python benchmarks/{script} {args}`\n- settings: {settings}\n\n{table}\n")
    print()
    print(table)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(md)
    print(f"\nwritten to {out}")


def hidden_sizes(text: str) -> tuple:
    """``128,128,128`` -> (128, 128, 128): the hidden layers of one network size."""
    try:
        sizes = tuple(int(x) for x in text.split(","))
    except ValueError:
        sizes = ()
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of layer widths >= 1")
    return sizes


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--agents", nargs="+", default=["sac", "td3", "ddpg"], choices=["sac", "td3", "ddpg"])
    ap.add_argument("--members", type=int, nargs="+", default=[1, 20],
                    help="ensemble sizes of ours (1: single seed); E > 1 reports aggregate member steps/s")
    peer = ap.add_mutually_exclusive_group()
    peer.add_argument("--peer", dest="peer", action="store_true", default=None,
                      help="require the stable-baselines3 peer (default: run it if installed)")
    peer.add_argument("--no-peer", dest="peer", action="store_false")
    ap.add_argument("--hidden", type=hidden_sizes, nargs="+", metavar="N,N[,N]",
                    help="network sizes of ours, each a row (default: conf/'s, [32, 32]); e.g. 128,128 128,128,128")
    ap.add_argument("--episodes", type=int, default=20,
                    help=f"training episodes per run, the first {WARMUP_EPISODES} being warm-up (default 20)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "train_speed.md"))
    ap.add_argument("--resume-log", metavar="FILE",
                    help="the printed output of an interrupted run with the same options: its measurements are kept, "
                         "only the missing ones are run")
    args = ap.parse_args(argv)
    if args.episodes < WARMUP_EPISODES + 2:
        ap.error(f"--episodes must be at least {WARMUP_EPISODES + 2}")

    version = sb3_version()
    use_peer = args.peer is not False and version is not None
    if version is None:
        msg = "stable-baselines3 is not installed (pip install stable-baselines3): the peer is skipped"
        if args.peer:
            ap.error(msg)
        print(msg)

    done = {}  # (threads, agent, rep, contender) -> steps/s, from --resume-log
    if args.resume_log:
        pat = re.compile(r"threads=(\d+) (\w+) rep (\d+): (ours E=\d+(?: h=[\d,]+)?|SB3): ([\d,.]+)")
        for line in Path(args.resume_log).read_text().splitlines():
            m = pat.match(line)
            if m:
                key = (int(m[1]), m[2], int(m[3]), "sb3" if m[4] == "SB3" else m[4])
                done[key] = float(m[5].replace(",", ""))
    sizes = args.hidden or [None]  # None: conf/'s network
    label = {h: "" if h is None else " h=" + ",".join(map(str, h)) for h in sizes}
    results = {}  # (threads, agent, contender) -> list of steps/s
    t_start = time.perf_counter()
    for threads in args.threads:
        for agent in args.agents:
            for rep in range(args.repeats):
                seed = rep
                contenders = [(f"ours E={E}{label[h]}", E, h) for h in sizes for E in args.members]
                contenders += [("sb3", 1, None)] if use_peer else []
                for who, E, h in contenders:
                    v = done.get((threads, agent, rep, who))
                    if v is None:
                        torch.set_num_threads(threads)
                        v = run_sb3(agent, args.episodes, seed) if who == "sb3" else \
                            run_ours(agent, E, args.episodes, threads, seed, h)
                    results.setdefault((threads, agent, who), []).append(v)
                    unit = "steps/s" if who == "sb3" else "member-steps/s"
                    print(f"threads={threads} {agent} rep {rep}: {'SB3' if who == 'sb3' else who}: {v:,.0f} {unit}", flush=True)
    elapsed = time.perf_counter() - t_start

    header = ["threads", "agent"] + (["hidden"] if args.hidden else []) + [
        f"ours E={E} steps/s" if E == 1 else f"ours E={E} member-steps/s (aggregate)" for E in args.members]
    if len(sizes) > 1:
        header += [f"E={E} / {list(sizes[0])}" for E in args.members]
    if use_peer:
        header += ["SB3 steps/s"] + [f"E={E} / SB3" for E in args.members]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for threads in args.threads:
        for agent in args.agents:
            for h in sizes:
                ours = {E: results[(threads, agent, f"ours E={E}{label[h]}")] for E in args.members}
                row = [str(threads), agent] + ([str(list(h))] if args.hidden else []) + [fmt(ours[E]) for E in args.members]
                if len(sizes) > 1:  # per repeat, against the first size of the same repeat
                    first = {E: results[(threads, agent, f"ours E={E}{label[sizes[0]]}")] for E in args.members}
                    row += [ratio([o / f for o, f in zip(ours[E], first[E])]) for E in args.members]
                if use_peer:
                    peer_v = results[(threads, agent, "sb3")]
                    row.append(fmt(peer_v))
                    row += [ratio([o / p for o, p in zip(ours[E], peer_v)]) for E in args.members]
                lines.append("| " + " | ".join(row) + " |")
    table = "\n".join(lines)
    peer_line = f"stable-baselines3 {version}" if use_peer else "peer skipped (stable-baselines3 not installed or --no-peer)"
    settings = (f"{args.episodes} episodes per run ({WARMUP_EPISODES} warm-up), steady-state window after warm-up, "
                f"{args.repeats} repeats (median, range in parentheses), ratios = median over repeats of ours / SB3 "
                f"of the same repeat{' (and of ours / ours with the first network size)' if len(sizes) > 1 else ''}; "
                f"total benchmark time {elapsed:.0f} s{' (plus the resumed measurements)' if done else ''}")
    publish("Training speed, evaluation included", "train_speed.py", argv, peer_line, settings, table, args.out)


if __name__ == "__main__":
    main()

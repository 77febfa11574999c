"""How many seeds a CFD job should train together: the cost of a Task 1 CFD training per plate
control step, for jobs of 1 to 5 members (each job one process, its training plates on one solver
server and its evaluation plates on another), on the training grid c50.

    taskset -c 0 env OMP_NUM_THREADS=1 python benchmarks/cfd_job_size.py [--members 1 2 3 4 5]
        [--episodes 4] [--repeats 1] [--agent sac] [--json out.json]

Each arm is a real run of ``+experiment=cfd members=K episodes=E`` (warm-up 1 episode, so gradient
steps are timed too; start-up, tests and outputs included) in this process, with the initial flow
already cached (a first untimed run computes it). Timed: the whole run, over the plate control
steps it made (every training and evaluation plate counted each time it is stepped). The arms alternate ``--repeats`` times;
medians are reported with the CPU, with the projection of a 500-episode trial: the plate control
steps of an archived-like trial (``--trial-steps``, 118,000: 500 training and 500 evaluation
episodes of 118 steps on average) times the measured cost, per trial and per job of K trials on
one core.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments.archive import machine_provenance  # noqa: E402

TRIAL_STEPS = 118_000


def one_run(members: int, episodes: int, agent: str, out: Path, seed: int = 0) -> dict:
    """Train once, in this process (its solver servers inherit this process's core); the run's wall
    time and the plate control steps it made (training and evaluation plates, counted as stepped)."""
    from hydra import compose, initialize_config_dir

    from aerorl.train import CONF_DIR
    from aerorl.trainer import Trainer

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=cfd", f"agent={agent}", f"members={members}", f"seed={seed}",
                                           f"episodes={episodes}", "warmup_episodes=1", "checkpoint_every=0",
                                           "progress=false"])
    trainer = Trainer(cfg, out / f"m{members}_s{seed}_{time.monotonic_ns()}")
    counted = {"plate_steps": 0, "first": None, "last": None}
    for batch in (trainer.train_env, trainer.eval_env):
        def step(action, mask=None, _step=batch.step, n=batch.n):
            if counted["first"] is None:
                counted["first"] = time.perf_counter()
            counted["plate_steps"] += n if mask is None else int(sum(bool(m) for m in mask))
            out = _step(action, mask)
            counted["last"] = time.perf_counter()
            return out
        batch.step = step
    t0 = time.perf_counter()
    trainer.run()
    return {"run_wall": time.perf_counter() - t0, "wall": counted["last"] - counted["first"],
            "plate_steps": counted["plate_steps"]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--members", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--agent", default="sac")
    ap.add_argument("--trial-steps", type=int, default=TRIAL_STEPS)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="aerorl_job_size_"))
    t0 = time.perf_counter()
    one_run(1, 1, a.agent, tmp)  # the initial flow, if not cached yet; not timed
    print(f"warm-up run: {time.perf_counter() - t0:.0f} s", flush=True)
    res = {"cpu": machine_provenance()["cpu"], "date": time.strftime("%Y-%m-%d"), "agent": a.agent,
           "episodes": a.episodes, "grid": "c50", "ms_per_plate_step": {}, "runs": {str(k): [] for k in a.members}}
    for r in range(a.repeats):
        for k in a.members:
            x = one_run(k, a.episodes, a.agent, tmp, seed=r)
            res["runs"][str(k)].append(x)
            print(f"repeat {r + 1}, {k} member(s): {x['wall']:.1f} s for {x['plate_steps']} plate control steps, "
                  f"{1e3 * x['wall'] / x['plate_steps']:.1f} ms each (whole run {x['run_wall']:.1f} s)", flush=True)
    print(f"CPU: {res['cpu']}; agent {a.agent}; {a.episodes} episodes per run; training grid c50")
    print("| members per job | ms per plate control step (median) | plate steps per second per core | "
          "h per 500-episode trial | h per job of K trials on one core |")
    print("|---|---|---|---|---|")
    for k in a.members:
        ms = statistics.median(1e3 * x["wall"] / x["plate_steps"] for x in res["runs"][str(k)])
        res["ms_per_plate_step"][str(k)] = ms
        trial_h = a.trial_steps * ms / 1e3 / 3600
        print(f"| {k} | {ms:.1f} | {1e3 / ms:.0f} | {trial_h:.2f} | {k * trial_h:.2f} |")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

"""How many seeds a CFD job should train together: the cost of a CFD training per plate control
step, for jobs of 1 to 5 members (each job one process, its training plates on one solver server
and its evaluation plates on another), on the training grid c50.

    taskset -c 0 env OMP_NUM_THREADS=1 python benchmarks/cfd_job_size.py [--members 1 2 3 4 5]
        [--episodes 4] [--repeats 1] [--agent sac] [--experiment cfd | bvar_cfd] [--json out.json]

``--experiment``: Table 4's CFD row (``cfd``, Task 1: one evaluation plate per member, on B) or
Table 5's Bvar^CFD (``bvar_cfd``, Task 2: four evaluation plates per member, the points of eval4).
Each arm is a real run of ``+experiment=EXPERIMENT members=K episodes=E`` (warm-up 1 episode, so
gradient steps are timed too; start-up, tests and outputs included) in this process, with the
initial flow already cached (a first untimed run computes it). Timed: the whole run, over the
plate control steps it made (every training and evaluation plate counted each time it is
stepped). The arms alternate ``--repeats`` times; medians are reported with the CPU, with the
projection of a 500-episode trial: the plate control steps of an archived-like trial
(``--trial-steps``; default: 500 training episodes of 118 steps on average, 103 on Task 2, after
each one evaluation episode per evaluation plate, then the final test: 118,118 for ``cfd``,
270,066 for ``bvar_cfd``) times the measured cost, per trial and per job of K trials on one core.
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

EPISODES = 500  # a trial of the study
# Mean control steps of an episode: Task 1, the archived CFD trials; Task 2, the 60,000 training
# episodes of the Bvar^LO sources (docs/results/transfer/source/bvar_lo: 101.7-103.6 per agent).
STEPS_PER_EPISODE = {"cfd": 118, "bvar_cfd": 103}
EVAL_PLATES = {"cfd": 1, "bvar_cfd": 4}  # evaluation episodes after each training episode, per member
# A trial's final test, in episodes: Task 1, B; Task 2, conf/env/cfd_variable.yaml's test sets
# (eval4, random100, eval11, ood, fixed). The timed runs test on eval4 only (Task 2), which a
# 4-episode run would otherwise spend most of its time on.
TEST_PLATES = {"cfd": 1, "bvar_cfd": 4 + 100 + 11 + 6 + 1}
RUN_OVERRIDES = {"cfd": [], "bvar_cfd": ["env.test_sets=[eval4]"]}


def trial_steps(experiment: str) -> int:
    """Plate control steps of one 500-episode trial: each training episode and its evaluations,
    then the final test."""
    per_episode = STEPS_PER_EPISODE[experiment]
    return per_episode * (EPISODES * (1 + EVAL_PLATES[experiment]) + TEST_PLATES[experiment])


def one_run(members: int, episodes: int, agent: str, out: Path, seed: int = 0, experiment: str = "cfd") -> dict:
    """Train once, in this process (its solver servers inherit this process's core); the run's wall
    time and the plate control steps it made (training and evaluation plates, counted as stepped)."""
    from hydra import compose, initialize_config_dir

    from aerorl.train import CONF_DIR
    from aerorl.trainer import Trainer

    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=[f"+experiment={experiment}", f"agent={agent}", f"members={members}", f"seed={seed}",
                                           f"episodes={episodes}", "warmup_episodes=1", "checkpoint_every=0",
                                           "progress=false", *RUN_OVERRIDES[experiment]])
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
    ap.add_argument("--experiment", choices=sorted(EVAL_PLATES), default="cfd")
    ap.add_argument("--trial-steps", type=int, default=None, help="default: 500 episodes of the experiment")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    steps = a.trial_steps or trial_steps(a.experiment)
    tmp = Path(tempfile.mkdtemp(prefix="aerorl_job_size_"))
    t0 = time.perf_counter()
    one_run(1, 1, a.agent, tmp, experiment=a.experiment)  # the initial flow, if not cached yet; not timed
    print(f"warm-up run: {time.perf_counter() - t0:.0f} s", flush=True)
    res = {"cpu": machine_provenance()["cpu"], "date": time.strftime("%Y-%m-%d"), "agent": a.agent,
           "episodes": a.episodes, "experiment": a.experiment, "trial_steps": steps, "grid": "c50",
           "ms_per_plate_step": {}, "runs": {str(k): [] for k in a.members}}
    for r in range(a.repeats):
        for k in a.members:
            x = one_run(k, a.episodes, a.agent, tmp, seed=r, experiment=a.experiment)
            res["runs"][str(k)].append(x)
            print(f"repeat {r + 1}, {k} member(s): {x['wall']:.1f} s for {x['plate_steps']} plate control steps, "
                  f"{1e3 * x['wall'] / x['plate_steps']:.1f} ms each (whole run {x['run_wall']:.1f} s)", flush=True)
    print(f"CPU: {res['cpu']}; {a.experiment}, agent {a.agent}; {a.episodes} episodes per run; training grid c50")
    print("| members per job | ms per plate control step (median) | plate steps per second per core | "
          f"h per 500-episode trial ({steps:,} plate steps) | h per job of K trials on one core |")
    print("|---|---|---|---|---|")
    for k in a.members:
        ms = statistics.median(1e3 * x["wall"] / x["plate_steps"] for x in res["runs"][str(k)])
        res["ms_per_plate_step"][str(k)] = ms
        trial_h = steps * ms / 1e3 / 3600
        print(f"| {k} | {ms:.1f} | {1e3 / ms:.0f} | {trial_h:.2f} | {k * trial_h:.2f} |")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

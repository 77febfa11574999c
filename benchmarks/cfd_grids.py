"""Cost of the box: the solver batched on the default grid with 6 levels against the same grid with 4.

    taskset -c 1 env OMP_NUM_THREADS=1 python benchmarks/cfd_levels.py [--plates 20] [--steps 150]
        [--repeats 3] [--levels 4 6] [--json out.json]

Each arm steps ``--plates`` plates batched (c/50, 200 x 128 cells per level), from its own
converged initial flow (the solver's cache), each plate replaying a different recorded pitch-rate
sequence from the archived CFD test episodes (as benchmarks/cfd_step.py). The arms alternate
``--repeats`` times; medians, the ratio to the first arm per repeat, and the CPU are reported.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aerorl.cfd.flow_cache import initial_flow  # noqa: E402
from aerorl.cfd.solver import CfdParams, PlateSolver  # noqa: E402
from benchmarks.cfd_step import recorded_sequences, run_batched  # noqa: E402
from experiments.archive import machine_provenance  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plates", type=int, default=20)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--levels", type=int, nargs="+", default=[4, 6])
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    rates = recorded_sequences(a.plates, a.steps)
    cache = Path(tempfile.gettempdir()) / "aerorl_cfd_bench_cache"
    arms = {}
    for n in a.levels:
        p = CfdParams(levels=n)
        t0 = time.perf_counter()
        arms[n] = (p, initial_flow(PlateSolver(p), cache=cache), None)
        print(f"{n} levels: initial flow {time.perf_counter() - t0:.1f} s", flush=True)
    res = {"cpu": machine_provenance()["cpu"], "date": time.strftime("%Y-%m-%d"), "plates": a.plates, "steps": a.steps,
           "levels": a.levels, "seconds": {str(n): [] for n in a.levels}, "substeps": {}}
    for r in range(a.repeats):
        line = []
        for n in a.levels:
            p, flow, ops = arms[n]
            t, _, _, subs, ops = run_batched(p, flow, rates, None, ops)
            arms[n] = (p, flow, ops)
            res["seconds"][str(n)].append(t)
            res["substeps"][str(n)] = subs
            line.append(f"{n} levels {1e3 * t / rates.size:.1f} ms ({subs:.2f} substeps)")
        print(f"repeat {r + 1}: " + ", ".join(line), flush=True)
    base = str(a.levels[0])
    res["ms_per_plate_step"] = {k: 1e3 * statistics.median(v) / rates.size for k, v in res["seconds"].items()}
    res["ratio_to_first_median"] = {k: statistics.median([x / y for x, y in zip(v, res["seconds"][base])])
                                    for k, v in res["seconds"].items()}
    print(f"CPU: {res['cpu']}; {a.plates} plates x {a.steps} steps, c/50 200x128")
    for k in res["seconds"]:
        print(f"{k} levels: {res['ms_per_plate_step'][k]:.1f} ms per plate control step (median), "
              f"ratio to {base} levels {res['ratio_to_first_median'][k]:.3f}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

"""Cost of each CFD grid per plate control step: the solver batched on grids of the validation study.

    taskset -c 1 env OMP_NUM_THREADS=1 python benchmarks/cfd_grids.py [--grids c50_L4 c50_L6 c50_in200]
        [--plates 20] [--steps 150] [--repeats 3] [--json out.json]

``--grids``: grids of aerorl/cfd/grids.py's validation families (c50_L4: the 4-level box of the first series
and of benchmarks/cfd_step.py; c50_L6: its 6-level box, the training grid c50; c50_in200: c/200 over the plate, the
reference grid; any other of its grids). Each arm steps ``--plates`` plates batched from its own
converged initial flow (the solver's cache), each plate replaying a different recorded pitch-rate
sequence from the archived CFD test episodes (as benchmarks/cfd_step.py). The arms alternate
``--repeats`` times; medians, the ratio to the first arm per repeat, the substeps per control step
and the CPU are reported.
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
from aerorl.cfd.grids import FIRST_SERIES, LOCAL, UNIFORM_L6  # noqa: E402

KNOWN = {**FIRST_SERIES, **UNIFORM_L6, **LOCAL}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--grids", nargs="+", default=["c50_L4", "c50_L6", "c50_in200"], choices=sorted(KNOWN), metavar="GRID",
                    help=f"validation grids, the first the baseline (among {', '.join(sorted(KNOWN))})")
    ap.add_argument("--plates", type=int, default=20)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    rates = recorded_sequences(a.plates, a.steps)
    cache = Path(tempfile.gettempdir()) / "aerorl_cfd_bench_cache"
    arms = {}
    for n in a.grids:
        p = CfdParams(**KNOWN[n])
        t0 = time.perf_counter()
        arms[n] = (p, initial_flow(PlateSolver(p), cache=cache), None)
        print(f"{n}: initial flow {time.perf_counter() - t0:.1f} s", flush=True)
    res = {"cpu": machine_provenance()["cpu"], "date": time.strftime("%Y-%m-%d"), "plates": a.plates, "steps": a.steps,
           "grids": {n: arms[n][0].__dict__ for n in a.grids}, "seconds": {n: [] for n in a.grids}, "substeps": {}}
    for r in range(a.repeats):
        line = []
        for n in a.grids:
            p, flow, ops = arms[n]
            t, _, _, subs, ops = run_batched(p, flow, rates, None, ops)
            arms[n] = (p, flow, ops)
            res["seconds"][n].append(t)
            res["substeps"][n] = subs
            line.append(f"{n} {1e3 * t / rates.size:.1f} ms ({subs:.2f} substeps)")
        print(f"repeat {r + 1}: " + ", ".join(line), flush=True)
    base = a.grids[0]
    res["ms_per_plate_step"] = {k: 1e3 * statistics.median(v) / rates.size for k, v in res["seconds"].items()}
    res["ratio_to_first"] = {k: [x / y for x, y in zip(v, res["seconds"][base])] for k, v in res["seconds"].items()}
    res["ratio_to_first_median"] = {k: statistics.median(v) for k, v in res["ratio_to_first"].items()}
    print(f"CPU: {res['cpu']}; {a.plates} plates x {a.steps} steps")
    for k in a.grids:
        p = arms[k][0]
        print(f"{k} (c/{p.cells_per_chord}, {p.nx} x {p.ny} x {p.levels}): {res['ms_per_plate_step'][k]:.1f} ms per plate "
              f"control step (median), {res['substeps'][k]:.2f} substeps, ratio to {base} {res['ratio_to_first_median'][k]:.2f} "
              f"(repeats {', '.join(f'{x:.2f}' for x in res['ratio_to_first'][k])})")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

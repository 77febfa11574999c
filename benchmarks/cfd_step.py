"""Cost of CFD control steps: the first-generation solver, one plate after another, against the
second-generation solver, all plates batched; and the fast path's accuracy (docs/cfd.md, *Cost*).

    taskset -c 1 env OMP_NUM_THREADS=1 python benchmarks/cfd_step.py [--plates 20] [--steps 150]
        [--repeats 3] [--json out.json] [--solver key=value ...] [--baseline-commit 8ee1591]

(a) the solver of ``--baseline-commit`` (extracted from git into a temporary package, run with its
    own defaults) steps ``--plates`` plates one after another;
(b) the current solver (the benchmark's grid, or ``--solver`` overrides) steps the same plates batched;
on the same grid (c/50, 200 x 128 x 4 unless overridden), from the same initial flow (computed
once by (a)'s code and loaded into both), each plate replaying a different 150-step pitch-rate
sequence: the actions of the archived CFD test episodes (docs/results/study/archive_solver1/cfd), each
shifted cyclically by a different number of steps. (a) and (b) alternate ``--repeats`` times;
medians and the ratio (a)/(b) per repeat are reported with the CPU model. Finally the fast path is
compared with the current solver in float64 over the same episodes (not timed): each plate's force
history against its RMS, and its final position against the win tolerance 0.01 rho0 = 2e-4 m.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from aerorl.cfd.solver import CfdParams, PlateSolver  # noqa: E402
from experiments.archive import machine_provenance  # noqa: E402
from aerorl.cfd.grids import FIRST_SERIES  # noqa: E402
from experiments.cfd_validation.episodes import archived_episodes  # noqa: E402

GRID_KEYS = ("cells_per_chord", "nx", "ny", "levels")
# the benchmark's grid: c/50, 200 x 128 x 4 levels (the first generation's default; --solver levels=6: its
# 6-level box), explicit diffusion, as the validation's case c50_L4
BENCH_GRID = FIRST_SERIES["c50_L4"]


def parse_kv(items):
    out = {}
    for it in items or []:
        k, v = it.split("=", 1)
        for cast in (int, float):
            try:
                out[k] = cast(v)
                break
            except ValueError:
                continue
        else:
            out[k] = v
    return out


def recorded_sequences(n_plates: int, steps: int) -> np.ndarray:
    """(steps, n_plates) pitch rates [rad/s]: archived test episodes' actions, cyclically shifted."""
    episodes = [np.asarray(a) for a in archived_episodes()]
    if not episodes:
        raise SystemExit("no archived CFD test trajectories under docs/results/study/archive_solver1/cfd")
    out = np.empty((steps, n_plates))
    for j in range(n_plates):
        a = episodes[j % len(episodes)]
        shift = j // len(episodes)
        out[:, j] = np.resize(np.roll(a, -shift), steps)
    return out


def baseline_solver_module(commit: str):
    """The CFD solver of ``commit`` as an importable package (its grid.py and solver.py from git)."""
    tmp = Path(tempfile.mkdtemp(prefix="aerorl_cfd_baseline_"))
    pkg = tmp / f"cfd_{commit}"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for name in ("grid.py", "solver.py"):
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:aerorl/cfd/{name}"], check=True, capture_output=True,
                             text=True).stdout
        (pkg / name).write_text(src.replace("from aerorl.cfd.grid import", "from .grid import"))
    sys.path.insert(0, str(tmp))
    return importlib.import_module(f"cfd_{commit}.solver")


def run_baseline(old, params, flow, rates) -> float:
    """Seconds for plates one after another, each ``rates[:, j]``, with the baseline solver."""
    s = old.PlateSolver(params)
    s._factor(True)
    wall = 0.0
    for j in range(rates.shape[1]):
        s.reset_flow()
        s.set_flow(flow)
        s.set_body([0.0, 0.0], [-params.speed0, 0.0], 0.0)
        t0 = time.perf_counter()
        for k in range(rates.shape[0]):
            s.advance(float(rates[k, j]))
        wall += time.perf_counter() - t0
    return wall


def run_batched(params, flow, rates, timers=None, ops=None):
    """(seconds, forces (steps, N, 2), final xy (N, 2), mean substeps) of the batched solver."""
    s = PlateSolver(params, plates=rates.shape[1], operators=ops)
    s.set_flow(flow)
    s.set_body([0.0, 0.0], [-params.speed0, 0.0], 0.0)
    s.timers = timers
    forces, subs = [], 0
    t0 = time.perf_counter()
    for k in range(rates.shape[0]):
        s.advance(rates[k])
        forces.append(s.force.copy())
        subs += s.last_substeps.sum()
    return time.perf_counter() - t0, np.array(forces), s.xy.copy(), subs / rates.size, s.ops


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plates", type=int, default=20)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline-commit", default="8ee1591")
    ap.add_argument("--solver", nargs="*", help="CfdParams overrides of the current solver, key=value")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    kw = {**BENCH_GRID, **parse_kv(a.solver)}
    new_p = CfdParams(**kw)
    old = baseline_solver_module(a.baseline_commit)
    old_p = old.CfdParams(**{k: getattr(new_p, k) for k in GRID_KEYS})
    rates = recorded_sequences(a.plates, a.steps)
    cache = Path(tempfile.gettempdir()) / "aerorl_cfd_bench_cache"
    t0 = time.perf_counter()
    flow = old.initial_flow(old.PlateSolver(old_p), cache=cache)  # the same initial flow for (a) and (b)
    print(f"initial flow {time.perf_counter() - t0:.1f} s (cached in {cache})", flush=True)
    res = {"cpu": machine_provenance()["cpu"], "date": time.strftime("%Y-%m-%d"), "plates": a.plates, "steps": a.steps,
           "baseline_commit": a.baseline_commit, "baseline_params": old_p.__dict__, "params": new_p.__dict__,
           "baseline_s": [], "batched_s": [], "ratio": []}
    ops = None
    timers = defaultdict(float)
    for r in range(a.repeats):
        ta = run_baseline(old, old_p, flow, rates)
        tb, forces, xy, subs, ops = run_batched(new_p, flow, rates, timers if r == a.repeats - 1 else None, ops)
        res["baseline_s"].append(ta)
        res["batched_s"].append(tb)
        res["ratio"].append(ta / tb)
        print(f"repeat {r + 1}: (a) {1e3 * ta / rates.size:.1f} ms per plate control step, (b) {1e3 * tb / rates.size:.1f}, "
              f"(a)/(b) = {ta / tb:.2f}; (b) {subs:.2f} substeps per control step", flush=True)
    res["baseline_ms_per_plate_step"] = 1e3 * statistics.median(res["baseline_s"]) / rates.size
    res["batched_ms_per_plate_step"] = 1e3 * statistics.median(res["batched_s"]) / rates.size
    res["ratio_median"] = statistics.median(res["ratio"])
    res["batched_substeps_per_control_step"] = subs
    n_sub = timers.pop("substeps")
    res["batched_breakdown_ms_per_plate_step"] = {k: 1e3 * v / rates.size for k, v in timers.items()}
    res["batched_ms_per_plate_substep"] = 1e3 * sum(timers.values()) / n_sub

    # accuracy of the fast path against the current solver in float64 (same time step)
    ref_p = CfdParams(**{**kw, "precision": "float64"})
    _, f64, xy64, _, _ = run_batched(ref_p, flow, rates)
    rms = np.sqrt((f64 ** 2).mean(axis=0))  # (N, 2)
    res["force_error_over_rms_max"] = float((np.abs(forces - f64).max(axis=0) / rms).max())
    res["final_position_error_over_tolerance_max"] = float(np.hypot(*(xy - xy64).T).max() / 2e-4)

    print(f"CPU: {res['cpu']}; {a.plates} plates x {a.steps} steps, grid c/{new_p.cells_per_chord} {new_p.nx}x{new_p.ny}x{new_p.levels}")
    print(f"(a) {a.baseline_commit}, one plate after another: {res['baseline_ms_per_plate_step']:.1f} ms per plate control step (median)")
    print(f"(b) current, batched: {res['batched_ms_per_plate_step']:.1f} ms per plate control step (median), "
          f"{res['batched_ms_per_plate_substep']:.2f} ms per plate substep")
    print(f"(a)/(b): median {res['ratio_median']:.2f} (repeats {', '.join(f'{x:.2f}' for x in res['ratio'])})")
    for k, v in res["batched_breakdown_ms_per_plate_step"].items():
        print(f"    {k:42s} {v:6.2f} ms per plate control step")
    print(f"fast path vs float64: force error <= {100 * res['force_error_over_rms_max']:.3f}% of its RMS, final position "
          f"within {100 * res['final_position_error_over_tolerance_max']:.2f}% of the win tolerance")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()

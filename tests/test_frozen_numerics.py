"""Frozen numerics (issue 38): any change to the numbers fails here.

Two kinds of stored values, under tests/data/frozen/:

* ``solver.json``: the CFD solver's forces, moments and plate states over a few control steps of
  free flight at fixed pitch-rate sequences, from an initial flow computed here, on tiny grids and
  on the training grid ``c50`` (``aerorl.cfd.grids.GRIDS``), in float64 and in float32 (the
  production precision). Compared at ``RTOL_F64 = 1e-9`` of each quantity's largest magnitude on
  every machine: in float64 a CPU family's other rounding (the order of the sums in BLAS/LAPACK's
  LU solve and in the FFTs, ~1e-16 each) grows to at most 1.2e-13 over these steps (measured:
  OpenBLAS forced to its SSE kernels, OPENBLAS_CORETYPE=Nehalem), while a real change (the AB2
  weight 0.5 off by 1e-7 relative) moves the forces by 1e-8 or more: orders of magnitude to spare
  on both sides. float32 fields round at 6e-8 (their forces stay within 6e-6 of float64's), so
  their case uses ``RTOL_F32 = 1e-4``. Where this machine's CPU family has stored values every
  value must also be equal to the last bit (a reordering of the arithmetic changes a training's
  bytes, see below). Each case flies in a process of its own with BLAS at one thread, as in the
  servers the env starts: from BASIS_MIN_PLATES plates the explicit corrector is one matrix
  product whose last bits depend on the number of threads sharing it (measured on 5 plates,
  1 against 2 threads: 1e-14 of the forces in float64, 7e-6 in float32).
* ``training.json``: short fixed-seed runs through the Trainer, low-order TD3 and SAC with 3
  members, a low-order Task 2 run (``env=low_order_variable``, DDPG, 2 members) and a tiny CFD
  ensemble (SAC, 2 members, a c/16 two-level grid, episodes of 10 control steps): every member's
  eval.csv (stored whole) and the SHA-256 of its results.json with the values of
  ``aerorl.run_format.PROVENANCE_FIELDS`` (wall_time) blanked out, compared byte for byte where
  this machine's CPU family is among the stored ones. Low-order runs on another family differ
  after the first network updates (docs/results.md), so there the byte comparison is skipped,
  naming both families, after a looser one that always runs: the first episode (a warm-up episode:
  random actions, no update, then the untrained policy's evaluation) to 1e-6 (CFD: 1e-5), its
  steps exactly, the episodes, and results.json's structure (keys, seeds, settings, test sets).
  (Measured with torch's kernels switched from AVX2 to DEFAULT, ATEN_CPU_CAPABILITY=default: the
  first train_return stays bit-identical, the first eval_return moves by at most 4e-9 relative,
  and every later number by 1e-9-1e-7: the bytes differ, as on another CPU family.)

**The CPU-family key** (:func:`cpu_family`): ``vendor_id``, ``cpu family`` and ``model`` of the
first processor in /proc/cpuinfo (``platform.machine()``/``processor()`` where there is none) and
torch's CPU capability (``torch.backends.cpu.get_cpu_capability()``: AVX2, AVX512, ... picks its
kernels), e.g. ``AuthenticAMD family 25 model 1, torch AVX2``. ``AERORL_FROZEN_FAMILY`` overrides
it (to try the other-family path). The library versions are stored beside the values and named
when a comparison fails (a numpy/scipy/torch upgrade can change the last bits too).

**Regenerating on purpose** (a commit that changes the numbers on purpose regenerates these and
says so in its message)::

    AERORL_FROZEN_UPDATE=1 OMP_NUM_THREADS=1 python -m pytest tests/test_frozen_numerics.py
    python tests/test_frozen_numerics.py --update          # the same

rewrites each case with this machine's values and drops the other families' (the numbers moved,
theirs are stale). ``AERORL_FROZEN_UPDATE=add`` (``--add``) records this machine's family beside
the stored ones without dropping any, after the tolerance comparisons against them pass (a new CI
machine, numbers unchanged).
"""

from __future__ import annotations

import difflib
import hashlib
import json
import os
import platform
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parent / "data" / "frozen"
ROOT = Path(__file__).resolve().parent.parent
RTOL_F64 = 1e-9
RTOL_F32 = 1e-4
UPDATE_VAR, FAMILY_VAR = "AERORL_FROZEN_UPDATE", "AERORL_FROZEN_FAMILY"


# ------------------------------------------------------------------------------------ the key and the store
def cpu_family() -> str:
    """The CPU family whose floating-point rounding a stored byte comparison holds for (the one a CFD
    job's provenance records: experiments.archive.cpu_family)."""
    if os.environ.get(FAMILY_VAR):
        return os.environ[FAMILY_VAR]
    if str(ROOT) not in sys.path:  # experiments/ is not part of the installed package
        sys.path.insert(0, str(ROOT))
    from experiments.archive import cpu_family as family

    return family()


def versions() -> dict:
    import scipy
    import torch

    return {"python": platform.python_version(), "numpy": np.__version__, "scipy": scipy.__version__,
            "torch": torch.__version__}


def update_mode() -> str:
    """'' (compare), '1' (regenerate: this family only) or 'add' (add this family)."""
    mode = os.environ.get(UPDATE_VAR, "").strip().lower()
    mode = {"0": "", "false": "", "true": "1", "yes": "1"}.get(mode, mode)
    if mode not in ("", "1", "add"):
        raise ValueError(f"{UPDATE_VAR}={os.environ[UPDATE_VAR]!r}: expected 1 (regenerate) or add (add this CPU family)")
    return mode


def stored(store: str, case: str) -> dict:
    """{family: record} of ``case`` in tests/data/frozen/STORE.json."""
    path = DATA / f"{store}.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    return data.get("cases", {}).get(case, {})


ABOUT = ("Frozen numerics of tests/test_frozen_numerics.py: per case, per CPU family, the values it compares. "
         "Regenerate on purpose only (AERORL_FROZEN_UPDATE=1, see the test's docstring) and say so in the commit message.")


def save(store: str, case: str, record: dict, mode: str) -> None:
    path = DATA / f"{store}.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    data["about"] = ABOUT
    families = data.setdefault("cases", {}).setdefault(case, {})
    if mode == "1":
        families.clear()
    families[cpu_family()] = {"versions": versions(), **record}
    DATA.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)
    warnings.warn(f"frozen values of {store}/{case} written for {cpu_family()} ({'regenerated' if mode == '1' else 'added'})",
                  stacklevel=2)


def check(store: str, case: str, record: dict, loose, exact) -> None:
    """The protocol of every case: regenerate, or ``loose(record, reference)`` (a list of problems)
    against this family's stored record or another family's, then ``exact`` against this family's."""
    mode = update_mode()
    if mode == "1":
        save(store, case, record, mode)
        return
    families = stored(store, case)
    if not families:
        pytest.fail(f"no stored values for {store}/{case}: generate them with {UPDATE_VAR}=1 (see this file's docstring)")
    me = cpu_family()
    ref = me if me in families else sorted(families)[0]
    note = version_note(families[ref])
    problems = loose(record, families[ref])
    assert not problems, (f"{store}/{case} differs from the values stored for {ref} beyond the tolerance{note}:\n  "
                          + "\n  ".join(problems))
    if mode == "add":
        save(store, case, record, mode)
        return
    if me not in families:
        pytest.skip(f"{store}/{case}: byte comparison skipped: stored for CPU family {', '.join(map(repr, sorted(families)))}, "
                    f"this machine is {me!r} (the tolerance comparison passed; {UPDATE_VAR}=add records this family)")
    problems = exact(record, families[me])
    assert not problems, (f"{store}/{case} is not bit-identical to the values stored for {me}{note} (a change to the numbers; "
                          f"if it is meant, regenerate with {UPDATE_VAR}=1 and say so in the commit message):\n  "
                          + "\n  ".join(problems))


def version_note(entry: dict) -> str:
    now, then = versions(), entry.get("versions", {})
    moved = [f"{k} {then.get(k)} stored, {v} here" for k, v in now.items() if then.get(k) != v]
    return f" (note: {'; '.join(moved)})" if moved else ""


# ------------------------------------------------------------------------------------ the solver
# the tiny grids of tests/test_cfd_solver.py (every grid key given: no default of CfdParams is relied on)
TINY_EXPLICIT = {"cells_per_chord": 16, "nx": 64, "ny": 44, "levels": 4, "center_x": 0.75, "center_y": 0.0,
                 "diffusion": "explicit", "max_substeps": 24, "substeps": 1, "max_cfl": 0.36}  # mixed substep counts
TINY_CN = {"cells_per_chord": 24, "nx": 96, "ny": 64, "levels": 4, "center_x": 0.75, "center_y": 0.0,
           "diffusion": "crank_nicolson", "max_substeps": 24, "substeps": 2}  # the reference grid's diffusion scheme

# pitch rates [rad/s] per control step and plate (literal numbers: no libm between them and the solver)
RATES_4 = [[0.0, 250.0, -400.0, 500.0],
           [0.0, -125.0, 300.0, 500.0],
           [0.0, 375.0, -500.0, -250.0],
           [0.0, 50.0, 450.0, -500.0],
           [0.0, -300.0, 100.0, 0.0],
           [0.0, 200.0, -150.0, 350.0]]
RATES_1 = [[300.0], [-200.0], [450.0], [-500.0], [125.0], [0.0]]
RATES_5 = [r + [x] for r, x in zip(RATES_4, [150.0, -350.0, 425.0, -75.0, 275.0, -450.0])]
# every plate at the same time-step count (max_cfl 0): groups of 5 plates >= BASIS_MIN_PLATES, so the
# explicit scheme's corrector goes through its stored streamfunction basis (the 4-plate cases split into smaller groups)
TINY_BASIS = {**TINY_EXPLICIT, "max_cfl": 0.0, "substeps": 2}

SOLVER_CASES = {  # name: (grid and precision, warmup_convective [c/U0], pitch rates)
    "tiny_explicit_4plates_f64": ({**TINY_EXPLICIT, "precision": "float64"}, 0.5, RATES_4),
    "tiny_crank_nicolson_1plate_f64": ({**TINY_CN, "precision": "float64"}, 0.5, RATES_1),
    "tiny_explicit_5plates_basis_f64": ({**TINY_BASIS, "precision": "float64"}, 0.5, RATES_5),
    "tiny_explicit_5plates_basis_f32": ({**TINY_BASIS, "precision": "float32"}, 0.5, RATES_5),
    "c50_4plates_f64": ("c50", 0.2, RATES_4[:4]),
    "c50_4plates_f32": ("c50", 0.2, RATES_4[:4]),
}


def solver_record(case: str) -> dict:
    """:func:`flight_record` of ``case`` in a process of its own with BLAS at the thread count of a
    CFD server started by the env (``CfdConnection.threads``, set through OMP/OPENBLAS/MKL_NUM_THREADS
    before numpy loads): the last bits of the batched corrector's matrix product depend on how
    many threads split it, and the stored values are the numbers the campaign's servers compute."""
    import aerorl
    from aerorl.cfd.client import CfdConnection

    threads = str(int(CfdConnection.threads))
    env = {**os.environ, **{var: threads for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}}
    here = str(Path(aerorl.__file__).resolve().parent.parent)  # the aerorl this process tests, installed or not
    env["PYTHONPATH"] = os.pathsep.join([here, *filter(None, [os.environ.get("PYTHONPATH")])])
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--flight-record", case], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, f"{case}: the flight's process failed ({out.returncode}):\n{out.stderr[-4000:]}"
    return json.loads(out.stdout)


def flight_record(case: str) -> dict:
    """Free flight from the initial flow (computed here, not cached): per control step every plate's
    force, moment, position, velocity, pitch and time steps; at the end its time and the norm of
    its vorticity on each level."""
    from aerorl.cfd.flow_cache import initial_flow
    from aerorl.cfd.grids import GRIDS
    from aerorl.cfd.solver import CfdParams, PlateSolver

    grid, warmup, rates = SOLVER_CASES[case]
    keys = {**GRIDS[grid], "precision": case[-3:].replace("f", "float")} if isinstance(grid, str) else dict(grid)
    p = CfdParams(**keys, warmup_convective=warmup)
    s = PlateSolver(p, plates=len(rates[0]))
    flow = initial_flow(s, use_cache=False)
    s.set_flow(flow)
    s.set_body([0.0, 0.0], [-p.speed0, 0.0], 0.0)
    out = {"initial_force": np.asarray(flow["force"]).tolist(), "force": [], "moment": [], "xy": [], "vel": [], "beta": [],
           "substeps": []}
    for r in rates:
        s.advance(np.array(r, dtype=float))
        for name, v in (("force", s.force), ("moment", s.moment), ("xy", s.xy), ("vel", s.vel), ("beta", s.beta),
                        ("substeps", s.last_substeps)):
            out[name].append(np.asarray(v).tolist())
    assert s.finite().all()
    out["t"] = s.t.tolist()
    out["omega_norm"] = [[float(np.sqrt(np.square(w[i], dtype=np.float64).sum())) for w in s.omega] for i in range(s.N)]
    return {"grid": grid if isinstance(grid, str) else keys, "values": out}


def solver_close(rtol: float):
    def loose(got: dict, want: dict) -> list:
        problems = []
        if got["grid"] != want["grid"]:
            problems.append(f"grid {got['grid']} here, {want['grid']} stored")
        g, w = got["values"], want["values"]
        for key in sorted(set(g) | set(w)):
            if key not in g or key not in w:
                problems.append(f"{key}: {'stored only' if key in w else 'not stored'}")
                continue
            a, b = np.asarray(g[key], dtype=float), np.asarray(w[key], dtype=float)
            if a.shape != b.shape:
                problems.append(f"{key}: shape {a.shape} here, {b.shape} stored")
            elif key == "substeps":
                if not np.array_equal(a, b):
                    problems.append(f"substeps per control step: {g[key]} here, {w[key]} stored")
            else:
                err = float(np.abs(a - b).max() / max(float(np.abs(b).max()), 1e-300))
                if not err <= rtol:
                    problems.append(f"{key}: off by {err:.3g} of its largest magnitude (tolerance {rtol:g})")
        return problems

    return loose


def solver_exact(got: dict, want: dict) -> list:
    problems = []
    for key, w in want["values"].items():
        a, b = np.asarray(got["values"][key], dtype=float), np.asarray(w, dtype=float)
        if not np.array_equal(a, b):
            err = float(np.abs(a - b).max() / max(float(np.abs(b).max()), 1e-300))
            problems.append(f"{key}: off by {err:.3g} of its largest magnitude ({int((a != b).sum())} of {a.size} values differ)")
    return problems


@pytest.mark.parametrize("case", list(SOLVER_CASES))
def test_solver_forces_and_plate_states_are_frozen(case):
    rtol = RTOL_F32 if case.endswith("f32") else RTOL_F64
    check("solver", case, solver_record(case), solver_close(rtol), solver_exact)


# ------------------------------------------------------------------------------------ short trainings
SHORT = ["episodes=3", "warmup_episodes=1", "progress=false", "checkpoint_every=0", "seed=3"]
# the tiny grid of tests/test_cfd_protocol.py; every grid key of aerorl.cfd.grids.GRID_KEYS given
CFD_TINY = {"cells_per_chord": 16, "nx": 64, "ny": 32, "levels": 2, "center_x": 0.75, "center_y": 0.0,
            "diffusion": "explicit", "max_substeps": 24, "substeps": 1, "warmup_convective": 0.5}

TRAINING_CASES = {  # name: (overrides, members, first episode's tolerance on another CPU family)
    "td3_low_order_m3": (["agent=td3", "members=3"], 3, 1e-6),
    "sac_low_order_m3": (["agent=sac", "members=3"], 3, 1e-6),
    "ddpg_task2_low_order_variable_m2": (["env=low_order_variable", "agent=ddpg", "members=2"], 2, 1e-6),
    "sac_cfd_tiny_m2": (["env=cfd", *(f"env.cfd.solver.{k}={v}" for k, v in CFD_TINY.items()), "env.task.max_steps=10",
                         "agent=sac", "members=2"], 2, 1e-5),
}


def mask_provenance(raw: bytes) -> bytes:
    """results.json's bytes with the value of each provenance field (wall_time) replaced by null."""
    from aerorl.run_format import PROVENANCE_FIELDS

    for field in PROVENANCE_FIELDS:
        raw, n = re.subn(rb'("' + re.escape(field.encode()) + rb'": )(null|true|false|"[^"]*"|[-+0-9.eE]+)', rb"\1null", raw)
        assert n == 1, f"results.json holds {n} {field!r} entries, expected one"
    return raw


def training_record(run_dir: Path, members: int) -> dict:
    from aerorl import run_format as rf

    rec: dict = {"eval_csv": {}, "results_sha256": {}, "results": {}}
    for e in range(members):
        d = rf.member_dir(run_dir, e, members)
        name = d.name if members > 1 else "."
        rec["eval_csv"][name] = (d / rf.EVAL).read_bytes().decode("ascii")
        raw = (d / rf.RESULTS).read_bytes()
        rec["results_sha256"][name] = hashlib.sha256(mask_provenance(raw)).hexdigest()
        r = json.loads(raw)
        rec["results"][name] = {"keys": sorted(r), "test_return": r["test_return"], "steps": r["steps"],
                                "structure": {k: r[k] for k in ("episodes", "seed", "member", "member_seed", "members", "agent",
                                                                "env", "test_set", "tested_policy", "settings")},
                                "tests": {k: v["total"] for k, v in r["tests"].items()}}
    return rec


def training_close(rtol: float):
    """The comparison that holds on any CPU family: the files' structure, and the first (warm-up)
    episode's numbers, computed before any network update."""

    def loose(got: dict, want: dict) -> list:
        problems = []
        if sorted(got["eval_csv"]) != sorted(want["eval_csv"]):
            return [f"members {sorted(got['eval_csv'])} here, {sorted(want['eval_csv'])} stored"]
        for m in sorted(want["eval_csv"]):
            a, b = got["eval_csv"][m].splitlines(), want["eval_csv"][m].splitlines()
            if a[0] != b[0] or len(a) != len(b):
                problems.append(f"{m}/eval.csv: header {a[0]!r} and {len(a) - 1} rows here, {b[0]!r} and {len(b) - 1} stored")
                continue
            ra, rb = (np.array([float(v) for v in rows[1].split(",")]) for rows in (a, b))
            # episode, steps, train_return, train_length, eval_return, eval_won
            if [ra[i] for i in (0, 1, 3, 5)] != [rb[i] for i in (0, 1, 3, 5)]:
                problems.append(f"{m}/eval.csv: first episode {a[1]!r} here, {b[1]!r} stored")
            for i, col in ((2, "train_return"), (4, "eval_return")):
                if not abs(ra[i] - rb[i]) <= rtol * abs(rb[i]):
                    problems.append(f"{m}/eval.csv: first episode's {col} {ra[i]!r} here, {rb[i]!r} stored (tolerance {rtol:g})")
            if [r.split(",")[0] for r in a] != [r.split(",")[0] for r in b]:
                problems.append(f"{m}/eval.csv: episodes {[r.split(',')[0] for r in a[1:]]} here, {[r.split(',')[0] for r in b[1:]]} stored")
            ga, wa = got["results"][m], want["results"][m]
            for key in ("keys", "structure", "tests"):
                if ga[key] != wa[key]:
                    problems.append(f"{m}/results.json: {key} {ga[key]} here, {wa[key]} stored")
            if not np.isfinite(ga["test_return"]):
                problems.append(f"{m}/results.json: test_return {ga['test_return']}")
        return problems

    return loose


def training_exact(got: dict, want: dict) -> list:
    problems = []
    for m, text in want["eval_csv"].items():
        if got["eval_csv"][m] != text:
            diff = difflib.unified_diff(text.splitlines(), got["eval_csv"][m].splitlines(), "stored", "here", lineterm="")
            problems.append(f"{m}/eval.csv differs:\n    " + "\n    ".join(diff))
    for m, digest in want["results_sha256"].items():
        if got["results_sha256"][m] != digest:
            g, w = got["results"][m], want["results"][m]
            what = [f"{k} {g[k]!r} here, {w[k]!r} stored" for k in ("test_return", "steps") if g[k] != w[k]]
            problems.append(f"{m}/results.json (wall_time aside) differs" + (": " + ", ".join(what) if what else ""))
    return problems


@pytest.mark.parametrize("case", list(TRAINING_CASES))
def test_short_fixed_seed_trainings_are_frozen(case, compose_cfg, tmp_path):
    from aerorl.trainer import Trainer

    overrides, members, rtol = TRAINING_CASES[case]
    extra = [f"env.cfd.cache_dir={tmp_path / 'cfd_cache'}"] if "env=cfd" in overrides else []
    Trainer(compose_cfg(*overrides, *SHORT, *extra), tmp_path / "run").run()
    check("training", case, training_record(tmp_path / "run", members), training_close(rtol), training_exact)


def test_the_family_key_and_the_provenance_mask():
    key = cpu_family()
    assert ", torch " in key and key.split(", torch ")[1]
    raw = b'{\n  "steps": 30,\n  "wall_time": 1.25e-05,\n  "seed": 3\n}'
    assert mask_provenance(raw) == b'{\n  "steps": 30,\n  "wall_time": null,\n  "seed": 3\n}'


if __name__ == "__main__":  # python tests/test_frozen_numerics.py --update | --add [pytest arguments]
    args = sys.argv[1:]
    if args[:1] == ["--flight-record"]:  # one solver case's record as JSON (solver_record's process)
        print(json.dumps(flight_record(args[1])))
        sys.exit(0)
    for flag, mode in (("--update", "1"), ("--add", "add")):
        if flag in args:
            args.remove(flag)
            os.environ[UPDATE_VAR] = mode
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    sys.exit(subprocess.call([sys.executable, "-m", "pytest", "-q", str(Path(__file__).resolve()), *args], cwd=ROOT))

"""The study's files: one JSON file per case and study, docs/results/cfd/<study>/<case>.json (a
forces case computed in parts: <case>.a<angles>.json, joined by angle once whole), each with its
provenance: the solver version, the commit the study started from and the last commit of the
solver's files (``solver_commit``), the CPU, the date and the wall time. The first cases of the
second-generation study record, instead of the start commit, ``commit_at_write`` (the checkout's
commit when the file was written, later than the code that ran; their solver_commit is b316174)."""

from __future__ import annotations

import functools
import json
import os
import subprocess
import time
from pathlib import Path

from aerorl.cfd.solver import SOLVER_VERSION
from experiments.archive import machine_provenance
from experiments.cfd_validation.families import ALPHAS

ROOT = Path(__file__).resolve().parents[2]
OUT = ROOT / "docs" / "results" / "cfd"
SOLVER_FILES = ["aerorl/cfd/solver.py", "aerorl/cfd/body.py", "aerorl/cfd/grid.py", "aerorl/cfd/flow_cache.py"]


def _git(*args) -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


@functools.cache
def code_version() -> dict:
    """The commit of the solver code this process imported (read once, at the study's first case)."""
    commit = _git("rev-parse", "--short", "HEAD") or "unknown"
    solver = _git("log", "-1", "--format=%h", "--", *SOLVER_FILES) or "unknown"
    if _git("status", "--porcelain", "--", *SOLVER_FILES):
        solver += "+local changes"
    return {"commit": commit, "solver_commit": solver}


def provenance(wall: float) -> dict:
    cpu = machine_provenance()["cpu"]
    return {"solver_version": SOLVER_VERSION, **code_version(), "cpu": cpu, "date": time.strftime("%Y-%m-%d"), "wall_s": round(wall, 1)}


def _rounded(x, digits=6):
    if isinstance(x, float):
        return float(f"{x:.{digits}g}")
    if isinstance(x, dict):
        return {k: _rounded(v, digits) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_rounded(v, digits) for v in x]
    return x


def path(study: str, case: str) -> Path:
    return OUT / study / f"{case}.json"


def save(study: str, case: str, data: dict) -> None:
    f = path(study, case)
    f.parent.mkdir(parents=True, exist_ok=True)
    tmp = f.with_suffix(".tmp")
    tmp.write_text(json.dumps(_rounded(data), separators=(",", ":")) + "\n")
    os.replace(tmp, f)


def load(study: str, case: str):
    """A case's file, or (forces) its parts joined once they cover every angle; None if neither."""
    f = path(study, case)
    if f.exists():
        return json.loads(f.read_text())
    return load_parts(case) if study == "forces" else None


def part_name(case: str, alphas: list[int]) -> str:
    return case if list(alphas) == ALPHAS else f"{case}.a" + "-".join(str(a) for a in alphas)


def _part_files(study: str, case: str) -> list[Path]:
    whole = path(study, case)
    return [whole] if whole.exists() else sorted((OUT / study).glob(f"{case}.a*.json"))


def load_parts(case: str):
    """A forces case computed in parts (``run --alphas``): joined once its parts cover every angle."""
    parts = [json.loads(f.read_text()) for f in sorted((OUT / "forces").glob(f"{case}.a*.json"))]
    per_alpha = {a: p["per_alpha"][a] for p in parts for a in p["per_alpha"]}
    if sorted(int(a) for a in per_alpha) != ALPHAS:
        return None
    steps = sum(p["wall_s"] / p["ms_per_plate_control_step"] for p in parts)  # plate control steps / 1000
    return {**parts[0], "alphas": ALPHAS, "per_alpha": {str(a): per_alpha[str(a)] for a in ALPHAS},
            "parts": [p["alphas"] for p in parts], "wall_s": sum(p["wall_s"] for p in parts),
            "ms_per_plate_control_step": sum(p["wall_s"] for p in parts) / steps}


def part_angles(case: str) -> dict:
    """{angle: its per-angle record, with its part's ms per plate control step} of every computed part
    of a forces case (joined or not)."""
    out = {}
    for f in _part_files("forces", case):
        d = json.loads(f.read_text())
        out.update({int(a): {**v, "_ms": d["ms_per_plate_control_step"]} for a, v in d["per_alpha"].items()})
    return out


def solver_commits(study: str, case: str) -> list[str]:
    """The solver commits that produced a case's files (its parts'), in order of first appearance."""
    return list(dict.fromkeys(json.loads(f.read_text()).get("solver_commit", "unknown") for f in _part_files(study, case)))


def computed(names) -> dict:
    """The forces cases among ``names`` that have results (whole or joined from parts)."""
    return {n: r for n in names if (r := load("forces", n))}

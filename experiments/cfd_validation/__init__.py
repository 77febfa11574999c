"""Validation study of the CFD solver (docs/cfd.md): one JSON file per case, tables and figures.

    python experiments/cfd_validation.py run [--only forces,flight,impulsive] [--cases c50_L4,c80]
    python experiments/cfd_validation.py report      # docs/results/cfd/tables.md and docs/img/cfd_*.png

``run`` computes every case that has no file yet under docs/results/cfd/<study>/<case>.json (each
file is written when its case finishes, so a killed run loses at most the case in progress and a
rerun resumes); ``--force`` recomputes. Each file records the solver version, the parameters, the
commit the study started from and the last commit of the solver's files (``solver_commit``), the
CPU, the date and the wall time (the first cases of the second-generation study record, instead of
the start commit, ``commit_at_write``: the checkout's commit when the file was written, later than
the code that ran, whose ``solver_commit`` the solver files' history gives: b316174).
``report`` reads only the files.

Studies, each run on the grids of ``GRIDS`` (c/32, c/50 = the default, c/80: h ratios 1.6 and
1.5625, finest level ~4c x 2.56c, 4 levels) and on the setting variants of ``VARIANTS`` (the
default grid with one setting changed: box, time step, markers, retraction, diffusion, precision):

* ``forces``: a fixed plate at alpha = 0, 10, ..., 60 deg (seven plates in one batched solver, the
  grid fixed to the plate as in flight), impulsively started at U0, 35 c/U0; means of cL and cD
  over the whole shedding periods after 15 c/U0, with batch-means standard errors (one batch per
  period; steady flows: five equal batches).
* ``flight``: free flight from the initial flow for 150 control steps, seven plates in one solver:
  zero pitch rate at density ratios 30 and 5, the hand-made bang-bang episode that reaches B on the
  low-order model, and the actions of the four archived CFD test episodes.
* ``impulsive``: the first-step (inviscid) response to a normal and an angular acceleration from
  rest on c/16 ... c/128: added mass and added moment of inertia, as an effective plate length.

The h -> 0 extrapolation of the three grids follows Celik et al. (2008, J. Fluids Eng. 130,
078001): observed order p from the fixed-point iteration, extrapolated value, and the fine-grid
convergence index GCI = 1.25 |e21| / (r21^p - 1).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import subprocess
import sys
import tarfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from aerorl.cfd.flow_cache import initial_flow  # noqa: E402
from aerorl.cfd.grids import FIRST_SERIES, LOCAL, UNIFORM_L6  # noqa: E402
from aerorl.cfd.grids import uniform as finest  # noqa: E402
from aerorl.cfd.solver import SOLVER_VERSION, CfdParams, PlateSolver  # noqa: E402
from aerorl.quasi_steady import PlateParams, QuasiSteadyPhysics  # noqa: E402
from experiments.archive import machine_provenance  # noqa: E402

OUT = ROOT / "docs" / "results" / "cfd"
IMG = ROOT / "docs" / "img"
ARCHIVE = ROOT / "docs" / "results" / "study" / "archive_solver1" / "cfd"  # the first-generation CFD trials, whose test episodes are replayed
ALPHAS = [0, 10, 20, 30, 40, 50, 60]
T_FORCES, T_START = 35.0, 15.0  # run length and start of the averaging window, c/U0
TARGET = (-0.02, 0.002)


# The grids of the study (FIRST_SERIES, UNIFORM_L6, LOCAL) are declared with the library's named
# grids, in aerorl/cfd/grids.py; the cases below are grids with one setting changed.
GRIDS, GRIDS_L6, GRIDS_LOCAL = FIRST_SERIES, UNIFORM_L6, LOCAL
UNIFORM = ("c32_L6", "c50_L6", "c80_L6")  # the uniform 6-level series whose h -> 0 is the reference (with c/128)
LOCAL_FAMILY = ["c50_in100", "c50_in200"]  # with c/50: the finest spacing halved twice
LOCAL_H = [1 / 50, 1 / 100, 1 / 200]  # the finest spacing of c50_L6 and LOCAL_FAMILY
# The 2-point (hat) delta instead of the 3-point one (aerorl/cfd/body.py): on the flight grid (the
# plate on a node line, midpoint markers at the v-edges) it imposes the normal velocity exactly on
# the c/h v-edges crossing the chord and the tangential one as the mean of the two u-rows around
# the plate, instead of smearing both over three rows and past the edges. Chosen from that
# argument alone, before any of its results; its own series c/32, c/50, c/80 on the 6-level box.
GRIDS_HAT = {f"{n}_hat": {**GRIDS_L6[n], "kernel": "hat"} for n in UNIFORM}
# The tangential jump correction (aerorl/cfd/body.py): E samples the tangential velocity on the
# u-rows h/2 above and below the plate, where the shear's jump across the force sheet has already
# moved it by (h/4) f_t / nu; the correction imposes no-slip at the plate itself. Derived from the
# jump condition and E's sample points alone, before any of its results; its own series.
GRIDS_SHEAR = {f"{n}_sj": {**GRIDS_L6[n], "jump_correction": "shear"} for n in UNIFORM}
# Is the mean stationary by 15 c/U0? At 40 and 50 deg the means over 15-25 and 25-35 c/U0 differ by
# more than the grid increments; these runs go on to 80 c/U0 and average from 40. The uniform series
# c32_L6_long, c50_L6_long, c80_L6_long (30-60 deg) gives a stationary h -> 0 of its own;
# c128_L6_long (about 90 min of a core per angle) is defined, not computed.
GRIDS_LONG = {f"{n}_long": {**kw, "t_end": 80.0, "t_start": 40.0}
              for n, kw in {**{m: GRIDS_L6[m] for m in (*UNIFORM, "c128_L6")}, **{m: GRIDS_LOCAL[m] for m in LOCAL_FAMILY},
                            **{m: GRIDS_SHEAR[m] for m in ("c50_L6_sj", "c80_L6_sj")}}.items()}
# and on c/128 (Crank-Nicolson, as c128_L6) at some angles: does it converge to the same limit where it overshoots?
GRIDS_SHEAR_FINE = {"c128_L6_sj": {**GRIDS_L6["c128_L6"], "jump_correction": "shear"}}
# The impulsive start resolved in time. The Courant rule sees the uniform start flow, not the edge
# speeds the first time step creates: on the default grid the first control step's own Courant
# number is 0.9 at 0 deg, 4.4 at 30, 9.9 at 40 and 40 at 60 deg (8 time steps; max_cfl 0.75), and
# at 50-60 deg the next steps are held at max_substeps (96). c50_in200_start takes the first
# control step in 480 time steps and lets the rule go to 480 (Courant <= 0.75 throughout at 60 deg):
# do the default's means depend on its under-resolved start?
GRIDS_START = {"c50_in200_start": {**GRIDS_LOCAL["c50_in200"], "max_substeps": 480, "start_substeps": 480}}
# c/400 over the plate diverges in its first control step at 40 deg with the Courant rule's start
# (the first-step Courant number grows as h^(-3/2) near the edges: 2.8x the default grid's at equal
# time steps). Its resolved start, for 40-60 deg: 1000 time steps (2.1x the default's 480; the
# largest max_substeps allowed). The flow that start leaves has a Courant number of 0.049, 0.056,
# 0.060 at 40, 50, 60 deg at its time step (the default's 480-step start: 0.012-0.066 at 0-60;
# its Courant-rule start: 0.94, 4.4, 9.9, 40 at 0, 30, 40, 60), and the rule takes the next
# control step in 66-81 time steps.
GRIDS_START["c50_in400_start"] = {**GRIDS_LOCAL["c50_in400"], "max_substeps": 1000, "start_substeps": 1000}
# the boundary treatments measured against the default's h -> 0: (cases, label)
TREATMENTS = {"hat": (GRIDS_HAT, "the 2-point kernel"), "sj": (GRIDS_SHEAR, "the tangential jump correction")}

VARIANTS = {name: {**GRIDS["c50_L4"], **kw} for name, kw in {
    "c50_L5": {"levels": 5},                               # the box doubled
    "c50_L6": {"levels": 6},                               # and doubled again
    "c50_L7": {"levels": 7},                               # and again
    "c50_dt2": {"substeps": 6},                            # half the time step
    "c50_f64": {"precision": "float64"},
    "c50_cn": {"diffusion": "crank_nicolson"},
    "c50_ends": {"markers": "ends"},
    "c50_ends_r2": {"markers": "ends", "ib_retraction": 2.0},  # the first-generation boundary
    "gen1": {"markers": "ends", "ib_retraction": 2.0, "diffusion": "crank_nicolson", "precision": "float64"},
    "c50_aligned": {"aligned": True},                      # the grid aligned with the free stream
}.items()}
IMPULSIVE_GRIDS = [16, 24, 32, 48, 50, 64, 80, 96, 128]


# the tabulated means: (alpha, coefficient, index in fit()), every one but the lift at 0 deg
QUANTITIES = [(a, qn, i) for a in ALPHAS for i, qn in enumerate(("cL", "cD")) if not (qn == "cL" and a == 0)]


def fit(alpha_deg):
    """The paper's fit of its CFD forces (Eq. 3), a comparison only."""
    a = math.radians(alpha_deg)
    return 1.3433 * math.sin(2 * a), 1.5055 - 1.3509 * math.cos(2 * a)


def log(*a):
    print(time.strftime("%H:%M:%S"), *a, flush=True)


SOLVER_FILES = ["aerorl/cfd/solver.py", "aerorl/cfd/body.py", "aerorl/cfd/grid.py", "aerorl/cfd/flow_cache.py"]


def _git(*args) -> str:
    try:
        return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def _code_version() -> dict:
    """The commit of the solver code this process imported (read once, when the study starts)."""
    commit = _git("rev-parse", "--short", "HEAD") or "unknown"
    solver = _git("log", "-1", "--format=%h", "--", *SOLVER_FILES) or "unknown"
    if _git("status", "--porcelain", "--", *SOLVER_FILES):
        solver += "+local changes"
    return {"commit": commit, "solver_commit": solver}


CODE = _code_version()


def provenance(wall: float) -> dict:
    cpu = machine_provenance()["cpu"]
    return {"solver_version": SOLVER_VERSION, **CODE, "cpu": cpu, "date": time.strftime("%Y-%m-%d"), "wall_s": round(wall, 1)}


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
    f = path(study, case)
    if f.exists():
        return json.loads(f.read_text())
    return load_parts(case) if study == "forces" else None


def part_name(case: str, alphas: list[int]) -> str:
    return case if list(alphas) == ALPHAS else f"{case}.a" + "-".join(str(a) for a in alphas)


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
    whole = path("forces", case)
    parts = [whole] if whole.exists() else sorted((OUT / "forces").glob(f"{case}.a*.json"))
    out = {}
    for f in parts:
        d = json.loads(f.read_text())
        out.update({int(a): {**v, "_ms": d["ms_per_plate_control_step"]} for a, v in d["per_alpha"].items()})
    return out


# ------------------------------------------------------------------------------ statistics
def period_mean(t: np.ndarray, q: np.ndarray, cl: np.ndarray, t_start: float) -> dict:
    """Mean of q over the whole periods of cl's oscillation after t_start, with a batch-means
    standard error (one batch per period); a flow with fewer than two periods: five equal batches."""
    m = t >= t_start
    t, q, cl = t[m], q[m], cl[m]
    x = cl - cl.mean()
    up = np.flatnonzero((x[:-1] < 0) & (x[1:] >= 0)) + 1  # upward crossings
    amplitude = float(x.std())
    if len(up) >= 3 and amplitude > 1e-3:
        # keep crossings separated by at least half the median spacing (noise near a crossing)
        keep = [up[0]]
        for i in up[1:]:
            if t[i] - t[keep[-1]] > 0.5 * np.median(np.diff(t[up])):
                keep.append(i)
        up = np.array(keep)
    if len(up) >= 3 and amplitude > 1e-3:
        batches = [q[a:b].mean() for a, b in zip(up[:-1], up[1:])]
        window = (float(t[up[0]]), float(t[up[-1]]))
        period = (window[1] - window[0]) / len(batches)
        mean = float(q[up[0]:up[-1]].mean())
    else:
        edges = np.linspace(0, len(q), 6).astype(int)
        batches = [q[a:b].mean() for a, b in zip(edges[:-1], edges[1:])]
        window, period, mean = (float(t[0]), float(t[-1])), None, float(q.mean())
    k = len(batches)
    se = float(np.std(batches, ddof=1) / math.sqrt(k)) if k > 1 else float("nan")
    return {"mean": mean, "se": se, "batches": k, "period": period, "window": window}


def celik(h: list[float], phi: list[float]) -> dict:
    """Observed order, h -> 0 value and fine-grid GCI from three grids (h coarse to fine)."""
    h3, h2, h1 = h
    p3, p2, p1 = phi
    r21, r32 = h2 / h1, h3 / h2
    e21, e32 = p2 - p1, p3 - p2
    out = {"monotone": bool(e21 * e32 > 0)}
    if e21 == 0 or e32 == 0:
        return {**out, "order": None, "extrapolated": p1, "gci": 0.0}
    s = math.copysign(1.0, e32 / e21)
    p = abs(math.log(abs(e32 / e21))) / math.log(r21)
    for _ in range(200):
        q = math.log(max(1e-12, (r21 ** p - s) / (r32 ** p - s)))
        p_new = abs(math.log(abs(e32 / e21)) + q) / math.log(r21)
        if abs(p_new - p) < 1e-12:
            break
        p = p_new
    ext = (r21 ** p * p1 - p2) / (r21 ** p - 1)
    gci = 1.25 * abs(e21 / p1) / (r21 ** p - 1) if p1 else float("nan")
    return {**out, "order": p, "extrapolated": ext, "gci": gci}


def order_text(c: dict) -> str:
    """A table cell for celik()'s observed order."""
    return "-" if c["order"] is None else f"{c['order']:.2f}" + ("" if c["monotone"] else " (not monotone)")


# ------------------------------------------------------------------------------ cases
def impulsive_start(p: CfdParams, angles: np.ndarray, start_substeps: int = 0) -> PlateSolver:
    """Plates at rest in fluid at rest, started at U0 at incidences ``angles`` [deg], after their
    first control step: in ``start_substeps`` time steps, or (0) in the Courant rule's. The rule sees
    the uniform flow of the start; the first time step creates the potential flow, whose edge speeds
    grow as h^(-1/2): the first control step's own Courant number on c/400 is 1.6 at 10 deg, 19 at
    30 deg and unbounded at 40 deg (it diverges)."""
    s = PlateSolver(p, plates=len(angles))
    s.set_body([0, 0], [-p.speed0, 0], -np.radians(angles))
    s.advance(0.0, free=False, substeps=start_substeps or None)
    return s


def forces_case(params: dict, alphas: list[int] = ALPHAS) -> dict:
    """All angles in one batched solver (grid fixed to the plate, as in flight), or with
    ``aligned`` one solver per angle whose grid is aligned with the free stream. ``alphas``: a
    part of the angles (a case split over processes; ``load`` joins the parts)."""
    params = dict(params)
    aligned = params.pop("aligned", False)
    t_end, t_start = params.pop("t_end", T_FORCES), params.pop("t_start", T_START)
    start_substeps = params.pop("start_substeps", 0)
    p = CfdParams(**params)
    n = int(round(t_end * p.chord / p.speed0 / p.control_dt))
    t = np.empty(n)
    cl, cd = np.empty((n, len(alphas))), np.empty((n, len(alphas)))
    subs = np.zeros(len(alphas))
    groups = [[j] for j in range(len(alphas))] if aligned else [list(range(len(alphas)))]
    t0 = time.perf_counter()
    for cols in groups:
        angles = np.array([alphas[j] for j in cols], dtype=float)
        q = CfdParams(**{**params, "plate_angle_deg": -float(angles[0])}) if aligned else p
        s = impulsive_start(q, angles, start_substeps)
        subs[cols] += s.last_substeps
        for i in range(n):
            if i > 0:
                s.advance(0.0, free=False)
                subs[cols] += s.last_substeps
            t[i] = s.t[0] * p.speed0 / p.chord
            cl[i, cols], cd[i, cols] = s.coefficients()
            if (i + 1) % 250 == 0:
                log(f"  forces {angles}: step {i + 1}/{n}, cL {np.round(cl[i, cols], 3)}")
    wall = time.perf_counter() - t0
    bad = [a for j, a in enumerate(alphas) if not np.all(np.isfinite(cl[:, j])) or not np.all(np.isfinite(cd[:, j]))]
    if bad:
        raise RuntimeError(f"forces case diverged at alpha {bad} deg (non-finite forces): nothing written")
    out = {"params": p.__dict__, "aligned": aligned, "alphas": list(alphas), "t_end": t_end, "t_start": t_start,
           **({"start_substeps": start_substeps} if start_substeps else {}),
           "per_alpha": {}, **provenance(wall)}
    for j, a in enumerate(alphas):
        out["per_alpha"][str(a)] = {"cL": period_mean(t, cl[:, j], cl[:, j], t_start), "cD": period_mean(t, cd[:, j], cl[:, j], t_start),
                                    "cL_rms": float(cl[t >= t_start, j].std()), "mean_substeps": float(subs[j] / n),
                                    "t": t[4::5].tolist(), "cl": cl[4::5, j].tolist(), "cd": cd[4::5, j].tolist()}
    out["ms_per_plate_control_step"] = 1e3 * wall / (n * len(alphas))
    return out


def archived_episodes() -> list[list[float]]:
    """Pitch rates [rad/s] of the archived CFD test episodes."""
    seqs = []
    for tar in sorted(ARCHIVE.glob("*.tar.xz")):
        with tarfile.open(tar) as tf:
            for m in tf.getmembers():
                if m.name.endswith("test_trajectory.csv"):
                    rows = np.genfromtxt(io.BytesIO(tf.extractfile(m).read()), delimiter=",", names=True, dtype=None, encoding="utf-8")
                    a = np.asarray(rows["action"], dtype=float)
                    seqs.append((500.0 * a[np.isfinite(a)]).tolist())
    return seqs


def hand_made_rates(n=150):
    """A bang-bang pitch-rate sequence that reaches B = (-2c, 0.2c) on the low-order model.

    k_up steps at -500 rad/s (nose up), k_hold at 0, k_down at +500 rad/s, then 0; all
    combinations on the batched low-order model; the one passing closest to B, cut there.
    """
    combos = [(a, b, d) for a in range(1, 30) for b in range(0, 60, 2) for d in range(0, 30)]
    N = len(combos)
    rates = np.zeros((N, n))
    for i, (a, b, d) in enumerate(combos):
        rates[i, :a] = -500.0
        rates[i, a + b:a + b + d] = 500.0
    q = QuasiSteadyPhysics(PlateParams(density_ratio=30.0))
    st = q.reset(np.tile([0, 0, -10.0, 0, 0], (N, 1)))
    tgt = np.array(TARGET)
    best_d = np.hypot(*(st[:, :2] - tgt).T)
    best_k = np.zeros(N, dtype=int)
    alive = np.ones(N, dtype=bool)
    for k in range(n):
        st = q.advance(rates[:, k])
        d = np.hypot(st[:, 0] - tgt[0], st[:, 1] - tgt[1])
        better = alive & (d < best_d)
        best_d[better], best_k[better] = d[better], k + 1
        alive &= st[:, 0] - tgt[0] > 0
    i = int(np.argmin(best_d))
    return rates[i, :best_k[i]].tolist()


def flight_plates() -> list[dict]:
    plates = [{"name": "free, density 30", "density_ratio": 30.0, "rates": [0.0] * 150},
              {"name": "free, density 5", "density_ratio": 5.0, "rates": [0.0] * 150},
              {"name": "hand-made episode", "density_ratio": 30.0, "rates": hand_made_rates()}]
    for j, r in enumerate(archived_episodes()):
        plates.append({"name": f"archived episode {j}", "density_ratio": 30.0, "rates": r})
    return plates


def low_order_path(rates, density_ratio):
    q = QuasiSteadyPhysics(PlateParams(density_ratio=density_ratio))
    st = [q.reset(np.array([[0, 0, -10.0, 0, 0]]))[0]]
    for r in rates:
        st.append(q.advance(np.array([r]))[0])
    return np.array(st)


def flight_case(params: dict) -> dict:
    p = CfdParams(**{k: v for k, v in params.items() if k != "aligned"})
    plates = flight_plates()
    N = len(plates)
    s = PlateSolver(p, plates=N)
    t0 = time.perf_counter()
    flow = initial_flow(s, log_fn=log)
    t_flow = time.perf_counter() - t0
    s.set_flow(flow)
    s.set_body([0, 0], [-p.speed0, 0], 0.0)
    for i, pl in enumerate(plates):
        s.set_mass(pl["density_ratio"] * p.fluid_density * p.chord ** 2 * p.thickness_ratio, [i])
    steps = max(len(pl["rates"]) for pl in plates)
    states = [np.concatenate([s.xy, s.vel, s.beta[:, None]], axis=1)]
    forces = []
    t0 = time.perf_counter()
    for k in range(steps):
        active = np.array([k < len(pl["rates"]) for pl in plates])
        rates = np.array([pl["rates"][k] if k < len(pl["rates"]) else 0.0 for pl in plates])
        s.advance(rates, active=active)
        states.append(np.concatenate([s.xy, s.vel, s.beta[:, None]], axis=1))
        forces.append(s.force * p.span)
    wall = time.perf_counter() - t0
    states, forces = np.array(states), np.array(forces)
    out = {"params": p.__dict__, "initial_flow_s": t_flow, "plates": [], **provenance(wall)}
    for i, pl in enumerate(plates):
        k = len(pl["rates"])
        lo = low_order_path(pl["rates"], pl["density_ratio"])
        out["plates"].append({"name": pl["name"], "density_ratio": pl["density_ratio"], "steps": k,
                              "cfd": states[:k + 1, i].tolist(), "low_order": lo.tolist(), "force": forces[:k, i].tolist(),
                              "distance_to_B": float(np.hypot(*(states[k, i, :2] - np.array(TARGET))))})
    return out


def impulsive_case(markers="midpoint", retraction=0.0, grids: dict | None = None, kernel: str = "roma3",
                   jump_correction: str = "none") -> dict:
    """The inviscid impulsive response on each grid of IMPULSIVE_GRIDS (or of ``grids``, name ->
    grid keys: a row per grid, with its name). Explicit diffusion on every grid: the first step's
    vorticity is then the no-slip solve's alone (Crank-Nicolson would diffuse it within the step)."""
    t0 = time.perf_counter()
    rows = []
    for name, kw in (grids.items() if grids else [(None, finest(cpc)) for cpc in IMPULSIVE_GRIDS]):
        p = CfdParams(**{**kw, "precision": "float64", "markers": markers, "ib_retraction": retraction, "kernel": kernel,
                         "jump_correction": jump_correction, "diffusion": "explicit"})
        cpc = p.cells_per_chord
        s = PlateSolver(p, plates=2)
        s.set_body([0, 0], [0, 0], 0.0)
        acc, ang = 1e4, 1e6
        s.substep(np.array([0.0, ang * p.dt]), [[0.0, acc * p.dt], [0.0, 0.0]])
        mass = -s.force[0, 1] / (math.pi / 4 * p.fluid_density * p.chord ** 2 * acc)
        inertia = -s.moment[1] / (math.pi / 128 * p.fluid_density * p.chord ** 4 * ang)
        rows.append({**({"grid": name} if name else {}), "cells_per_chord": cpc, "added_mass_ratio": float(mass), "inertia_ratio": float(inertia),
                     "length_from_mass": math.sqrt(mass), "length_from_inertia": inertia ** 0.25})
        log(f"  impulsive c/{cpc}: added-mass ratio {mass:.4f}, inertia ratio {inertia:.4f}")
    return {"markers": markers, "ib_retraction": retraction, "kernel": kernel, "jump_correction": jump_correction,
            "diffusion": "explicit", "grids": rows, **provenance(time.perf_counter() - t0)}


def cases() -> list[tuple[str, str, callable]]:
    out = []
    for name, kw in {**GRIDS, **VARIANTS, **GRIDS_L6, **GRIDS_LOCAL, **GRIDS_LONG, **GRIDS_HAT, **GRIDS_SHEAR, **GRIDS_SHEAR_FINE, **GRIDS_START}.items():
        if any(c[1] == name for c in out):
            continue
        out.append(("forces", name, lambda alphas, kw=kw: forces_case(kw, alphas)))
        # flight is always in the plate-fixed grid; none for the long runs and the misplaced level
        if "aligned" not in kw and "t_end" not in kw and "start_substeps" not in kw and name != "c50_in200_edge":
            out.append(("flight", name, lambda kw=kw: flight_case(kw)))
    out.append(("impulsive", "midpoint", lambda: impulsive_case()))
    out.append(("impulsive", "ends", lambda: impulsive_case("ends")))
    out.append(("impulsive", "ends_r2", lambda: impulsive_case("ends", 2.0)))
    local = {"c50_L6": GRIDS_L6["c50_L6"], **GRIDS_LOCAL}  # the default beside its locally refined grids
    out.append(("impulsive", "local", lambda: impulsive_case(grids=local)))
    out.append(("impulsive", "hat", lambda: impulsive_case(kernel="hat")))
    out.append(("impulsive", "local_hat", lambda: impulsive_case(grids=local, kernel="hat")))
    out.append(("impulsive", "shear", lambda: impulsive_case(jump_correction="shear")))
    return out


def run(only: set, names: set, force: bool, alphas: list[int] = ALPHAS) -> None:
    todo = [c for c in cases() if (not only or c[0] in only) and (not names or c[1] in names)]
    # the targets first: every study on the three grids, then the variants
    todo.sort(key=lambda c: (c[1] not in GRIDS and c[0] != "impulsive", c[0] != "impulsive"))
    for study, name, fn in todo:
        part = part_name(name, alphas) if study == "forces" else name
        if (path(study, part).exists() or load(study, name)) and not force:
            continue
        log(f"{study}/{part}")
        save(study, part, fn(alphas) if study == "forces" else fn())
        log(f"{study}/{part} written")


# ------------------------------------------------------------------------------ report
def forces_table() -> list[str]:
    res = {n: load("forces", n) for n in [*GRIDS, *VARIANTS]}
    if not all(res[g] for g in GRIDS):
        return ["(forces: the three grids are not all computed yet)", ""]
    hs = [1 / res[g]["params"]["cells_per_chord"] for g in GRIDS]
    out = ["Forces on the 4-level box (the first series; the variants below are its c/50 grid with one setting changed):", "",
           "| alpha | quantity | c/32 | c/50 | c/80 | order p | h->0 | GCI(c/80) | c/50 vs h->0 | "
           "batch-means SE (c/50) | periods | paper's fit |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for a, qn, fi in QUANTITIES:
        vals = [res[g]["per_alpha"][str(a)][qn]["mean"] for g in GRIDS]
        c = celik(hs, vals)
        d = res["c50_L4"]["per_alpha"][str(a)][qn]
        ext = c["extrapolated"]
        rel = f"{100 * (vals[1] / ext - 1):+.1f}%" if ext else "-"
        order = order_text(c)
        out.append(f"| {a} | {qn} | {vals[0]:.4f} | {vals[1]:.4f} | {vals[2]:.4f} | {order} | {ext:.4f} | "
                   f"{100 * c['gci']:.1f}% | {rel} | {d['se']:.4f} | {d['batches']} | {fit(a)[fi]:.4f} |")
    out.append("")
    variants = [n for n in VARIANTS if res[n]]
    if variants:
        out += ["| alpha | quantity | c/50, 4 levels | " + " | ".join(variants) + " |", "|---|---|---|" + "---|" * len(variants)]
        for a, qn, _ in QUANTITIES:
            base = res["c50_L4"]["per_alpha"][str(a)][qn]["mean"]
            cells = [f"{100 * (res[n]['per_alpha'][str(a)][qn]['mean'] / base - 1):+.2f}%" for n in variants]
            out.append(f"| {a} | {qn} | {base:.4f} | " + " | ".join(cells) + " |")
        out.append("")
    return out + series_l6_table() + finest_grid_table() + local_table() + finest_local_table() + accuracy_table() + treatment_table("hat") + treatment_table("sj") + shear_fine_table() + long_table() + start_table() + box_table()


def series_l6_table() -> list[str]:
    """The grid series on the 6-level box: h -> 0 from its three finest computed grids (with
    c/128: also from c/32, c/50, c/80 as a check), each grid's distance from it."""
    res = {n: load("forces", n) for n in GRIDS_L6}
    done = [n for n in GRIDS_L6 if res[n]]
    if len(done) < 3:
        return [f"(forces on the 6-level box: {', '.join(done) or 'none'} computed so far)", ""]
    cpc = {n: res[n]["params"]["cells_per_chord"] for n in done}
    fine = done[-3:]
    head = " | ".join(f"c/{cpc[n]}" for n in done)
    out = [f"Forces on the 6-level box; h -> 0 from {', '.join(f'c/{cpc[n]}' for n in fine)}:", "",
           f"| alpha | quantity | {head} | order p | h->0 | GCI(c/{cpc[fine[-1]]}) | "
           + " | ".join(f"c/{cpc[n]} vs h->0" for n in done) + (" | h->0 from the three coarser" if len(done) == 4 else "")
           + " | SE (c/50) |", "|---|---|" + "---|" * (2 * len(done) + 4 + (len(done) == 4))]
    for a, qn, _ in QUANTITIES:
        vals = [res[n]["per_alpha"][str(a)][qn]["mean"] for n in done]
        c = celik([1 / cpc[n] for n in fine], vals[-3:])
        ext = c["extrapolated"]
        order = order_text(c)
        coarse = f" | {celik([1 / cpc[n] for n in done[:3]], vals[:3])['extrapolated']:.4f}" if len(done) == 4 else ""
        se = res["c50_L6"]["per_alpha"][str(a)][qn]["se"] if res["c50_L6"] else float("nan")
        out.append(f"| {a} | {qn} | " + " | ".join(f"{v:.4f}" for v in vals) + f" | {order} | {ext:.4f} | {100 * c['gci']:.1f}% | "
                   + " | ".join(f"{100 * (v / ext - 1):+.1f}%" for v in vals) + f"{coarse} | {se:.4f} |")
    return out + [""]


def finest_grid_table() -> list[str]:
    """The angles computed so far on c/128 (6-level box), while it is not computed at every angle:
    h -> 0 from c/50, c/80, c/128 beside the one from c/32, c/50, c/80."""
    if load("forces", "c128_L6"):
        return []  # whole: in the series table
    fine = part_angles("c128_L6")
    res = {n: load("forces", n) for n in ("c32_L6", "c50_L6", "c80_L6")}
    if not fine or not all(res.values()):
        return []
    angles = sorted(fine)
    out = [f"c/128 on the 6-level box at {', '.join(f'{a} deg' for a in angles)} (the other angles not computed); "
           "h -> 0 from c/50, c/80, c/128, and from c/32, c/50, c/80 as above:", "",
           "| alpha | quantity | c/32 | c/50 | c/80 | c/128 | order p | h->0 | GCI(c/128) | c/50 vs h->0 | c/80 vs h->0 | "
           "h->0 from c/32-c/80 | SE (c/128) | ms per plate control step (c/128) |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for a, qn, _ in QUANTITIES:
        if a not in fine:
            continue
        vals = [res[n]["per_alpha"][str(a)][qn]["mean"] for n in res] + [fine[a][qn]["mean"]]
        c = celik([1 / 50, 1 / 80, 1 / 128], vals[1:])
        old = celik([1 / 32, 1 / 50, 1 / 80], vals[:3])["extrapolated"]
        ext = c["extrapolated"]
        order = order_text(c)
        out.append(f"| {a} | {qn} | " + " | ".join(f"{v:.4f}" for v in vals) + f" | {order} | {ext:.4f} | "
                   f"{100 * c['gci']:.1f}% | {100 * (vals[1] / ext - 1):+.1f}% | {100 * (vals[2] / ext - 1):+.1f}% | "
                   f"{old:.4f} | {fine[a][qn]['se']:.4f} | {fine[a]['_ms']:.0f} |")
    return out + [""]


def clean(c: dict) -> bool:
    """Whether celik()'s extrapolation is a reference: a monotone series of observed order in [0.5, 3]."""
    return c["monotone"] and c["order"] is not None and 0.5 <= c["order"] <= 3


def reference(a: int, qn: str, uniform: dict, fine: dict, corrected: bool = True) -> tuple[dict, str]:
    """The h -> 0 reference of one mean on the 6-level box: from c/50, c/80, c/128 where c/128 is
    computed at that angle (``fine``: part_angles("c128_L6")), else from c/32, c/50, c/80
    (``uniform``: their loaded cases by name). Where the c/50-c/128 series is not clean and the
    jump-corrected c/50, c/80, c/128 at that angle is (``corrected``), the corrected series' h -> 0:
    the two boundaries converge to one limit wherever both are clean (docs/cfd.md, study 2)."""
    names = ["c50_L6", "c80_L6"] if a in fine else ["c32_L6", "c50_L6", "c80_L6"]
    vals = [uniform[n]["per_alpha"][str(a)][qn]["mean"] for n in names] + ([fine[a][qn]["mean"]] if a in fine else [])
    hs = [1 / 50, 1 / 80, 1 / 128] if a in fine else [1 / 32, 1 / 50, 1 / 80]
    c = celik(hs, vals)
    if corrected and a in fine and not clean(c):
        sj, fine_sj = [load("forces", n) for n in ("c50_L6_sj", "c80_L6_sj")], part_angles("c128_L6_sj")
        if all(sj) and a in fine_sj:
            alt = celik(hs, [r["per_alpha"][str(a)][qn]["mean"] for r in sj] + [fine_sj[a][qn]["mean"]])
            if clean(alt):
                return alt, "c/50-c/128 sj"
    return c, "c/50-c/128" if a in fine else "c/32-c/80"


def computed(names) -> dict:
    """The forces cases among ``names`` that have results (whole or joined from parts)."""
    return {n: r for n in names if (r := load("forces", n))}


def distance_cell(v: float | None, ref: dict) -> str:
    """v's distance from a reference (celik()'s dict), in brackets where the reference's order is
    outside [0.5, 3] or its series not monotone; "-" for a value not computed."""
    if v is None:
        return "-"
    text = f"{100 * (v / ref['extrapolated'] - 1):+.1f}%"
    return text if clean(ref) else f"({text})"


def local_table() -> list[str]:
    """Each locally refined grid (GRIDS_LOCAL) beside the uniform series: every mean's distance
    from the reference of its angle, and the cost per plate control step."""
    uniform = {n: load("forces", n) for n in UNIFORM}
    local = computed(GRIDS_LOCAL)
    if not local or not all(uniform.values()):
        return []
    fine = part_angles("c128_L6")
    cols = ["c/50", "c/80", "c/128", *local]
    family = all(n in local for n in LOCAL_FAMILY)
    out = ["Locally refined grids against the uniform 6-level series (distance from the h -> 0 reference of each angle; "
           "a reference of order outside [0.5, 3] or from a series not monotone in brackets)"
           + ("; last columns: h -> 0 of the local family c/50, c50_in100, c50_in200 (the outer levels fixed)" if family else "")
           + ":", "",
           "| alpha | quantity | reference | h->0 | " + " | ".join(f"{c} vs h->0" for c in cols) + " |"
           + (" local order | local h->0 | vs h->0 |" if family else ""),
           "|---|---|---|---|" + "---|" * (len(cols) + 3 * family)]
    for a, qn, _ in QUANTITIES:
        ref, label = reference(a, qn, uniform, fine)
        ext = ref["extrapolated"]
        vals = [uniform["c50_L6"]["per_alpha"][str(a)][qn]["mean"], uniform["c80_L6"]["per_alpha"][str(a)][qn]["mean"],
                fine[a][qn]["mean"] if a in fine else None] + [r["per_alpha"][str(a)][qn]["mean"] for r in local.values()]
        cells = [distance_cell(v, ref) for v in vals]
        if family:
            lc = celik(LOCAL_H, [vals[0], *(local[n]["per_alpha"][str(a)][qn]["mean"] for n in LOCAL_FAMILY)])
            cells += [order_text(lc), f"{lc['extrapolated']:.4f}", f"{100 * (lc['extrapolated'] / ext - 1):+.1f}%"]
        out.append(f"| {a} | {qn} | {label} | {ext:.4f} | " + " | ".join(cells) + " |")
    ms = [uniform["c50_L6"]["ms_per_plate_control_step"], uniform["c80_L6"]["ms_per_plate_control_step"],
          (np.median([v["_ms"] for v in fine.values()]) if fine else float("nan"))] + [r["ms_per_plate_control_step"] for r in local.values()]
    out.append("| | ms per plate control step | | | " + " | ".join(f"{m:.0f}" for m in ms) + " |" + " |" * (3 * family))
    return out + [""]


def finest_local_table() -> list[str]:
    """c/400 over the plate (c50_in400) at its computed angles: h -> 0 of c/100, c/200, c/400 at the
    plate (the finest grid 2x finer than the default's) and the default grid's (c50_in200) distance
    from it, beside the uniform references."""
    fine400 = part_angles("c50_in400")
    started = {a: v for a, v in part_angles("c50_in400_start").items() if a not in fine400}
    fine400.update(started)
    res = computed(["c50_in100", "c50_in200", *UNIFORM])
    if not fine400 or len(res) < 2 + len(UNIFORM):
        return []
    uniform, fine = {n: res[n] for n in UNIFORM}, part_angles("c128_L6")
    out = ["c/400 over the plate (c50_in400, angles computed so far): h -> 0 of c/100, c/200, c/400 at the plate, "
           "and the default grid's distance from it and from the reference of study 1"
           + (f" (c50_in400 at {', '.join(str(a) for a in sorted(started))} deg: c50_in400_start, its impulsive start "
              f"resolved in {GRIDS_START['c50_in400_start']['start_substeps']} time steps)" if started else "") + ":", "",
           "| alpha | quantity | c50_in100 | c50_in200 (default) | c50_in400 | order | h->0 | c50_in200 vs h->0 | "
           "reference (study 1) | c50_in200 vs reference | c50_in400 vs reference | SE (c50_in400) |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for a, qn, _ in QUANTITIES:
        if a not in fine400:
            continue
        vals = [res["c50_in100"]["per_alpha"][str(a)][qn]["mean"], res["c50_in200"]["per_alpha"][str(a)][qn]["mean"],
                fine400[a][qn]["mean"]]
        c = celik([1 / 100, 1 / 200, 1 / 400], vals)
        ref, where = reference(a, qn, uniform, fine)
        out.append(f"| {a} | {qn} | " + " | ".join(f"{v:.4f}" for v in vals) + f" | {order_text(c)} | {c['extrapolated']:.4f} | "
                   f"{distance_cell(vals[1], c)} | {ref['extrapolated']:.4f} ({where}) | {distance_cell(vals[1], ref)} | "
                   f"{distance_cell(vals[2], ref)} | {fine400[a][qn]['se']:.4f} |")
    return out + [""] + history_convergence(res["c50_in100"], res["c50_in200"], fine400)


def history_convergence(coarse: dict, mid: dict, fine400: dict) -> list[str]:
    """Whether the force histories themselves converge, whatever a window's mean does: the RMS over
    T_START to the end of the difference between consecutive grids (c/100 to c/200, c/200 to c/400 at
    the plate), and its ratio (2^p at order p), at each angle of c50_in400."""
    out = [f"The force histories on c/100, c/200, c/400 at the plate: RMS of the difference between consecutive grids over "
           f"{T_START:g}-{T_FORCES:g} c/U0, and its ratio (2^p at order p):", "",
           "| alpha | cL: c/200 - c/100 | cL: c/400 - c/200 | ratio | cD: c/200 - c/100 | cD: c/400 - c/200 | ratio |",
           "|---|---|---|---|---|---|---|"]
    validated = {(a, qn) for a, qn, _ in QUANTITIES}  # no lift at 0 deg (zero by symmetry)
    for a in sorted(fine400):
        runs = [coarse["per_alpha"][str(a)], mid["per_alpha"][str(a)], fine400[a]]
        t = np.asarray(runs[0]["t"])
        if any(len(r["t"]) != len(t) or not np.allclose(r["t"], t) for r in runs):
            raise ValueError(f"forces at {a} deg: the three grids' histories are not sampled at the same times")
        m = t >= T_START
        cells = []
        for key, qn in (("cl", "cL"), ("cd", "cD")):
            if (a, qn) not in validated:
                cells += ["-"] * 3
                continue
            q = [np.asarray(r[key])[m] for r in runs]
            d1, d2 = (float(np.sqrt(np.mean((q[i + 1] - q[i]) ** 2))) for i in (0, 1))
            cells += [f"{d1:.4f}", f"{d2:.4f}", f"{d1 / d2:.2f}"]
        out.append(f"| {a} | " + " | ".join(cells) + " |")
    return out + [""]


def accuracy_table() -> list[str]:
    """Every grid and boundary treatment against the reference of each mean at 10-60 deg (the force
    target's angles): how many of the means with a clean reference lie within 3% of it, the largest
    distance, and the cost per plate control step."""
    uniform = {n: load("forces", n) for n in UNIFORM}
    fine = part_angles("c128_L6")
    if not all(uniform.values()) or not fine:
        return []
    def as_case(parts: dict) -> dict:  # part_angles() in the shape of a loaded case
        return {"per_alpha": {str(a): v for a, v in parts.items()},
                "ms_per_plate_control_step": float(np.median([v["_ms"] for v in parts.values()]))}

    rows = {**uniform, "c128_L6": as_case(fine), **computed([*GRIDS_LOCAL, *GRIDS_HAT, *GRIDS_SHEAR])}
    if fine_sj := part_angles("c128_L6_sj"):
        rows["c128_L6_sj"] = as_case(fine_sj)
    refs = {(a, qn): reference(a, qn, uniform, fine)[0] for a, qn, _ in QUANTITIES if a >= 10}
    out = ["Every grid against the reference of each mean at 10-60 deg (the means whose reference is clean: order in "
           "[0.5, 3], monotone; c128_L6_sj: its computed angles only):", "",
           "| grid | means with a reference | within 3% | largest distance | ms per plate control step |", "|---|---|---|---|---|"]
    for n, r in rows.items():
        d = {(a, qn): 100 * (r["per_alpha"][str(a)][qn]["mean"] / ref["extrapolated"] - 1)
             for (a, qn), ref in refs.items() if clean(ref) and str(a) in r["per_alpha"]}
        worst = max(d, key=lambda k: abs(d[k]))
        out.append(f"| {n} | {len(d)} | {sum(abs(v) <= 3 for v in d.values())} | {d[worst]:+.1f}% ({worst[0]} deg {worst[1]}) | "
                   f"{r['ms_per_plate_control_step']:.0f} |")
    return out + [""]


def treatment_table(tag: str) -> list[str]:
    """A boundary treatment's series (TREATMENTS[tag]) against the default treatment's h -> 0
    reference of each angle: each grid's distance from it beside the default-treatment grid of the
    same h, and the treatment's own h -> 0 (c/32, c/50, c/80) with its distance from the reference."""
    grids, label = TREATMENTS[tag]
    uniform = {n: load("forces", n) for n in UNIFORM}
    res = computed(grids)
    if not res or not all(uniform.values()):
        return []
    fine = part_angles("c128_L6")
    family = len(res) == len(grids)
    cols = [n.removesuffix(f"_L6_{tag}") for n in res]
    out = [f"{label[0].upper()}{label[1:]} ({tag}) against the default boundary on the 6-level box (distance from the h -> 0 "
           "reference of each angle, as above; in brackets where that reference's order is outside [0.5, 3] or its "
           "series not monotone)" + (f"; last columns: h -> 0 of the {tag} series c/32, c/50, c/80" if family else "") + ":", "",
           "| alpha | quantity | reference | h->0 | " + " | ".join(f"{c} | {c} {tag}" for c in cols) + " |"
           + (f" {tag} order | {tag} h->0 | vs h->0 |" if family else ""),
           "|---|---|---|---|" + "---|---|" * len(cols) + "---|" * (3 * family)]
    for a, qn, _ in QUANTITIES:
        ref, where = reference(a, qn, uniform, fine)
        ext = ref["extrapolated"]
        cells = [distance_cell(r["per_alpha"][str(a)][qn]["mean"], ref) for n in res for r in (uniform[n.removesuffix(f"_{tag}")], res[n])]
        if family:
            c = celik([1 / 32, 1 / 50, 1 / 80], [res[n]["per_alpha"][str(a)][qn]["mean"] for n in grids])
            cells += [order_text(c), f"{c['extrapolated']:.4f}", f"{100 * (c['extrapolated'] / ext - 1):+.1f}%"]
        out.append(f"| {a} | {qn} | {where} | {ext:.4f} | " + " | ".join(cells) + " |")
    ms = [f"{uniform[n.removesuffix(f'_{tag}')]['ms_per_plate_control_step']:.0f} | {r['ms_per_plate_control_step']:.0f}" for n, r in res.items()]
    out.append("| | ms per plate control step | | | " + " | ".join(ms) + " |" + " |" * (3 * family))
    return out + [""]


def shear_fine_table() -> list[str]:
    """The jump-corrected series with c/128 (GRIDS_SHEAR_FINE) at its computed angles: h -> 0 of the
    corrected c/50, c/80, c/128 beside the default boundary's reference."""
    fine_sj = part_angles("c128_L6_sj")
    res = {n: load("forces", n) for n in ("c50_L6_sj", "c80_L6_sj", *UNIFORM)}
    if not fine_sj or not all(res.values()):
        return []
    fine = part_angles("c128_L6")
    uniform = {n: res[n] for n in UNIFORM}
    out = ["The jump correction with c/128 (angles computed so far), against the default boundary's reference:", "",
           "| alpha | quantity | reference h->0 | c/50 sj | c/80 sj | c/128 sj | c/128 | sj order (c/50-c/128) | sj h->0 | vs h->0 | "
           "c/128 sj vs h->0 | c/128 vs h->0 | SE (c/128 sj) |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for a, qn, _ in QUANTITIES:
        if a not in fine_sj:
            continue
        ref, _ = reference(a, qn, uniform, fine, corrected=False)
        ext = ref["extrapolated"]
        vals = [res["c50_L6_sj"]["per_alpha"][str(a)][qn]["mean"], res["c80_L6_sj"]["per_alpha"][str(a)][qn]["mean"], fine_sj[a][qn]["mean"]]
        c = celik([1 / 50, 1 / 80, 1 / 128], vals)
        plain = fine[a][qn]["mean"] if a in fine else None
        out.append(f"| {a} | {qn} | {ext:.4f} | " + " | ".join(f"{v:.4f}" for v in vals) + " | "
                   + ("-" if plain is None else f"{plain:.4f}") + f" | {order_text(c)} | "
                   f"{c['extrapolated']:.4f} | {100 * (c['extrapolated'] / ext - 1):+.1f}% | {distance_cell(vals[2], ref)} | "
                   f"{distance_cell(plain, ref)} | {fine_sj[a][qn]['se']:.4f} |")
    return out + [""]


def long_table() -> list[str]:
    """The long runs (GRIDS_LONG, to 80 c/U0, means from 40): each grid's mean beside its 15-35 c/U0
    one; the h -> 0 of the long means of the local family (c/50, c50_in100, c50_in200) and of the
    uniform series (c/32, c/50, c/80), in brackets where not clean, and the default grid's
    (c50_in200) distance from the latter."""
    runs = {n.removesuffix("_long"): part_angles(n) for n in GRIDS_LONG}
    runs = {n: r for n, r in runs.items() if r}
    if not runs:
        return []
    shorts = {n: part_angles(n) for n in runs}
    families = {"local": (["c50_L6", *LOCAL_FAMILY], LOCAL_H), "uniform": (list(UNIFORM), [1 / 32, 1 / 50, 1 / 80])}
    out = ["Long runs (80 c/U0; means over the whole periods after 40 c/U0, batch-means SE in brackets) beside "
           "the same grid's 15-35 c/U0 mean; h -> 0 of the long means of the local family (c/50, c50_in100, c50_in200) "
           "and of the uniform series (c/32, c/50, c/80); the default grid's (c50_in200) distance from the uniform one:", "",
           "| alpha | quantity | " + " | ".join(f"{n}: 40-80 | 15-35" for n in runs)
           + " | local order | local h->0 | uniform order | uniform h->0 | c50_in200 vs uniform h->0 |",
           "|---|---|" + "---|---|" * len(runs) + "---|---|---|---|---|"]
    angles = sorted(set().union(*(set(r) for r in runs.values())))
    for a in angles:
        for qn in ("cL", "cD"):
            cells = [f"{r[a][qn]['mean']:.4f} ({r[a][qn]['se']:.4f}) | {shorts[n][a][qn]['mean']:.4f}" if a in r else "- | -"
                     for n, r in runs.items()]
            lims = {}
            for fam, (names, hs) in families.items():
                if all(m in runs and a in runs[m] for m in names):
                    lims[fam] = celik(hs, [runs[m][a][qn]["mean"] for m in names])
                    ext = f"{lims[fam]['extrapolated']:.4f}"
                    cells.append(f"{order_text(lims[fam])} | " + (ext if clean(lims[fam]) else f"({ext})"))
                else:
                    cells.append("- | -")
            default = runs.get("c50_in200", {}).get(a)
            cells.append(distance_cell(default[qn]["mean"], lims["uniform"]) if default and "uniform" in lims else "-")
            out.append(f"| {a} | {qn} | " + " | ".join(cells) + " |")
    return out + [""]


def start_table() -> list[str]:
    """The default grid with its impulsive start resolved in time (c50_in200_start) against the
    default (c50_in200) at its computed angles: change of each mean, in % and in the two runs'
    combined batch-means SE."""
    runs, default = part_angles("c50_in200_start"), part_angles("c50_in200")
    if not runs or not default:
        return []
    n = GRIDS_START["c50_in200_start"]["start_substeps"]
    out = [f"The impulsive start resolved in time (c50_in200_start: its first control step in {n} time steps, the Courant "
           f"rule up to {n}) against the default grid's Courant-rule start (c50_in200):", "",
           "| alpha | quantity | c50_in200 | c50_in200_start | change | change / SE |", "|---|---|---|---|---|---|"]
    for a in sorted(runs):
        for qn in ("cL", "cD"):
            x, y = default[a][qn], runs[a][qn]
            se = math.hypot(x["se"], y["se"])
            out.append(f"| {a} | {qn} | {x['mean']:.4f} | {y['mean']:.4f} | {100 * (y['mean'] / x['mean'] - 1):+.2f}% | "
                       + (f"{(y['mean'] - x['mean']) / se:+.1f} |" if se > 0 else "- |"))
    return out + [""]


def box_table() -> list[str]:
    """Each doubling of the box at c/50 (4 -> 5 -> 6 -> 7 levels): change of every mean."""
    names = ["c50_L4", "c50_L5", "c50_L6", "c50_L7"]
    res = {n: load("forces", n) for n in names}
    names = [n for n in names if res[n]]
    if len(names) < 2:
        return []
    lv = {n: res[n]["params"]["levels"] for n in names}
    out = ["Box doubled at c/50 (change of each mean; its batch-means SE at the larger box in brackets):", "",
           "| alpha | quantity | " + " | ".join(f"{lv[a]} -> {lv[b]} levels" for a, b in zip(names, names[1:])) + " |",
           "|---|---|" + "---|" * (len(names) - 1)]
    for a, qn, _ in QUANTITIES:
        cells = []
        for x, y in zip(names, names[1:]):
            vx, vy = res[x]["per_alpha"][str(a)][qn], res[y]["per_alpha"][str(a)][qn]
            cells.append(f"{100 * (vy['mean'] / vx['mean'] - 1):+.2f}% ({100 * vy['se'] / vy['mean']:.2f}%)")
        out.append(f"| {a} | {qn} | " + " | ".join(cells) + " |")
    return out + [""]


def impulsive_table() -> list[str]:
    out = []
    for name in ("midpoint", "ends", "ends_r2", "local", "hat", "local_hat", "shear"):
        r = load("impulsive", name)
        if not r:
            continue
        g = r["grids"]
        kernel = r.get("kernel", "roma3")
        what = (f"the uniform c/50 grid (6 levels) and the locally refined grids (c50_in200: the default; h: the finest level's), "
                f"kernel {kernel}, explicit diffusion"
                if name.startswith("local") else f"markers {r['markers']}, retraction {r['ib_retraction']} cells, kernel {kernel}"
                   f", jump correction {r.get('jump_correction', 'none')}")
        out += [f"Impulsive response, {what}:", "",
                "| grid | added-mass ratio | inertia ratio | L/c from mass | L/c from inertia |", "|---|---|---|---|---|"]
        for row in g:
            label = f"{row['grid']} (c/{row['cells_per_chord']})" if "grid" in row else f"c/{row['cells_per_chord']}"
            out.append(f"| {label} | {row['added_mass_ratio']:.4f} | {row['inertia_ratio']:.4f} | "
                       f"{row['length_from_mass']:.4f} | {row['length_from_inertia']:.4f} |")
        fine = [x for x in g if x["grid"] in ("c50_L6", *LOCAL_FAMILY)] if name.startswith("local") else g[-3:]
        for key in ("added_mass_ratio", "length_from_mass", "length_from_inertia"):
            c = celik([1 / x["cells_per_chord"] for x in fine], [x[key] for x in fine])
            out.append(f"\n{key}: h -> 0 from c/{fine[0]['cells_per_chord']}, c/{fine[1]['cells_per_chord']}, "
                       f"c/{fine[2]['cells_per_chord']}: {c['extrapolated']:.4f} (order {c['order']:.2f})")
        out.append("")
    return out


def flight_table() -> list[str]:
    out = []
    names = [n for n in dict.fromkeys([*GRIDS, *VARIANTS, *GRIDS_L6, *GRIDS_LOCAL, *GRIDS_HAT, *GRIDS_SHEAR]) if load("flight", n)]
    if not names:
        return out
    res = {n: load("flight", n) for n in names}
    plates = [pl["name"] for pl in res[names[0]]["plates"]]
    out += ["| plate | " + " | ".join(names) + " | low-order |", "|---|" + "---|" * (len(names) + 1)]
    for j, pn in enumerate(plates):
        cells = []
        for n in names:
            pl = res[n]["plates"][j]
            x, y, u = pl["cfd"][-1][0], pl["cfd"][-1][1], pl["cfd"][-1][2]
            cells.append(f"({x / 0.01:.3f}, {y / 0.01:.3f})c u {u:.3f}")
        lo = res[names[0]]["plates"][j]["low_order"][-1]
        out.append(f"| {pn} | " + " | ".join(cells) + f" | ({lo[0] / 0.01:.3f}, {lo[1] / 0.01:.3f})c u {lo[2]:.3f} |")
    out.append("")
    out += ["Distance to B at the end of each episode [c]:", "", "| plate | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for j, pn in enumerate(plates):
        if "episode" in pn:
            out.append(f"| {pn} | " + " | ".join(f"{res[n]['plates'][j]['distance_to_B'] / 0.01:.4f}" for n in names) + " |")
    out.append("")
    return out


def report() -> str:
    text = "\n".join(["# CFD validation tables (generated by experiments/cfd_validation.py report)", "",
                      *forces_table(), *impulsive_table(), *flight_table()])
    (OUT / "tables.md").write_text(text + "\n")
    figures()
    return text


def figures() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    IMG.mkdir(parents=True, exist_ok=True)
    res = {n: load("forces", n) for n in GRIDS}
    if all(res.values()):
        al = np.linspace(0, 60, 100)
        fig, ax = plt.subplots(1, 2, figsize=(9, 3.6))
        for i, qn in enumerate(("cL", "cD")):
            ax[i].plot(al, [fit(x)[i] for x in al], "k-", lw=0.8, label="paper's fit (comparison)")
            for g, mk in zip(GRIDS, "os^"):
                pa = res[g]["per_alpha"]
                ax[i].errorbar(ALPHAS, [pa[str(a)][qn]["mean"] for a in ALPHAS], yerr=[2 * pa[str(a)][qn]["se"] for a in ALPHAS],
                               fmt=mk, ms=4, capsize=2, label=f"c/{res[g]['params']['cells_per_chord']}")
            ax[i].set_xlabel(r"$\alpha$ [deg]")
            ax[i].set_ylabel(f"mean ${qn[0].lower()}_{qn[1]}$")
            ax[i].grid(alpha=0.3)
            ax[i].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(IMG / "cfd_polar.png", dpi=120)
        plt.close(fig)
        fig, ax = plt.subplots(figsize=(7, 3.4))
        default = load("forces", "c50_in200")  # the default grid, when computed; else the first series' c/50
        pa = (default or res["c50_L4"])["per_alpha"]
        for a in ALPHAS:
            ax.plot(pa[str(a)]["t"], pa[str(a)]["cl"], lw=0.8, label=f"{a} deg")
        ax.axvline(T_START, color="k", lw=0.6, ls=":")
        ax.set_xlabel("t U0 / c")
        ax.set_ylabel("$c_L$ (default grid)" if default else "$c_L$ (c/50, 4 levels)")
        ax.set_ylim(-0.5, 3)
        ax.legend(ncol=4, fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(IMG / "cfd_history.png", dpi=120)
        plt.close(fig)
    imp = {n: load("impulsive", n) for n in ("midpoint", "ends", "ends_r2")}
    if any(imp.values()):
        fig, ax = plt.subplots(figsize=(5.5, 3.4))
        for n, r in imp.items():
            if r:
                h = [1 / g["cells_per_chord"] for g in r["grids"]]
                ax.plot(h, [g["added_mass_ratio"] for g in r["grids"]], "o-", ms=3, label=f"{n}: added mass")
                ax.plot(h, [g["inertia_ratio"] for g in r["grids"]], "s--", ms=3, label=f"{n}: inertia")
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_xlabel("h / c")
        ax.set_ylabel("ratio to potential flow")
        ax.set_xlim(left=0)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(IMG / "cfd_added_mass.png", dpi=120)
        plt.close(fig)
    fl = {n: load("flight", n) for n in GRIDS}
    if all(fl.values()):
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
        for g, ls in zip(GRIDS, ("-", "--", ":")):
            for pl, col in zip(fl[g]["plates"], plt.rcParams["axes.prop_cycle"].by_key()["color"]):
                c = np.array(pl["cfd"])
                ax[0].plot(c[:, 0] / 0.01, c[:, 1] / 0.01, ls, color=col, lw=1, label=pl["name"] if g == "c50_L4" else None)
                if pl["name"] == "hand-made episode":
                    ax[1].plot(np.array(pl["force"])[:, 1], ls, color=col, label=f"c/{fl[g]['params']['cells_per_chord']}")
        lo = np.array(fl["c50_L4"]["plates"][2]["low_order"])
        ax[0].plot(lo[:, 0] / 0.01, lo[:, 1] / 0.01, "k-.", lw=0.8, label="hand-made, low-order")
        ax[0].plot([TARGET[0] / 0.01], [TARGET[1] / 0.01], "r*", ms=10)
        ax[0].set_xlabel("x / c")
        ax[0].set_ylabel("y / c")
        ax[0].legend(fontsize=6)
        ax[1].set_xlabel("control step")
        ax[1].set_ylabel("$F_y$ [N], hand-made episode")
        ax[1].legend(fontsize=7)
        for axi in ax:
            axi.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(IMG / "cfd_flight.png", dpi=120)
        plt.close(fig)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("action", choices=["run", "report"])
    ap.add_argument("--only", default="", help="comma-separated studies: forces, flight, impulsive")
    ap.add_argument("--cases", default="", help="comma-separated case names (c32, c50_L4, c80, c50_L5, ...)")
    ap.add_argument("--force", action="store_true", help="recompute cases whose file exists")
    ap.add_argument("--alphas", default="", help="forces: only these angles (a part of each case, joined by report)")
    a = ap.parse_args()
    if a.action == "run":
        alphas = sorted(int(x) for x in a.alphas.split(",") if x) or ALPHAS
        if not set(alphas) <= set(ALPHAS):
            ap.error(f"--alphas: each angle one of {ALPHAS}, got {a.alphas}")
        run({x for x in a.only.split(",") if x}, {x for x in a.cases.split(",") if x}, a.force, alphas)
    print(report())


if __name__ == "__main__":
    main()

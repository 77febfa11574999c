"""The live case runners: forces on fixed plates, free flight, the impulsive response; and ``run``,
which computes every live case of families.py that has no file yet (a killed run loses at most the
case in progress; a rerun resumes). Archived cases have no runner."""

from __future__ import annotations

import math
import time

import numpy as np

from aerorl.cfd.flow_cache import initial_flow
from aerorl.cfd.grids import GRIDS, IMPULSIVE_CELLS_PER_CHORD, LOCAL, UNIFORM_L6, uniform
from aerorl.cfd.solver import CfdParams, PlateSolver
from experiments.cfd_validation.episodes import flight_plates, low_order_path
from experiments.cfd_validation.families import ALPHAS, CASES, FAMILIES, IMPULSIVE, T_FORCES, T_START, TARGET, live
from experiments.cfd_validation.numerics import period_mean
from experiments.cfd_validation.store import load, part_name, path, provenance, save


def log(*a):
    print(time.strftime("%H:%M:%S"), *a, flush=True)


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


def flight_case(params: dict) -> dict:
    """The seven plates of episodes.flight_plates() in one solver from the converged initial flow,
    beside the low-order model's paths."""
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


def impulsive_case(grids: dict | None = None) -> dict:
    """The inviscid impulsive response on each grid of the uniform series (IMPULSIVE_CELLS_PER_CHORD)
    or of ``grids`` (name -> grid keys: a row per grid, with its name). Explicit diffusion on every
    grid: the first step's vorticity is then the no-slip solve's alone (Crank-Nicolson would
    diffuse it within the step)."""
    t0 = time.perf_counter()
    rows = []
    for name, kw in (grids.items() if grids else [(None, uniform(cpc)) for cpc in IMPULSIVE_CELLS_PER_CHORD]):
        p = CfdParams(**{**kw, "precision": "float64", "diffusion": "explicit"})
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
    return {"diffusion": "explicit", "grids": rows, **provenance(time.perf_counter() - t0)}


def runners() -> list[tuple[str, str, callable]]:
    """(study, case, runner) of every live case; a forces runner takes the angles to compute."""
    out = []
    for c in live("forces"):
        out.append(("forces", c.name, lambda alphas, kw=c.params: forces_case(kw, alphas)))
        if "flight" in c.studies:
            out.append(("flight", c.name, lambda kw=c.params: flight_case(kw)))
    named = {**UNIFORM_L6, **LOCAL, **GRIDS}
    for c in IMPULSIVE.values():
        if not c.archived:
            grids = {n: named[n] for n in c.grids} or None
            out.append(("impulsive", c.name, lambda grids=grids: impulsive_case(grids)))
    return out


def run(only: set, names: set, force: bool, alphas: list[int] = ALPHAS) -> None:
    """Compute every live case of the studies ``only`` and names ``names`` (empty: all) that has no
    file yet (``force``: every one); forces cases only at ``alphas`` (a part, joined by ``load``)."""
    unknown = names - {n for _, n, _ in runners()}
    if unknown:
        archived = sorted(n for n in unknown if n in CASES or n in IMPULSIVE)
        raise SystemExit(f"no live runner for {', '.join(sorted(unknown))}"
                         + (f" ({', '.join(archived)}: archived results, their settings outside the production configuration)" if archived else ""))
    todo = [c for c in runners() if (not only or c[0] in only) and (not names or c[1] in names)]
    first = set(FAMILIES["first"].cases)
    # the targets first: every study on the three grids, then the variants
    todo.sort(key=lambda c: (c[1] not in first and c[0] != "impulsive", c[0] != "impulsive"))
    for study, name, fn in todo:
        part = part_name(name, alphas) if study == "forces" else name
        if (path(study, part).exists() or load(study, name)) and not force:
            continue
        log(f"{study}/{part}")
        save(study, part, fn(alphas) if study == "forces" else fn())
        log(f"{study}/{part} written")

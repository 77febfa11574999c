"""The validation study's cases and refinement families, declared as data.

A **case** is a grid of aerorl/cfd/grids.py, at most one setting changed, and the studies it is run
in (``forces``: a fixed plate at every angle of ALPHAS; ``flight``: the seven free plates); each
writes one file per study, docs/results/cfd/<study>/<case>.json. A case is **live** (``run``
computes it from this code) or **archived**: its settings are outside the production
configuration (the first-generation boundary, the 2-point kernel, the jump correction), its files stay, the report still reads them and names the solver commit that produced them
(``solver_commit`` in each file), and no runner for it remains. ``archived`` says which setting.

A **family** is the cases of one refinement, coarse to fine, with the finest spacing of each: what
it measures and which table of docs/results/cfd/tables.md shows it. tables.py generates the tables
from these declarations; CASES' order is the order of the report's columns.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from aerorl.cfd.grids import BOX, FIRST_SERIES, LOCAL, UNIFORM_L6

ALPHAS = [0, 10, 20, 30, 40, 50, 60]
T_FORCES, T_START = 35.0, 15.0  # a forces case's run length and the start of its averaging window, c/U0
TARGET = (-0.02, 0.002)  # B, the flights' target [m]
# the tabulated means: (alpha, coefficient, its index in the paper's fit), every one but the lift at 0 deg (zero by symmetry)
QUANTITIES = [(a, qn, i) for a in ALPHAS for i, qn in enumerate(("cL", "cD")) if not (qn == "cL" and a == 0)]

# the settings of the first-generation boundary, of the 2-point kernel and of the tangential jump correction:
# measured (docs/cfd.md), not the production solver's
ENDS, ENDS_R2, HAT, SHEAR = "markers ends", "markers ends, ib_retraction 2", "kernel hat", "jump_correction shear"


@dataclass(frozen=True)
class Case:
    name: str
    params: dict = field(default_factory=dict)  # CfdParams keys, and a forces case's t_end, t_start, start_substeps, aligned
    studies: tuple[str, ...] = ("forces", "flight")
    archived: str = ""  # the setting, no longer in the production solver, of an archived case ("": live)


@dataclass(frozen=True)
class Family:
    name: str
    cases: tuple[str, ...]  # coarse to fine
    h: tuple[float, ...]  # the finest spacing of each [c]
    measures: str
    table: str  # the table that shows it


def _forces(name: str, params: dict | None = None, archived: str = "") -> Case:
    return Case(name, params or {}, ("forces",), archived)


_C50_L4 = FIRST_SERIES["c50_L4"]
_LONG = {"t_end": 80.0, "t_start": 40.0}  # run on to 80 c/U0, the mean over the whole periods after 40
CASES = {c.name: c for c in [
    # the first series, c/32, c/50, c/80 on the 4-level box
    *(Case(n, g) for n, g in FIRST_SERIES.items()),
    # the variants: the first series' c/50 with one setting changed
    Case("c50_L5", BOX["c50_L5"]),                            # the box doubled
    Case("c50_L6", UNIFORM_L6["c50_L6"]),                     # and doubled again (the training grid)
    Case("c50_L7", BOX["c50_L7"]),                            # and again
    Case("c50_dt2", {**_C50_L4, "substeps": 6}),              # half the time step
    Case("c50_f64", {**_C50_L4, "precision": "float64"}),
    Case("c50_cn", {**_C50_L4, "diffusion": "crank_nicolson"}),
    Case("c50_ends", archived=ENDS),
    Case("c50_ends_r2", archived=ENDS_R2),                    # the first-generation boundary
    Case("gen1", archived=ENDS_R2),                           # and its Crank-Nicolson diffusion and float64 fields
    _forces("c50_aligned", {**_C50_L4, "aligned": True}),     # the grid aligned with the free stream (forces only)
    # the uniform series on the 6-level box, with c/128
    *(Case(n, g) for n, g in UNIFORM_L6.items() if n != "c50_L6"),
    # finer levels over the plate only; c50_in200_edge: a misplaced finest level (forces only)
    *(Case(n, g) if n != "c50_in200_edge" else _forces(n, g) for n, g in LOCAL.items()),
    # is the mean stationary by 15 c/U0? the long runs (c128_L6_long, about 90 min of a core per angle: declared, not computed)
    *(_forces(f"{n}_long", {**g, **_LONG}) for n, g in {**UNIFORM_L6, **{m: LOCAL[m] for m in ("c50_in100", "c50_in200")}}.items()),
    _forces("c50_L6_sj_long", archived=SHEAR), _forces("c80_L6_sj_long", archived=SHEAR),
    # the two boundary treatments' series on the 6-level box (and the jump correction's c/128, forces only)
    *(Case(f"{n}_hat", archived=HAT) for n in ("c32_L6", "c50_L6", "c80_L6")),
    *(Case(f"{n}_sj", archived=SHEAR) for n in ("c32_L6", "c50_L6", "c80_L6")),
    _forces("c128_L6_sj", archived=SHEAR),
    # the impulsive start resolved in time: the first control step in start_substeps time steps, the
    # Courant rule up to max_substeps (the rule's own start diverges on c50_in400 at 40 deg)
    _forces("c50_in200_start", {**LOCAL["c50_in200"], "max_substeps": 480, "start_substeps": 480}),
    _forces("c50_in400_start", {**LOCAL["c50_in400"], "max_substeps": 1000, "start_substeps": 1000}),
]}


@dataclass(frozen=True)
class Impulsive:
    """An impulsive-response case: the uniform series (IMPULSIVE_CELLS_PER_CHORD) or named grids."""
    name: str
    grids: tuple[str, ...] = ()  # () : the uniform series
    archived: str = ""


_LOCAL_GRIDS = ("c50_L6", *LOCAL)  # the default beside its locally refined grids
IMPULSIVE = {c.name: c for c in [
    Impulsive("midpoint"), Impulsive("ends", archived=ENDS), Impulsive("ends_r2", archived=ENDS_R2),
    Impulsive("local", _LOCAL_GRIDS), Impulsive("hat", archived=HAT), Impulsive("local_hat", _LOCAL_GRIDS, archived=HAT),
    Impulsive("shear", archived=SHEAR),
]}

_UNIFORM_H = (1 / 32, 1 / 50, 1 / 80)
FAMILIES = {f.name: f for f in [
    Family("first", ("c32", "c50_L4", "c80"), _UNIFORM_H,
           "h -> 0 of every mean on the 4-level box (superseded as the reference by the 6-level series)", "Forces on the 4-level box"),
    Family("variants", ("c50_L4", "c50_L5", "c50_L6", "c50_L7", "c50_dt2", "c50_f64", "c50_cn", "c50_ends", "c50_ends_r2",
                        "gen1", "c50_aligned"), (1 / 50,) * 11,
           "the change of every mean with one setting of the first series' c/50", "(the variants, below the first series)"),
    Family("box", ("c50_L4", "c50_L5", "c50_L6", "c50_L7"), (1 / 50,) * 4,
           "the change of every mean per doubling of the box", "Box doubled at c/50"),
    Family("uniform", ("c32_L6", "c50_L6", "c80_L6", "c128_L6"), (*_UNIFORM_H, 1 / 128),
           "h -> 0 of every mean: the reference (c/50, c/80, c/128; c/32, c/50, c/80 as a check)", "Forces on the 6-level box"),
    Family("local", ("c50_L6", "c50_in100", "c50_in200"), (1 / 50, 1 / 100, 1 / 200),
           "each locally refined grid against the reference, and the family's own h -> 0", "Locally refined grids"),
    Family("local_fine", ("c50_in100", "c50_in200", "c50_in400"), (1 / 100, 1 / 200, 1 / 400),
           "h -> 0 at the plate with a grid 2x finer than the reference grid; the force histories' convergence", "c/400 over the plate"),
    Family("hat", ("c32_L6_hat", "c50_L6_hat", "c80_L6_hat"), _UNIFORM_H,
           "the 2-point kernel against the default boundary's reference", "The 2-point kernel"),
    Family("sj", ("c32_L6_sj", "c50_L6_sj", "c80_L6_sj"), _UNIFORM_H,
           "the tangential jump correction against the default boundary's reference", "The tangential jump correction"),
    Family("sj_fine", ("c50_L6_sj", "c80_L6_sj", "c128_L6_sj"), (1 / 50, 1 / 80, 1 / 128),
           "the jump-corrected h -> 0: the reference where the default boundary's series is not clean", "The jump correction with c/128"),
    Family("long_local", ("c50_L6_long", "c50_in100_long", "c50_in200_long"), (1 / 50, 1 / 100, 1 / 200),
           "h -> 0 of the means over 40-80 c/U0, local family", "Long runs"),
    Family("long_uniform", ("c32_L6_long", "c50_L6_long", "c80_L6_long"), _UNIFORM_H,
           "h -> 0 of the means over 40-80 c/U0, uniform series", "Long runs"),
    Family("start", ("c50_in200", "c50_in200_start"), (1 / 200, 1 / 200),
           "the reference grid's means with its impulsive start resolved in time", "The impulsive start resolved in time"),
]}

LONG = [n for n in CASES if n.endswith("_long")]  # the long runs, in the long-run table's order


def live(study: str) -> list[Case]:
    """The live cases run in ``study``, in declaration order."""
    return [c for c in CASES.values() if study in c.studies and not c.archived]

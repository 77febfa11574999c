"""The named CFD grids: one name, one grid.

A grid is the part of :class:`aerorl.cfd.solver.CfdParams` that says where the flow is computed
(finest spacing, cells per level, levels, centre, diffusion scheme, substep cap). Two grids are
the study's, and every CFD entry point names one of them:

- ``c50``, the **training grid**: uniform c/50 on the 6-level box (200 x 128 cells per level,
  finest level 4c x 2.56c from 0.75c behind mid-chord, explicit diffusion). The CFD presets,
  ``env=cfd``, ``env=cfd_variable`` and the CFD Gymnasium ids train on it.
- ``c50_in200``, the **reference grid**: c/200 over the plate (1.44c x 0.72c, centred on it), then
  c/100 and c/50 levels, 8 levels in all, Crank-Nicolson diffusion: the cheapest validated grid
  within 3% of h -> 0 for every mean at 10-60 deg (docs/cfd.md). Final policies are re-tested on
  it; ``cfd_grid=c50_in200`` trains on it.

``ACCURACY`` holds each grid's validated figures (docs/cfd.md, docs/results/cfd/tables.md;
benchmarks/results/cfd_grids.md for the cost), the one line a run prints about its grid. The
validation study's grids (docs/results/cfd/) are declared here too: FIRST_SERIES, BOX, UNIFORM_L6,
LOCAL (the two named grids among them) and IMPULSIVE_CELLS_PER_CHORD.

In Hydra, ``cfd_grid=NAME`` selects a grid over ``env.cfd.solver`` (registered by
:func:`register_configs`, which :mod:`aerorl.train` calls).
"""

from __future__ import annotations

# the CfdParams keys a grid sets (every other solver key is physics or step control)
GRID_KEYS = ("cells_per_chord", "nx", "ny", "levels", "center_x", "center_y", "diffusion", "max_substeps")


def uniform(cpc: int, width: float = 4.0, height: float = 2.56, levels: int = 4) -> dict:
    """A uniform grid: a finest level of about width x height chords at h = c/cpc, ``levels``
    levels (each doubling the spacing), 0.75c behind mid-chord, explicit diffusion, up to 24 substeps."""
    return {"cells_per_chord": cpc, "nx": int(round(width * cpc / 4)) * 4, "ny": int(round(height * cpc / 4)) * 4,
            "levels": levels, "center_x": 0.75, "diffusion": "explicit", "max_substeps": 24}


TRAINING = "c50"
REFERENCE = "c50_in200"

GRIDS = {
    TRAINING: {**uniform(50, levels=6), "center_y": 0.0},
    REFERENCE: {"cells_per_chord": 200, "nx": 288, "ny": 144, "levels": 8, "center_x": 0.0, "center_y": 0.0,
                "diffusion": "crank_nicolson", "max_substeps": 96},
}

# ------------------------------------------------------------------ the validation study's grids
# (docs/cfd.md; experiments/cfd_validation/families.py runs its cases on these, some with one setting changed)
# The first series: c/32, c/50, c/80 on the 4-level box (finest level about 4c x 2.56c).
FIRST_SERIES = {"c32": uniform(32), "c50_L4": uniform(50), "c80": uniform(80)}
# The box study: the first series' c/50 with the box doubled (5 levels) and doubled twice more (7; 6: c50_L6 below).
BOX = {"c50_L5": uniform(50, levels=5), "c50_L7": uniform(50, levels=7)}
# The impulsive response's series: uniform(cpc) on the 4-level box for each of these cells per chord.
IMPULSIVE_CELLS_PER_CHORD = (16, 24, 32, 48, 50, 64, 80, 96, 128)
# The same on the 6-level box (the coarsest level 0.64c over about 128c x 82c), and c/128 with
# Crank-Nicolson diffusion (which moves every mean by less than 0.01% at c/50); c50_L6 is the
# training grid.
UNIFORM_L6 = {"c32_L6": uniform(32, levels=6), "c50_L6": GRIDS[TRAINING], "c80_L6": uniform(80, levels=6),
              "c128_L6": {**uniform(128, levels=6), "diffusion": "crank_nicolson"}}
# Local refinement (the multi-domain idea of Colonius & Taira 2008): the 6-level c/50 box with finer
# levels over the plate only, the same coarsest level (0.64c), Crank-Nicolson. c50_in100: one c/100
# level (2.4c x 1.28c from 0.6c behind mid-chord), 7 levels; c50_in200: the reference grid;
# c50_in200_edge: c/200 over 1.4c x 0.64c from 0.18c behind mid-chord, its finest level ending 0.02c
# ahead of the leading edge (a placement that spoils the forces); c50_in400: c/400 over 1.24c x 0.6c
# (0.12c beyond each edge), then c/200 and so on, 9 levels: 2x finer than the reference at the plate.
LOCAL = {"c50_in100": {"cells_per_chord": 100, "nx": 240, "ny": 128, "levels": 7, "center_x": 0.6, "max_substeps": 24,
                       "diffusion": "crank_nicolson"},
         "c50_in200": GRIDS[REFERENCE],
         "c50_in200_edge": {"cells_per_chord": 200, "nx": 280, "ny": 128, "levels": 8, "center_x": 0.18, "max_substeps": 96,
                            "diffusion": "crank_nicolson"},
         "c50_in400": {"cells_per_chord": 400, "nx": 496, "ny": 240, "levels": 9, "center_x": 0.0, "max_substeps": 192,
                       "diffusion": "crank_nicolson"}}

# (worst mean vs h -> 0 at 10-60 deg, added mass vs (pi/4) rho c^2, force histories' RMS against
# c/400's over the five replayed episodes, ms per plate control step with 20 plates batched on one
# AMD EPYC core)
ACCURACY = {
    TRAINING: {"worst_mean": "-7.8% (10 deg cL; 3-8% at most angles)", "added_mass": "+12.9%",
               "history_rms": "5.4-8.4%", "ms_per_plate_step": 20.0},
    REFERENCE: {"worst_mean": "1.9%", "added_mass": "+3.6%", "history_rms": "0.9-1.35%", "ms_per_plate_step": 168.0},
}


def grid(name: str) -> dict:
    """The grid keys of the named grid (ConfigError-style ValueError naming the known ones)."""
    if name not in GRIDS:
        raise ValueError(f"unknown CFD grid {name!r}: one of {', '.join(sorted(GRIDS))}")
    return dict(GRIDS[name])


def grid_name(solver: dict) -> str:
    """The name of the grid that the solver parameters ``solver`` (a dict of CfdParams keys, missing
    keys at CfdParams' defaults: the reference grid's) run on, or ``custom`` if no named grid matches them."""
    values = {k: solver.get(k, GRIDS[REFERENCE][k]) for k in GRID_KEYS}
    for name, keys in GRIDS.items():
        if all(values[k] == v for k, v in keys.items()):
            return name
    return "custom"


def describe(name: str) -> str:
    """One line about a named grid: what it is, its accuracy and its cost."""
    if name not in GRIDS:
        return f"CFD grid {name}: not a named grid (no validated accuracy or cost)"
    g, a = GRIDS[name], ACCURACY[name]
    role = "training grid" if name == TRAINING else "reference grid"
    return (f"CFD grid {name} ({role}: c/{g['cells_per_chord']} finest, {g['nx']} x {g['ny']} x {g['levels']} levels): "
            f"mean forces within {a['worst_mean']} of h -> 0, added mass {a['added_mass']}, "
            f"about {a['ms_per_plate_step']:g} ms of a core per plate control step (20 plates batched)")


def register_configs() -> None:
    """Register every named grid as the Hydra config ``cfd_grid/NAME`` over ``env.cfd.solver``."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    for name, keys in GRIDS.items():
        cs.store(group="cfd_grid", name=name, node=dict(keys), package="env.cfd.solver")

"""Initial flows on disk: the converged flow around a plate in steady motion, computed once.

Every episode starts from the flow around the plate moving steadily at its initial velocity and
pitch (the task's A: (-U0, 0) at beta = 0). It is computed by an impulsive start and
``warmup_convective`` c/U0 of prescribed motion, and stored as ``ibpm_<key>.npz`` (a NumPy archive
without pickled objects) under a key of the grid and physical parameters, the motion and the
solver version, in ``cache_dir``: ``$AERORL_CFD_CACHE`` or ``~/.cache/aerorl/cfd`` unless given.

The folder is user-settable, so a file is validated before it is used (keys, shapes, dtype,
finite values, its key matching its name); a file that fails is reported in the log naming the
file and the problem, and recomputed in its place. The folder is bounded: at most
``MAX_ENTRIES`` flows, the least recently used removed first.
"""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path

import numpy as np

log = logging.getLogger("aerorl.cfd.flow_cache")
MAX_ENTRIES = 32
PREFIX = "ibpm_"


def cache_dir(path: str | os.PathLike | None = None) -> Path:
    """Where computed initial flows live: ``path``, $AERORL_CFD_CACHE or ~/.cache/aerorl/cfd."""
    if path is None:
        path = os.environ.get("AERORL_CFD_CACHE") or Path.home() / ".cache" / "aerorl" / "cfd"
    return Path(path)


def validate_flow(d, solver) -> dict:
    """The flow of an opened npz ``d`` for ``solver``'s grid, or ValueError saying what is wrong."""
    g = solver.grid
    need = {"omega", "nl_prev", "t", "force", "dt_prev"}
    missing = sorted(need - set(d.files))
    if missing:
        raise ValueError(f"lacks the arrays {missing}")
    omega, nl = d["omega"], d["nl_prev"]
    shape = (g.levels, g.nx + 1, g.ny + 1)
    if omega.shape != shape or omega.dtype.kind != "f":
        raise ValueError(f"omega has shape {omega.shape} and dtype {omega.dtype}, expected {shape} floats")
    if nl.size and (nl.shape != (g.levels, g.nx - 1, g.ny - 1) or nl.dtype.kind != "f"):
        raise ValueError(f"nl_prev has shape {nl.shape}, expected {(g.levels, g.nx - 1, g.ny - 1)}")
    t, force, dt_prev = d["t"], d["force"], d["dt_prev"]
    if t.shape != () or force.shape != (2,) or dt_prev.shape != ():
        raise ValueError("t, force or dt_prev has the wrong shape")
    for name, a in (("omega", omega), ("nl_prev", nl), ("t", t), ("force", force), ("dt_prev", dt_prev)):
        if a.dtype.kind != "f" or not np.all(np.isfinite(a)):
            raise ValueError(f"{name} holds non-finite or non-float values")
    if not 0 < float(dt_prev) <= solver.p.control_dt:
        raise ValueError(f"dt_prev={float(dt_prev)} is outside (0, control_dt]")
    return {"omega": omega, "nl_prev": nl, "t": float(t), "force": force.astype(float), "dt_prev": float(dt_prev)}


def _evict(folder: Path, keep: int) -> None:
    files = sorted(folder.glob(PREFIX + "*.npz"), key=lambda f: f.stat().st_mtime)
    for f in files[:max(0, len(files) - keep)]:
        try:
            f.unlink()
        except OSError:
            pass


def initial_flow(solver, vel=None, beta: float = 0.0, cache: str | os.PathLike | None = None,
                 use_cache: bool = True, log_fn=None) -> dict:
    """The converged flow around one plate moving at ``vel`` (default (-U0, 0)) with pitch beta.

    ``solver``: a :class:`~aerorl.cfd.solver.PlateSolver` of the grid (any number of plates: the
    flow is computed on a one-plate solver sharing its operators). Returns the dict of
    ``PlateSolver.get_flow``.
    """
    from aerorl.cfd.solver import PlateSolver

    p = solver.p
    vel = [-p.speed0, 0.0] if vel is None else [float(v) for v in vel]
    key = p.key({"vel": vel, "beta": float(beta)})
    folder = cache_dir(cache)
    path = folder / f"{PREFIX}{key}.npz"
    if use_cache and path.exists():
        try:
            with np.load(path, allow_pickle=False) as d:
                flow = validate_flow(d, solver)
            os.utime(path)  # most recently used
            return flow
        except Exception as err:  # noqa: BLE001 - any unreadable file is reported and recomputed
            log.warning("initial-flow cache file %s refused (%s: %s); recomputing it", path, type(err).__name__, err)
    one = PlateSolver(p, 1, solver.ops)
    one.set_body([0.0, 0.0], vel, beta)
    n = int(round(p.warmup_convective * p.chord / p.speed0 / p.control_dt))
    for i in range(n):  # control steps, each with the solver's own choice of time steps (Courant limit)
        one.advance(0.0, free=False, vel=np.array([vel]))
        if log_fn is not None and (i + 1) % 250 == 0:
            cl, cd = one.coefficients()
            log_fn(f"initial flow: control step {i + 1}/{n}, cL={cl[0]:.4f} cD={cd[0]:.4f}")
    flow = one.get_flow(0)
    if not np.isfinite(flow["omega"]).all():
        raise FloatingPointError(f"the initial flow diverged on this grid (cells_per_chord {p.cells_per_chord}, nx {p.nx}, "
                                 f"ny {p.ny}, levels {p.levels}, max_substeps {p.max_substeps}, control_dt {p.control_dt:g}); "
                                 "nothing cached")
    if use_cache:
        folder.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}_{threading.get_ident()}.npz")
        np.savez(tmp, omega=flow["omega"], nl_prev=flow["nl_prev"], t=flow["t"], force=flow["force"], dt_prev=flow["dt_prev"])
        os.replace(tmp, path)
        _evict(folder, MAX_ENTRIES)
    return flow

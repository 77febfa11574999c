"""Initial flows on disk: the converged flow around a plate in steady motion, computed once.

Every episode starts from the flow around the plate moving steadily at its initial velocity and
pitch (the task's A: (-U0, 0) at beta = 0). It is computed by an impulsive start and
``warmup_convective`` c/U0 of prescribed motion, and stored as ``ibpm_<key>.npz`` (a NumPy archive
without pickled objects) under a key of the grid and physical parameters, the motion and the
solver version, in ``cache_dir``: ``$AERORL_CFD_CACHE`` or ``~/.cache/aerorl/cfd`` unless given.

The folder is user-settable, so a file is validated before it is used: a regular file (a FIFO or
folder there is never waited on), an uncompressed archive of exactly the members of a flow whose
sizes in its directory fit this grid (checked before anything is unpacked, see
:func:`member_limits`), the solver's dtype, shapes, finite values, and the key it holds (``key``)
equal to that of its name. A file that fails is reported in the log naming the file and the
problem, and recomputed in its place (files written before the key was stored are recomputed
once); one that cannot be written (a folder in its place) is reported and not cached. The folder is
bounded: at most ``MAX_ENTRIES`` flows, the least recently used removed first. The training
grid's initial flow ships with the package (``SHIPPED``), read where the cache has none.
"""

from __future__ import annotations

import logging
import os
import stat
import threading
import zipfile
from pathlib import Path

import numpy as np

log = logging.getLogger("aerorl.cfd.flow_cache")
MAX_ENTRIES = 32
PREFIX = "ibpm_"
# flows shipped with the package (read only, validated like any other): the training grid's initial
# flow, so that the first reset on c50 starts at once (the file is named by its key: a change of the
# solver or of the grid's parameters makes it unused, and tests/test_cfd_solver.py says so)
SHIPPED = Path(__file__).resolve().parent / "flows"


def cache_dir(path: str | os.PathLike | None = None) -> Path:
    """Where computed initial flows live: ``path``, $AERORL_CFD_CACHE or ~/.cache/aerorl/cfd."""
    if path is None:
        path = os.environ.get("AERORL_CFD_CACHE") or Path.home() / ".cache" / "aerorl" / "cfd"
    return Path(path)


ARRAYS = ("omega", "nl_prev", "t", "force", "dt_prev", "key")  # the members of a cache file
HEADER_BYTES = 4096  # room for each member's .npy header


def member_limits(solver) -> dict:
    """The most bytes each member of a cache file for ``solver``'s grid may take (its array at 8 bytes
    per value, and a header): checked in the archive's directory before anything is unpacked."""
    g = solver.grid
    n = {"omega": g.levels * (g.nx + 1) * (g.ny + 1), "nl_prev": g.levels * max(g.nx - 1, 0) * max(g.ny - 1, 0),
         "t": 1, "force": 2, "dt_prev": 1, "key": 64 // 2}  # key: 64 UCS-4 characters = 32 values of 8 bytes
    return {f"{k}.npy": HEADER_BYTES + 8 * v for k, v in n.items()}


def validate_flow(d, solver, key: str | None = None) -> dict:
    """The flow of an opened npz ``d`` for ``solver``'s grid, or ValueError saying what is wrong.
    ``key``: the key the file must hold (that of its name)."""
    g = solver.grid
    need = {"omega", "nl_prev", "t", "force", "dt_prev"} | ({"key"} if key is not None else set())
    missing = sorted(need - set(d.files))
    if missing:
        raise ValueError(f"lacks the arrays {missing}")
    if key is not None:
        stored = d["key"]
        if stored.dtype.kind != "U" or stored.shape != () or str(stored) != key:
            raise ValueError(f"holds the flow of key {str(stored)[:64]!r}, not of its name's {key!r}")
    omega, nl = d["omega"], d["nl_prev"]
    dtype = np.dtype(solver.dtype)
    shape = (g.levels, g.nx + 1, g.ny + 1)
    if omega.shape != shape or omega.dtype != dtype:
        raise ValueError(f"omega has shape {omega.shape} and dtype {omega.dtype}, expected {shape} {dtype}")
    if nl.dtype != dtype or (nl.size and nl.shape != (g.levels, g.nx - 1, g.ny - 1)):
        raise ValueError(f"nl_prev has shape {nl.shape} and dtype {nl.dtype}, expected {(g.levels, g.nx - 1, g.ny - 1)} {dtype}")
    t, force, dt_prev = d["t"], d["force"], d["dt_prev"]
    if t.shape != () or force.shape != (2,) or dt_prev.shape != ():
        raise ValueError("t, force or dt_prev has the wrong shape")
    for name, a in (("t", t), ("force", force), ("dt_prev", dt_prev)):
        if a.dtype != np.float64:
            raise ValueError(f"{name} has dtype {a.dtype}, expected float64")
    for name, a in (("omega", omega), ("nl_prev", nl), ("t", t), ("force", force), ("dt_prev", dt_prev)):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} holds non-finite values")
    if not 0 < float(dt_prev) <= solver.p.control_dt:
        raise ValueError(f"dt_prev={float(dt_prev)} is outside (0, control_dt]")
    return {"omega": omega, "nl_prev": nl, "t": float(t), "force": force.astype(float), "dt_prev": float(dt_prev)}


def read_flow(path: Path, solver, key: str) -> dict:
    """The cached flow of file ``path`` (ValueError saying what is wrong). A FIFO, device or folder
    is refused without waiting on it, and an archive whose directory announces more bytes than the
    grid's arrays (or compressed members) before anything is unpacked."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode):
            raise ValueError("not a regular file")
        limits = member_limits(solver)
        if st.st_size > sum(limits.values()) + 64 * 1024:
            raise ValueError(f"{st.st_size} bytes, more than a flow of this grid takes")
        try:
            with zipfile.ZipFile(f) as z:
                infos = z.infolist()
        except zipfile.BadZipFile as err:
            raise ValueError(f"not a NumPy archive ({err})") from None
        names = sorted(i.filename for i in infos)
        if names != sorted(limits):
            raise ValueError(f"holds the members {names[:10]}, expected {sorted(limits)}")
        for i in infos:
            if i.compress_type != zipfile.ZIP_STORED or i.file_size > limits[i.filename]:
                raise ValueError(f"its member {i.filename} is compressed or larger ({i.file_size} bytes) than this grid's "
                                 f"{limits[i.filename]}")
        f.seek(0)
        with np.load(f, allow_pickle=False) as d:
            return validate_flow(d, solver, key)


def _evict(folder: Path, keep: int) -> None:
    def age(f):
        try:
            return f.stat().st_mtime
        except OSError:
            return 0.0

    files = sorted(folder.glob(PREFIX + "*.npz"), key=age)
    for f in files[:max(0, len(files) - keep)]:
        try:
            f.unlink()
        except OSError:
            pass


def initial_flow(solver, vel=None, beta: float = 0.0, cache: str | os.PathLike | None = None,
                 use_cache: bool = True, log_fn=None, timers=None) -> dict:
    """The converged flow around one plate moving at ``vel`` (default (-U0, 0)) with pitch beta.

    ``solver``: a :class:`~aerorl.cfd.solver.PlateSolver` of the grid (any number of plates: the
    flow is computed on a one-plate solver sharing its operators). Returns the dict of
    ``PlateSolver.get_flow``. ``timers``: the one-plate solver's ``timers`` (the server's check,
    between time steps, that its client is still there).
    """
    from aerorl.cfd.solver import PlateSolver

    p = solver.p
    vel = [-p.speed0, 0.0] if vel is None else [float(v) for v in vel]
    key = p.key({"vel": vel, "beta": float(beta)})
    folder = cache_dir(cache)
    path = folder / f"{PREFIX}{key}.npz"
    if use_cache and (path.exists() or path.is_symlink()):
        try:
            flow = read_flow(path, solver, key)
            os.utime(path)  # most recently used
            return flow
        except Exception as err:  # noqa: BLE001 - any unreadable file is reported and recomputed
            log.warning("initial-flow cache file %s refused (%s: %s); recomputing it", path, type(err).__name__, err)
    shipped = SHIPPED / path.name
    if use_cache and shipped.is_file():
        try:
            return read_flow(shipped, solver, key)
        except Exception as err:  # noqa: BLE001 - a damaged installation: computed instead
            log.warning("shipped initial flow %s refused (%s: %s); computing it", shipped, type(err).__name__, err)
    one = PlateSolver(p, 1, solver.ops)
    one.timers = timers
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
        tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}_{threading.get_ident()}.npz")
        try:
            folder.mkdir(parents=True, exist_ok=True)
            np.savez(tmp, omega=flow["omega"], nl_prev=flow["nl_prev"], t=np.float64(flow["t"]), force=flow["force"],
                     dt_prev=np.float64(flow["dt_prev"]), key=np.array(key))
            os.replace(tmp, path)
        except OSError as err:  # a folder or a file the user keeps there: computed, not cached
            log.warning("initial flow not cached at %s (%s: %s)", path, type(err).__name__, err)
            try:
                tmp.unlink()
            except OSError:
                pass
        _evict(folder, MAX_ENTRIES)
    return flow

"""The study's finished runs, packed small enough to commit, and restored into a study root.

A study takes many machine-hours and its run directory (``runs/study``) is not part of the
repository, so a lost machine loses it. Every finished (preset, agent) cell is therefore packed
into ``ARCHIVE/PRESET/AGENT.tar.xz`` (default ARCHIVE: ``docs/results/study/archive``) with only
the files the analysis and the figures read:

- top of the cell: ``config.yaml`` and ``.hydra/overrides.yaml`` (what was run);
- each trial (``member_XX/`` of an ensemble, ``seed_S/`` of single runs, or the cell itself):
  ``results.json``, ``eval.csv``, ``test_trajectory.csv``, ``policy.pt`` (the tested policy,
  a few kB: re-testing a cell, or testing it on another environment, needs it) and
  ``networks.pt`` (the final actor, critics and targets, from which ``init_from`` starts a
  fine-tuning run).

Checkpoints, TensorBoard events and plots stay behind, and the floats of the CSV files are
written with 7 significant digits (returns to about 1e-5; results.json, policy.pt and
networks.pt are kept exactly), so that an ensemble cell of 20 trials x 1000 episodes packs to about 200 kB (xz).
Cells archived before policies (or networks) were archived have none (restored, such a trial has
no ``policy.pt`` or ``networks.pt``; the analysis reads neither).
``restore`` unpacks every archived cell whose trials are missing under a root, so that
``python -m experiments.reproduce`` skips them and the analysis finds them, exactly as if they
had been trained there. Used by ``python -m experiments.reproduce ... --archive [DIR]``.

Unfinished runs are carried too, where their checkpoint is small: ``carry`` packs the
``checkpoint/`` (and the ``eval.csv`` files, and a job's ``provenance.json``) of every run directory
of an unfinished cell into ``ARCHIVE/unfinished/PRESET/AGENT[/seed_S].tar.xz`` when it is at most
``limit_mb`` (a CFD trial: agent, optimisers and a buffer of <= 500 episodes, up to ~2 MB packed; an
ensemble of 20 low-order members holds 20 buffers, 53 MB at episode 200 of 1000, and stays behind),
and ``restore_unfinished`` puts it back where the run directory has no checkpoint, so that the next
command resumes the run where the lost machine last checkpointed it (the trainer checks that the
configuration is the same). A finished cell's carried checkpoints are deleted when it is archived.
TensorBoard events of the carried episodes are not kept. A single run (``seed_S``) that finishes
before the rest of its cell is carried as its outputs (TRIAL_FILES, as in a finished cell's archive)
in place of its last checkpoint, so that a lost machine does not send it back to that checkpoint.
"""

from __future__ import annotations

import csv
import io
import math
import os
import tarfile
import time
from pathlib import Path

from aerorl import run_format as rf
from aerorl.errors import FileFormatError
from experiments.paper import ROOT

DEFAULT_ARCHIVE = ROOT / "docs" / "results" / "study" / "archive"
UNFINISHED = "unfinished"
CHECKPOINT = rf.CHECKPOINT
CARRY_LIMIT_MB = 16.0
UNPACK_LIMIT_BYTES = 1 << 28  # what one archive may unpack to (a cell of 20 trials: a few MB; a carried checkpoint: tens)
UNPACK_LIMIT_MEMBER_BYTES = 1 << 27  # one file of it (a carried checkpoint's buffer.npz: tens of MB)
UNPACK_LIMIT_MEMBERS = 20000
TOP_FILES = (rf.CONFIG, ".hydra/overrides.yaml")
TRIAL_FILES = (rf.RESULTS, rf.EVAL, rf.TEST_TRAJECTORY, rf.POLICY, rf.NETWORKS)
JOB_PROVENANCE = "provenance.json"  # a job's: written by experiments.jobs.run_jobs when it starts the job
RUN_FILES = (rf.CONFIG, JOB_PROVENANCE)  # of each run directory below a cell (seed_S, seeds_A-B)
# the test sets whose trajectories an archive keeps whole (the study's figures draw them: the first
# test set of Task 2, and Task 1's B); of the others, one row per target (compact_trajectories)
FIGURE_SETS = ("fixed", "eval4")


def cell_archive(archive, preset: str, agent: str) -> Path:
    return Path(archive) / preset / f"{agent}.tar.xz"


# ---------------------------------------------------------------------- provenance
PROVENANCE_KEYS = ("commit", "cpu", "torch", "date", "wall_time_s")
UNKNOWN = "unknown"


def provenance_file(archive, preset: str, agent: str) -> Path:
    """ARCHIVE/PRESET/AGENT.provenance.json: where and with what a cell was trained, beside its archive."""
    return Path(archive) / preset / f"{agent}.provenance.json"


def machine_provenance() -> dict:
    """The checkout's commit, the CPU model and the torch version of this machine (UNKNOWN where
    they cannot be read); recorded when a cell is archived, by the command that trained it."""
    import platform
    import subprocess
    from importlib import metadata

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                                timeout=10).stdout.strip() or UNKNOWN
    except (OSError, subprocess.SubprocessError):
        commit = UNKNOWN
    info = _cpuinfo()
    cpu = (platform.processor() or UNKNOWN) if info is None else info.get("model name", UNKNOWN)
    try:
        torch = metadata.version("torch")
    except metadata.PackageNotFoundError:
        torch = UNKNOWN
    return {"commit": commit, "cpu": cpu, "torch": torch}


def _cpuinfo() -> dict | None:
    """Each key of /proc/cpuinfo with its first value (the first processor's), or None where the
    file cannot be read."""
    info: dict = {}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            info.setdefault(key.strip(), value.strip())
    except OSError:
        return None
    return info


def cpu_family() -> str:
    """The CPU family whose floating-point rounding a run's bytes hold for: vendor, family and model
    from /proc/cpuinfo and torch's CPU capability (its kernels), e.g. ``AuthenticAMD family 25 model 1,
    torch AVX2``; two machines whose model names read the same ("AMD EPYC") can differ here."""
    import platform

    import torch

    info = _cpuinfo() or {}
    if all(k in info for k in ("vendor_id", "cpu family", "model")):
        cpu = f"{info['vendor_id']} family {info['cpu family']} model {info['model']}"
    else:
        cpu = " ".join(x for x in (platform.machine(), platform.processor()) if x) or "unknown CPU"
    return f"{cpu}, torch {torch.backends.cpu.get_cpu_capability()}"


def job_provenance(seeds: list[int], run_dir: Path) -> dict:
    """Where and with what a CFD job runs: machine_provenance(), the files of the solver and of the
    package that differ from the commit (none for a clean checkout), the solver's version, the job's
    seeds and members; experiments.jobs.run_jobs writes it as RUN_DIR/provenance.json when it starts the job."""
    import subprocess

    from aerorl.cfd.solver import SOLVER_VERSION

    try:
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "aerorl", "conf"], cwd=ROOT, capture_output=True,
                               text=True, timeout=10).stdout.split("\n")
        dirty = sorted(line[3:] for line in dirty if line.strip())
    except (OSError, subprocess.SubprocessError):
        dirty = UNKNOWN
    return {**machine_provenance(), "cpu_family": cpu_family(), "uncommitted": dirty, "solver_version": SOLVER_VERSION,
            "job": {"seeds": list(seeds), "members": len(seeds), "run_dir": Path(run_dir).name},
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def write_provenance(archive, preset: str, agent: str, results: list[Path], machine: dict | None = None) -> Path:
    """The provenance of a finished cell: ``machine`` (default machine_provenance()), the date its
    last trial finished (UTC, from its results.json) and the longest wall time of its trials."""
    import datetime
    import json

    records = [rf.read_json_object(p, "a run record") for p in results]  # only their wall_time is needed
    walls = [float(r["wall_time"]) for r in records if isinstance(r, dict) and r.get("wall_time") is not None]
    last = max(Path(p).stat().st_mtime for p in results)
    prov = {**(machine or machine_provenance()),
            "date": datetime.datetime.fromtimestamp(last, datetime.timezone.utc).strftime("%Y-%m-%d"),
            "wall_time_s": round(max(walls), 1) if walls else UNKNOWN}
    dest = provenance_file(archive, preset, agent)
    dest.write_text(json.dumps(prov, indent=1) + "\n")
    return dest


def read_provenance(archive, preset: str, agent: str) -> dict:
    """A cell's recorded provenance; UNKNOWN for every field its archive does not record (cells
    archived before provenance was recorded: nothing is reconstructed)."""
    f = provenance_file(archive, preset, agent)
    got = rf.read_json_object(f, "a cell's provenance") if f.exists() else {}  # bounded nesting, a mapping
    return {k: got.get(k, UNKNOWN) for k in PROVENANCE_KEYS}


def _rounded(v: str, digits: int) -> str:
    if "." not in v and "e" not in v and "E" not in v:
        return v  # integers, names
    try:
        f = float(v)
    except ValueError:
        return v
    return f"{f:.{digits}g}" if math.isfinite(f) else v


def round_csv(text: str, digits: int = 7) -> str:
    """A CSV text with every float written with `digits` significant digits (integers and text as they are)."""
    rows = csv.reader(io.StringIO(text))
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows([[_rounded(v, digits) for v in r] for r in rows])
    return out.getvalue()


def _write_tar(entries, dest: Path, preset: int = 9) -> Path:
    """``entries`` ((name, bytes) pairs) into the xz tar ``dest``, written atomically, with
    reproducible bytes (mtime 0, no owner) and the floats of CSV files rounded (round_csv)."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:xz", preset=preset) as tar:
        for name, data in entries:
            if name.endswith(".csv"):
                data = round_csv(data.decode()).encode()
            info = tarfile.TarInfo(name)
            info.size, info.mode = len(data), 0o644
            tar.addfile(info, io.BytesIO(data))
    tmp = dest.with_name(dest.name + ".tmp")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(dest)
    return dest


def compact_trajectories(dest: Path, whole, targets: bool = True) -> bool:
    """Rewrite the archive ``dest`` with each trial's test_trajectory.csv holding every row of the
    sets in ``whole`` and, of every other set, the first row of each target (its position, which
    the Task 2 target map reads; ``targets=False``: no row); every other file as it is. The
    verdicts and returns of every set stay in results.json. Whether anything was dropped."""
    entries, dropped = [], False
    with tarfile.open(dest, "r:xz") as tar:
        for m in tar.getmembers():
            data = tar.extractfile(m).read()
            if m.name.endswith(rf.TEST_TRAJECTORY):
                lines = data.decode().splitlines(keepends=True)
                seen, kept = set(), lines[:1]
                for x in lines[1:]:
                    name, target = x.split(",", 2)[:2]
                    if name in whole or (targets and (name, target) not in seen):
                        kept.append(x)
                    seen.add((name, target))
                dropped |= len(kept) < len(lines)
                data = "".join(kept).encode()
            entries.append((m.name, data))
    if dropped:
        _write_tar(entries, dest)
    return dropped


def pack(cell: Path, results: list[Path], dest: Path) -> Path:
    """Pack one finished cell (its directory and the results.json of each of its trials) into
    ``dest``, written atomically; paths inside are relative to the cell directory. Test
    trajectories: those of FIGURE_SETS whole, of the other sets each target's first row."""
    cell = Path(cell)
    missing = [p for p in results if not Path(p).exists()]
    if missing:
        raise FileNotFoundError(f"cell {cell} is not finished: {len(missing)} results.json missing, e.g. {missing[0]}")
    files = [cell / f for f in TOP_FILES if (cell / f).exists()]
    for d in sorted({_run_dir(Path(p).parent) for p in results} - {cell}):
        files += [d / f for f in RUN_FILES if (d / f).exists()]
    for d in sorted({Path(p).parent for p in results}):
        files += _trial_files(d)
    _tar_files(files, cell, dest)
    compact_trajectories(dest, FIGURE_SETS)
    return dest


def _tar_files(files, base: Path, dest: Path) -> Path:
    """The ``files`` into the xz tar ``dest``, named relative to ``base``."""
    return _write_tar([(f.relative_to(base).as_posix(), f.read_bytes()) for f in files], dest)


def _trial_files(d: Path) -> list[Path]:
    return [d / f for f in TRIAL_FILES if (d / f).exists()]


def _up_to_date(dest: Path, files) -> bool:
    """Whether the archive ``dest`` exists and is at least as new as every one of ``files``."""
    return dest.exists() and dest.stat().st_mtime >= max(Path(f).stat().st_mtime for f in files)


def _target(cell: Path, rel: Path, src) -> Path:
    """Where member ``rel`` goes under ``cell``: refused (FileFormatError naming the archive) where a
    folder on the way is a link or a file, or the member's own path is a link or a folder, so that
    no write follows a link out of the cell."""
    cur = cell
    for part in rel.parts[:-1]:
        cur = cur / part
        if cur.is_symlink():
            raise FileFormatError(src, f"refusing archive member {rel.as_posix()!r}: {cur} is a link (nothing is written through one)")
        if cur.exists() and not cur.is_dir():
            raise FileFormatError(src, f"refusing archive member {rel.as_posix()!r}: {cur} is a file, not a folder")
    out = cur / rel.name
    if out.is_symlink():
        raise FileFormatError(src, f"refusing archive member {rel.as_posix()!r}: {out} is a link (nothing is written through one)")
    if out.is_dir():
        raise FileFormatError(src, f"refusing archive member {rel.as_posix()!r}: {out} is a folder")
    return out


def _write_member(tar, m, out: Path, src) -> None:
    """Member ``m``'s bytes into ``out`` (created or truncated, never through a link), in chunks."""
    fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0), 0o644)
    n = 0
    with os.fdopen(fd, "wb") as f, tar.extractfile(m) as data:
        while chunk := data.read(1 << 20):
            n += len(chunk)
            if n > m.size:
                break
            f.write(chunk)
    if n != m.size:
        raise FileFormatError(src, f"member {m.name!r} holds {n} bytes, its header says {m.size}")


def unpack(src: Path, cell: Path, replace=(), max_bytes: int = UNPACK_LIMIT_BYTES) -> list[Path]:
    """Unpack an archived cell into ``cell`` (only regular files with relative paths inside the
    cell are accepted, each at most UNPACK_LIMIT_MEMBER_BYTES and ``max_bytes`` unpacked in all,
    at most UNPACK_LIMIT_MEMBERS files, none of them also a folder of another, none written through
    a link); returns the files written. Files already there are kept, except under the directories
    ``replace`` (relative to the cell): there the archive's copies win. An archive that breaks a
    rule is refused (FileFormatError naming it) before anything is written: each header is checked
    as it is read, before the data it announces is unpacked."""
    cell, replace = Path(cell), {Path(r) for r in replace}
    written = []
    stamp = Path(src).stat().st_mtime  # restored files are as old as their archive: not repacked
    try:
        with tarfile.open(src, "r:*") as tar:
            members, names, total = [], set(), 0
            while (m := tar.next()) is not None:  # headers one by one: each is checked before its data is read past
                p = Path(m.name)
                if not m.isfile() or not p.parts or p.is_absolute() or ".." in p.parts:
                    raise FileFormatError(src, f"refusing archive member {m.name!r} (only relative regular files)")
                if m.size > UNPACK_LIMIT_MEMBER_BYTES:
                    raise FileFormatError(src, f"member {m.name!r} unpacks to {m.size} bytes, more than the limit of "
                                               f"{UNPACK_LIMIT_MEMBER_BYTES} per file")
                total += m.size
                if total > max_bytes:
                    raise FileFormatError(src, f"unpacks to {total} bytes or more, more than the limit of {max_bytes}")
                if p.as_posix() in names:
                    raise FileFormatError(src, f"refusing archive member {m.name!r}: it appears twice")
                names.add(p.as_posix())
                members.append(m)
                if len(members) > UNPACK_LIMIT_MEMBERS:
                    raise FileFormatError(src, f"more than {UNPACK_LIMIT_MEMBERS} members")
            folders = {q.as_posix() for n in names for q in Path(n).parents}
            both = sorted(names & folders)
            if both:
                raise FileFormatError(src, f"refusing archive member {both[0]!r}: it is a file and also the folder of "
                                           "other members")
            plan = []
            for m in members:
                p = Path(m.name)
                out = _target(cell, p, src)
                if out.exists() and p.parent not in replace:
                    continue
                plan.append((m, out))
            for m, out in plan:
                out.parent.mkdir(parents=True, exist_ok=True)
                _write_member(tar, m, out, src)
                os.utime(out, (stamp, stamp))
                written.append(out)
    except (tarfile.TarError, EOFError, OSError, ValueError) as err:
        if isinstance(err, FileFormatError):
            raise
        raise FileFormatError(src, f"not a readable archive ({type(err).__name__}: {err})") from None
    return written


def finished(results) -> bool:
    """Whether a cell has all its trials: a results.json for each (and at least one trial)."""
    return bool(results) and all(Path(p).exists() for p in results)


def archive_finished(archive, cells: dict) -> list[Path]:
    """Pack every finished cell not yet archived, or whose archive is older than its results.
    ``cells``: {(preset, agent): (cell directory, [results.json of each trial])}."""
    packed = []
    for (preset, agent), (cell, results) in cells.items():
        if not finished(results):
            continue
        dest = cell_archive(archive, preset, agent)
        if _up_to_date(dest, results):
            continue
        packed.append(pack(cell, results, dest))
        write_provenance(archive, preset, agent, results)
    return packed


def restore(archive, cells: dict) -> list[tuple[str, str]]:
    """Unpack the archived cells that have trials missing; returns the (preset, agent) restored."""
    restored = []
    for (preset, agent), (cell, results) in cells.items():
        src = cell_archive(archive, preset, agent)
        if src.exists() and not finished(results):
            # a trial unfinished here but finished in the archive (e.g. resumed from a carried
            # checkpoint): the archive's results and its whole eval.csv replace the partial ones
            unfinished = [Path(p).parent.relative_to(cell) for p in results if not Path(p).exists()]
            unpack(src, cell, replace=unfinished)
            restored.append((preset, agent))
    return restored


# ---------------------------------------------------------------------- unfinished runs
def unfinished_archive(archive, preset: str, agent: str, rel: str = ".") -> Path:
    """Where the checkpoint of one run directory of a cell is carried (``rel``: the run directory
    relative to the cell: ``.`` for an ensemble, ``seed_S`` for single runs)."""
    name = agent if rel in (".", "") else f"{agent}/{rel}"
    return Path(archive) / UNFINISHED / preset / f"{name}.tar.xz"


def _run_dir(trial: Path) -> Path:
    """The run directory (config.yaml, checkpoint/) of a trial's directory: an ensemble member's
    (``member_XX``) is its parent; a single run's is itself."""
    trial = Path(trial)
    return trial.parent if trial.name.startswith(rf.MEMBER_PREFIX) else trial


def _run_dirs(cell: Path, results: list[Path]) -> list[Path]:
    """The directories that can hold a run's checkpoint: the cell (an ensemble, or one run) and
    the run directory of each unfinished trial (single runs: seed_S; jobs of a few seeds:
    seeds_A-B, whose members are member_XX/)."""
    return sorted({Path(cell)} | {_run_dir(Path(p).parent) for p in results if not Path(p).exists()})


def _carry_files(d: Path) -> list[Path]:
    """A run directory's checkpoint, its eval.csv files and a job's provenance.json (its starts so far,
    so that a start on the next machine is added to them, not recorded alone)."""
    ck = d / CHECKPOINT
    if not (ck / rf.CHECKPOINT_META).exists():  # no checkpoint, or one being written
        return []
    return (sorted(f for f in ck.iterdir() if f.is_file()) + sorted(d.glob(rf.EVAL))
            + sorted(d.glob(f"{rf.MEMBER_PREFIX}*/{rf.EVAL}")) + sorted(d.glob(JOB_PROVENANCE)))


def _read_checkpoint(d: Path, files: list[Path], tries: int = 5):
    """The bytes of ``files`` (under ``d``) as one checkpoint: a running trainer replaces its
    checkpoint directory as a whole, so the files are read again until trainer.json is the same
    before and after (no mix of two checkpoints); None if it kept changing."""
    meta = d / CHECKPOINT / rf.CHECKPOINT_META
    for _ in range(tries):
        try:
            before = meta.read_bytes()
            entries = [(f.relative_to(d).as_posix(), f.read_bytes()) for f in files]
            if meta.read_bytes() == before:
                return entries
        except FileNotFoundError:  # caught between the trainer's renames
            pass
        time.sleep(0.5)
        files = _carry_files(d)
    return None


def carry(archive, cells: dict, limit_mb: float = CARRY_LIMIT_MB, log=print) -> list[Path]:
    """Pack the checkpoint of every run of an unfinished cell whose checkpoint files total at most
    ``limit_mb`` MB and are newer than their carried copy, and the outputs (TRIAL_FILES) of each of
    its single runs that has finished (unless the cell's archive has it); delete the carried
    checkpoints of finished cells. Returns the archives written."""
    written = []
    for (preset, agent), (cell, results) in cells.items():
        if finished(results):
            ensemble = unfinished_archive(archive, preset, agent)
            for f in [ensemble, *sorted((ensemble.parent / agent).glob("*.tar.xz"))]:  # AGENT.tar.xz, AGENT/seed_S.tar.xz
                if f.exists():
                    f.unlink()
                    log(f"deleted {f} (the cell is finished)")
            continue
        for d in _run_dirs(cell, results):
            files = _carry_files(d)
            if not files:
                continue
            dest = unfinished_archive(archive, preset, agent, d.relative_to(cell).as_posix())
            size = sum(f.stat().st_size for f in files) / 2 ** 20
            if size > limit_mb:
                log(f"not carried: {d} (checkpoint {size:.0f} MB > {limit_mb:g} MB)")
                continue
            if _up_to_date(dest, files):
                continue
            entries = _read_checkpoint(d, files)
            if entries is None:
                log(f"not carried: {d} (its checkpoint was being rewritten; run again)")
                continue
            written.append(_write_tar(entries, dest, preset=6))
        runs = _finished_runs(cell, results)  # their outputs, in place of their last checkpoint
        archived = _members(cell_archive(archive, preset, agent)) if runs else set()  # e.g. a smaller --seeds
        for d, trials in runs.items():
            if all(f"{t.relative_to(cell).as_posix()}/{rf.RESULTS}" in archived for t in trials):  # restore() brings them back
                continue
            dest = unfinished_archive(archive, preset, agent, d.relative_to(cell).as_posix())
            files = [d / f for f in RUN_FILES if (d / f).exists()] + [f for t in trials for f in _trial_files(t)]
            if not _up_to_date(dest, files):
                written.append(_tar_files(files, d, dest))
    return written


def _members(src: Path) -> set[str]:
    if not src.exists():
        return set()
    with tarfile.open(src, "r:*") as tar:
        return set(tar.getnames())


def _finished_runs(cell: Path, results: list[Path]) -> dict[Path, list[Path]]:
    """{run directory: its trial directories} of the finished runs below a cell (single runs
    ``seed_S``, jobs ``seeds_A-B``): in an unfinished cell of CFD trials they finish one run at a
    time, and a lost machine would otherwise take them back to their last carried checkpoint (the
    cell's own ensemble finishes as a whole)."""
    runs: dict = {}
    for p in results:
        runs.setdefault(_run_dir(Path(p).parent), []).append(Path(p))
    return {d: sorted(p.parent for p in ps) for d, ps in sorted(runs.items())
            if d != Path(cell) and d.parent == Path(cell) and all(p.exists() for p in ps)}


def restore_unfinished(archive, cells: dict) -> list[Path]:
    """Unpack each carried checkpoint whose run directory has none (a lost machine); returns the
    run directories restored."""
    restored = []
    for (preset, agent), (cell, results) in cells.items():
        if finished(results):
            continue
        for d in _run_dirs(cell, results):
            src = unfinished_archive(archive, preset, agent, d.relative_to(cell).as_posix())
            if src.exists() and not (d / CHECKPOINT).exists() and not (d / rf.RESULTS).exists():
                unpack(src, d)
                restored.append(d)
    return restored

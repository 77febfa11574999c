"""A run's checkpoint: the composed ``state_dict()`` of the trainer's parts, written to and read from
``RUN_DIR/checkpoint/``.

The trainer's state is a dict of its own entries and of its parts' state dicts (agent,
evaluator, training plates, recorder, metrics). It is stored by kind of value: every NumPy array
in ``trainer.npz`` (its key the path of names to it, joined by ``/``), every entry holding torch
tensors (a module's or optimiser's state, stored whole) in ``PART.pt`` for the top-level entry
PART it belongs to (``agent.pt``, ...), everything else in ``trainer.json``; the replay buffer
writes ``buffer.npz`` itself. ``manifest.json`` holds the sha256 of every file; a checkpoint is
written beside the last one and then swapped in, so that a kill while writing leaves the last one.

Reading verifies every file against the manifest, then compares the structure read with the
state of a freshly built trainer (``template``): same entries, arrays of the same dtype and shape
(except those of the recorder, whose length grows) and finite floats. Every refusal is a
:class:`~aerorl.errors.FileFormatError` naming the file and what is wrong.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import torch

from aerorl import run_format as rf
from aerorl.errors import ConfigError, FileFormatError
from aerorl.tensorfile import load_tensors

GROWING = ("recorder",)  # top-level parts whose arrays change length as training goes on
NON_FINITE_OK = ("recorder",)  # a recorded episode's final row has action NaN


def _holds_tensor(v) -> bool:
    if isinstance(v, torch.Tensor):
        return True
    if isinstance(v, dict):
        return any(_holds_tensor(x) for x in v.values())
    if isinstance(v, (list, tuple)):
        return any(_holds_tensor(x) for x in v)
    return False


def _holds_array(v) -> bool:
    return isinstance(v, np.ndarray) or (isinstance(v, dict) and any(_holds_array(x) for x in v.values()))


def split(state: dict, path: tuple = ()) -> tuple[dict, dict, dict]:
    """(arrays {path: array}, tensor entries {path: value}, the plain rest as nested dicts)."""
    arrays, tensors, plain = {}, {}, {}
    for k, v in state.items():
        p = (*path, str(k))
        if isinstance(v, np.ndarray):
            arrays["/".join(p)] = v
        elif _holds_tensor(v) and not _holds_array(v):
            tensors[p] = v
        elif isinstance(v, dict) and _holds_array(v):
            a, t, rest = split(v, p)
            arrays.update(a)
            tensors.update(t)
            plain[k] = rest
        else:
            plain[k] = v
    return arrays, tensors, plain


def _put(tree: dict, path, value, file) -> None:
    for k in path[:-1]:
        node = tree.get(k)
        if not isinstance(node, dict):
            raise FileFormatError(file, f"holds the entry {'/'.join(path)}, which the checkpoint's other files do not place")
        tree = node
    tree[path[-1]] = value


def save(run_dir, state: dict, buffer) -> None:
    """Write ``state`` (and the replay buffer's rings) as RUN_DIR/checkpoint/, replacing the last one."""
    run_dir = Path(run_dir)
    tmp = run_dir / (rf.CHECKPOINT + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    arrays, tensors, plain = split(state)
    by_file: dict = {}
    for p, v in tensors.items():
        by_file.setdefault(p[0] + ".pt", {})["/".join(p[1:])] = v
    for name, entries in by_file.items():
        torch.save(entries, tmp / name)
    buffer.save(tmp / rf.CHECKPOINT_BUFFER)
    np.savez(tmp / rf.CHECKPOINT_ARRAYS, **arrays)
    (tmp / rf.CHECKPOINT_META).write_text(json.dumps(plain))
    rf.write_manifest(tmp, sorted(f.name for f in tmp.iterdir()))
    final, old = run_dir / rf.CHECKPOINT, run_dir / (rf.CHECKPOINT + ".old")
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def find(run_dir) -> Path | None:
    """The checkpoint directory of a run (the last one, or the one before if a swap was cut short), or None."""
    for name in (rf.CHECKPOINT, rf.CHECKPOINT + ".old"):
        d = Path(run_dir) / name
        if d.exists():
            return d
    return None


def read_meta(d: Path) -> dict:
    """The plain entries of checkpoint ``d`` (after checking every file against the manifest)."""
    names = rf.verify_manifest(d)
    for required in (rf.CHECKPOINT_META, rf.CHECKPOINT_ARRAYS, rf.CHECKPOINT_BUFFER):
        if required not in names:
            raise FileFormatError(d / rf.MANIFEST, f"does not list {required}")
    return rf.read_json_object(d / rf.CHECKPOINT_META, "a checkpoint's JSON")


def load(d: Path, plain: dict, template: dict, map_location) -> dict:
    """The state written by :func:`save` in checkpoint ``d`` (whose plain entries :func:`read_meta`
    gave), checked against ``template`` (the state of a freshly built trainer of the same configuration)."""
    state = json.loads(json.dumps(plain))
    t_arrays, _, _ = split(template)
    path = d / rf.CHECKPOINT_ARRAYS
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except Exception as err:  # noqa: BLE001 - every failure of a received file becomes one clear error
        raise FileFormatError(path, f"not a NumPy archive ({type(err).__name__}: {err})") from None
    missing = sorted(set(t_arrays) - set(arrays))
    if missing:
        raise FileFormatError(path, f"lacks the arrays {missing}")
    for k, want in t_arrays.items():
        got, part = arrays[k], k.split("/")[0]
        shape_ok = got.shape == want.shape or (part in GROWING and got.shape[1:] == want.shape[1:])
        if got.dtype != want.dtype or not shape_ok:
            raise FileFormatError(path, f"array {k} is {got.dtype} {got.shape}, expected {want.dtype} {want.shape}")
        if got.dtype.kind == "f" and part not in NON_FINITE_OK and not np.all(np.isfinite(got)):
            raise FileFormatError(path, f"array {k} holds NaN or infinite values")
        _put(state, tuple(k.split("/")), got, path)
    expected = dict(_tensor_leaves(template))
    listed = json.loads((d / rf.MANIFEST).read_text())["files"]  # verified by read_meta
    for name in sorted(n for n in listed if n.endswith(".pt")):
        file = d / name
        for key, v in load_tensors(file, map_location=map_location).items():
            p = (name[:-3], *key.split("/")) if key else (name[:-3],)
            _put(state, p, v, file)
            for leaf, t in _tensor_leaves(v, "/".join(p)):
                ref = expected.get(leaf)
                if ref is not None and (t.shape != ref.shape or t.dtype != ref.dtype):
                    raise FileFormatError(file, f"tensor {leaf} is {t.dtype} {tuple(t.shape)}, expected {ref.dtype} {tuple(ref.shape)}")
                if t.is_floating_point() and not bool(torch.isfinite(t).all()):
                    raise FileFormatError(file, f"tensor {leaf} holds NaN or infinite values")
    return state


def restore(d: Path, plain: dict, owner, buffer, map_location, what: str) -> None:
    """Load checkpoint ``d`` into ``owner`` (a trainer or a learner: ``state_dict``/``load_state_dict``)
    and its replay buffer; a file whose contents do not fit is refused naming ``d`` and ``what``."""
    state = load(d, plain, owner.state_dict(), map_location)
    buffer.load(d / rf.CHECKPOINT_BUFFER)
    try:
        owner.load_state_dict(state)
    except (KeyError, IndexError, TypeError, ValueError, OverflowError, RuntimeError, AttributeError) as err:
        if isinstance(err, (FileFormatError, ConfigError)):
            raise
        raise FileFormatError(d, f"does not hold {what} ({type(err).__name__}: {err})") from None


def _tensor_leaves(v, path: str = ""):
    """(path, tensor) of every tensor in a nested state."""
    if isinstance(v, torch.Tensor):
        yield path, v
    elif isinstance(v, dict):
        for k, x in v.items():
            yield from _tensor_leaves(x, f"{path}/{k}" if path else str(k))
    elif isinstance(v, (list, tuple)):
        for i, x in enumerate(v):
            yield from _tensor_leaves(x, f"{path}/{i}")

"""The run directory: its file names, their columns, and the functions that write and read them.

A run (``python -m aerorl.train``) writes into its run directory; an ensemble run (E > 1) writes
the per-member files into ``member_00/`` ... ``member_{E-1}/`` (see :func:`member_dir`). Every
reader and writer of these files goes through this module, which imports no agent, and torch only
to write or read ``policy.pt`` and ``networks.pt``, so that analyses of finished runs load fast. docs/outputs.md describes the same files.

Per member: ``results.json`` (the run record), ``eval.csv`` (one row per training episode,
:data:`EVAL_COLUMNS`), ``test_trajectory.csv`` (:data:`TRAJECTORY_COLUMNS`), ``policy.pt``, ``networks.pt``,
``tb/`` (TensorBoard, names in :data:`TENSORBOARD_NAMES`), ``run.png``; with
``record_training``, member 0 also has ``training_paths.npz`` and ``training.png``. At the top:
``config.yaml`` and ``checkpoint/`` (:data:`CHECKPOINT_FILES` and :data:`MANIFEST`).
"""

from __future__ import annotations

import csv
import json
import math
import os
import stat
from pathlib import Path

import numpy as np

from aerorl.errors import FileFormatError

# ------------------------------------------------------------------------------------ file names
CONFIG = "config.yaml"
RESULTS = "results.json"
EVAL = "eval.csv"
POLICY = "policy.pt"
NETWORKS = "networks.pt"  # a member's final actor, critics and targets (init_from; aerorl.training.initialization)
NETWORKS_FORMAT = "aerorl.networks"
TEST_TRAJECTORY = "test_trajectory.csv"
TENSORBOARD = "tb"
RUN_FIGURE = "run.png"
TEST_FIGURE = "test.png"
TRAINING_PATHS = "training_paths.npz"
TRAINING_FIGURE = "training.png"
CHECKPOINT = "checkpoint"
MEMBER_PREFIX = "member_"

# the files of a checkpoint directory, and its manifest (sha256 of each of them)
CHECKPOINT_AGENT = "agent.pt"
CHECKPOINT_BUFFER = "buffer.npz"
CHECKPOINT_ARRAYS = "trainer.npz"
CHECKPOINT_META = "trainer.json"
CHECKPOINT_METRICS = "metrics.pt"
CHECKPOINT_FILES = (CHECKPOINT_AGENT, CHECKPOINT_BUFFER, CHECKPOINT_ARRAYS, CHECKPOINT_META, CHECKPOINT_METRICS,
                    TRAINING_PATHS)
MANIFEST = "manifest.json"

# ------------------------------------------------------------------------------------ columns
EVAL_COLUMNS = ("episode", "steps", "train_return", "train_length", "eval_return", "eval_won")
TRAJECTORY_COLUMNS = ("set", "target", "target_x", "target_y", "step", "x", "y", "u", "v", "beta", "action")
TRAINING_PATH_COLUMNS = ("x", "y", "u", "v", "beta", "action")

# TensorBoard scalars: the agents' metric names -> the logged names; and the trainer's own
TENSORBOARD_NAMES = {"critic_loss": "loss/critic", "actor_loss": "loss/actor", "q": "q/mean",
                     "alpha": "sac/alpha", "entropy": "sac/entropy"}
TB_TRAIN_RETURN, TB_TRAIN_LENGTH = "train/return", "train/length"
TB_EVAL_RETURN, TB_EVAL_WON = "eval/return", "eval/won"
TB_STEPS_PER_SECOND = "perf/steps_per_second"

# ------------------------------------------------------------------------------------ the run record
# keys every results.json holds
RESULTS_KEYS = ("won", "test_return", "test_set", "tests", "steps", "episodes", "wall_time", "seed", "member",
                "member_seed", "members", "agent", "env", "tested_policy", "best_episode", "best_eval_return",
                "settings")
# fields of results.json that differ between two runs of the same configuration and seed on the
# same machine (where the run took place and how long, not what it computed); wall_time is the
# only one recorded
PROVENANCE_FIELDS = ("wall_time",)


def member_dir(run_dir, member: int, members: int) -> Path:
    """The directory of member ``member`` of a run of ``members`` members (the run directory itself for one)."""
    run_dir = Path(run_dir)
    return run_dir if members == 1 else run_dir / f"{MEMBER_PREFIX}{member:02d}"


def write_results(path, record: dict) -> None:
    """results.json, written whole or not at all (beside it, then renamed): it marks a finished run,
    so a kill while writing must not leave a part of one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, path)


def write_policy(path, actor: dict, algo: str, policy: str, episode: int) -> None:
    """policy.pt: a member's tested actor ({name: tensor}), its algorithm, which policy it is
    (``final`` or ``best``) and the training episode it was taken after (with its sha256: see
    :mod:`aerorl.tensorfile`, which imports torch when a policy is first written or read)."""
    from aerorl.tensorfile import save_tensors

    save_tensors({"actor": actor, "algo": algo, "policy": policy, "episode": int(episode)}, path)


def read_policy(path) -> dict:
    """policy.pt's contents; FileFormatError naming the file unless its actor is a dict of finite
    tensors (whether they fit an agent is the reader's to check: :func:`aerorl.evaluate.load_policy`)."""
    import torch

    from aerorl.tensorfile import load_tensors, require_keys

    policy = load_tensors(path)
    require_keys(policy, ("actor",), path)
    actor = policy["actor"]
    if not (isinstance(actor, dict) and all(isinstance(v, torch.Tensor) for v in actor.values())):
        raise FileFormatError(path, "its 'actor' entry is not a dict of tensors")
    if not all(bool(torch.isfinite(v).all()) for v in actor.values()):
        raise FileFormatError(path, "its actor holds NaN or infinite values")
    return policy


def write_networks(path, algo: str, episode: int, networks: dict) -> None:
    """networks.pt: a member's final networks (actor, critics, targets), from which another run starts
    (``init_from``, :mod:`aerorl.training.initialization`)."""
    from aerorl.tensorfile import save_tensors

    save_tensors({"format": NETWORKS_FORMAT, "algo": algo, "episode": int(episode), "networks": networks}, path)


def read_networks(path, algo: str) -> dict:
    """The member networks of networks.pt (FileFormatError naming it if it is not one of ``algo``)."""
    from aerorl.tensorfile import load_tensors, require_keys

    obj = load_tensors(path)
    require_keys(obj, ("format", "algo", "networks"), path)
    if obj["format"] != NETWORKS_FORMAT:
        raise FileFormatError(path, f"its 'format' entry is {obj['format']!r}, expected {NETWORKS_FORMAT!r}")
    if obj["algo"] != algo:
        raise FileFormatError(path, f"holds {obj['algo']!r} networks; this run trains {algo!r}")
    if not isinstance(obj["networks"], dict):
        raise FileFormatError(path, "its 'networks' entry is not a dict of networks")
    return obj["networks"]


# bounds on the files read back (a received run folder): nesting of JSON and YAML, size of config.yaml
MAX_NESTING = 100  # levels of objects/lists (aerorl writes fewer than 10)
CONFIG_MAX_BYTES = 1 << 20  # config.yaml (aerorl writes a few KB)
CONFIG_MAX_NODES = 20_000  # YAML nodes, aliases counted as often as they are used (aerorl writes about 200)


def read_regular(path, max_bytes: int | None = None) -> bytes:
    """The bytes of the regular file ``path``: a FIFO, device or folder there is refused without
    waiting on it, and a file beyond ``max_bytes`` before it is read (FileFormatError naming it)."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise FileFormatError(path, "no such file") from None
    except OSError as err:
        raise FileFormatError(path, f"not readable ({type(err).__name__}: {err.strerror or err})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FileFormatError(path, "not a regular file (a folder, FIFO or device is never read)")
        if max_bytes is not None and st.st_size > max_bytes:
            raise FileFormatError(path, f"{st.st_size} bytes, more than the {max_bytes} such a file may have")
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(max_bytes + 1) if max_bytes is not None else f.read()
        if max_bytes is not None and len(data) > max_bytes:
            raise FileFormatError(path, f"more than the {max_bytes} bytes such a file may have")
        return data
    except OSError as err:
        raise FileFormatError(path, f"not readable ({type(err).__name__}: {err})") from None
    finally:
        os.close(fd)


def nesting(obj, limit: int = MAX_NESTING) -> int:
    """How deep lists and dicts nest in ``obj`` (counted without recursion), up to ``limit`` + 1."""
    deepest, stack = 0, [(obj, 1)]
    while stack:
        o, d = stack.pop()
        if isinstance(o, (dict, list, tuple)):
            deepest = max(deepest, d)
            if d > limit:
                return d
            stack.extend((v, d + 1) for v in (o.values() if isinstance(o, dict) else o))
    return deepest


def parse_json(text, path):
    """The JSON value of ``text`` (the contents of ``path``), nested at most :data:`MAX_NESTING` deep."""
    try:
        obj = json.loads(text)
    except RecursionError:
        obj = None
        deep = True
    else:
        deep = nesting(obj) > MAX_NESTING
    if deep:
        raise FileFormatError(path, f"its JSON nests deeper than {MAX_NESTING} levels (aerorl writes fewer than 10)")
    return obj


def read_json_object(path, what: str) -> dict:
    """The JSON object of file ``path``; refused naming the file (``what`` it should have been)."""
    path = Path(path)
    try:
        obj = parse_json(read_regular(path).decode("utf-8"), path)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise FileFormatError(path, f"not {what} ({type(err).__name__}: {err})") from None
    except FileFormatError as err:
        raise FileFormatError(path, f"not {what}: {err.problem}") from None
    if not isinstance(obj, dict):
        raise FileFormatError(path, f"holds a {type(obj).__name__}, expected a JSON object")
    return obj


def _yaml_nodes(root, limit: int, depth_limit: int) -> None:
    """Refuse (ValueError) a YAML node graph of more than ``limit`` nodes once aliases are
    expanded, or nested deeper than ``depth_limit`` (a few lines of anchors can stand for billions)."""
    count, stack = 0, [(root, 1)]
    while stack:
        node, d = stack.pop()
        count += 1
        if count > limit:
            raise ValueError(f"it holds more than {limit} values (an alias *name counted each time it is used)")
        if d > depth_limit:
            raise ValueError(f"it nests deeper than {depth_limit} levels")
        value = getattr(node, "value", None)
        if isinstance(value, list):
            for item in value:
                if isinstance(item, tuple):  # a mapping's (key, value) pair
                    stack.extend((n, d + 1) for n in item)
                else:
                    stack.append((item, d + 1))


def _yaml_loader():
    """OmegaConf.load's YAML loader (its number syntax, duplicate keys refused) over libyaml where
    there is one (a received file of a few hundred KB parses in milliseconds, not seconds)."""
    import yaml
    from omegaconf._utils import get_yaml_loader

    base = get_yaml_loader()
    if not getattr(yaml, "__with_libyaml__", False):  # pragma: no cover
        return base

    class Loader(yaml.CSafeLoader):
        yaml_implicit_resolvers = base.yaml_implicit_resolvers

        def construct_mapping(self, node, deep=False):
            keys = set()
            for key_node, _ in node.value:
                if key_node.tag == yaml.resolver.BaseResolver.DEFAULT_SCALAR_TAG:
                    if key_node.value in keys:
                        raise yaml.constructor.ConstructorError("while constructing a mapping", node.start_mark,
                                                                f"found duplicate key {key_node.value}", key_node.start_mark)
                    keys.add(key_node.value)
            return super().construct_mapping(node, deep=deep)

    return Loader


def _yaml_events(text: str, loader) -> None:
    """Refuse (ValueError) a YAML text nested deeper than MAX_NESTING or of more than CONFIG_MAX_NODES
    values, from its parse events (a stream, without recursion: libyaml's composer would recurse)."""
    import yaml

    depth = count = 0
    for event in yaml.parse(text, Loader=loader):
        count += 1
        if count > 2 * CONFIG_MAX_NODES:
            raise ValueError(f"it holds more than {CONFIG_MAX_NODES} values")
        if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            depth += 1
            if depth > MAX_NESTING:
                raise ValueError(f"it nests deeper than {MAX_NESTING} levels")
        elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1


def _interpolation(obj, where: str = "") -> str | None:
    """The dotted key of the first string of ``obj`` (a plain YAML document) holding ``${``, or None."""
    if isinstance(obj, str):
        return where or "the top" if "${" in obj else None
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        if isinstance(k, str) and "${" in k:
            return f"{where}.{k}".lstrip(".")
        found = _interpolation(v, f"{where}.{k}".lstrip(".") if isinstance(obj, dict) else f"{where}[{k}]")
        if found is not None:
            return found
    return None


def read_config(path):
    """A run's ``config.yaml`` as an OmegaConf DictConfig; FileFormatError naming the file if it is
    not a readable configuration (not YAML, not a mapping, too large, nested or aliased beyond
    :data:`CONFIG_MAX_BYTES`, :data:`MAX_NESTING`, :data:`CONFIG_MAX_NODES`)."""
    from omegaconf import OmegaConf

    path = Path(path)
    data = read_regular(path, CONFIG_MAX_BYTES)
    try:
        text = data.decode("utf-8")
        _yaml_events(text, _yaml_loader())  # streamed first: nothing deep or huge reaches the composer
        loader = _yaml_loader()(text)
        try:
            node = loader.get_single_node()
            _yaml_nodes(node, CONFIG_MAX_NODES, MAX_NESTING)  # before anything is built from it
            obj = None if node is None else loader.construct_document(node)
        finally:
            loader.dispose()
        if not isinstance(obj, dict):
            raise FileFormatError(path, f"holds {'nothing' if obj is None else 'a ' + type(obj).__name__}, "
                                        "expected a mapping of configuration keys")
        where = _interpolation(obj)
        if where is not None:  # a run saves its configuration resolved: none of ours holds one
            raise FileFormatError(path, f"holds an interpolation at {where} (e.g. ${{oc.env:...}}, which would read "
                                        "this machine's environment); a run's config.yaml is saved resolved")
        cfg = OmegaConf.create(obj)
    except FileFormatError:
        raise
    except RecursionError:
        raise FileFormatError(path, f"not a readable configuration: it nests deeper than {MAX_NESTING} levels") from None
    except Exception as err:  # noqa: BLE001 - a YAML file received from someone else: every failure is one clear error
        said = " ".join(str(err).split())
        raise FileFormatError(path, f"not a readable configuration ({type(err).__name__}: {said[:300]})") from None
    return cfg


def read_results(path) -> dict:
    """A results.json (the run record); refused naming the file if it is not one."""
    path = Path(path)
    record = read_json_object(path, "a readable run record")
    missing = [k for k in RESULTS_KEYS if k not in record]
    if missing:
        raise FileFormatError(path, f"lacks the run-record entries {missing}")
    return record


def without_provenance(record: dict) -> dict:
    """The record less :data:`PROVENANCE_FIELDS`: what two runs of the same configuration and seed share."""
    return {k: v for k, v in record.items() if k not in PROVENANCE_FIELDS}


def write_eval(path, rows) -> None:
    """eval.csv: a header of :data:`EVAL_COLUMNS`, then one row per evaluated training episode."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(EVAL_COLUMNS)
        w.writerows(rows)


def read_eval(path) -> dict:
    """eval.csv as named columns: {column: array (episodes,)} for each of :data:`EVAL_COLUMNS`."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as err:
        raise FileFormatError(path, f"not readable ({type(err).__name__}: {err})") from None
    if not rows or tuple(rows[0]) != EVAL_COLUMNS:
        raise FileFormatError(path, f"its header is {rows[0] if rows else 'missing'}, expected {list(EVAL_COLUMNS)}")
    try:
        values = np.array([[float(v) for v in r] for r in rows[1:] if r], dtype=np.float64).reshape(-1, len(EVAL_COLUMNS))
    except ValueError as err:
        raise FileFormatError(path, f"rows of {len(EVAL_COLUMNS)} numbers expected ({err})") from None
    return {name: values[:, i] for i, name in enumerate(EVAL_COLUMNS)}


def eval_rows(columns: dict) -> np.ndarray:
    """Named eval.csv columns (from :func:`read_eval`) as an array (episodes, 6) in :data:`EVAL_COLUMNS` order."""
    return np.stack([np.asarray(columns[c], dtype=np.float64) for c in EVAL_COLUMNS], axis=1).reshape(-1, len(EVAL_COLUMNS))


def write_test_trajectories(path, tests: dict, member: int) -> None:
    """test_trajectory.csv of member ``member``: every test episode of every set, one row per state.

    ``tests``: per set, ``targets`` (T, 2), ``won`` (E, T), ``paths`` and ``actions`` (E*T
    episodes, member-major), as :func:`aerorl.training.rollout.test_policy` returns them."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TRAJECTORY_COLUMNS)
        for name, t in tests.items():
            T = t["won"].shape[1]
            for j in range(T):
                i = member * T + j
                acts = t["actions"][i] + [float("nan")]
                for k, s in enumerate(t["paths"][i]):
                    w.writerow([name, j, *t["targets"][j], k, *s, acts[k]])


def read_test_trajectories(path) -> dict:
    """test_trajectory.csv: {set: [one dict per target: ``target`` (2,), ``states`` (n, 5: x, y, u,
    v, beta), ``xy`` (n, 2), ``beta`` (n,), ``action`` (n - 1,)]}."""
    path = Path(path)
    out: dict = {}
    try:
        with open(path, newline="") as f:
            rd = csv.reader(f)
            header = next(rd, None)
            if header is None or tuple(header) != TRAJECTORY_COLUMNS:
                raise FileFormatError(path, f"its header is {header}, expected {list(TRAJECTORY_COLUMNS)}")
            rows: dict = {}
            for n, row in enumerate(rd, start=2):
                if len(row) != len(TRAJECTORY_COLUMNS):
                    raise FileFormatError(path, f"line {n} has {len(row)} fields, expected {len(TRAJECTORY_COLUMNS)}")
                eps = rows.setdefault(row[0], [])
                j = int(row[1])
                while len(eps) <= j:
                    eps.append([])
                eps[j].append([float(v) for v in row[2:]])
    except (OSError, UnicodeDecodeError) as err:
        raise FileFormatError(path, f"not readable ({type(err).__name__}: {err})") from None
    except ValueError as err:
        if isinstance(err, FileFormatError):
            raise
        raise FileFormatError(path, f"a field is not a number ({err})") from None
    col = {c: i for i, c in enumerate(TRAJECTORY_COLUMNS[2:])}
    states = [col[c] for c in ("x", "y", "u", "v", "beta")]
    for name, eps in rows.items():
        out[name] = []
        for e in eps:
            a = np.array(e, dtype=np.float64).reshape(-1, len(col))
            out[name].append({"target": a[0, [col["target_x"], col["target_y"]]] if len(a) else np.full(2, np.nan),
                              "states": a[:, states], "xy": a[:, [col["x"], col["y"]]], "beta": a[:, col["beta"]],
                              "action": a[:-1, col["action"]]})
    return out


def reached(final_xy, targets, task_config: dict | None = None) -> np.ndarray:
    """The task's win test (:meth:`aerorl.envs.task.GliderTask.reached`) for plates that ended at
    ``final_xy`` (N, 2) with targets (N, 2); ``task_config``: the run's ``env.task`` settings
    (chord, target, ring_r_max, won_tolerance, ...; defaults for those missing)."""
    from aerorl.envs.task import GliderTask, TaskConfig

    fields = TaskConfig.__dataclass_fields__
    task = GliderTask(TaskConfig(**{k: v for k, v in (task_config or {}).items() if k in fields}))
    return task.reached(final_xy, targets)


def trajectory_wins(episodes: list, task_config: dict | None = None) -> np.ndarray:
    """Per test episode of :func:`read_test_trajectories` (one set): whether its final state reached its target."""
    if not episodes:
        return np.zeros(0, dtype=bool)
    final = np.array([e["xy"][-1] if len(e["xy"]) else (math.nan, math.nan) for e in episodes])
    return reached(final, np.array([e["target"] for e in episodes]), task_config)


def config_path(run_dir) -> Path | None:
    """The config.yaml of a run or member directory (a member's is its run's), or None."""
    for d in (Path(run_dir), Path(run_dir).parent):
        if (d / CONFIG).exists():
            return d / CONFIG
    return None


def write_manifest(directory, names) -> None:
    """A checkpoint's manifest: the sha256 and size of each of ``names`` in ``directory``."""
    directory = Path(directory)
    files = {n: {"sha256": sha256(directory / n), "bytes": (directory / n).stat().st_size} for n in names}
    (directory / MANIFEST).write_text(json.dumps({"format": 1, "files": files}, indent=1))


def verify_manifest(directory) -> list[str]:
    """Check every file that a checkpoint's manifest lists against its checksum; returns their names.

    Refused (FileFormatError naming the file) when the manifest is missing or malformed, a listed
    file is missing, or its sha256 differs (a truncated, corrupted or replaced file)."""
    directory = Path(directory)
    path = directory / MANIFEST
    try:
        manifest = parse_json(read_regular(path, 1 << 20).decode("utf-8"), path)
        files = manifest["files"]
        ok = isinstance(files, dict) and all(isinstance(v, dict) and isinstance(v.get("sha256"), str) for v in files.values())
    except FileFormatError as err:
        if err.problem == "no such file":
            raise FileFormatError(path, "missing: a checkpoint lists the checksum of each of its files") from None
        raise
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as err:
        raise FileFormatError(path, f"not a checkpoint manifest ({type(err).__name__}: {err})") from None
    if not ok:
        raise FileFormatError(path, "not a checkpoint manifest: 'files' maps names to {'sha256': ...}")
    for name, entry in files.items():
        f = directory / name
        if Path(name).name != name or name == MANIFEST:
            raise FileFormatError(path, f"lists {name!r}, which is not a checkpoint file name")
        if not f.is_file():
            raise FileFormatError(f, "missing, though the checkpoint manifest lists it")
        if sha256(f) != entry["sha256"]:
            raise FileFormatError(f, "its sha256 differs from the checkpoint manifest's: the file is corrupted or was replaced")
    return list(files)


def sha256(path) -> str:
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()

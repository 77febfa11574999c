"""The agent file: what :meth:`OffPolicyAgent.save` writes and ``SAC.load(path)`` reads.

A ``torch.save`` dict of tensors and plain values only, read back through
:func:`aerorl.tensorfile.load_tensors` (PyTorch's ``weights_only`` unpickler, so a crafted file
runs nothing):

=====================  ====================================================================
``format``             ``"aerorl.agent"``
``format_version``     :data:`FORMAT_VERSION` (an int; bumped when the layout changes)
``aerorl_version``     ``aerorl.__version__`` of the writer
``metadata``           a JSON string: ``algo`` (``"SAC"``, ``"TD3"``, ``"DDPG"``), ``obs_dim``,
                       ``act_dim``, ``action_low``, ``action_high``, ``config`` (the agent's
                       config dataclass as a dict), ``seed``, ``num_timesteps``, ``env_id``
                       (the env's Gymnasium id, or null)
``state``              :meth:`OffPolicyAgent.state_dict` (networks, targets, optimisers,
                       update counters, RNG state; SAC: log alpha)
=====================  ====================================================================

A file of another ``format_version`` is refused, naming the file, both versions and the aerorl
version that wrote it; so is a file that is not an agent file, or whose contents do not match the
agent they describe.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import torch

from aerorl.errors import ConfigError, FileFormatError
from aerorl.tensorfile import load_tensors

FORMAT = "aerorl.agent"
FORMAT_VERSION = 1
ENTRIES = ("format", "format_version", "aerorl_version", "metadata", "state")


def _version() -> str:
    from aerorl import __version__

    return __version__


def _plain(v):
    """``v`` as JSON values (tuples as lists, NaN refused by json.dumps below)."""
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    return v


def metadata(agent) -> dict:
    env = agent.env
    spec = getattr(env, "spec", None) if env is not None else None
    return {"algo": type(agent).__name__, "obs_dim": agent.obs_dim, "act_dim": agent.act_dim,
            "action_low": [float(x) for x in agent.action_low], "action_high": [float(x) for x in agent.action_high],
            "config": _plain(dataclasses.asdict(agent.cfg)), "seed": int(agent.seed),
            "num_timesteps": int(agent.num_timesteps), "env_id": getattr(spec, "id", None)}


def save_agent(agent, path) -> None:
    path = Path(path)
    meta = json.dumps(metadata(agent), allow_nan=False)
    torch.save({"format": FORMAT, "format_version": FORMAT_VERSION, "aerorl_version": _version(),
                "metadata": meta, "state": agent.state_dict()}, path)


def read_agent_file(path) -> tuple[dict, dict]:
    """(metadata, state) of an agent file, after checking its format and version."""
    path = Path(path)
    obj = load_tensors(path)
    if obj.get("format") != FORMAT:
        raise FileFormatError(path, f"not an agent file written by aerorl's save() (its 'format' entry is "
                                    f"{obj.get('format')!r}, expected {FORMAT!r})")
    missing = [k for k in ENTRIES if k not in obj]
    if missing:
        raise FileFormatError(path, f"lacks the agent-file entries {missing}")
    version, writer = obj["format_version"], obj["aerorl_version"]
    if version != FORMAT_VERSION:
        raise FileFormatError(path, f"agent file format version {version!r} (written by aerorl {writer}); this aerorl "
                                    f"({_version()}) reads format version {FORMAT_VERSION} only: load it with aerorl "
                                    f"{writer}, or train the agent again")
    try:
        meta = json.loads(obj["metadata"])
    except (TypeError, ValueError) as err:
        raise FileFormatError(path, f"its metadata is not JSON ({type(err).__name__}: {err})") from None
    keys = ("algo", "obs_dim", "act_dim", "action_low", "action_high", "config", "seed")
    if not isinstance(meta, dict) or any(k not in meta for k in keys) or not isinstance(meta["config"], dict):
        raise FileFormatError(path, f"its metadata lacks some of {list(keys)}")
    if not isinstance(obj["state"], dict):
        raise FileFormatError(path, "its 'state' entry is not an agent state dict")
    return meta, obj["state"]


MAX_DIM = 1 << 20  # obs_dim, act_dim and each layer width an agent file may state
MAX_MEMBERS = 1 << 16
MAX_LAYERS = 64


def _whole(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _numel(tensors, path, name: str) -> int:
    """Elements of the tensors of ``tensors`` (a state dict), each backed by storage of its own size."""
    if not isinstance(tensors, dict) or not tensors:
        raise FileFormatError(path, f"its state's {name!r} entry is not a network's state dict")
    n = 0
    for k, t in tensors.items():
        if not isinstance(t, torch.Tensor):
            raise FileFormatError(path, f"its state's {name}.{k} is a {type(t).__name__}, expected a tensor")
        if t.untyped_storage().nbytes() < t.numel() * t.element_size():
            raise FileFormatError(path, f"its state's {name}.{k} claims {t.numel()} elements over a smaller storage")
        n += t.numel()
    return n


def check_sizes(meta: dict, state: dict, cls, path) -> None:
    """Refuse (FileFormatError naming the file) an agent file whose stated sizes (obs_dim, act_dim,
    hidden_sizes, members) are out of bounds or describe networks other than the tensors it holds:
    checked before any network is built, so the memory taken is that of the file's own tensors."""
    fields = cls.config_class.__dataclass_fields__
    config = meta["config"]
    hs = config.get("hidden_sizes", fields["hidden_sizes"].default)
    members = config.get("members", fields["members"].default)
    obs, act = meta["obs_dim"], meta["act_dim"]
    ok = (_whole(obs) and _whole(act) and 1 <= obs <= MAX_DIM and 1 <= act <= MAX_DIM
          and _whole(members) and 1 <= members <= MAX_MEMBERS
          and isinstance(hs, (list, tuple)) and 1 <= len(hs) <= MAX_LAYERS and all(_whole(h) and 1 <= h <= MAX_DIM for h in hs))
    if not ok:
        raise FileFormatError(path, f"its metadata states sizes out of bounds (obs_dim={obs!r}, act_dim={act!r}, "
                                    f"hidden_sizes={hs!r}, members={members!r}; allowed: integers in [1, {MAX_DIM}], "
                                    f"1 to {MAX_LAYERS} layers, members in [1, {MAX_MEMBERS}])")

    def mlp(n_in: int, n_out: int) -> int:
        sizes = [n_in, *hs, n_out]
        return sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:]))

    want = {"actor": members * mlp(obs, cls.actor_outputs * act), "critic": members * cls.n_critics * mlp(obs + act, 1)}
    for name, n in want.items():
        got = _numel(state.get(name), path, name)
        if got != n:
            raise FileFormatError(path, f"its metadata (obs_dim={obs}, act_dim={act}, hidden_sizes={list(hs)}, "
                                        f"members={members}) describes a {name} of {n} parameters, but the file holds {got}")


def _load_state(agent, state: dict, path) -> None:
    try:
        agent.load_state_dict(state)
    except (KeyError, IndexError, TypeError, ValueError, RuntimeError, AttributeError) as err:
        if isinstance(err, FileFormatError):
            raise
        raise FileFormatError(path, f"does not match this agent: {type(err).__name__}: {err}") from None
    for name, m in agent._modules().items():  # noqa: SLF001 - the agent's own parts
        if not bool(torch.isfinite(m.flat).all()):
            raise FileFormatError(path, f"network {name} holds NaN or infinite values")


def load_into(agent, path) -> None:
    """Load the state of agent file ``path`` into ``agent`` (same class, sizes and members)."""
    meta, state = read_agent_file(path)
    if meta["algo"] != type(agent).__name__:
        raise FileFormatError(path, f"holds a {meta['algo']} agent, which does not match this {type(agent).__name__}")
    _load_state(agent, state, path)
    agent.num_timesteps = int(meta.get("num_timesteps", 0))


def load_agent(path, classes: dict, cls=None, device: str | None = None):
    """The agent of agent file ``path``, built from the file alone. ``classes``: {algorithm name: class}
    of the agents a file may hold; ``cls``: the class asked for (None: the file's own)."""
    path = Path(path)
    meta, state = read_agent_file(path)
    algo = meta["algo"]
    if algo not in classes:
        raise FileFormatError(path, f"holds an agent of algorithm {algo!r}; known: {sorted(classes)}")
    if cls is not None and cls.__name__ != algo:
        raise FileFormatError(path, f"holds a {algo} agent, not a {cls.__name__}: load it with aerorl.agents.{algo}.load")
    cls = classes[algo]
    check_sizes(meta, state, cls, path)
    config = dict(meta["config"])
    if device is not None:
        config["device"] = str(device)
    try:
        cfg = cls.config_class(**config)
        low, high = [float(x) for x in meta["action_low"]], [float(x) for x in meta["action_high"]]
        if not all(math.isfinite(x) for x in low + high):
            raise ValueError("non-finite action bounds")
        agent = cls(int(meta["obs_dim"]), int(meta["act_dim"]), low, high, config=cfg, seed=int(meta["seed"]))
    except (TypeError, ValueError, OverflowError, RuntimeError, ConfigError) as err:
        raise FileFormatError(path, f"its metadata does not describe a {algo} agent ({type(err).__name__}: {err})") from None
    _load_state(agent, state, path)
    agent.num_timesteps = int(meta.get("num_timesteps", 0))
    return agent

"""The schema of the training configuration (``conf/``), its defaults, and the one check it drives.

Every key of the training configuration is a field of one configuration dataclass, declared once
with its default and its kind (:func:`aerorl.kinds.setting`): the top level
:class:`~aerorl.training.settings.TrainConfig` (``buffer``:
:class:`~aerorl.buffers.replay.BufferConfig`), ``agent`` the agent's config class
(:data:`aerorl.agents.AGENTS`), ``env`` :class:`~aerorl.envs.env_config.EnvConfig` with
``env.task`` :class:`~aerorl.envs.task.TaskConfig`, ``env.physics``
:class:`~aerorl.quasi_steady.PlateParams`, ``env.cfd`` :class:`~aerorl.cfd.client.CfdConnection`
and ``env.cfd.solver`` :class:`~aerorl.cfd.solver.CfdParams`.

:func:`register_configs` stores those defaults in Hydra's ConfigStore (group ``base``, and the
agents as the options of ``agent``); ``conf/`` selects among them (``conf/config.yaml``'s defaults
list, ``conf/env/*.yaml``) and sets only what an environment or a preset changes.

:data:`SCHEMA` is built from the same fields. :func:`validate` walks the composed configuration
against it and raises a :class:`~aerorl.errors.ConfigError` for the first bad value, naming the
key by its full path as it is typed on the command line (``env.cfd.solver.nx``,
``env.test_sets[1]``) and what is allowed; unknown keys are refused the same way, with the keys
that are known. The ``agent`` node follows ``agent.name``; the ``env`` node follows
``env.physics_model`` (``physics`` for the low-order model, ``cfd`` for the Navier-Stokes solver).

After the per-key checks, :func:`validate` checks what involves several keys (``warmup_episodes``
against ``episodes``, ``agent.batch_size`` against ``buffer.capacity``, the memory the replay
buffer will take against the memory available, the dataclasses' own cross-field rules) and
reports those errors under the keys as typed too.
"""

from __future__ import annotations

import contextlib
import os

from aerorl.errors import ConfigError
from aerorl.kinds import (  # noqa: F401  (the kinds, re-exported: where they were first defined)
    CPUS,
    Boolean,
    Check,
    Choice,
    Device,
    Integer,
    ListOf,
    Node,
    Number,
    Optional,
    Pair,
    Positive,
    Probability,
    Sizes,
    Switch,
    Text,
    defaults_of,
    fail,
    kinds_of,
)

__all__ = ["SCHEMA", "Boolean", "Check", "Choice", "Device", "ListOf", "Node", "Integer", "Number", "Optional",
           "Pair", "Probability", "Sizes", "Text", "available_memory", "buffer_bytes", "check_memory", "clamp_warmup",
           "network_bytes", "register_configs", "retired_overrides", "unlisted", "validate", "with_defaults",
           "without_retired"]


# ---------------------------------------------------------------------------------------- the schema
def _agent_node(name: str) -> Node:
    from aerorl.agents import AGENTS

    cls = AGENTS[name].config_class
    return Node({"name": _AGENT_NAME}, required=("name",), fields=cls, ignored=cls.run_level)


def _env_node(model: str) -> Node:
    from aerorl.cfd.client import CfdConnection
    from aerorl.cfd.solver import CfdParams
    from aerorl.envs.env_config import EnvConfig
    from aerorl.envs.task import TaskConfig
    from aerorl.quasi_steady import PlateParams

    physics = ({"physics": Node({}, fields=PlateParams)} if model == "low_order" else
               {"cfd": Node({"solver": Node({}, fields=CfdParams)}, fields=CfdConnection)})
    return Node({"task": Node({}, fields=TaskConfig), **physics}, fields=EnvConfig,
                required=("task", "physics") if model == "low_order" else ("task", "cfd"))


def _agent_names() -> Choice:
    from aerorl.agents import AGENTS

    return Choice(*sorted(AGENTS))


def _physics_models() -> Choice:
    from aerorl.envs.physics import PHYSICS_MODELS

    return Choice(*PHYSICS_MODELS)


def _schema() -> Node:
    from aerorl.training.settings import TrainConfig

    return Node({"agent": Switch("name", _AGENT_NAME, _agent_node),
                 "env": Switch("physics_model", _physics_models(), _env_node, default="low_order")},
                required=("seed", "members", "device", "threads", "episodes", "warmup_episodes", "buffer",
                          "checkpoint_every", "agent", "env"), fields=TrainConfig)


_AGENT_NAME = _agent_names()
SCHEMA = _schema()


def register_configs() -> None:
    """Store the configuration dataclasses' defaults in Hydra's ConfigStore, where ``conf/`` selects them:
    ``base/run`` (the top level, :class:`~aerorl.training.settings.TrainConfig`), ``agent/NAME`` (each
    agent's options and its name), ``base/env``, ``base/task``, ``base/physics``, ``base/cfd`` (the
    connection) and ``base/solver`` (the solver's physics and numerics; its grid keys come from the
    named grid of ``cfd_grid``, :func:`aerorl.cfd.grids.register_configs`)."""
    from hydra.core.config_store import ConfigStore

    from aerorl.agents import AGENTS
    from aerorl.cfd.client import CfdConnection
    from aerorl.cfd.grids import GRID_KEYS
    from aerorl.cfd.grids import register_configs as register_grids
    from aerorl.cfd.solver import CfdParams
    from aerorl.envs.env_config import EnvConfig
    from aerorl.envs.task import TaskConfig
    from aerorl.quasi_steady import PlateParams
    from aerorl.training.settings import TrainConfig

    cs = ConfigStore.instance()
    cs.store(group="base", name="run", node=defaults_of(TrainConfig), package="_global_")
    for name, agent in AGENTS.items():
        cfg = agent.config_class
        cs.store(group="agent", name=name, node={"name": name, **defaults_of(cfg, skip=cfg.run_level)})
    for name, cls, skip in (("env", EnvConfig, ()), ("task", TaskConfig, ()), ("physics", PlateParams, ()),
                            ("cfd", CfdConnection, ()), ("solver", CfdParams, ("chord", "speed0", *GRID_KEYS))):
        cs.store(group="base", name=name, node=defaults_of(cls, skip=skip))
    register_grids()


def unlisted(plain: dict, node: Check = None, prefix: str = "") -> list:
    """Paths of the leaves of a plain configuration that :data:`SCHEMA` does not declare: unknown
    keys, and dataclass fields declared without :func:`~aerorl.kinds.setting` (checked only by the
    type of their default): what a new key needs to get its range."""
    node = SCHEMA if node is None else node
    if isinstance(node, Switch):
        node = node.nodes(plain.get(node.on, node.default))
    if not isinstance(node, Node) or not isinstance(plain, dict):
        return []
    declared = node.declared()
    out = []
    for k, v in plain.items():
        path = f"{prefix}.{k}" if prefix else k
        if k not in declared:
            out.append(path)
        else:
            out += unlisted(v, declared[k], path)
    return out


# ---------------------------------------------------------------------------------------- retired keys
SOLVER_PREFIX = "env.cfd.solver."


def without_retired(plain: dict) -> dict:
    """A plain configuration without the solver settings that left (:data:`aerorl.cfd.solver.RETIRED`,
    ``env.cfd.solver.kernel``, ``env.cfd.solver.jump_correction``) where they hold the value whose
    behaviour remains (a copy where any is dropped): a run folder's config.yaml or a checkpoint
    written before they left means what the solver does now. At any other value a ConfigError
    names the key, the value and the last commit that runs it."""
    from aerorl.cfd.solver import RETIRED, retired_params

    env = plain.get("env") if isinstance(plain, dict) else None
    cfd = env.get("cfd") if isinstance(env, dict) else None
    solver = cfd.get("solver") if isinstance(cfd, dict) else None
    if not isinstance(solver, dict) or not set(solver) & set(RETIRED):
        return plain
    return {**plain, "env": {**env, "cfd": {**cfd, "solver": retired_params(solver, SOLVER_PREFIX)}}}


def _drop_retired(cfg) -> None:
    """Remove the retired solver settings from ``cfg`` itself (an OmegaConf configuration or a dict
    whose ``env.cfd.solver`` :func:`without_retired` found holding them): what builds the run from
    it then never sees them."""
    from aerorl.cfd.solver import RETIRED

    solver = cfg["env"]["cfd"]["solver"]
    try:
        from omegaconf import OmegaConf, open_dict

        writable = open_dict(solver) if OmegaConf.is_config(solver) else contextlib.nullcontext()
    except ImportError:  # pragma: no cover
        writable = contextlib.nullcontext()
    with writable:
        for k in RETIRED:
            solver.pop(k, None)


def retired_overrides(overrides) -> tuple[list, list]:
    """(overrides, notes): command-line overrides without those of a retired solver setting at the
    value whose behaviour remains (``env.cfd.solver.kernel=roma3``, also with ``+``, or ``~`` deleting
    it), each with a note saying it is ignored; one at any other value raises the ConfigError of
    :func:`aerorl.cfd.solver.retired_check` (naming the last commit that runs it). Accepted at that
    value because a job script or a resume command written before (a resume may repeat the run's
    overrides) means what the solver does now; refused elsewhere because nothing else can run."""
    from aerorl.cfd.solver import RETIRED, retired_check

    kept, notes = [], []
    for o in overrides:
        key, eq, value = str(o).partition("=")
        name = key.lstrip("+~")
        if not name.startswith(SOLVER_PREFIX) or name[len(SOLVER_PREFIX):] not in RETIRED:
            kept.append(o)
            continue
        k = name[len(SOLVER_PREFIX):]
        if eq:
            v = value.strip()
            retired_check(k, v[1:-1] if len(v) >= 2 and v[0] == v[-1] and v[0] in "'\"" else v, SOLVER_PREFIX)
        notes.append(f"note: {o} is ignored: {k} was removed from the solver, which always runs "
                     f"{k}={RETIRED[k][0]!r} now; leave it out")
    return kept, notes


def with_defaults(plain: dict, node: Check = None) -> dict:
    """A plain configuration with every key it lacks at its dataclass default (a copy; the ``agent``
    and ``env`` nodes by their ``name`` and ``physics_model``). Two configurations that differ only in
    keys one of them leaves at the default are then equal: a run folder written before a key was
    added to ``conf/`` (conf/ leaving it to the dataclass) still resumes."""
    if node is None:
        node, plain = SCHEMA, without_retired(plain)
    if isinstance(node, Switch) and isinstance(plain, dict):
        which = plain.get(node.on, node.default)
        if not isinstance(which, str) or which not in node.kind.options:
            return plain
        node = node.nodes(which)
    if not isinstance(node, Node) or not isinstance(plain, dict):
        return plain
    out = dict(plain)
    if node.fields is not None:
        for k, v in defaults_of(node.fields, skip=node.ignored).items():
            out.setdefault(k, v)
    for k, kind in node.known().items():
        if isinstance(out.get(k), dict):
            out[k] = with_defaults(out[k], kind)
    return out


# ---------------------------------------------------------------------------------------- memory
def buffer_bytes(capacity: int, members: int) -> int:
    """Bytes of the replay buffer's storage: members x capacity rows of float32 transitions."""
    from aerorl.buffers.replay import ROW_BYTES, row_width
    from aerorl.envs.task import GliderTask

    return int(members) * int(capacity) * row_width(GliderTask.obs_dim, GliderTask.act_dim) * ROW_BYTES


def available_memory(device: str = "cpu") -> int | None:
    """Bytes that an allocation can take now on ``device`` (None: unknown). CPU: the smaller of the
    system's available memory (/proc/meminfo) and what the cgroup limit leaves; CUDA: the free memory."""
    if str(device).startswith("cuda"):
        import torch

        try:
            return int(torch.cuda.mem_get_info(torch.device(device))[0])
        except (RuntimeError, AssertionError):  # pragma: no cover
            return None
    found = []
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    found.append(int(line.split()[1]) * 1024)
    except OSError:
        try:
            found.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            pass
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            limit = f.read().strip()
        if limit != "max":
            with open("/sys/fs/cgroup/memory.current") as f:
                found.append(int(limit) - int(f.read().strip()))
    except (OSError, ValueError):
        pass
    return min(found) if found else None


def network_bytes(agent: dict, members: int) -> int:
    """Bytes the agent's networks take (members x (actor and critics: parameters, targets, gradients
    and the two moments of Adam), float32), from its name and ``hidden_sizes``: computed, never allocated."""
    from aerorl.agents import AGENTS
    from aerorl.envs.task import GliderTask

    cls = AGENTS[agent["name"]]
    obs, act, hs = GliderTask.obs_dim, GliderTask.act_dim, [int(h) for h in agent["hidden_sizes"]]

    def mlp(n_in: int, n_out: int) -> int:
        sizes = [n_in, *hs, n_out]
        return sum((a + 1) * b for a, b in zip(sizes[:-1], sizes[1:]))

    actor, critic = mlp(obs, cls.actor_outputs * act), cls.n_critics * mlp(obs + act, 1)
    return int(members) * 5 * (actor + critic) * 4  # parameters, target, gradient, Adam's two moments


def check_memory(out: dict, memory: int | None = -1, buffer: bool = True) -> None:
    """Refuse (ConfigError naming the key) a checked configuration ``out`` whose replay buffer
    (``buffer``) would take more than ``memory`` bytes (-1: :func:`available_memory`), or whose
    networks would take more than the memory available (None: neither is checked)."""
    if memory is None:
        return
    available = available_memory(out["device"])
    cap = out["buffer"]["capacity"]
    need = buffer_bytes(cap, out["members"]) if buffer else 0
    if memory == -1:
        memory = available
    if memory is not None and need > memory:
        per = need // (cap * out["members"])
        most = max(memory // (per * out["members"]), 0)
        fail("buffer.capacity", cap, f"the replay buffer would take {_size(need)} for members={out['members']} "
             f"({per} bytes per transition) but {_size(memory)} of memory is available on {out['device']}: "
             f"at most {most} transitions per member")
    nets = network_bytes(out["agent"], out["members"])
    if available is not None and nets > available:  # before anything is allocated, as the buffer's
        fail("agent.hidden_sizes", out["agent"]["hidden_sizes"], f"the networks of {out['agent']['name']} would take "
             f"{_size(nets)} for members={out['members']} (parameters, targets, gradients, optimiser state) but "
             f"{_size(available)} of memory is available on {out['device']}: narrower or fewer layers, or fewer members")


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    return ""  # pragma: no cover


# ---------------------------------------------------------------------------------------- the checks
def _plain(cfg) -> dict:
    try:
        from omegaconf import OmegaConf

        if OmegaConf.is_config(cfg):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return dict(cfg)


def _rename_cfd(err: ConfigError) -> ConfigError:
    """CfdParams names its fields ``cfd.<field>``; in the training configuration they are ``env.cfd.solver.<field>``."""
    msg = str(err)
    parts = msg.split("=", 1)
    head = parts[0]
    if head.startswith("cfd."):
        head = "/".join("env.cfd.solver." + k.removeprefix("cfd.") for k in head.split("/"))
        return ConfigError(head + ("=" + parts[1] if len(parts) > 1 else ""))
    return err


# what a preset (conf/experiment/transfer.yaml) puts in init_from to make it mandatory: Hydra's own
# mandatory value (???) does not survive the merge onto config.yaml's null
INIT_FROM_REQUIRED = "required"


def validate(cfg, memory: int | None = -1, buffer: bool = True) -> dict:
    """Check a composed training configuration against :data:`SCHEMA` and the rules across keys.

    Raises a ConfigError naming the first bad key (its full path, as typed) and what is allowed.
    Returns the configuration as plain containers, integer keys as ints. ``memory``: bytes the replay
    buffer may take (-1: what :func:`available_memory` finds; None: no memory check, of the networks
    either, which must fit in the memory available); ``buffer``: False where no replay buffer is
    built (evaluating a run's policy).
    """
    try:
        plain = _plain(cfg)
    except Exception as err:  # an interpolation that does not resolve, ...
        raise ConfigError(f"the configuration does not resolve: {err}") from None
    mapped = without_retired(plain)  # a run folder's config.yaml written before they left
    if mapped is not plain:
        plain = mapped
        _drop_retired(cfg)
    out = SCHEMA(plain, "")
    _write_back(cfg, plain, out, "")
    # across keys
    if out["init_from"] == INIT_FROM_REQUIRED:
        raise ConfigError("init_from is missing: this preset trains from a finished run's networks; give it as "
                          "init_from=<run dir> (a finished low-order run, e.g. an archived cell unpacked)")
    if out["warmup_episodes"] > out["episodes"]:
        fail("warmup_episodes", out["warmup_episodes"], f"an integer in [0, episodes={out['episodes']}] "
             "(lower warmup_episodes, or raise episodes)")
    cap = out["buffer"]["capacity"]
    if out["agent"]["batch_size"] > cap:
        fail("agent.batch_size", out["agent"]["batch_size"], f"at most buffer.capacity={cap}")
    check_memory(out, memory, buffer)
    env = out["env"]
    from aerorl.envs.task import TaskConfig

    task = TaskConfig(**env["task"])  # its own rules across keys (x_B < 0, ring bounds), named env.task.*
    if env.get("physics_model", "low_order") == "low_order":
        from aerorl.quasi_steady import PlateParams

        phys = PlateParams(**env["physics"])
        if phys.chord != task.chord:
            fail("env.physics.chord", phys.chord, f"equal to env.task.chord={task.chord}")
    else:
        solver = dict(env["cfd"].get("solver") or {})
        for k in ("chord", "speed0"):
            solver.setdefault(k, getattr(task, k))
            if solver[k] != getattr(task, k):
                fail(f"env.cfd.solver.{k}", solver[k], f"equal to env.task.{k}={getattr(task, k)}")
        from aerorl.cfd.solver import CfdParams

        try:
            CfdParams(**solver)
        except ConfigError as err:
            raise _rename_cfd(err) from None
    return out


def _write_back(cfg, given, checked, prefix: str) -> None:
    """Store integer keys given as floats (``seed=1e3``) as ints in an OmegaConf ``cfg``: what
    config.yaml records. Lists are written whole."""
    try:
        from omegaconf import OmegaConf
    except ImportError:  # pragma: no cover
        return
    if not OmegaConf.is_config(cfg) or not isinstance(given, dict):
        return
    for k, v in checked.items():
        path = f"{prefix}.{k}" if prefix else k
        g = given.get(k)
        if isinstance(v, dict):
            _write_back(cfg, g, v, path)
        elif v != g or type(v) is not type(g) or (isinstance(v, list) and any(type(a) is not type(b) for a, b in zip(v, g))):
            OmegaConf.update(cfg, path, v, merge=False)


def clamp_warmup(cfg, explicit: bool = False) -> str | None:
    """A short run in one override: when ``warmup_episodes`` (not set explicitly) leaves no episode
    to learn in (``warmup_episodes >= episodes``), lower it to ``episodes - 1`` in ``cfg`` and return
    the note to print (None: nothing changed). An explicit ``warmup_episodes`` is left to :func:`validate`."""
    from aerorl.training.settings import TrainConfig

    kinds = kinds_of(TrainConfig)
    episodes = kinds["episodes"](cfg.get("episodes"), "episodes")
    warmup = kinds["warmup_episodes"](cfg.get("warmup_episodes"), "warmup_episodes")
    if explicit or warmup < episodes:
        return None
    lowered = episodes - 1
    cfg.warmup_episodes = lowered
    return (f"note: warmup_episodes={warmup} lowered to {lowered} so that episodes={episodes} has an episode "
            f"that learns (set warmup_episodes explicitly to keep it)")


# ---------------------------------------------------------------------------------------- the reference
def _nodes() -> list:
    """(key prefix, dataclass, fields left out, what selects it) of every node, in the order of docs/configuration.md."""
    from aerorl.agents import AGENTS
    from aerorl.agents.base import AgentConfig
    from aerorl.buffers.replay import BufferConfig
    from aerorl.cfd.client import CfdConnection
    from aerorl.cfd.solver import CfdParams
    from aerorl.envs.env_config import EnvConfig
    from aerorl.envs.task import TaskConfig
    from aerorl.quasi_steady import PlateParams
    from aerorl.training.settings import TrainConfig

    out = [("", TrainConfig, ("buffer",), ""), ("buffer.", BufferConfig, (), ""),
           ("agent.", AgentConfig, AgentConfig.run_level, "every agent")]
    seen = set(f.name for f in AgentConfig.__dataclass_fields__.values())
    for name in ("ddpg", "td3", "sac"):
        cls = AGENTS[name].config_class
        extra = tuple(k for k in cls.__dataclass_fields__ if k in seen)
        seen |= set(cls.__dataclass_fields__)
        out.append(("agent.", cls, extra, "agent=ddpg and agent=td3" if name == "ddpg" else f"agent={name}"))
    out += [("env.", EnvConfig, (), ""), ("env.task.", TaskConfig, (), ""),
            ("env.physics.", PlateParams, (), "the low-order env"), ("env.cfd.", CfdConnection, (), "a CFD env"),
            ("env.cfd.solver.", CfdParams, ("chord", "speed0"), "a CFD env; the grid keys: cfd_grid")]
    return out


def reference() -> str:
    """The tables of every configuration key, its default and what it allows, generated from the
    dataclasses (``python -m aerorl.config_schema``: docs/configuration.md holds them)."""
    lines = []
    for prefix, cls, skip, where in _nodes():
        kinds, defaults = kinds_of(cls, skip), defaults_of(cls, skip)  # the fields of a configuration, as Node reads them
        if not kinds:
            continue
        lines += ["", f"`{cls.__module__}.{cls.__name__}`" + (f" ({where})" if where else "") + ":", "",
                  "| key | default | allowed |", "|---|---|---|"]
        for name, kind in kinds.items():
            d = defaults[name]
            shown = ("null" if d is None else str(d).lower() if isinstance(d, bool) else
                     "[" + ", ".join(map(str, d)) + "]" if isinstance(d, list) else f"{d}")
            lines.append(f"| `{prefix}{name}` | {shown} | {kind.documented} |")
    return "\n".join(lines[1:]) + "\n"


if __name__ == "__main__":
    print(reference(), end="")

"""The schema of the training configuration (``conf/``), and the one check it drives.

Every key that ``conf/`` defines (``conf/config.yaml``, ``conf/agent/*.yaml``, ``conf/env/*.yaml``
and the presets of ``conf/experiment/``, which only set those keys) has an entry in :data:`SCHEMA`:
a *kind* of key (:class:`Integer`, :class:`Number`, :class:`Probability`, :class:`Sizes`,
:class:`Choice`, ...). :func:`validate` walks the composed configuration against it and raises a
:class:`~aerorl.errors.ConfigError` for the first bad value, naming the key by its full path as it
is typed on the command line (``env.cfd.solver.nx``, ``env.test_sets[1]``) and what is allowed.
Unknown keys are refused the same way, with the keys that are known.

The ``agent`` node follows ``agent.name``; the ``env`` node follows ``env.physics_model``
(``physics`` for the low-order model, ``cfd`` for the Navier-Stokes solver). Fields of the
dataclasses behind a node (:class:`~aerorl.envs.task.TaskConfig`,
:class:`~aerorl.quasi_steady.PlateParams`, :class:`~aerorl.cfd.solver.CfdParams`, the agents'
configs) that the schema does not list are accepted and checked by the kind of their default, so
a new field does not need a schema entry to be usable (it gets one to get a precise range).

After the per-key checks, :func:`validate` checks what involves several keys (``warmup_episodes``
against ``episodes``, ``agent.batch_size`` against ``buffer.capacity``, the memory the replay
buffer will take against the memory available, the dataclasses' own cross-field rules) and
reports those errors under the keys as typed too.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Callable

from aerorl.errors import ConfigError

__all__ = ["SCHEMA", "Boolean", "Check", "Choice", "Device", "ListOf", "Node", "Integer", "Number", "Optional",
           "Pair", "Probability", "Sizes", "Text", "available_memory", "buffer_bytes", "check_memory", "clamp_warmup",
           "network_bytes", "unlisted", "validate"]

_MAX_EXACT = 2 ** 53  # larger floats do not hold every integer


def _given(value) -> str:
    return {str: "a string", bool: "a boolean", list: "a list", dict: "a mapping", type(None): "null"}.get(
        type(value), type(value).__name__)


def fail(key: str, value, allowed: str, note: str = "") -> None:
    """Raise the ConfigError of ``key``: its value, what is allowed (and what was given, for a wrong type)."""
    raise ConfigError(f"{key}={value!r} is not allowed: {allowed}{note}")


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


class Check:
    """One kind of key: ``check(value, key)`` returns the value (ints for integer keys) or raises."""

    allowed = "a value"

    def __call__(self, value, key: str):
        raise NotImplementedError


class Integer(Check):
    """An integer in [lo, hi] (either bound optional), a multiple of ``multiple``. A float that holds
    an integer exactly (``1e3`` on the command line) is accepted and returned as an int."""

    def __init__(self, lo: int | None = None, hi: int | None = None, multiple: int = 1, what: str = ""):
        self.lo, self.hi, self.multiple = lo, hi, multiple
        if lo is not None and hi is not None:
            rng = f"an integer in [{lo}, {hi}]"
        elif lo is not None:
            rng = f"an integer >= {lo}"
        else:
            rng = "an integer"
        if multiple != 1:
            rng += f", a multiple of {multiple}"
        self.allowed = rng + (f" ({what})" if what else "")

    def __call__(self, value, key):
        if not _is_number(value) or (isinstance(value, float) and not (math.isfinite(value) and value.is_integer())):
            fail(key, value, self.allowed, "" if _is_number(value) else f"; {_given(value)} was given")
        if isinstance(value, float) and abs(value) > _MAX_EXACT and (self.hi is None or value <= self.hi):
            fail(key, value, self.allowed, "; a float this large is not an exact integer: write it in digits")
        v = int(value)
        if (self.lo is not None and v < self.lo) or (self.hi is not None and v > self.hi) or v % self.multiple:
            fail(key, value, self.allowed)
        return v


class Number(Check):
    """A finite real number with optional bounds (``lo_open``/``hi_open``: the bound itself excluded)."""

    def __init__(self, lo: float | None = None, hi: float | None = None, lo_open: bool = False, hi_open: bool = False,
                 what: str = "", allowed: str | None = None):
        self.lo, self.hi, self.lo_open, self.hi_open = lo, hi, lo_open, hi_open
        if allowed is None:
            if lo == 0 and lo_open and hi is None:
                allowed = "a positive number"
            elif lo is not None and hi is None:
                allowed = f"a number {'>' if lo_open else '>='} {lo}"
            elif lo is not None and hi is not None:
                allowed = f"a number in {'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
            elif hi is not None:
                allowed = f"a number {'<' if hi_open else '<='} {hi}"
            else:
                allowed = "a finite number"
        self.allowed = allowed + (f" ({what})" if what else "")

    def __call__(self, value, key):
        if not _is_number(value):
            fail(key, value, self.allowed, f"; {_given(value)} was given" + (
                " (quotes make a string: write the number bare)" if isinstance(value, str) else ""))
        if not math.isfinite(value):
            fail(key, value, self.allowed)
        lo_bad = self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo)
        hi_bad = self.hi is not None and (value >= self.hi if self.hi_open else value > self.hi)
        if lo_bad or hi_bad:
            fail(key, value, self.allowed)
        return value


def Probability(what: str = "") -> Number:  # noqa: N802  (a kind of key, like the classes)
    """A number in [0, 1]."""
    return Number(0.0, 1.0, what=what, allowed="a probability in [0, 1]")


def Positive(what: str = "") -> Number:  # noqa: N802
    """A number > 0."""
    return Number(0.0, lo_open=True, what=what)


class Boolean(Check):
    allowed = "true or false"

    def __call__(self, value, key):
        if not isinstance(value, bool):
            fail(key, value, self.allowed, f"; {_given(value)} was given")
        return value


class Choice(Check):
    """One of the given strings."""

    def __init__(self, *options: str, what: str = ""):
        self.options = tuple(options)
        self.allowed = "one of " + ", ".join(self.options) + (f" ({what})" if what else "")

    def __call__(self, value, key):
        if not isinstance(value, str) or value not in self.options:
            fail(key, value, self.allowed)
        return value


class Text(Check):
    """A non-empty string."""

    def __init__(self, what: str = ""):
        self.allowed = "a non-empty string" + (f" ({what})" if what else "")

    def __call__(self, value, key):
        if not isinstance(value, str) or not value:
            fail(key, value, self.allowed)
        return value


class Optional(Check):
    """null, or a value of the given kind."""

    def __init__(self, inner: Check, null_means: str = ""):
        self.inner = inner
        self.allowed = f"null{' (' + null_means + ')' if null_means else ''} or {inner.allowed}"

    def __call__(self, value, key):
        if value is None:
            return None
        try:
            return self.inner(value, key)
        except ConfigError:
            fail(key, value, self.allowed)


class ListOf(Check):
    """A list of values of one kind; at least ``min_len`` of them (1: not empty), at most ``max_len``."""

    def __init__(self, item: Check, min_len: int = 1, max_len: int | None = None, what: str = ""):
        self.item, self.min_len, self.max_len = item, min_len, max_len
        n = "a non-empty list" if min_len == 1 and max_len is None else (
            f"a list of {min_len}" if min_len == max_len else f"a list of at least {min_len}")
        self.allowed = what or f"{n} of {item.allowed.replace('a ', '', 1).replace('an ', '', 1)}"

    def __call__(self, value, key):
        if not isinstance(value, (list, tuple)):
            fail(key, value, self.allowed, f"; {_given(value)} was given")
        if len(value) < self.min_len or (self.max_len is not None and len(value) > self.max_len):
            fail(key, list(value), self.allowed)
        return [self.item(v, f"{key}[{i}]") for i, v in enumerate(value)]


def Sizes(what: str = "layer widths, e.g. [32, 32]") -> ListOf:  # noqa: N802
    """A non-empty list of positive integers."""
    return ListOf(Integer(1), what=f"a non-empty list of positive integer {what}")


def Pair(what: str) -> ListOf:  # noqa: N802
    """A list of two finite numbers."""
    return ListOf(Number(), 2, 2, what=f"a pair [x, y] of finite numbers ({what})")


class Device(Check):
    allowed = "a torch device such as 'cpu' or 'cuda'"

    def __call__(self, value, key):
        import torch

        if not isinstance(value, str):
            fail(key, value, self.allowed, f"; {_given(value)} was given")
        try:
            torch.device(value)
        except (RuntimeError, ValueError):
            fail(key, value, self.allowed)
        if value.startswith("cuda") and not torch.cuda.is_available():
            fail(key, value, "'cpu' on this machine (CUDA is not available)")
        return value


class Node:
    """A mapping of keys to kinds (or nested Nodes). ``required``: keys that must be present;
    ``fields``: a dataclass whose other fields are accepted too, checked by the kind of their default;
    ``ignored``: fields of that dataclass that are not configuration keys here."""

    def __init__(self, keys: dict, required: tuple = (), fields=None, ignored: tuple = ()):
        self.keys, self.required, self.fields, self.ignored = dict(keys), tuple(required), fields, tuple(ignored)

    def known(self) -> dict:
        out = dict(self.keys)
        if self.fields is not None:
            for f in dataclasses.fields(self.fields):
                if f.name not in out and f.name not in self.ignored:
                    out[f.name] = _kind_of_default(f.default)
        return out

    def __call__(self, value, key):
        if not isinstance(value, dict):
            fail(key, value, "a mapping of " + ", ".join(sorted(self.known())), f"; {_given(value)} was given")
        known = self.known()
        unknown = sorted(set(value) - set(known))
        if unknown:
            k = f"{key}.{unknown[0]}" if key else unknown[0]
            raise ConfigError(f"{k} is not a configuration key: the keys {'of ' + key if key else 'at the top level'} "
                              f"are {', '.join(sorted(known))}")
        for r in self.required:
            if r not in value:
                raise ConfigError(f"{key + '.' if key else ''}{r} is missing: {_allowed_of(known[r])}")
        return {k: known[k](v, f"{key}.{k}" if key else k) for k, v in value.items()}


def _allowed_of(kind) -> str:
    return getattr(kind, "allowed", "a mapping")


class _Any(Check):
    allowed = "any value"

    def __call__(self, value, key):
        return value


def _kind_of_default(default) -> Check:
    if isinstance(default, bool):
        return Boolean()
    if isinstance(default, int):
        return Integer()
    if isinstance(default, float):
        return Number()
    if isinstance(default, str):
        return Text()
    return _Any()


class Switch(Check):
    """A node whose schema depends on one of its keys (``agent.name``, ``env.physics_model``)."""

    def __init__(self, on: str, kind: Choice, nodes: Callable[[str], Node], default: str | None = None):
        self.on, self.kind, self.nodes, self.default = on, kind, nodes, default
        self.allowed = "a mapping"

    def __call__(self, value, key):
        if not isinstance(value, dict):
            fail(key, value, f"a mapping with {self.on}", f"; {_given(value)} was given")
        if self.on not in value and self.default is None:
            raise ConfigError(f"{key}.{self.on} is missing: {self.kind.allowed}")
        which = self.kind(value.get(self.on, self.default), f"{key}.{self.on}")
        return self.nodes(which)(value, key)


# ---------------------------------------------------------------------------------------- the schema
SEED_MAX = 2 ** 32 - 1
# upper bounds of keys that otherwise ask for unbounded work in one step (docs/configuration.md, Bounds)
THREADS_MAX = max(os.cpu_count() or 1, 1)  # threads, env.cfd.threads: more than the CPUs only slow down (and
# thousands of threads exhaust the process)
MAX_STEPS = 100_000  # env.task.max_steps (the paper's episodes: 150 control steps)
PHYSICS_SUBSTEPS_MAX = 1000  # env.physics.substeps (the paper: 1, 2, 5); one control step is one uninterruptible call

AGENT_COMMON = {
    "name": Choice("ddpg", "sac", "td3"),
    "hidden_sizes": Sizes(),
    "actor_lr": Positive("a learning rate"),
    "critic_lr": Positive("a learning rate"),
    "gamma": Number(0.0, 1.0, hi_open=True, what="a discount factor"),
    "tau": Number(0.0, 1.0, lo_open=True, what="a Polyak coefficient"),
    "batch_size": Integer(1, what="transitions per gradient step"),
}
AGENT_EXTRA = {
    "ddpg": {"exploration_noise": Number(0.0, what="a standard deviation on the normalised action")},
    "td3": {"exploration_noise": Number(0.0, what="a standard deviation on the normalised action"),
            "target_noise": Number(0.0, what="a standard deviation"),
            "target_noise_clip": Number(0.0, what="a bound on the smoothing noise"),
            "policy_delay": Integer(1, what="critic updates per actor update")},
    "sac": {"alpha_lr": Positive("a learning rate"),
            "init_alpha": Positive("a temperature"),
            "target_entropy": Optional(Number(), "-dim(A)"),
            "learn_alpha": Boolean()},
}


def _agent_node(name: str) -> Node:
    from aerorl.agents import AGENTS

    return Node({**AGENT_COMMON, **AGENT_EXTRA.get(name, {})}, required=("name",),
                fields=AGENTS[name].config_class, ignored=("members", "device"))


def _task_node() -> Node:
    from aerorl.envs.task import TaskConfig

    return Node({
        "chord": Positive("metres"), "speed0": Positive("m/s"),
        "target": Choice("fixed", "variable"),
        "target_xy": Pair("metres"),
        "ring_r_min": Positive("chords"), "ring_r_max": Positive("chords"),
        "ring_half_angle_deg": Number(0.0, 90.0, hi_open=True, what="degrees"),
        "pitch_rate_max": Positive("rad/s"), "k3": Positive("m/s"),
        "obs_beta": Choice("beta", "sin"),
        "c1": Number(0.0, what="a reward weight"), "c2": Number(0.0, what="a reward weight"),
        "dense_reward": Choice("progress", "constant"),
        "won_tolerance": Number(0.0, 1.0, lo_open=True, hi_open=True, what="a fraction of rho0"),
        "max_steps": Integer(1, MAX_STEPS, what="control steps"),
        "lose_if_backwards": Boolean(),
    }, fields=TaskConfig)


def _physics_node() -> Node:
    from aerorl.quasi_steady import PlateParams

    return Node({
        "chord": Positive("metres"), "span": Positive("metres"), "thickness": Positive("metres"),
        "fluid_density": Positive("kg/m^3"), "density_ratio": Positive(), "gravity": Number(0.0, what="m/s^2"),
        "dt": Positive("seconds"), "substeps": Integer(1, PHYSICS_SUBSTEPS_MAX, what="physical steps per control step"),
        "cl_amp": Number(), "cd_mean": Number(), "cd_amp": Number(),
    }, fields=PlateParams)


def _solver_fields():
    try:  # the CFD solver is optional at this level: its module may be rewritten independently
        from aerorl.cfd.solver import CfdParams

        return CfdParams
    except ImportError:  # pragma: no cover
        return None


SOLVER = {
    "chord": Positive("metres; equal to env.task.chord"), "speed0": Positive("m/s; equal to env.task.speed0"),
    "reynolds": Positive("U0 c / nu"), "fluid_density": Positive("kg/m^3"), "span": Positive("metres"),
    "thickness_ratio": Positive("t/c"), "density_ratio": Positive(), "gravity": Number(0.0, what="m/s^2"),
    "control_dt": Positive("seconds"), "substeps": Integer(1, what="solver time steps per control step"),
    "cells_per_chord": Integer(4, what="c/h on the finest grid"),
    "nx": Integer(8, multiple=4, what="cells per grid level"), "ny": Integer(8, multiple=4, what="cells per grid level"),
    "levels": Integer(1, what="nested grids"),
    "center_x": Number(what="chords"), "center_y": Number(what="chords"), "plate_angle_deg": Number(what="degrees"),
    "ib_retraction": Number(0.0, what="cells"), "max_cfl": Number(0.0, 1.5, what="a Courant number; 0 disables"),
    "max_substeps": Integer(1), "warmup_convective": Number(0.0, what="c/U0"),
    "markers": Choice("midpoint", "ends"), "kernel": Choice("roma3", "hat"), "jump_correction": Choice("none", "shear"), "diffusion": Choice("explicit", "crank_nicolson"),
    "precision": Choice("float32", "float64"),
}


def _cfd_node() -> Node:
    seconds = Positive("seconds")
    return Node({
        "solver": Node(SOLVER, fields=_solver_fields()),
        "host": Optional(Text("a host name or address"), "start a local server"),
        "port": Optional(Integer(1, 65535, what="a TCP port"), "any free port"),
        "cache_dir": Optional(Text("a directory"), "$AERORL_CFD_CACHE or ~/.cache/aerorl/cfd"),
        "threads": Integer(1, THREADS_MAX, what="numpy threads of a started server; at most this machine's CPUs"),
        "start_timeout": seconds, "connect_timeout": seconds, "step_timeout": seconds, "reset_timeout": seconds,
    })


def _eval_sets() -> tuple:
    from aerorl.envs.task import EVAL_SETS

    return ("fixed", "random100", *sorted(EVAL_SETS))


def _env_node(model: str) -> Node:
    sets = Choice(*_eval_sets())
    keys = {
        "name": Text("a label"),
        "physics_model": Choice("low_order", "cfd"),
        "task": _task_node(),
        **({"physics": _physics_node()} if model == "low_order" else {"cfd": _cfd_node()}),
        "action_noise": Number(0.0, what="a standard deviation, fraction of pitch_rate_max"),
        "eval_set": Choice(*sets.options, what="the eval set of the evaluation after each episode"),
        "test_sets": ListOf(sets, what=f"a non-empty list of target sets among {', '.join(sets.options)} "
                                       "(the first decides won/lost)"),
        "test_best_policy": Boolean(),
    }
    return Node(keys, required=("task", "physics") if model == "low_order" else ("task", "cfd"))


SCHEMA = Node({
    "seed": Integer(0, SEED_MAX),
    "members": Integer(1, what="independent members of an ensemble"),
    "device": Device(),
    "threads": Integer(0, THREADS_MAX, what="torch threads; 0 keeps torch's default; at most this machine's CPUs"),
    "episodes": Integer(1, what="training episodes per member"),
    "warmup_episodes": Integer(0, what="episodes of random actions before learning"),
    "buffer": Node({"capacity": Integer(1, what="transitions per member")}, required=("capacity",)),
    "checkpoint_every": Integer(0, what="episodes; 0 disables checkpoints"),
    "progress": Boolean(),
    "tb_loss_every": Integer(0, what="gradient steps per TensorBoard point of the losses (updates/*); 0: none"),
    "record_training": Boolean(),
    "resume": Optional(Text("a run directory"), "a new run"),
    "init_from": Optional(Text("a finished run's directory"), "networks drawn from the seed"),
    "agent": Switch("name", AGENT_COMMON["name"], _agent_node),
    "env": Switch("physics_model", Choice("low_order", "cfd"), _env_node, default="low_order"),
}, required=("seed", "members", "device", "threads", "episodes", "warmup_episodes", "buffer", "checkpoint_every",
             "agent", "env"))


def unlisted(plain: dict, node: Check = None, prefix: str = "") -> list:
    """Paths of the leaves of a plain configuration that :data:`SCHEMA` does not list by name
    (accepted through a dataclass field, or unknown): what a new key of conf/ needs added here."""
    node = SCHEMA if node is None else node
    if isinstance(node, Switch):
        node = node.nodes(plain.get(node.on, node.default))
    if not isinstance(node, Node) or not isinstance(plain, dict):
        return []
    out = []
    for k, v in plain.items():
        path = f"{prefix}.{k}" if prefix else k
        if k not in node.keys:
            out.append(path)
        else:
            out += unlisted(v, node.keys[k], path)
    return out


# ---------------------------------------------------------------------------------------- memory
def buffer_bytes(capacity: int, members: int) -> int:
    """Bytes of the replay buffer's storage: members x capacity rows of float32 transitions."""
    from aerorl.envs.task import GliderTask

    row = 2 * GliderTask.obs_dim + GliderTask.act_dim + 2
    return int(members) * int(capacity) * row * 4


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
        params = _solver_fields()
        if params is not None:
            try:
                params(**solver)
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
    episodes = Integer(1)(cfg.get("episodes"), "episodes")
    warmup = Integer(0)(cfg.get("warmup_episodes"), "warmup_episodes")
    if explicit or warmup < episodes:
        return None
    lowered = episodes - 1
    cfg.warmup_episodes = lowered
    return (f"note: warmup_episodes={warmup} lowered to {lowered} so that episodes={episodes} has an episode "
            f"that learns (set warmup_episodes explicitly to keep it)")

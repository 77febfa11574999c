"""The kinds of a configuration value, and the settings of a dataclass that carry them.

A *kind* (:class:`Integer`, :class:`Number`, :class:`Probability`, :class:`Sizes`, :class:`Choice`,
...) checks one value: ``kind(value, key)`` returns it (an int for an integer key given as ``1e3``)
or raises a :class:`~aerorl.errors.ConfigError` naming the key as typed and what is allowed
(``env.task.max_steps=1.5 is not allowed: an integer in [1, 100000] (control steps)``).

Every configuration dataclass (the task's, the physics models', the agents', the run's) declares
each field once with :func:`setting`: its default and its kind. From that one declaration come

- the dataclass's own check (:func:`check_fields`, in its ``__post_init__`` or ``validate``),
- the training configuration's schema (:mod:`aerorl.config_schema` builds its nodes with
  :func:`kinds_of`), so a value given on the command line and one given to the class in Python
  are refused with the same message,
- the defaults that Hydra composes (:func:`defaults_of`, registered by
  :func:`aerorl.config_schema.register_configs`): ``conf/`` selects among them and never restates them.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
from typing import Callable

from aerorl.errors import ConfigError

__all__ = ["Boolean", "Check", "Choice", "Device", "Integer", "ListOf", "Node", "Number", "Optional", "Pair",
           "Positive", "Probability", "Sizes", "Switch", "Text", "CPUS", "check_fields", "defaults_of", "fail", "kinds_of",
           "setting"]

CPUS = max(os.cpu_count() or 1, 1)  # the bound of a thread count: more threads than CPUs only slow down (and
# thousands of threads exhaust the process)
_MAX_EXACT = 2 ** 53  # larger floats do not hold every integer


def _given(value) -> str:
    return {str: "a string", bool: "a boolean", list: "a list", dict: "a mapping", type(None): "null"}.get(
        type(value), type(value).__name__)


def fail(key: str, value, allowed: str, note: str = "") -> None:
    """Raise the ConfigError of ``key``: its value, what is allowed (and what was given, for a wrong type)."""
    raise ConfigError(f"{key}={value!r} is not allowed: {allowed}{note}")


def _is_number(v) -> bool:
    """A real number that is not a boolean: Python's, or numpy's scalars (registered as numbers.Real)."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


class Check:
    """One kind of key: ``check(value, key)`` returns the value (ints for integer keys) or raises.
    ``allowed``: what its errors say is allowed; ``documented``: the same for the reference
    (docs/configuration.md), where a bound that depends on the machine is named, not given."""

    allowed = "a value"

    @property
    def documented(self) -> str:
        return self.allowed

    def __call__(self, value, key: str):
        raise NotImplementedError


class Integer(Check):
    """An integer in [lo, hi] (either bound optional), a multiple of ``multiple``. A float that holds
    an integer exactly (``1e3`` on the command line) is accepted and returned as an int."""

    def __init__(self, lo: int | None = None, hi: int | None = None, multiple: int = 1, what: str = "",
                 hi_doc: str | None = None):
        self.lo, self.hi, self.multiple = lo, hi, multiple
        self.allowed, self._documented = (self._text(lo, h, multiple, what) for h in (hi, hi_doc or hi))

    @property
    def documented(self) -> str:
        return self._documented

    @staticmethod
    def _text(lo, hi, multiple, what) -> str:
        if lo is not None and hi is not None:
            rng = f"an integer in [{lo}, {hi}]"
        elif lo is not None:
            rng = f"an integer >= {lo}"
        else:
            rng = "an integer"
        if multiple != 1:
            rng += f", a multiple of {multiple}"
        return rng + (f" ({what})" if what else "")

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
        if hasattr(value, "tolist") and getattr(value, "ndim", None) == 1:  # a 1-D numpy array, as a list
            value = value.tolist()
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

        if isinstance(value, torch.device):
            value = str(value)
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
    ``fields``: a configuration dataclass whose fields are keys too, each checked by the kind its
    :func:`setting` declares; ``ignored``: fields of that dataclass that are not keys here."""

    def __init__(self, keys: dict, required: tuple = (), fields=None, ignored: tuple = ()):
        self.keys, self.required, self.fields, self.ignored = dict(keys), tuple(required), fields, tuple(ignored)

    def known(self) -> dict:
        out = dict(self.keys)
        if self.fields is not None:
            for name, kind in kinds_of(self.fields, skip=self.ignored).items():
                out.setdefault(name, kind)
        return out

    def declared(self) -> dict:
        """The keys of :meth:`known` whose kind is declared (a nested node, or a :func:`setting`)."""
        fields = {f.name: f for f in dataclasses.fields(self.fields)} if self.fields is not None else {}
        return {k: kind for k, kind in self.known().items()
                if k in self.keys or KIND in fields[k].metadata or _nested(fields[k]) is not None}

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


# ---------------------------------------------------------------------------------------- settings
KIND = "kind"  # the metadata key of a setting's kind
IN_CONF = "in_conf"  # the metadata key of a setting that the composed configuration leaves out (False)


def setting(default, kind: Check, in_conf: bool = True):
    """A dataclass field: its ``default`` and the ``kind`` that checks its value. ``in_conf=False``:
    a field of the class that the composed configuration does not hold (a secret given otherwise)."""
    return dataclasses.field(default=default, metadata={KIND: kind, IN_CONF: in_conf})


def members_setting():
    """The ``members`` field (E independent members trained side by side), declared once for the
    agents' configuration and the run's top level, which sets the agent's (``members=``)."""
    return setting(1, Integer(1, what="independent members of an ensemble"))


def device_setting():
    """The ``device`` field (a torch device), declared once for the agents' configuration and the
    run's top level, which sets the agent's (``device=``)."""
    return setting("cpu", Device())


def _nested(f: dataclasses.Field):
    """The configuration dataclass of a field that holds one (a node of its own), else None."""
    factory = f.default_factory
    return factory if factory is not dataclasses.MISSING and dataclasses.is_dataclass(factory) else None


def kind_of(f: dataclasses.Field) -> Check:
    """The kind of a dataclass field: the one its :func:`setting` declares; a :class:`Node` of every
    key for a field that holds a configuration dataclass; else that of its default's type."""
    nested = _nested(f)
    if nested is not None:
        return Node({}, required=tuple(defaults_of(nested)), fields=nested)
    return f.metadata.get(KIND) or _kind_of_default(f.default)


def kinds_of(cls, skip: tuple = ()) -> dict:
    """{field: kind} of a configuration dataclass (or an instance) in the order of its fields, but
    those declared ``in_conf=False`` (not keys of a configuration)."""
    return {f.name: kind_of(f) for f in dataclasses.fields(cls) if f.name not in skip and f.metadata.get(IN_CONF, True)}


def defaults_of(cls, skip: tuple = ()) -> dict:
    """{field: default} of a configuration dataclass, as the plain values a configuration holds
    (tuples as lists, a nested dataclass as its mapping), in the order of its fields; fields
    declared ``in_conf=False`` left out."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.name in skip or not f.metadata.get(IN_CONF, True):
            continue
        nested = _nested(f)
        out[f.name] = (defaults_of(nested) if nested is not None else
                       list(f.default) if isinstance(f.default, tuple) else f.default)
    return out


def check_fields(obj, prefix: str) -> None:
    """Check every field of the dataclass instance ``obj`` against its kind (ConfigError naming
    ``prefix + field``); an integer field given as an integral float is stored as the int. A field
    holding a configuration dataclass is left to that class's own check."""
    for f in dataclasses.fields(obj):
        if _nested(f) is not None:
            continue
        value = getattr(obj, f.name)
        checked = kind_of(f)(value, prefix + f.name)
        if isinstance(checked, int) and not isinstance(checked, bool) and type(value) is not int:
            setattr(obj, f.name, checked)

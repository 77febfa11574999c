"""One source for every configuration key (issue 40, step 1): its default and its range are declared
once, on a configuration dataclass (aerorl.kinds.setting); conf/ selects among the defaults and sets
only what differs; the dataclass and the command line refuse a bad value with the same message."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from aerorl.agents import AGENTS
from aerorl.agents.base import AgentConfig
from aerorl.buffers.replay import BufferConfig
from aerorl.cfd.client import CfdConnection
from aerorl.cfd.grids import GRID_KEYS
from aerorl.cfd.solver import CfdParams
from aerorl.config_schema import unlisted, validate
from aerorl.envs.env_config import EnvConfig
from aerorl.envs.task import TaskConfig
from aerorl.errors import ConfigError
from aerorl.kinds import KIND, defaults_of
from aerorl.quasi_steady import PlateParams
from aerorl.training.settings import TrainConfig

CONF = Path(__file__).resolve().parent.parent / "conf"
NODES = {"": TrainConfig, "buffer": BufferConfig, "agent": AgentConfig, "env": EnvConfig, "env.task": TaskConfig,
         "env.physics": PlateParams, "env.cfd": CfdConnection, "env.cfd.solver": CfdParams}
CLASSES = [TrainConfig, BufferConfig, EnvConfig, TaskConfig, PlateParams, CfdConnection, CfdParams,
           *(a.config_class for a in AGENTS.values())]


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_every_field_declares_its_kind(cls):
    plain = [f.name for f in dataclasses.fields(cls) if KIND not in f.metadata and not dataclasses.is_dataclass(f.default_factory)]
    assert plain == []


def _leaves(node, prefix=""):
    for k, v in node.items():
        path = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict):
            yield from _leaves(v, path)
        else:
            yield path, v


def _default(path: str):
    node, _, key = path.rpartition(".")
    if node == "agent":
        classes = [a.config_class for a in AGENTS.values() if key in a.config_class.__dataclass_fields__]
        return [c.__dataclass_fields__[key].default for c in classes]
    if node == "env.cfd.solver" and key in GRID_KEYS:
        return []  # a named grid's (cfd_grid), not a default
    cls = NODES[node]
    d = cls.__dataclass_fields__[key].default
    return [list(d) if isinstance(d, tuple) else d]


@pytest.mark.parametrize("f", sorted(p.relative_to(CONF).as_posix() for p in CONF.rglob("*.yaml") if "hydra" not in p.parts))
def test_no_file_of_conf_restates_a_default(f):
    text = (CONF / f).read_text()
    node = OmegaConf.to_container(OmegaConf.create(text))
    node.pop("defaults", None)
    node.pop("hydra", None)
    prefix = "" if f == "config.yaml" or "@package _global_" in text else "env" if f.startswith("env/") else None
    assert prefix is not None, f
    restated = [(p, v) for p, v in _leaves(node, prefix) if v in _default(p)]
    assert restated == []


@pytest.mark.parametrize("env", ["low_order", "cfd"])
@pytest.mark.parametrize("agent", sorted(AGENTS))
def test_the_composed_defaults_are_the_dataclasses(compose_cfg, agent, env):
    cfg = OmegaConf.to_container(compose_cfg(f"agent={agent}", f"env={env}"), resolve=True)
    top = {k: v for k, v in cfg.items() if k not in ("agent", "env")}
    assert top == defaults_of(TrainConfig)
    cls = AGENTS[agent].config_class
    assert cfg["agent"] == {"name": agent, **defaults_of(cls, skip=cls.run_level)}
    e = cfg["env"]
    assert e["task"] == defaults_of(TaskConfig)
    assert {k: e[k] for k in defaults_of(EnvConfig)} == {**defaults_of(EnvConfig), "name": env, "physics_model": env}
    if env == "low_order":
        assert e["physics"] == defaults_of(PlateParams)
    else:
        solver = e["cfd"].pop("solver")
        assert e["cfd"] == defaults_of(CfdConnection)  # the token is never a key of the configuration
        assert {k: v for k, v in solver.items() if k not in GRID_KEYS} == defaults_of(CfdParams, skip=("chord", "speed0", *GRID_KEYS))
    assert unlisted(cfg) == []


# (the dataclass, its field, a bad value, the key on the command line, the overrides that select the node)
CASES = [
    (TrainConfig, "seed", -1, "seed", ()), (TrainConfig, "threads", 10 ** 6, "threads", ()),
    (BufferConfig, "capacity", 0, "buffer.capacity", ()),
    (TaskConfig, "max_steps", 0, "env.task.max_steps", ()), (TaskConfig, "won_tolerance", 1.0, "env.task.won_tolerance", ()),
    (PlateParams, "substeps", 1001, "env.physics.substeps", ()),
    (EnvConfig, "eval_set", "eval5", "env.eval_set", ()), (EnvConfig, "action_noise", -0.1, "env.action_noise", ()),
    (AGENTS["td3"].config_class, "policy_delay", 0, "agent.policy_delay", ("agent=td3",)),
    (AGENTS["sac"].config_class, "gamma", 1.0, "agent.gamma", ()),
    (CfdConnection, "port", 70000, "env.cfd.port", ("env=cfd",)),
    (CfdParams, "nx", 7, "env.cfd.solver.nx", ("env=cfd",)), (CfdParams, "max_cfl", 2.0, "env.cfd.solver.max_cfl", ("env=cfd",)),
]


@pytest.mark.parametrize("cls, field, bad, key, select", CASES, ids=[c[3] for c in CASES])
def test_the_dataclass_and_the_command_line_refuse_alike(compose_cfg, cls, field, bad, key, select):
    with pytest.raises(ConfigError) as in_python:
        obj = cls(**{field: bad})
        if isinstance(obj, AgentConfig):
            obj.validate()
    with pytest.raises(ConfigError) as typed:
        validate(compose_cfg(*select, f"{key}={bad}"))
    assert str(typed.value).startswith(f"{key}={bad!r} is not allowed: ")
    # the same rule, one message: the class names the field under its own prefix (CfdParams: cfd.)
    assert str(in_python.value).split(" is not allowed: ")[1] == str(typed.value).split(" is not allowed: ")[1]


def test_the_reference_in_the_docs_is_generated_from_the_dataclasses():
    from aerorl.config_schema import reference

    text = (CONF.parent / "docs" / "configuration.md").read_text()
    begin, end = "<!-- generated: python -m aerorl.config_schema -->\n", "<!-- end of the generated section -->"
    assert text[text.index(begin) + len(begin):text.index(end)] == reference()


@pytest.mark.parametrize("env", ["low_order", "cfd"])
def test_a_run_saved_without_the_keys_conf_did_not_name_still_resumes(compose_cfg, env):
    """A checkpoint written before conf/ named every key (env.task.ring_*, env.physics.cl_amp, ...,
    env.cfd.solver.plate_angle_deg were the dataclasses' alone) matches the run composed today: a
    key absent is a key at its default. A key at another value still does not match."""
    from aerorl.training.loop import resume_config as run_config

    cfg = compose_cfg(f"env={env}", "checkpoint_every=10")
    old = OmegaConf.to_container(cfg, resolve=True)
    for k in ("ring_r_min", "ring_r_max", "ring_half_angle_deg"):
        del old["env"]["task"][k]
    if env == "low_order":
        for k in ("cl_amp", "cd_mean", "cd_amp"):
            del old["env"]["physics"][k]
    else:
        del old["env"]["cfd"]["solver"]["plate_angle_deg"]
    assert run_config(old) == run_config(cfg)
    old["env"]["task"]["ring_r_min"] = 1.6
    assert run_config(old) != run_config(cfg)
    odd = run_config({"env": "not a mapping", "agent": []})  # a received file: no crash, and no match
    assert odd["env"] == "not a mapping" and odd["agent"] == [] and odd != run_config(cfg)

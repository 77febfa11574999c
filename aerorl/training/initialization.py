"""``init_from=<run dir>``: start every member from the final networks of a finished run (transfer).

The source is a finished run's directory (a single run, or an ensemble's top directory): its
``config.yaml`` and, per member, ``networks.pt`` (the member's final actor, critics and targets,
written when the run finished; see :mod:`aerorl.run_format`). Member e of this run (member seed
``seed + e``) starts from the source member of the same member seed, so that ``seed=0 members=20
init_from=<a 20-member run of seed 0>`` continues each seed's own networks. The agent and its network
sizes must be the source's; the task may differ (a low-order run continued on the CFD). Optimiser
states, replay buffer and random streams start fresh, from this run's seed.

Every refusal names the key or the file: a source that is no finished run, another agent, a
member seed the source does not hold (ConfigError); a ``networks.pt`` that is not one, or whose
networks do not fit this agent (FileFormatError).
"""

from __future__ import annotations

from pathlib import Path

from aerorl import run_format as rf
from aerorl.errors import ConfigError, FileFormatError

KEY = "init_from"


def source_config(run_dir: Path):
    """The saved configuration of the finished run ``run_dir`` (ConfigError if it is none)."""
    from omegaconf import OmegaConf

    cfg_file = run_dir / rf.CONFIG
    if not cfg_file.is_file():
        raise ConfigError(f"{KEY}={str(run_dir)!r} is not allowed: a finished run's directory holding {rf.CONFIG}; "
                          f"{cfg_file} does not exist")
    cfg = rf.read_config(cfg_file)
    try:
        plain = OmegaConf.to_container(cfg, resolve=True)
        agent, seed, members = plain.get("agent"), plain.get("seed"), plain.get("members")
        ok = (isinstance(agent, dict) and isinstance(agent.get("name"), str) and isinstance(agent.get("hidden_sizes"), list)
              and all(isinstance(v, int) and not isinstance(v, bool) for v in (seed, members)) and members >= 1)
    except Exception as err:  # noqa: BLE001 - a YAML file received from someone else (an interpolation that fails, ...)
        raise FileFormatError(cfg_file, f"not a run configuration ({type(err).__name__}: {str(err)[:300]})") from None
    if not ok:
        raise FileFormatError(cfg_file, "not a finished run's configuration: it needs agent.name, agent.hidden_sizes "
                                        "(a list), seed and members (integers, members >= 1)")
    return OmegaConf.create(plain)


def initialize(agent, cfg) -> list[Path]:
    """Load every member of ``agent`` from ``cfg.init_from`` (see the module's doc); the files read."""
    src = Path(str(cfg[KEY]))
    scfg = source_config(src)
    algo, salgo = str(cfg.agent.name), str(scfg.agent.name)
    if salgo != algo:
        raise ConfigError(f"{KEY}={str(src)!r} is not allowed with agent={algo}: that run trained {salgo}")
    if list(scfg.agent.hidden_sizes) != list(cfg.agent.hidden_sizes):
        raise ConfigError(f"{KEY}={str(src)!r} is not allowed with agent.hidden_sizes={list(cfg.agent.hidden_sizes)}: "
                          f"that run's networks are {list(scfg.agent.hidden_sizes)}")
    s_seed, s_members = int(scfg.seed), int(scfg.members)
    seed = int(cfg.seed)
    files = []
    for e in range(agent.members):
        j = agent.member_seed(seed, e) - s_seed
        if not 0 <= j < s_members:
            raise ConfigError(f"{KEY}={str(src)!r} is not allowed with seed={seed} members={agent.members}: that run "
                              f"holds member seeds {s_seed}..{s_seed + s_members - 1}, member {e} needs "
                              f"{agent.member_seed(seed, e)}")
        path = rf.member_dir(src, j, s_members) / rf.NETWORKS
        if not path.is_file():
            raise ConfigError(f"{KEY}={str(src)!r} is not allowed: {path} does not exist (a finished run writes it; "
                              f"runs of aerorl before it did not)")
        networks = rf.read_networks(path, algo)  # a refused file: its own FileFormatError, said once
        try:
            agent.load_member_networks(e, networks)
        except (ValueError, KeyError, TypeError, RuntimeError, AttributeError, IndexError) as err:
            raise FileFormatError(path, f"its networks do not fit this run's agent: {err}") from None
        files.append(path)
    return files

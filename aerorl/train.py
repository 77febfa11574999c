"""Train an agent: ``aerorl-train`` or ``python -m aerorl.train [agent=sac|td3|ddpg] [env=...] [+experiment=...] [key=value ...]``.

Hydra composes the configuration from ``conf/`` (see docs/configuration.md): the package's
``aerorl/conf`` in an installed wheel (the build maps the repository's ``conf/`` there), else the
repository's ``conf/`` beside the package (a clone, or an editable install). Each run writes its
outputs into Hydra's run directory.

``resume=<run dir>`` continues a killed run from its last checkpoint, with the configuration saved
in that directory (``config.yaml``; overrides beside it may only repeat it, or set ``progress``,
``threads``, ``checkpoint_every``, ``tb_loss_every``), and skips a finished one. Where its CFD solver
runs is this command's choice, never the directory's: ``env.cfd.host``, ``port``, ``token`` and
``cache_dir`` are taken from the command line (``+env.cfd.host=H +env.cfd.port=P``; default: a
local server), so a run folder received from someone else cannot send ``$AERORL_CFD_TOKEN`` elsewhere. The directory is taken literally:
a sweep's job directory (``multirun/<date>/<time>/agent=sac,seed=0``) needs no quoting. A sweep
resumes as a whole when the same multirun is rerun with its ``hydra.sweep.dir``.

A short run is one override: when ``episodes`` leaves no episode past ``warmup_episodes`` (not set
explicitly), ``warmup_episodes`` is lowered to ``episodes - 1`` with a printed note.

An override of a setting that left the solver (``env.cfd.solver.kernel``, ``jump_correction``:
:data:`aerorl.cfd.solver.RETIRED`) is ignored with a note at the value whose behaviour remains
(``roma3``, ``none``: a job script or a resume command written before), and refused at any other,
naming the last commit that runs it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from aerorl.config_schema import register_configs, retired_overrides
from aerorl.errors import ConfigError, FileFormatError
from aerorl.training.report import summary  # noqa: F401  (printed at the end of a run; imported from here before)
from aerorl.training.settings import USER_KEYS, free_on_resume, take_user_keys

RESUME = "resume"


def config_dir() -> str:
    """The folder of the Hydra configuration: ``aerorl/conf`` (installed wheel), else the clone's ``conf/``."""
    here = Path(__file__).resolve().parent
    for d in (here / "conf", here.parent / "conf"):
        if (d / "config.yaml").is_file():
            return str(d)
    return str(here / "conf")  # Hydra then names the folder it could not find


CONF_DIR = config_dir()
register_configs()  # the dataclasses' defaults and the named CFD grids, which conf/ selects


def compose_config(overrides=()) -> DictConfig:
    """The training configuration that ``python -m aerorl.train OVERRIDES`` composes (no run directory,
    nothing checked): e.g. ``compose_config(["env=cfd"]).env``, the CFD environment's node."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    overrides, notes = retired_overrides(overrides)
    for note in notes:
        print(note, file=sys.stderr)
    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def _override_keys(overrides) -> list[tuple[str, str]]:
    """(key, override) of Hydra's task overrides, without their +/++/~ prefix."""
    return [(o.split("=", 1)[0].lstrip("+~"), o) for o in overrides]


def resumed_config(cfg, run_dir: str, overrides):
    """The configuration saved in ``run_dir`` (what its checkpoint was written with); ``cfg`` (this
    command's) may differ from it only in the keys of free_on_resume(saved)."""
    from omegaconf import OmegaConf

    from aerorl import run_format as rf

    saved_file = Path(run_dir) / "config.yaml"
    if not saved_file.is_file():
        raise ConfigError(f"{RESUME}={run_dir!r} is not allowed: a run directory holding config.yaml "
                          f"(written when a run starts); {saved_file} does not exist")
    saved = rf.read_config(saved_file)
    for key, text in _override_keys(overrides):
        if key == RESUME or key.startswith("hydra.") or key == "hydra" or key in USER_KEYS:
            continue
        mine = OmegaConf.select(cfg, key, default=None)
        if key in free_on_resume(saved):
            OmegaConf.update(saved, key, mine, merge=False)
            continue
        theirs = OmegaConf.select(saved, key, default=None)
        plain = [OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v for v in (mine, theirs)]
        if plain[0] != plain[1]:
            given, kept = (text, "") if isinstance(plain[0], dict) or isinstance(plain[1], dict) else (
                f"{key}={plain[0]!r}", f"{key}={plain[1]!r}, ")
            raise ConfigError(f"{given} is not allowed with {RESUME}={run_dir}: the run continues with its own "
                              f"configuration ({kept}{saved_file}); leave {text!r} out, or start a new run")
    note = take_user_keys(saved, cfg)
    if note:
        print(note + " (+env.cfd.host=H +env.cfd.port=P connects to a running server)", file=sys.stderr)
    return saved


def _cfd_error(err: BaseException) -> bool:
    """Whether ``err`` is a CfdServerError (its module, which imports the solver, is loaded only by CFD runs)."""
    client = sys.modules.get("aerorl.cfd.client")
    return client is not None and isinstance(err, client.CfdServerError)


@hydra.main(config_path=CONF_DIR, config_name="config", version_base="1.3")
def train(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode
    from omegaconf import open_dict

    from aerorl.config_schema import clamp_warmup
    from aerorl.trainer import Trainer

    hc = HydraConfig.get()
    run_dir = hc.runtime.output_dir
    overrides = list(hc.overrides.task)
    try:
        resume = cfg.get(RESUME)
        if resume is not None:
            if hc.mode == RunMode.MULTIRUN:
                raise ConfigError(f"{RESUME}={resume!r} is not allowed in a multirun: it names one run directory "
                                  "(rerun the sweep with its hydra.sweep.dir to resume every job)")
            if not isinstance(resume, str) or not resume:
                raise ConfigError(f"{RESUME}={resume!r} is not allowed: null or a run directory")
            cfg, run_dir = resumed_config(cfg, resume, overrides), resume
        else:
            explicit = any(key == "warmup_episodes" for key, _ in _override_keys(overrides))
            note = clamp_warmup(cfg, explicit=explicit)
            if note:
                print(note, file=sys.stderr)
        if cfg.get(RESUME) is not None:  # a key of the command line: the run's config.yaml and checkpoints hold null
            with open_dict(cfg):
                cfg[RESUME] = None
        results = Trainer(cfg, run_dir).run()
    except ConfigError as err:
        print(f"configuration error: {err}", file=sys.stderr)
        sys.exit(2)
    except FileFormatError as err:
        print(f"refused file: {err}", file=sys.stderr)
        sys.exit(2)
    except Exception as err:  # a CFD server unreachable, dead, late or refusing: said, not a traceback
        if not _cfd_error(err):
            raise
        print(f"CFD server error: {err}", file=sys.stderr)
        sys.exit(3)
    print(summary(results))
    print(f"outputs in {run_dir}")
    return float(sum(r["won"] for r in results))


def _quote(value: str) -> str:
    return "'" + value.replace("'", "\\'") + "'"


def literal_resume(argv: list[str]) -> list[str]:
    """``resume=DIR`` as typed, for Hydra's parser: DIR quoted (a sweep's job directory holds ``=`` and
    ``,``), and Hydra's own files of this invocation kept out of it (it runs there: ``hydra.run.dir``)."""
    if "-m" in argv or "--multirun" in argv:
        return argv  # refused with a message by train()
    out = []
    for a in argv:
        if a.startswith(RESUME + "=") and len(a) > len(RESUME) + 1 and a[len(RESUME) + 1] not in "'\"":
            run_dir = a[len(RESUME) + 1:]
            if not (Path(run_dir) / "config.yaml").is_file():  # before Hydra makes the directory to run in
                print(f"configuration error: {RESUME}={run_dir!r} is not allowed: a run directory holding config.yaml "
                      f"(written when a run starts); {Path(run_dir) / 'config.yaml'} does not exist", file=sys.stderr)
                sys.exit(2)
            d = _quote(run_dir)
            out += [f"{RESUME}={d}", f"hydra.run.dir={d}", "hydra.output_subdir=null"]
        else:
            out.append(a)
    return out


def without_retired_arguments(argv: list[str]) -> list[str]:
    """The arguments without the overrides of a retired solver setting at the value that remains
    (each said in a note on stderr; :func:`aerorl.config_schema.retired_overrides`); one at another
    value ends the command with the configuration error that names the last commit that runs it."""
    try:
        kept, notes = retired_overrides(argv)
    except ConfigError as err:
        print(f"configuration error: {err}", file=sys.stderr)
        sys.exit(2)
    for note in notes:
        print(note, file=sys.stderr)
    return kept


def main() -> float:
    """The command line (``aerorl-train``, ``python -m aerorl.train``): Hydra's, arguments in ``sys.argv``."""
    sys.argv = [sys.argv[0], *literal_resume(without_retired_arguments(sys.argv[1:]))]
    return train()


if __name__ == "__main__":
    main()

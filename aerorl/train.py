"""Train an agent: ``aerorl-train`` or ``python -m aerorl.train [agent=sac|td3|ddpg] [env=...] [+experiment=...] [key=value ...]``.

Hydra composes the configuration from ``conf/`` (see docs/configuration.md): the package's
``aerorl/conf`` in an installed wheel (the build maps the repository's ``conf/`` there), else the
repository's ``conf/`` beside the package (a clone, or an editable install). Each run writes its
outputs into Hydra's run directory; rerunning the same command with ``hydra.run.dir=<that dir>``
(or a multirun with the same ``hydra.sweep.dir``) resumes killed runs from their last checkpoint
and skips finished ones.
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from aerorl.errors import ConfigError, FileFormatError



def config_dir() -> str:
    """The folder of the Hydra configuration: ``aerorl/conf`` (installed wheel), else the clone's ``conf/``."""
    here = Path(__file__).resolve().parent
    for d in (here / "conf", here.parent / "conf"):
        if (d / "config.yaml").is_file():
            return str(d)
    return str(here / "conf")  # Hydra then names the folder it could not find


CONF_DIR = config_dir()


def summary(results: list[dict]) -> str:
    lines = []
    for r in results:
        verdict = "WON" if r["won"] else "LOST"
        tests = ", ".join(f"{k}: {v['won']}/{v['total']}" for k, v in r["tests"].items())
        lines.append(f"{verdict}  {r['agent']} seed {r['member_seed']}: test return {r['test_return']:.2f} "
                     f"({tests}); {r['steps']} steps, {r['episodes']} episodes, {r['wall_time']:.0f} s")
    return "\n".join(lines)


@hydra.main(config_path=CONF_DIR, config_name="config", version_base="1.3")
def train(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig

    from aerorl.trainer import Trainer

    run_dir = HydraConfig.get().runtime.output_dir
    try:
        results = Trainer(cfg, run_dir).run()
    except ConfigError as err:
        print(f"configuration error: {err}", file=sys.stderr)
        sys.exit(2)
    except FileFormatError as err:
        print(f"refused file: {err}", file=sys.stderr)
        sys.exit(2)
    print(summary(results))
    print(f"outputs in {run_dir}")
    return float(sum(r["won"] for r in results))


def main() -> float:
    """The command line (``aerorl-train``, ``python -m aerorl.train``): Hydra's, arguments in ``sys.argv``."""
    return train()


if __name__ == "__main__":
    main()

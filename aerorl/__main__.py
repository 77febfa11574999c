"""``python -m aerorl``: what the installed package offers (commands, environments, configuration)."""

from __future__ import annotations

import sys


def describe() -> str:
    import gymnasium as gym

    import aerorl
    from aerorl.train import CONF_DIR

    ids = sorted(k for k in gym.registry if k.startswith("aerorl/"))
    lines = [
        f"aerorl {aerorl.__version__}: off-policy deep RL for the gliding-plate benchmark (Berger et al. 2024)",
        "",
        "commands (each also as python -m <module>; --help for its options):",
        "  aerorl-train       (aerorl.train)       train DDPG/TD3/SAC; Hydra overrides, e.g. aerorl-train agent=td3 seed=3",
        "  aerorl-evaluate    (aerorl.evaluate)    reload a run's policy, test it and plot it: aerorl-evaluate RUN_DIR",
        "  aerorl-cfd-server  (aerorl.cfd.server)  the Navier-Stokes solver's socket server (docs/cfd_protocol.md)",
        "",
        "Gymnasium environments (after import aerorl):",
        *(f"  {i}" for i in ids),
        "",
        "agents: from aerorl.agents import DDPG, TD3, SAC",
        f"configuration (Hydra): {CONF_DIR}",
        "  groups: agent=sac|td3|ddpg, env=low_order|low_order_variable|cfd|cfd_variable, +experiment=<preset>",
        "  print it: aerorl-train --cfg job; tab completion: eval \"$(aerorl-train -sc install=bash)\"",
    ]
    return "\n".join(lines)


def main() -> int:
    print(describe())
    return 0


if __name__ == "__main__":
    sys.exit(main())

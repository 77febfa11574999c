# aerorl training configuration (python -m aerorl.train). Every key, its default and what it allows
# is declared once, in a configuration dataclass (aerorl/config_schema.py says which), and documented
# in docs/configuration.md; the defaults are the paper's baseline (Berger et al. 2024, Tables 2-4).
# This file and conf/env/ select among them; conf/experiment/ holds the presets of the paper's tables.
defaults:
  - base/run           # the top-level keys: aerorl.training.settings.TrainConfig
  - agent: sac         # ddpg | td3 | sac: the agent's config class (aerorl/agents/)
  - cfd_grid: null     # a named CFD grid over env.cfd.solver (aerorl/cfd/grids.py): env=cfd selects c50; cfd_grid=c50_in200
  - env: low_order
  - _self_

hydra:
  help:
    app_name: aerorl-train
    template: |-
      aerorl-train (= python -m aerorl.train): train DDPG, TD3 or SAC on the glider task of Berger et al. (2024),
      on the low-order model or on our Navier-Stokes solver; results, policies and TensorBoard events in the run
      directory (docs/outputs.md). Every key: docs/configuration.md.

      Usage: aerorl-train [-m] [group=option ...] [key=value ...]

      == Main options ==
        agent=sac|td3|ddpg          the algorithm (aerorl/agents/)
        env=low_order|low_order_variable|cfd|cfd_variable   Task 1 or 2, low-order or CFD
        +experiment=NAME            a row of the paper's tables (conf/experiment/), e.g. rb_500, cfd
        cfd_grid=c50|c50_in200      a CFD run's grid: training (default) or reference
        seed=S members=E            seeds S..S+E-1 in one process (an ensemble)
        episodes=N device=cpu|cuda threads=1 progress=true|false
        resume=RUN_DIR              continue a stopped run from its last checkpoint
        init_from=RUN_DIR           start from a finished run's networks (transfer)
        -m key=a,b,c                a sweep (Hydra multirun), e.g. -m agent=sac,td3,ddpg 'seed=range(20)'

      == Configuration groups ==
      $APP_CONFIG_GROUPS
      == The configuration (override any key: foo.bar=value) ==
      $CONFIG
      Hydra's own options: --hydra-help
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${agent.name}_seed${seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.override_dirname}
  job:
    chdir: false
    config:
      override_dirname:
        kv_sep: "="
        item_sep: ","
        exclude_keys: [progress, threads, device]

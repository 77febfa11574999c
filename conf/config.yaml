# aerorl training configuration (python -m aerorl.train). Every key is documented in
# docs/configuration.md; values are the paper's baseline (Berger et al. 2024, Tables 2-4).
defaults:
  - agent: sac
  - cfd_grid: null     # a named CFD grid over env.cfd.solver (aerorl/cfd/grids.py): env=cfd selects c50; cfd_grid=c50_in200
  - env: low_order
  - _self_

seed: 0              # drives torch, numpy and the environment
members: 1           # E independent members trained together in one process (ensemble)
device: cpu          # torch device: cpu, cuda, cuda:1, ...
threads: 1           # torch.set_num_threads (0: torch's default); 1 is fastest for these small nets
episodes: 1000       # training episodes per member
warmup_episodes: 8   # first episodes with uniform random actions and no gradient step
buffer:
  capacity: 500000   # FIFO replay buffer capacity per member (paper: 500000, 5000, 500)
checkpoint_every: 50 # episodes between checkpoints (0: none; else also on SIGTERM/Ctrl-C); a killed run resumes from the last
progress: true       # progress bar (turn off in batch jobs: progress=false)
tb_loss_every: 100   # gradient steps per TensorBoard point of the losses (updates/*); 0: per-episode means only
record_training: false # true: member 0's every training step to training_paths.npz, drawn in training.png (Figs. 8-9)
resume: null         # a run directory: continue that killed run from its last checkpoint, with its own config.yaml
init_from: null      # a finished run's directory: each member starts from that run's final networks of its member seed (transfer)

hydra:
  help:
    app_name: aerorl-train
    template: |-
      aerorl-train (= python -m aerorl.train): train DDPG, TD3 or SAC on the glider task of Berger et al. (2024),
      on the low-order model or on our Navier-Stokes solver; results, policies and TensorBoard events in the run
      directory (docs/outputs.md). Every key: docs/configuration.md.

      Usage: aerorl-train [-m] [group=option ...] [key=value ...]

      == Main options ==
        agent=sac|td3|ddpg          the algorithm (conf/agent/)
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

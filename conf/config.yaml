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

# Task 1 (fixed target B = (-2c, 0.2c)) on our Navier-Stokes solver (docs/cfd.md), coupled through a
# socket (docs/cfd_protocol.md). The paper trains the CFD cases for 500 episodes: run
#   python -m aerorl.train env=cfd agent=sac episodes=500
# The keys and their defaults: aerorl.envs.env_config.EnvConfig, env.task aerorl.envs.task.TaskConfig,
# env.cfd aerorl.cfd.client.CfdConnection, env.cfd.solver aerorl.cfd.solver.CfdParams
# (docs/configuration.md). The solver's grid is a named one of aerorl/cfd/grids.py: the training
# grid c50 (uniform c/50, 6 levels); cfd_grid=c50_in200 trains on the reference grid (c/200 over
# the plate: 8x dearer, forces within 1.9%).
defaults:
  - /base/env@_here_
  - /base/task@task
  - /base/cfd@cfd
  - /base/solver@cfd.solver
  - override /cfd_grid@_global_.cfd_grid: c50
  - _self_
name: cfd
physics_model: cfd

# Task 1 (fixed target B = (-2c, 0.2c)) on the quasi-steady low-order model: the defaults of
# aerorl.envs.env_config.EnvConfig (name, physics_model, ...), of env.task aerorl.envs.task.TaskConfig
# and of env.physics aerorl.quasi_steady.PlateParams (docs/configuration.md).
defaults:
  - /base/env@_here_
  - /base/task@task
  - /base/physics@physics
  - _self_

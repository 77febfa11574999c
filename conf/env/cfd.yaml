# Task 1 (fixed target B = (-2c, 0.2c)) on our Navier-Stokes solver (docs/cfd.md), coupled through a
# socket (docs/cfd_protocol.md). The paper trains the CFD cases for 500 episodes: run
#   python -m aerorl.train env=cfd agent=sac episodes=500
# The grid is a named one of aerorl/cfd/grids.py: the training grid c50 (uniform c/50, 6 levels);
# cfd_grid=c50_in200 trains on the reference grid (c/200 over the plate: 8x dearer, forces within 1.9%).
defaults:
  - override /cfd_grid@_global_.cfd_grid: c50
  - _self_
name: cfd
physics_model: cfd
task:
  chord: 0.01
  speed0: 10.0           # |U0| [m/s]; also k2
  target: fixed
  target_xy: [-0.02, 0.002]
  pitch_rate_max: 500.0  # beta_dot_0 [rad/s]
  k3: 5.0
  obs_beta: beta         # beta (as in the paper's code) or sin (Eq. 5 as printed)
  c1: 100.0
  c2: 10.0
  dense_reward: progress # progress (Eq. 9) or constant (-1 per step, case R^-1)
  won_tolerance: 0.01    # won when rho/rho0 <= this
  max_steps: 150
  lose_if_backwards: true
cfd:
  solver:                # aerorl.cfd.solver.CfdParams; chord and speed0 follow env.task
    reynolds: 300.0      # U0 c / nu
    fluid_density: 1.0
    span: 0.01           # forces in info are for this span [m]
    thickness_ratio: 0.02
    density_ratio: 30.0  # plate mass m = density_ratio * fluid_density * c * span * thickness
    gravity: 9.806
    control_dt: 2.0e-5   # one control step [s]
    substeps: 3          # the fewest solver time steps per control step
    # the grid (cells_per_chord, nx, ny, levels, center_x, center_y, diffusion, max_substeps): cfd_grid
    markers: midpoint    # one immersed-boundary marker at the centre of each of c/h segments (or: ends)
    ib_retraction: 0.0   # marker span ends this many cells inside each edge (2.0 with ends: the first-generation solver)
    kernel: roma3        # regularised delta of the boundary: roma3 (3-point) or hat (2-point)
    jump_correction: none  # or shear: no-slip at the plate itself through the shear's jump (docs/cfd.md)
    precision: float32   # vorticity and streamfunction fields (force solve and plate state: float64)
    max_cfl: 0.75        # more substeps when the flow's Courant number would exceed this
    warmup_convective: 20.0  # initial flow (alpha = 0 at U0): computed once, cached
  host: null             # null: start a local server (subprocess, free loopback port); else connect here
  port: null
  cache_dir: null        # initial-flow cache; null: $AERORL_CFD_CACHE or ~/.cache/aerorl/cfd
  threads: 1             # numpy threads of a started server
  start_timeout: 60.0    # [s] for a started server to listen
  connect_timeout: 120.0 # [s] connection and handshake
  step_timeout: 300.0    # [s] one control step of all plates (reference grid: ~0.17 s per plate, ~7 s per new substep count)
  reset_timeout: 1800.0  # [s] a reset (the first on a new grid computes the initial flow)
action_noise: 0.0        # std of the pitch-rate noise, fraction of pitch_rate_max
eval_set: fixed          # evaluation after each episode (each evaluation is a CFD episode)
test_sets: [fixed]       # final tests; the first decides won/lost
test_best_policy: false

# @package _global_
# Low-order to CFD transfer (docs/results.md): Task 1 on our Navier-Stokes solver, every member
# starting from a finished low-order run's final networks of its member seed. init_from is required:
#   python -m aerorl.train +experiment=transfer agent=sac members=20 seed=0 init_from=<low-order run dir>
# The recipe below is the starting point, not yet fixed on the tuning seeds 100-104
# (python -m experiments.reproduce transfer: docs/results.md, transfer). One run of `episodes`
# training episodes gives every smaller budget too: Task 1 evaluates the deterministic policy on B
# after each episode, the same episode as the final test after exactly that many.
defaults:
  - override /env: cfd
episodes: 50             # the largest budget of CFD training episodes (budgets 10, 25, 50)
warmup_episodes: 0       # the policy acts from the first CFD episode (no random warm-up)
checkpoint_every: 10
init_from: required      # mandatory: a finished low-order run's directory (init_from=<run dir>)

# Task 2 (target anywhere in the ring 1.5c..2.1c, +-8 deg) on our Navier-Stokes solver.
#   python -m aerorl.train env=cfd_variable agent=sac episodes=500
# Each evaluation target costs one CFD episode after every training episode: eval4 makes a
# training episode five times as expensive as on its own.
defaults:
  - cfd
  - _self_
name: cfd_variable
task:
  target: variable
eval_set: eval4
test_sets: [eval4, random100, eval11, ood, fixed]  # as the low-order Task 2 (fixed: Task 1's B, Figure 19); flown in chunks of targets
test_best_policy: true

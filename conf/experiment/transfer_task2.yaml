# @package _global_
# Low-order to CFD transfer on Task 2 (targets in the ring; issue 39 item 4): the Task 1 recipe of
# transfer.yaml as it is, from a finished Bvar^LO run's final networks, on CFD Task 2 with the
# paper's 4-point evaluation after each episode, for at most 100 CFD episodes.
#   python -m aerorl.train +experiment=transfer_task2 agent=sac members=5 seed=0 init_from=<Bvar^LO run dir>
defaults:
  - transfer
  - override /env: cfd_variable
episodes: 100            # the largest budget of CFD training episodes
env:
  test_sets: [eval4, fixed]  # the final test: the 4 evaluation points and B (random100 would add 500 CFD episodes a job)

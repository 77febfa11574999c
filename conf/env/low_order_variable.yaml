# Task 2 (target anywhere in the ring 1.5c..2.1c, +-8 deg) on the low-order model.
defaults:
  - low_order
  - _self_
name: low_order_variable
task:
  target: variable
eval_set: eval4
test_sets: [eval4, random100, eval11, ood, fixed]  # fixed: Task 1's B (Figure 19)
test_best_policy: true

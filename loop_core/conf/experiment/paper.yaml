# @package _global_
# The paper's comparison on the paper-sized data (15 scenes x 477 frames): LOOP_5, 10, 20, 30, 45
# and LOOP_10^S, SIFT and BOLD, on a CPU. Each model trains for train.time_budget_min minutes
# (6 models: about 2 hours of training on a 2-core machine, plus labelling and the baselines).
# Resumable: rerun the same command after an interruption. `loop compare experiment=paper`
# host: compare
defaults:
  - override /dataset: paper
  - override /train: cpu

steps: [5, 10, 20, 30, 45]
synthetic: true
synthetic_step: 10
out: runs/paper
train:
  time_budget_min: 15
every: 2

# @package _global_
# A reduced comparison that runs in a few minutes: the tiny dataset, LOOP_30 and LOOP_30^S trained
# a few steps, SIFT and BOLD. It checks the pipeline end to end, not the accuracy.
# host: compare
defaults:
  - override /dataset: tiny
  - override /train: smoke

steps: [30]
synthetic: true
synthetic_step: 30
out: runs/smoke
qualitative: 1

# @package _global_
# The paper's comparison on the paper-sized data (15 scenes x 477 frames): LOOP_5, 10, 20, 30, 45
# and LOOP_10^S, SIFT and BOLD, on a CPU. Each model trains for a fixed amount of work, 2 epochs
# (LOOP_5's larger head makes its 2 epochs about twice as long), so the figures do not depend on how loaded the
# machine is; the clock is only a safety cap (180 min). About 2 h 15 min on a 2-core machine with labelling
# and the baselines. Resumable: rerun the same command after an interruption; `only=[loop_10,sift]`
# runs part of it (the other cells follow in a later run with the same out).
# `loop compare experiment=paper`
# host: compare
defaults:
  - override /dataset: paper
  - override /train: cpu

steps: [5, 10, 20, 30, 45]
synthetic: true
synthetic_step: 10
out: runs/paper
train:
  epochs: 2
  schedule_on: steps
  time_budget_min: 180     # the safety cap only: LOOP_5's 2 epochs take about 75 min on a 2-core VM
                           # 2.2x slower than the one above (a 60-minute cap would cut it)
every: 2

# @package _global_
# The main job of `make demo`: the demo data, LOOP_10 with the default CPU detector, SIFT and BOLD,
# on a 2-core CPU within minutes. Run it with `loop compare experiment=demo`.
# host: compare
defaults:
  - override /dataset: demo
  - override /train: cpu

steps: [10]
synthetic: false
out: runs/demo
train:
  # A fixed amount of work, so the demo's figures do not depend on how loaded the machine is:
  # 8 epochs in two training processes of one thread each (train.processes, docs/gpu.md), at
  # twice the CPU preset's lr for the shorter schedule. The whole demo took 11 min 42 s on the
  # 2-core VM of 2026-12-21 (20:44); 10 epochs in one process, the setting until then, took
  # 20 min 19 s there in a slower hour (19:05), and the same work in two processes 13 min 47 s
  # at 20:19, before the fix below (BENCHMARKS.md). Two processes give another model than one,
  # the same one on every run (until 20:55 that day they did not: both updated one shared copy
  # of the weights, so each step was applied up to twice). The clock is only a safety cap, set
  # well above the training (20 min until 2026-12-19, which cut the slower VM's run after
  # epoch 7: figures that are not the reproducible ones). A run the cap cuts is not done:
  # `loop compare` stops and says so, and the same command with a larger cap
  # (DEMO_ARGS=train.time_budget_min=90) resumes it from its last whole epoch (the cap is not an
  # input of the cell: raising it keeps the model).
  epochs: 8
  processes: 2
  lr: 2.0e-3
  schedule_on: steps
  time_budget_min: 45
every: 2

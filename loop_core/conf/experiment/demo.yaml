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
  # 7 epochs in two processes of one thread each (train.processes: each loads half of every
  # batch, so neither core waits while the other loads: 1.48x the images per second of one
  # process of two threads on the 2-core VM of 2026-12-21). 10 epochs in one process until
  # 2026-12-21 (16.9 min of training on that VM, 8.9 on the VM of 2026-12-20: docs/detectors.md).
  # The clock is only a safety cap, set well above both (20 min until 2026-12-19, which cut the
  # slower VM's run after epoch 7: figures that are not the reproducible ones). A run the cap
  # cuts is not done: `loop compare` stops and says so, and the same command with a larger cap
  # (DEMO_ARGS=train.time_budget_min=90) resumes it from its last whole epoch (the cap is not an
  # input of the cell: raising it keeps the model).
  epochs: 7
  processes: 2
  schedule_on: steps
  time_budget_min: 45
every: 2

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
  # 10 epochs (about 10.5 min on an idle 2-core Intel Xeon VM, 24 min on a 2.2x slower one);
  # the clock is only a safety cap, set well above both (20 min until 2026-12-19, which cut the
  # slower VM's run after epoch 7: figures that are not the reproducible ones). A run the cap
  # cuts is not done: `loop compare` stops and says so, and the same command with a larger cap
  # (DEMO_ARGS=train.time_budget_min=90) resumes it from its last whole epoch (the cap is not an
  # input of the cell: raising it keeps the model).
  epochs: 10
  schedule_on: steps
  time_budget_min: 45
every: 2

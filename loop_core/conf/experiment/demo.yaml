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
  # twice the CPU preset's lr for the shorter schedule. The whole demo takes 11 min 42 s on an
  # idle 2-core AMD EPYC VM (BENCHMARKS.md). Two processes give another model than one, the same one
  # on every run (each process trains its own copy of the weights). The clock is only a safety
  # cap, set well above the training: a cap that cuts the training gives figures that are not
  # the reproducible ones. A run the cap cuts is not done:
  # `loop compare` stops and says so, and the same command with a larger cap
  # (DEMO_ARGS=train.time_budget_min=90) resumes it from its last whole epoch (the cap is not an
  # input of the cell: raising it keeps the model).
  epochs: 8
  processes: 2
  lr: 2.0e-3
  schedule_on: steps
  time_budget_min: 45
every: 2

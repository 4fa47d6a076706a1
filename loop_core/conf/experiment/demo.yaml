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
  # 10 epochs in one process (about 9 min of training on the 2-core VM of 2026-12-20, 17 min on
  # the 2.1x slower one of 2026-12-21). Two training processes (train.processes: 2) train 1.48x
  # faster there, but give another model: 7 epochs of them made the whole demo 15 min 2 s on the
  # slower VM and its servo cell 97.9% (symmetric law), one run short of the 98% this model
  # reaches; 8 epochs took 15 min 36 s and grasped 98.8%, its plain law not yet measured
  # (docs/gpu.md, BENCHMARKS.md). The clock is only a safety cap, set well above both (20 min
  # until 2026-12-19, which cut the slower VM's run after epoch 7: figures that are not the
  # reproducible ones). A run the cap cuts is not done: `loop compare` stops and says so, and
  # the same command with a larger cap (DEMO_ARGS=train.time_budget_min=90) resumes it from its
  # last whole epoch (the cap is not an input of the cell: raising it keeps the model).
  epochs: 10
  processes: 1
  schedule_on: steps
  time_budget_min: 45
every: 2

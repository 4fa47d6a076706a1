# The paper's schedule squeezed into a CPU budget (the demo's): same freeze/lr, fewer epochs,
# cosine decay over the wall-clock budget.
defaults:
  - paper
  - _self_
epochs: 30
lr_schedule: cosine
warmup_steps: 50
time_budget_min: 12
val_max_frames: 100
augment:
  paste_prob: 0.5         # copy-paste: +0.13 Hard mAP in 20 min (docs/detectors.md)

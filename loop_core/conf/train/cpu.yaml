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
  background_prob: 0.3    # a sample's whole parts moved onto a new table ...
  background_tables: [clutter]   # ... a clutter table of its own seed: on the demo's unseen clutter
                          # scene +0.065 mAP, servo on clutter 69 of 72 against 64 (docs/detectors.md)
  channel_gain: 0.05      # per-channel colour gain, sd (white balance, an instance's tint)
  grey_prob: 0.1          # a sample in grey: the servo missed tinted metal parts in colour and found them in grey

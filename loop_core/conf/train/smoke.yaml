# A few steps, for tests and for checking a set-up end to end.
defaults:
  - paper
  - _self_
epochs: 2
freeze_backbone_epochs: 1
batch_size: 2
val_fraction: 0.5
val_max_frames: 4

# `loop train`'s default: the CPU preset with a schedule that fits the data. As many epochs as make
# auto_images augmented samples (12000: 100 epochs of a 150-frame video's 120 training frames, 25 of
# 600), the cosine decay over those steps, so the model does not depend on how busy the machine is;
# the clock is only a safety cap (a run it cuts keeps its last whole epoch; resume=true goes on).
# On the 2-core VM a 150-frame video trains in about an hour; train.auto_images=6000 halves it.
defaults:
  - cpu
  - _self_
epochs: auto
schedule_on: steps
time_budget_min: 180

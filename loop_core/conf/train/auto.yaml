# `loop train`'s default: the CPU preset with a schedule that fits the data, and the user's parts
# shown on tables they were never filmed on. As many epochs as make auto_images augmented samples
# (12000: 100 epochs of a 150-frame video's 120 training frames, 25 of 600), the cosine decay over
# those steps, so the model does not depend on how busy the machine is; the clock is only a safety
# cap (a run it cuts keeps its last whole epoch; resume=true goes on). On the 2-core VM a 150-frame
# video trains in about 45 minutes; train.auto_images=6000 halves it.
defaults:
  - cpu
  - _self_
epochs: auto
schedule_on: steps
time_budget_min: 180
box_stage: true           # each detection moved onto its part by a network learnt from the labels (Rokey photographs:
                          # test mAP 0.67 -> see BENCHMARKS.md; docs/boxes.md), kept where it helps the validation frames
threshold: other_tables   # loop predict's threshold chosen on the validation frames' parts on new tables
scene_balance: true       # each scene (video, shoot) in an equal share of every epoch: a short video of other
                          # tables counts as much as a long one (Rokey photographs: test mAP 0.50 against 0.39, one ratio a class)
augment:
  background_prob: auto   # the frame's whole parts moved onto a new table: in 60% of the samples
                          # when the training frames come from one scene, 30% from several ...
  background_tables: [photo, clutter, homogeneous, black, wood]   # ... of any kind
  cut: mask               # ... cut along their silhouettes (no rim of the old table) ...
  table_light: 0.7        # ... under a lamp: shadows, uneven light, blur, noise (BENCHMARKS.md, uservideo)

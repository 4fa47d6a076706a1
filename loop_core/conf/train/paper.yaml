# The paper's schedule (section 4.B): backbone frozen for 2 epochs, then all layers, lr 1e-3.
epochs: 52                # or auto: as many as make auto_images training samples (few frames: many epochs)
auto_images: 12000        # with epochs: auto, the augmented samples a run makes in all ...
auto_epochs: [8, 200]     # ... within [min, max] epochs
freeze_backbone_epochs: 2
lr: 1.0e-3
weight_decay: 0.0
lr_schedule: constant
min_lr_factor: 0.05
warmup_steps: 0
batch_size: 8
processes: 1              # training processes on this machine's CPU, each loading its share of a batch
                          # (train.processes; 2 on a 2-core CPU: 1.0-1.5x as fast as 1, by the VM's hour; docs/gpu.md)
time_budget_min: null     # minutes; training stops (with a checkpoint) when it runs out
schedule_on: time         # what the cosine decay follows: time (the budget's elapsed fraction) or steps (epochs; the budget is then only a safety cap: a run it cuts keeps its last whole epoch, is not done, and resumes when rerun)
val_fraction: 0.2         # the paper's 80/20 split of the training scenes' frames
val_max_frames: 200
num_workers: auto         # DataLoader worker processes; auto: 0 on the CPU (the training process loads:
                          # a worker would take one of its cores), min(8, CPUs - 1) per process on a GPU
pin_memory: auto          # page-locked batches for a fast copy to the GPU (auto: on CUDA only)
persistent_workers: true  # workers live from one epoch to the next (with num_workers > 0)
amp: auto                 # mixed precision: auto (bf16 on a CUDA card that has it, else fp16 + grad
                          # scaler; float32 on the CPU), off, bf16, fp16 (CUDA only). docs/gpu.md
grad_clip: 10.0
visibility_threshold: ${oc.select:dataset.visibility_threshold,0.5}  # less visible instances are not targets
pose_check: true          # at the end, the pose stage checked part by part on the validation frames: off for
                          # the parts whose validation AP it costs (loop_core.pose.check)
pose_check_other_tables: false  # true: that check also on the validation frames' parts moved onto new tables
                          # (off where it costs a part > 10% there; helped the Rokey photographs, hurt the
                          # user video: docs/pose.md)
views_check: true         # at the end, the wrapper's views measured on the validation frames: the model runs on
                          # each frame alone when they add < views_min_gain mAP there (loop_core.views_check)
views_min_gain: 0.02      # the views cost the detector's time once more each (docs/codec.md, "Views of one frame")
box_stage: false          # true: at the end, the box stage learnt from the training labels (a network that moves each
                          # detection onto its part, loop_core.box_stage) and checked on the validation frames ...
box_stage_samples: auto   # ... from this many crops (auto: 16 a labelled part, 20000-80000) ...
box_stage_min_gain: 0.0   # ... kept off where it adds less validation mAP (0: where it costs; docs/boxes.md)
threshold: validation     # the threshold loop predict uses: validation (the training tables') or other_tables
                          # (the validation frames' parts moved onto new tables, loop_core.other_tables)
scene_balance: false      # true: each epoch draws from the training scenes in equal shares (a short video counts
                          # as much as a long one; the epoch keeps its length)
augment:
  rotate: true            # random turn in [0, 360): every angle bin gets examples
  rotate_prob: 1.0
  scale: [0.8, 1.2]
  translate: 0.05
  brightness: 25.0
  contrast: 0.2
  saturation: 0.3
  hue: 4.0
  min_visibility: 0.6
  paste_prob: 0.0         # copy-paste: parts of another training frame pasted at free places
  paste_max: 4
  cut: box                # how a moved or pasted part is cut out: box (its OBB) or mask (its silhouette)
  table_light: 0.0        # on a sample moved onto another table: probability of a lamp's light, shadows, blur, noise

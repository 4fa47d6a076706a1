# The paper's schedule (section 4.B) where a GPU makes it affordable: 52 epochs (the backbone frozen
# for the first 2 when it starts from pretrained weights), Adam at 1e-3, constant, batches of 8,
# no time budget; data loaded by worker processes into pinned memory, mixed precision (bf16 or
# fp16). Meant for the full detector (detector=yolov3: Darknet-53 and YOLOv3's three-scale head),
# as experiment=paper_gpu does:  loop train train=gpu detector=yolov3 device=cuda
# On a CPU it runs too (num_workers and amp resolve to 0 and off), only slowly.
defaults:
  - paper
  - _self_
num_workers: auto         # min(8, CPUs - 1) per process on a GPU
pin_memory: auto
persistent_workers: true
amp: auto                 # bf16 on an Ampere or later card, else fp16 with a gradient scaler
augment:
  paste_prob: 0.5         # copy-paste, as the CPU preset (+0.13 Hard mAP there, docs/detectors.md)

# @package _global_
# The paper's comparison on the paper-sized data (15 scenes x 477 frames) with the paper's schedule
# and the full detector, on a GPU: LOOP_5, 10, 20, 30, 45 and LOOP_10^S (YOLOv3 with Darknet-53,
# train=gpu: 52 epochs each, mixed precision, worker processes), SIFT and BOLD.
# `loop compare experiment=paper_gpu` (device=auto takes the GPU; under `torchrun` the models
# train on every GPU of the node). Resumable: rerun the same command after an interruption.
# Its figures are not measured yet (docs/gpu.md, BENCHMARKS.md).
# host: compare
defaults:
  - override /dataset: paper
  - override /detector: yolov3
  - override /train: gpu

steps: [5, 10, 20, 30, 45]
synthetic: true
synthetic_step: 10
out: runs/paper_gpu
every: 2

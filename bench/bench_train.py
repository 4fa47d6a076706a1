"""Where the demo's training time goes: the augmented samples and the detector's training step.

The demo trains LOOP_10 (``loop compare experiment=demo``) on the frames of ``runs/demo/labels``
with the CPU preset's augmentation (turn, zoom, shift, colour jitter, copy-paste at 0.5). This
benchmark times, in one process on ``THREADS`` torch threads:

- ``sample_ms``: one augmented training sample (image read, copy-paste, warp, jitter, targets),
  the mean over the first ``SAMPLES`` training frames of epoch 0, and ``plain_sample_ms``, the
  same without augmentation;
- ``step_ms``: one training step of the demo's detector (forward, loss, backward, Adam) on a
  batch of 8 of those samples, the median of ``STEPS`` steps (6, ``LOOP_TRAIN_STEPS``) after a
  warm-up;
- ``sample_cpu_ms``, ``step_cpu_ms``: the same in CPU time of the process (all its threads),
  which a second job on the machine changes less than the wall time;
- ``images_per_s``: what the two give a training run that reads its samples in the training
  process (``num_workers: auto`` is 0 on the CPU): ``8 / (8 * sample + step)``.

``LOOP_TRAIN_THREADS`` sets the torch threads (default 2; 1 when another job holds a core, where
two threads spend their time waiting for each other). It exists when the demo's labels do (``make demo`` writes them; ``LOOP_TRAIN_LABELS`` names
another LOOP dataset).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from bench.harness import benchmark

ROOT = Path(__file__).resolve().parents[1]
LABELS = Path(os.environ.get("LOOP_TRAIN_LABELS", ROOT / "runs/demo/labels"))
THREADS = int(os.environ.get("LOOP_TRAIN_THREADS", 2))  # 1 beside another job: 2 threads then wait
SAMPLES = 48
STEPS = int(os.environ.get("LOOP_TRAIN_STEPS", 6))
BATCH = 8


def measure(quick: bool = False) -> dict:
    import numpy as np
    import torch

    from loop_core.augment import AugmentConfig
    from loop_core.config import compose
    from loop_core.data.formats.native import read_dataset
    from loop_core.train import (DetectionSamples, build_training, collate, seed_everything,
                                 split_frames)

    torch.set_num_threads(1 if quick else THREADS)
    cfg = compose("compare", ["experiment=demo"])
    dataset = read_dataset(LABELS)
    seed_everything(0)
    codec, wrapper, train, model = build_training(dataset, cfg.detector, cfg.codec, cfg.wrapper,
                                                  cfg.train)
    items, _ = split_frames(dataset, train.val_fraction, train.val_max_frames)
    n = 8 if quick else SAMPLES
    timings = {}
    for name, aug in (("sample_ms", AugmentConfig(**train.augment)), ("plain_sample_ms", None)):
        samples = DetectionSamples(dataset, items, wrapper, aug, 0, train.visibility_threshold)
        start, start_cpu = time.perf_counter(), time.process_time()
        batch = [samples[(0, i)] for i in range(n)]
        timings[name] = 1000 * (time.perf_counter() - start) / n
        timings[name.replace("_ms", "_cpu_ms")] = 1000 * (time.process_time() - start_cpu) / n
        if aug is not None:
            augmented = batch
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=train.lr)
    images, targets = collate(augmented[:BATCH])
    times, cpu = [], []
    for _ in range(1 + (1 if quick else STEPS)):  # the first step warms up
        start, start_cpu = time.perf_counter(), time.process_time()
        loss = sum(model(images, targets).values())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    step_ms = 1000 * float(np.median(times[1:]))
    return {"threads": torch.get_num_threads(), "samples": n, "sample_ms": round(timings["sample_ms"], 1),
            "plain_sample_ms": round(timings["plain_sample_ms"], 1),
            "sample_cpu_ms": round(timings["sample_cpu_ms"], 1),
            "step_ms": round(step_ms, 1), "step_cpu_ms": round(1000 * float(np.median(cpu[1:])), 1),
            "images_per_s": round(BATCH / ((BATCH * timings["sample_ms"] + step_ms) / 1000), 2)}


if (LABELS / "dataset.yaml").is_file():
    @benchmark("train_step", "the demo's training, piece by piece: one augmented sample (ms), one "
               "plain sample, one training step of the demo's detector on 8 augmented samples "
               "(2 threads unless LOOP_TRAIN_THREADS), and the images/s the two give")
    def train_step(quick: bool) -> dict:
        return {"load_average_1min_at_start": round(os.getloadavg()[0], 2), **measure(quick)}

"""Learning the box stage from a dataset's labels: crops of jittered true boxes, the deltas
back to them (:mod:`loop_core.box_stage.crops`).

Each step draws :data:`FRAMES_PER_STEP` training frames (the scenes in equal shares with
``scene_balance``, else every frame alike), reads each once, and takes :data:`PARTS_PER_FRAME`
of its labelled parts (with repeats), each from a start box drawn around its true one as a
detector places boxes (:func:`~loop_core.box_stage.crops.jitter`); the crop is then lit,
blurred and noised at random and mirrored (its deltas mirrored with it). The network learns
``delta / DELTA_SCALE`` under a smooth L1 loss and, with ``num_classes``, the part's class
from the same crop under a cross-entropy (label smoothing 0.1; AdamW, one-cycle learning rate).
The labels alone train it: no detector is needed, so it serves any detector plugin.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Sequence

import cv2
import numpy as np
import torch

from loop_core.box_stage.crops import MIRROR_SIGNS, crops, encode, jitter
from loop_core.box_stage.net import DELTA_SCALE, BoxNet, normalise

FRAMES_PER_STEP, PARTS_PER_FRAME = 16, 4
#: Parts smaller than this (pixels, either side) are not learnt from.
MIN_SIDE = 4.0


@dataclass
class LearnConfig:
    """How the box stage learns (``train.box_stage_*``).

    :param samples: crops in all, or ``auto``: :data:`SAMPLES_PER_PART` per labelled part,
        within :data:`AUTO_SAMPLES`.
    :param lr: the one-cycle schedule's peak learning rate. :param weight_decay: AdamW's.
    """

    samples: int | str = "auto"
    lr: float = 2e-3
    weight_decay: float = 1e-4


SAMPLES_PER_PART = 16
AUTO_SAMPLES = (20000, 80000)


def resolve_samples(samples, parts: int) -> int:
    """The crops a learning makes: ``samples``, or with ``auto`` :data:`SAMPLES_PER_PART` per
    labelled part within :data:`AUTO_SAMPLES` (rounded to whole steps)."""
    step = FRAMES_PER_STEP * PARTS_PER_FRAME
    if samples == "auto":
        samples = min(max(SAMPLES_PER_PART * parts, AUTO_SAMPLES[0]), AUTO_SAMPLES[1])
    return max(step, int(round(int(samples) / step)) * step)


def relight(crop: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A crop under another light: gain, offset, colour cast, sometimes blur, sensor noise
    (float32, same shape)."""
    x = np.asarray(crop, dtype=np.float32) * rng.uniform(0.6, 1.4) + rng.uniform(-40, 40)
    x = x * rng.uniform(0.85, 1.15, size=3).astype(np.float32)
    if rng.random() < 0.3:
        x = cv2.GaussianBlur(x, (0, 0), rng.uniform(0.5, 1.5))
    x = x + rng.normal(0, rng.uniform(0, 8), x.shape).astype(np.float32)
    return np.clip(x, 0, 255)


def training_parts(frames: Sequence, min_side: float = MIN_SIDE) -> list[np.ndarray]:
    """For each frame, the indices of its parts that the stage learns from."""
    return [np.flatnonzero((np.abs(f.obb[:, 2]) >= min_side) & (np.abs(f.obb[:, 3]) >= min_side))
            if len(f.cls) else np.zeros(0, np.int64) for f in frames]


def frame_weights(groups: Sequence[int], usable: Sequence[np.ndarray], balance: bool) -> np.ndarray:
    """How often each frame is drawn: frames without usable parts never; with ``balance`` each
    group (scene) in an equal share; else every usable frame alike."""
    groups = np.asarray(groups)
    has = np.array([len(u) > 0 for u in usable], dtype=float)
    if balance:
        for g in np.unique(groups):
            mine = groups == g
            if has[mine].sum():
                has[mine] /= has[mine].sum()
    total = has.sum()
    if total == 0:
        raise ValueError("the box stage has no labelled part to learn from")
    return has / total


def sample_batch(frames, usable, weights, read, rng: np.random.Generator):
    """One step's crops: ``(crops (N, CROP_H, CROP_W, 3) float32, deltas (N, 5), classes
    (N,))``."""
    xs, ds, cs = [], [], []
    for i in rng.choice(len(frames), FRAMES_PER_STEP, p=weights):
        frame = frames[i]
        picks = rng.choice(usable[i], PARTS_PER_FRAME)
        truth = frame.obb[picks]
        start = jitter(truth, rng)
        image = read(frame).astype(np.float32)
        deltas = encode(start, truth)
        for crop, delta in zip(crops(image, start), deltas):
            crop = relight(crop, rng)
            if rng.random() < 0.5:
                crop, delta = crop[:, ::-1], delta * MIRROR_SIGNS["x"]
            if rng.random() < 0.5:
                crop, delta = crop[::-1], delta * MIRROR_SIGNS["y"]
            xs.append(crop)
            ds.append(delta)
        cs.append(np.asarray(frame.cls)[picks])
    return np.stack(xs), np.stack(ds), np.concatenate(cs)


def learn_box_net(frames: Sequence, groups: Sequence[int], read: Callable,
                  config: LearnConfig | None = None, balance: bool = True, seed: int = 0,
                  log: Callable[[str], None] = print, progress: bool = True,
                  device=None, num_classes: int = 0) -> tuple[BoxNet, dict]:
    """Train a :class:`BoxNet` on the labelled parts of ``frames`` (each frame's ``obb`` and
    ``cls``; ``read(frame)`` its BGR uint8 image; ``groups`` its scene).

    :param num_classes: with a class head for that many classes (0: the deltas alone).
    :param device: where the network learns (default: the CPU); it is returned there.
    :returns: the network in eval mode, and a record: samples, steps, seconds, the last
        steps' mean loss.
    """
    from tqdm.auto import tqdm

    config = config or LearnConfig()
    usable = training_parts(frames)
    weights = frame_weights(groups, usable, balance)
    samples = resolve_samples(config.samples, int(sum(len(u) for u in usable)))
    per_step = FRAMES_PER_STEP * PARTS_PER_FRAME
    steps = samples // per_step
    rng = np.random.default_rng(seed)
    device = torch.device(device or "cpu")
    scale = torch.tensor(DELTA_SCALE, dtype=torch.float32, device=device)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = BoxNet(num_classes).to(device)
        optimizer = torch.optim.AdamW(net.parameters(), config.lr, weight_decay=config.weight_decay)
        schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, config.lr, total_steps=steps)
        net.train()
        started, recent = time.perf_counter(), []
        bar = tqdm(total=steps, desc="box stage", disable=not progress, leave=False,
                   dynamic_ncols=True)
        for _ in range(steps):
            x, d, c = sample_batch(frames, usable, weights, read, rng)
            target = torch.from_numpy(d.astype(np.float32)).to(device) / scale
            out = net(normalise(x).to(device))
            loss = torch.nn.functional.smooth_l1_loss(out[:, :5], target, beta=0.5)
            if num_classes:
                loss = loss + torch.nn.functional.cross_entropy(
                    out[:, 5:], torch.from_numpy(c.astype(np.int64)).to(device),
                    label_smoothing=0.1)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            recent = (recent + [loss.item()])[-50:]
            bar.update(1)
            bar.set_postfix(loss=f"{np.mean(recent):.3f}")
        bar.close()
    net.eval()
    record = {"samples": steps * per_step, "steps": steps,
              "parts": int(sum(len(u) for u in usable)),
              "seconds": round(time.perf_counter() - started, 1),
              "loss": round(float(np.mean(recent)), 4)}
    log(f"box stage: learnt from {record['parts']} labelled parts, {record['samples']} crops in "
        f"{record['seconds']:.0f} s (loss {record['loss']:.3f})")
    return net, record

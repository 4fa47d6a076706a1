"""The one training loop of LOOP, shared by every detector plugin.

A detector plugin's module follows torchvision's detection contract (see
``loop_core.hookspecs``); this loop feeds it o2u targets, freezes its backbone for the first
epochs (the paper's schedule), shows a progress bar with the losses, validates mAP in oriented
space each epoch, writes atomic checkpoints each epoch and resumes a killed run. Launched with
``torchrun --nproc-per-node N``, it trains with ``torch.distributed`` (gloo on the CPU, nccl on
GPUs, each rank on ``cuda:$LOCAL_RANK``).

Device, workers and precision (``loop_core.device``, docs/gpu.md): the model trains on the run's
``device`` (the CPU or a CUDA device); DataLoader workers, pinned memory and mixed precision are
``train.num_workers``, ``train.pin_memory`` and ``train.amp``, whose ``auto`` values keep the CPU
path exactly as it was (no worker, no pinning, float32). Every sample's augmentation and the
epoch's order are functions of ``(seed, epoch, index)`` alone, so any number of workers gives
the same batches and a resumed run continues as the uninterrupted one. Checkpoints hold CPU
tensors and record the device in ``meta["trained_on"]``.
"""

from __future__ import annotations

import copy
import functools
import json
import math
import os
import random
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch

from loop_core import device as devices
from loop_core.augment import AugmentConfig, augment, augment_config, mask_cutter, on_table
from loop_core.data.model import Dataset
from loop_core.errors import CheckpointError, ConfigError, RecordError, UserError
from loop_core.io import (atomic_save_torch, atomic_write_json, json_default, read_record,
                          remove_stale_temps)
from loop_core import contracts
from loop_core.shape_modes import ShapeModes
from loop_core.views_check import DEFAULT_MIN_GAIN as DEFAULT_VIEWS_MIN_GAIN
from loop_core.box_stage.check import DEFAULT_MIN_GAIN as DEFAULT_BOX_MIN_GAIN
from loop_core.wrapper import LoopWrapper
from loop_core.inference import (  # noqa: F401  (re-exported)
    bgr_to_tensor, predict_oriented, predict_oriented_ways, read_image)

CHECKPOINT_LAST = "last.ckpt"
CHECKPOINT_BEST = "best.ckpt"
#: The training boxes whose shape counts (:func:`training_shape_modes`): whole parts only, as
#: the pose stage's templates (a part cut by the frame's edge has a shorter box).
SHAPE_MIN_VISIBILITY = 0.95
SCHEDULE_ON = ("time", "steps")


#: the pace check of a run (:func:`pace_warning`): steps skipped (start-up), then steps timed
PACE_SKIP, PACE_STEPS = 2, 10


@dataclass
class TrainConfig:
    """The schedule (``conf/train/*.yaml``); defaults are the paper's (section 4.B).

    :param epochs: epochs in all (the paper: 2 frozen + 50), or ``auto``: as many as make
        ``auto_images`` training samples, so that a few labelled frames get many epochs and
        many frames few (:func:`resolve_epochs`; within ``auto_epochs``).
    :param auto_images: with ``epochs: auto``, the training samples (augmented views) a run
        makes in all. :param auto_epochs: ``(min, max)`` epochs of ``epochs: auto``.
    :param freeze_backbone_epochs: epochs that train only the detection layers (for a model whose
        ``backbone_is_pretrained`` is not True, i.e. built from random weights, nothing is frozen:
        ``loop_core.contracts.Detector``).
    :param lr: learning rate (Adam). :param weight_decay: L2 weight decay.
    :param lr_schedule: ``constant`` or ``cosine`` (decays to ``lr * min_lr_factor``; with a
        time budget, the decay follows the elapsed fraction of the budget).
    :param warmup_steps: linear warm-up steps at the start.
    :param batch_size: images per step: per process under ``torchrun``; in all with
        ``processes`` (split over them).
    :param processes: CPU data parallelism without ``torchrun``: this many training processes on
        one machine (``torch.distributed``, gloo), each loading its own share of every batch
        (``batch_size / processes`` images) on ``CPUs / processes`` threads. On a 2-core CPU
        two processes of one thread trained 1.48x faster than one of two threads in one hour
        of the 2-core VM, and no faster in another (BENCHMARKS.md): one process leaves a core
        idle while it makes its samples, when its two threads step slowly. The batches' images are
        those of a one-process run split over the processes in another order
        (``DistributedSampler``), and the batch norm sees each process's share: another model of
        the same recipe, reproducible for a given number of processes. 1: one process.
    :param time_budget_min: stop after this many minutes of training (None: no limit).
    :param schedule_on: what the cosine decay follows: ``time`` (the elapsed fraction of
        ``time_budget_min`` when it is set, else the steps) or ``steps`` (the step fraction of
        ``epochs`` only). With ``steps`` a run does a fixed amount of work whatever the machine's
        load, and ``time_budget_min`` is only a safety cap (the demo's setting: reproducible).
    :param val_fraction: every ``round(1/val_fraction)``-th frame of the training scenes is held
        out for validation (the paper's 80/20 split); 0 disables validation.
    :param val_max_frames: at most this many validation frames (evenly spaced).
    :param num_workers: DataLoader worker processes, or ``auto``: 0 on the CPU (a worker would
        take a core from training: the CPU path is unchanged), ``min(8, CPUs / processes - 1)``
        on a GPU (see :func:`loop_core.device.resolve_num_workers`).
    :param pin_memory: page-locked batches for a fast copy to the GPU (``auto``: on CUDA only).
    :param persistent_workers: keep the workers alive from one epoch to the next (with workers).
    :param amp: mixed precision: ``auto`` (bf16 on a CUDA device that supports it, else fp16
        with a gradient scaler; off on the CPU), ``off``, ``bf16`` or ``fp16`` (CUDA only).
    :param grad_clip: clip the gradient norm to this (0: off).
    :param visibility_threshold: instances less visible than this are not targets.
    :param pose_check: at the end, check the pose stage part by part on the validation frames
        and switch it off for the parts whose AP it costs (:func:`check_pose_stage`).
    :param pose_check_other_tables: that check also on the validation frames' parts moved onto
        new tables (:func:`other_table_views`), off for the parts it costs more than 10% there.
        Off by default: on the Rokey photographs it turned the stage off where it costs the next
        table (mAP 0.489 -> 0.553), on the user video where it serves it (recall 0.904 -> 0.884,
        precision 0.913 -> 0.808, heading 0.63 -> 1.28 deg; docs/pose.md).
    :param views_check: at the end, measure the wrapper's views (:mod:`loop_core.views`) on the
        validation frames and let the checkpoint run on each frame alone when they add less
        than ``views_min_gain`` of mAP (:func:`check_views`, :mod:`loop_core.views_check`).
    :param views_min_gain: the validation mAP the views must add to be kept.
    :param box_stage: at the end, learn the box stage (:mod:`loop_core.box_stage`) from the
        training frames' labels and check it on the validation frames: kept switched off when
        it adds less than ``box_stage_min_gain`` of mAP there (:func:`learn_box_stage`).
    :param box_stage_samples: the crops it learns from, or ``auto`` (16 a labelled part, within
        20000-80000: :func:`loop_core.box_stage.learn.resolve_samples`).
    :param box_stage_min_gain: the validation mAP the box stage must add to be kept on.
    :param threshold: the score threshold a checkpoint stores for ``loop predict``:
        ``validation`` (the F-best on the validation frames, the training tables') or
        ``other_tables`` (at the end, the F-best on the validation frames' parts moved onto
        tables the model never saw, :func:`threshold_on_other_tables`: a new table scores its
        parts lower).
    :param augment: :class:`loop_core.augment.AugmentConfig` fields, or ``None`` for none.
    :param scene_balance: each epoch draws its samples from the training scenes in equal shares
        (a scene's frames in a new order each epoch, repeated when its share is larger than
        it; :func:`balanced_order`), instead of every frame once: a short video or shoot of
        other tables counts as much as a long one. The epoch keeps its length.
    """

    epochs: int | str = 52
    auto_images: int = 12000
    auto_epochs: tuple[int, int] = (8, 200)
    freeze_backbone_epochs: int = 2
    lr: float = 1e-3
    weight_decay: float = 0.0
    lr_schedule: str = "constant"
    min_lr_factor: float = 0.05
    warmup_steps: int = 0
    batch_size: int = 8
    processes: int = 1
    time_budget_min: float | None = None
    schedule_on: str = "time"
    val_fraction: float = 0.2
    val_max_frames: int = 200
    num_workers: int | str = "auto"
    pin_memory: bool | str = "auto"
    persistent_workers: bool = True
    amp: str = "auto"
    grad_clip: float = 10.0
    visibility_threshold: float = 0.5
    pose_check: bool = True
    pose_check_other_tables: bool = False
    views_check: bool = True
    views_min_gain: float = DEFAULT_VIEWS_MIN_GAIN
    box_stage: bool = False
    box_stage_samples: int | str = "auto"
    box_stage_min_gain: float = DEFAULT_BOX_MIN_GAIN
    threshold: str = "validation"
    augment: dict | None = field(default_factory=dict)
    scene_balance: bool = False

    @classmethod
    def from_mapping(cls, mapping) -> "TrainConfig":
        from loop_core.schema import check

        data = check(train_schema(), mapping, "train", ConfigError,
                     unknown=lambda bad, valid, where: (f"unknown train option(s) {bad}; "
                                                        f"valid: {sorted(valid)}"))
        if data.get("augment") is not None:
            if not isinstance(data["augment"], dict):
                raise ConfigError(f"train.augment={data['augment']!r}: expected a mapping of "
                                  "augment options or null")
            data["augment"] = dict(data["augment"])
        cfg = cls(**data)
        cfg.check()
        return cfg

    def check(self) -> None:
        """Refuse a wrong type or an out-of-range value, naming the key (``ConfigError``)."""
        def bad(key, want):
            raise ConfigError(f"train.{key}={getattr(self, key)!r}: expected {want}")

        def is_int(v):
            return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

        def is_num(v):
            return is_int(v) or (isinstance(v, (float, np.floating)) and math.isfinite(v))

        if self.epochs != "auto" and not (is_int(self.epochs) and self.epochs >= 1):
            bad("epochs", "a whole number >= 1, or auto (as many as make train.auto_images samples)")
        lo_hi = self.auto_epochs
        if not (len(lo_hi) == 2 and all(is_int(v) for v in lo_hi) and 1 <= lo_hi[0] <= lo_hi[1]):
            bad("auto_epochs", "[min, max], whole numbers with 1 <= min <= max")
        self.auto_epochs = (int(lo_hi[0]), int(lo_hi[1]))
        for key, low in (("auto_images", 1), ("batch_size", 1), ("processes", 1),
                         ("freeze_backbone_epochs", 0),
                         ("warmup_steps", 0), ("val_max_frames", 1)):
            if not is_int(getattr(self, key)) or getattr(self, key) < low:
                bad(key, f"a whole number >= {low}")
        for key in ("lr", "weight_decay", "grad_clip", "min_lr_factor", "val_fraction",
                    "visibility_threshold", "views_min_gain", "box_stage_min_gain"):
            if not is_num(getattr(self, key)) or getattr(self, key) < 0:
                bad(key, "a finite number >= 0")
        if not self.lr > 0:
            bad("lr", "a positive number, e.g. 1e-3")
        if not (self.box_stage_samples == "auto" or (is_int(self.box_stage_samples)
                                                     and self.box_stage_samples >= 1)):
            bad("box_stage_samples", "auto or a whole number >= 1 (crops to learn from)")
        for key in ("pose_check", "pose_check_other_tables", "views_check", "box_stage"):
            if not isinstance(getattr(self, key), bool):
                bad(key, "true or false")
        if self.threshold not in ("validation", "other_tables"):
            bad("threshold", "validation or other_tables")
        if self.batch_size % self.processes:
            bad("batch_size", f"a multiple of train.processes={self.processes} (each process "
                              f"loads an equal share of a batch)")
        if not self.val_fraction < 1:
            bad("val_fraction", "a fraction in [0, 1), e.g. 0.2 (0: no validation)")
        if not 0 <= self.visibility_threshold <= 1 or not self.min_lr_factor <= 1:
            bad("visibility_threshold" if self.visibility_threshold > 1 else "min_lr_factor",
                "a fraction in [0, 1]")
        if not (self.num_workers == "auto" or (is_int(self.num_workers) and self.num_workers >= 0)):
            bad("num_workers", "auto or a whole number >= 0 (0: load in the training process)")
        if not (self.pin_memory == "auto" or isinstance(self.pin_memory, bool)):
            bad("pin_memory", "auto, true or false")
        if not isinstance(self.persistent_workers, bool):
            bad("persistent_workers", "true or false")
        if self.amp not in devices.AMP_MODES:
            bad("amp", " or ".join(devices.AMP_MODES))
        if self.lr_schedule not in ("constant", "cosine"):
            bad("lr_schedule", "constant or cosine")
        if self.schedule_on not in SCHEDULE_ON:
            bad("schedule_on", " or ".join(SCHEDULE_ON))
        if self.time_budget_min is not None and not (is_num(self.time_budget_min)
                                                     and self.time_budget_min > 0):
            bad("time_budget_min", "a positive number of minutes or null")


def resolve_epochs(cfg: TrainConfig, train_frames: int) -> int:
    """``cfg.epochs``, or for ``auto`` ``ceil(auto_images / train_frames)`` within
    ``auto_epochs``: e.g. 12000 samples are 20 epochs of 600 frames and 200 (the cap) of 40."""
    if cfg.epochs != "auto":
        return int(cfg.epochs)
    low, high = cfg.auto_epochs
    return int(min(high, max(low, math.ceil(cfg.auto_images / max(1, train_frames)))))


# -- data ------------------------------------------------------------------------------------

def training_shape_modes(dataset: Dataset, items) -> ShapeModes:
    """The shapes of the classes' whole parts (visibility >= :data:`SHAPE_MIN_VISIBILITY`) in
    the training frames ``items`` (``(scene, frame)`` pairs; :mod:`loop_core.shape_modes`)."""
    obbs, classes = [np.zeros((0, 5))], [np.zeros(0, np.int64)]
    for si, fi in items:
        frame = dataset.scenes[si].frames[fi].visible(SHAPE_MIN_VISIBILITY)
        obbs.append(frame.obb)
        classes.append(frame.cls)
    return ShapeModes.from_labels(dataset.ratios, np.concatenate(obbs), np.concatenate(classes))


def log_shape_modes(modes: ShapeModes, classes, log=print) -> None:
    """One line for the classes whose training boxes show several shapes."""
    several = [f"{c.name} {'/'.join(f'{r:.2g}' for r in modes.ratios[i][modes.shares[i] > 0])}"
               for i, c in enumerate(classes) if modes.counts[i] > 1]
    if several:
        log(f"shapes: {len(several)} of {len(classes)} classes have boxes of several ratios w/h; "
            f"each box is fitted to the likeliest ({'; '.join(several)}; "
            f"wrapper.shape_modes=false: the class ratio alone)")


def split_frames(dataset: Dataset, val_fraction: float, val_max_frames: int):
    """Every ``round(1/val_fraction)``-th frame of each scene to validation, the rest to training.

    :return: ``(train_items, val_items)``: lists of ``(scene_index, frame_index)``.
    """
    stride = round(1.0 / val_fraction) if val_fraction > 0 else 0
    train, val = [], []
    for si, scene in enumerate(dataset.scenes):
        for fi in range(len(scene.frames)):
            (val if stride and fi % stride == stride // 2 else train).append((si, fi))
    if len(val) > val_max_frames:
        val = [val[i] for i in np.linspace(0, len(val) - 1, val_max_frames).round().astype(int)]
    return train, val


def scene_count(items) -> int:
    """The number of scenes that frames ``items`` (``(scene_index, frame_index)``) come from."""
    return len({si for si, _ in items})


#: instances of a copy-paste donor frame must be at least this visible (whole parts)
DONOR_VISIBILITY = 0.95


class DetectionSamples(torch.utils.data.Dataset):
    """Frames of a LOOP dataset as detector samples: ``(image tensor, {"boxes", "labels"})``.

    Augmentation (when given) is drawn from a generator seeded by ``(seed, epoch, index)``, so a
    run is reproducible whatever the number of workers. An item is asked for by its index (the
    epoch of :meth:`set_epoch`) or by an ``(epoch, index)`` pair, what :class:`EpochIndices`
    yields: persistent workers hold their own copy of this object, which ``set_epoch`` in the
    training process does not reach.
    """

    def __init__(self, dataset: Dataset, items, wrapper: LoopWrapper,
                 augment_cfg: AugmentConfig | None, seed: int, visibility_threshold: float):
        self.dataset, self.items, self.wrapper = dataset, list(items), wrapper
        self.augment_cfg, self.seed, self.epoch = augment_cfg, seed, 0
        self.visibility_threshold = visibility_threshold
        self._masks: dict = {}  # index -> {part: part_mask(...)} of its whole parts, once computed

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def frame(self, index: int):
        si, fi = self.items[index]
        return self.dataset.scenes[si].frames[fi]

    def whole_parts(self, index: int):
        """Frame ``index`` with only its whole parts (visibility >= ``DONOR_VISIBILITY``): the
        parts that may be cut out and moved (an occluded one would carry its occluder along)."""
        return self.frame(index).visible(max(self.visibility_threshold, DONOR_VISIBILITY))

    def mask_of(self, index: int, image: np.ndarray, obb: np.ndarray):
        """``None`` when parts are cut along their boxes (``train.augment.cut=box``), else
        ``mask_of(j)``: the silhouette of whole part ``j`` of frame ``index``
        (:func:`loop_core.augment.part_mask`, computed once per part and kept)."""
        if self.augment_cfg is None or self.augment_cfg.cut != "mask":
            return None
        return mask_cutter(image, obb, self._masks.setdefault(index, {}))

    def __getitem__(self, index):
        epoch = self.epoch
        if isinstance(index, tuple):
            epoch, index = index
        frame = self.frame(index).visible(self.visibility_threshold)
        image = read_image(self.dataset.image_path(frame))
        obb, cls = frame.obb, frame.cls
        if self.augment_cfg is not None:
            rng = np.random.default_rng([self.seed, epoch, index])
            # drawn only when enabled: a run without it keeps the random stream (and samples) of
            # the runs before the option existed
            if self.augment_cfg.background_prob > 0 and rng.random() < self.augment_cfg.background_prob:
                whole = self.whole_parts(index)
                image, obb, cls = on_table(image, whole.obb, whole.cls, rng,
                                           self.augment_cfg.background_tables,
                                           self.augment_cfg.background_px_per_mm,
                                           self.mask_of(index, image, whole.obb),
                                           self.augment_cfg.table_light)
            donor = None
            if self.augment_cfg.paste_prob > 0 and len(self) > 1:
                which = int(rng.integers(len(self)))
                other = self.whole_parts(which)

                def donor(other=other, which=which):  # read only when the sample's paste is drawn
                    donor_image = read_image(self.dataset.image_path(other))
                    return (donor_image, other.obb, other.cls,
                            self.mask_of(which, donor_image, other.obb))
            image, obb, cls = augment(image, obb, cls, rng, self.augment_cfg, donor)
        boxes, labels = self.wrapper.encode_targets(obb, cls)
        h, w = image.shape[:2]
        boxes = np.clip(boxes, 0, [w, h, w, h]) if len(boxes) else boxes.reshape(0, 4)
        ok = (boxes[:, 2] - boxes[:, 0] > 1) & (boxes[:, 3] - boxes[:, 1] > 1)
        target = {"boxes": torch.as_tensor(boxes[ok], dtype=torch.float32).reshape(-1, 4),
                  "labels": torch.as_tensor(labels[ok], dtype=torch.int64)}
        return bgr_to_tensor(image), target


def collate(batch):
    images, targets = zip(*batch)
    return list(images), list(targets)


class EpochShuffle(torch.utils.data.Sampler):
    """A permutation of ``range(n)`` that depends on ``(seed, epoch)`` alone.

    It is the order every LOOP run had before workers existed, so the CPU path keeps its batches:
    the loader shuffled with ``torch.Generator().manual_seed(seed * 1000 + epoch)``, and two
    iterators were made of it each epoch (``tqdm.auto`` makes one in its constructor and drops
    it), each drawing its workers' base seed from that generator before the permutation. Here the
    two draws are made explicitly, and no loader state is involved: a loader with persistent
    workers (which draws no base seed after its first epoch) shuffles as one without, and a
    resumed run as the uninterrupted one.
    """

    def __init__(self, n: int, seed: int):
        self.n, self.seed, self.epoch = int(n), int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return self.n

    def __iter__(self):
        generator = torch.Generator().manual_seed(self.seed * 1000 + self.epoch)
        for _ in range(2):  # the base seeds of the two iterators (see above)
            torch.empty((), dtype=torch.int64).random_(generator=generator)
        yield from torch.randperm(self.n, generator=generator).tolist()


def balanced_order(groups, generator: torch.Generator) -> list[int]:
    """``len(groups)`` indices, each group (``groups[i]``: the scene of index ``i``) in an equal
    share (the first ``len % G`` groups of a random order one more): a group's indices in a
    random order, cycled in new orders while its share is larger, then all the shares shuffled
    together. Depends on ``generator``'s state alone."""
    groups = np.asarray(groups)
    names = np.unique(groups)
    n, g = len(groups), len(names)
    extra = torch.randperm(g, generator=generator).tolist()[: n % g]
    picks = []
    for k, name in enumerate(names):
        members = np.flatnonzero(groups == name)
        share = n // g + (k in extra)
        while share > 0:
            order = members[torch.randperm(len(members), generator=generator).numpy()]
            picks += order[:share].tolist()
            share -= len(order)
    return [picks[i] for i in torch.randperm(n, generator=generator).tolist()]


class BalancedShuffle(EpochShuffle):
    """:class:`EpochShuffle` with the scenes in equal shares (``train.scene_balance``,
    :func:`balanced_order`), split over ``world`` ranks as ``DistributedSampler`` splits
    (every ``world``-th index from ``rank``, the order padded to a multiple of ``world``)."""

    def __init__(self, groups, seed: int, rank: int = 0, world: int = 1):
        super().__init__(-(-len(groups) // world), seed)
        self.groups, self.rank, self.world = list(groups), int(rank), int(world)

    def __iter__(self):
        generator = torch.Generator().manual_seed(self.seed * 1000 + self.epoch)
        order = balanced_order(self.groups, generator)
        order += order[: self.n * self.world - len(order)]
        yield from order[self.rank::self.world]


class EpochIndices(torch.utils.data.Sampler):
    """``(epoch, index)`` pairs of a sampler with ``set_epoch`` (:class:`EpochShuffle`,
    ``DistributedSampler``): each item carries its epoch to whichever worker loads it."""

    def __init__(self, base):
        self.base, self.epoch = base, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self.base.set_epoch(epoch)

    def __len__(self) -> int:
        return len(self.base)

    def __iter__(self):
        epoch = self.epoch
        for index in self.base:
            yield epoch, index


#: How DataLoader workers start (see :func:`make_loader`).
WORKER_START = "spawn"


def _worker_init(_worker_id: int) -> None:
    """A DataLoader worker: one OpenCV thread (the workers are the parallelism)."""
    cv2.setNumThreads(1)


def make_loader(samples: DetectionSamples, cfg: TrainConfig, seed: int, device: torch.device,
                rank: int = 0, world: int = 1):
    """The training DataLoader: shuffled by ``(seed, epoch)`` (the scenes in equal shares with
    ``cfg.scene_balance``; split over the ranks when distributed), ``cfg.num_workers`` workers
    (``auto`` resolved for ``device``), pinned memory and persistent workers as configured.
    Call ``loader.sampler.set_epoch(epoch)`` each epoch.

    :return: ``(loader, number of workers, pinned)``.
    """
    scenes = [si for si, _ in samples.items]
    if cfg.scene_balance and len(set(scenes)) > 1:
        base = BalancedShuffle(scenes, seed, rank, world)
    elif world > 1:
        base = torch.utils.data.distributed.DistributedSampler(samples, world, rank, seed=seed)
    else:
        base = EpochShuffle(len(samples), seed)
    # the processes that share this node's CPUs (torchrun sets LOCAL_WORLD_SIZE)
    local = int(os.environ.get("LOCAL_WORLD_SIZE", world))
    workers = devices.resolve_num_workers(cfg.num_workers, device, local)
    pin = devices.resolve_pin_memory(cfg.pin_memory, device)
    extra = {}
    if workers:
        # workers are started fresh, not forked: a forked child inherits OpenCV's thread pool
        # without its threads, and its first OpenCV call (cv2.setNumThreads included) then waits
        # for them for ever once this process has run a parallel OpenCV function (the pose
        # templates are learnt with them before the loader starts)
        extra = {"persistent_workers": bool(cfg.persistent_workers), "worker_init_fn": _worker_init,
                 "multiprocessing_context": WORKER_START}
    loader = torch.utils.data.DataLoader(
        samples, batch_size=cfg.batch_size, sampler=EpochIndices(base), num_workers=workers,
        collate_fn=collate, generator=torch.Generator().manual_seed(seed), drop_last=False,
        pin_memory=pin, **extra)
    return loader, workers, pin


# -- distributed -----------------------------------------------------------------------------

def training_device(spec=None) -> torch.device:
    """The device this process trains on (``spec``: a ``device`` option, ``None``: the process
    default). Under ``torchrun`` (``WORLD_SIZE`` > 1) a CUDA run puts each rank on
    ``cuda:$LOCAL_RANK`` (made the current device); ``cuda:N`` is refused there, since every rank
    would take the same card (choose cards with ``CUDA_VISIBLE_DEVICES``)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return devices.resolve(spec)
    text = devices.default_spec() if spec is None else devices.parse(spec)
    if text == "cpu" or (text == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if ":" in text:
        raise ConfigError(f"device={text} under torchrun ({world} processes): each rank trains on "
                          f"cuda:$LOCAL_RANK; use device=cuda (or auto) and pick the cards with "
                          f"CUDA_VISIBLE_DEVICES")
    devices.resolve("cuda")  # no CUDA here: the error that says so
    local = int(os.environ.get("LOCAL_RANK", "0"))
    count = torch.cuda.device_count()
    if local >= count:
        raise ConfigError(f"LOCAL_RANK={local}, but this node has {count} CUDA device(s): start at "
                          f"most {count} processes per node (torchrun --nproc-per-node {count})")
    torch.cuda.set_device(local)
    return torch.device("cuda", local)


def distributed_setup(device=None) -> tuple[int, int]:
    """Join the process group when launched by ``torchrun``; ``(rank, world_size)``.

    :param device: the device this process trains on (:func:`training_device`): nccl for CUDA,
        gloo for the CPU (default: the process's training device).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        device = training_device() if device is None else torch.device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return dist.get_rank(), world


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


# -- the loop --------------------------------------------------------------------------------

@dataclass
class TrainState:
    epoch: int = 0                 # epochs completed
    step: int = 0
    elapsed_s: float = 0.0
    best_map: float = -1.0
    history: list = field(default_factory=list)
    capped: bool = False           # a fixed amount of work (schedule_on: steps) cut by the safety cap


@functools.lru_cache(maxsize=1)
def train_schema() -> type:
    """The structured-config schema of :class:`TrainConfig` (``schema/train`` in the ConfigStore)."""
    from loop_core.schema import schema_of, store

    schema = schema_of("TrainSchema", TrainConfig)
    store("train", schema)
    return schema


def _set_backbone_trainable(model: torch.nn.Module, trainable: bool) -> None:
    for p in contracts.backbone_parameters(model):
        p.requires_grad_(trainable)


def _lr_factor(cfg: TrainConfig, state: TrainState, total_steps: int) -> float:
    warm = min(1.0, (state.step + 1) / cfg.warmup_steps) if cfg.warmup_steps else 1.0
    if cfg.lr_schedule == "constant":
        return warm
    progress = state.step / max(1, total_steps)
    if cfg.time_budget_min and cfg.schedule_on == "time":
        progress = max(progress, state.elapsed_s / (60.0 * cfg.time_budget_min))
    progress = min(1.0, progress)
    cosine = cfg.min_lr_factor + (1 - cfg.min_lr_factor) * 0.5 * (1 + math.cos(math.pi * progress))
    return warm * cosine


def validate(model, wrapper: LoopWrapper, dataset: Dataset, items, visibility_threshold: float,
             batch_size: int = 8, rank: int = 0, world: int = 1, refine: bool = False
             ) -> dict | None:
    """mAP (and the full result) of the model on frames ``items`` of ``dataset`` (``refine``:
    with the wrapper's pose stage; the epochs' validation runs without it).

    With ``world`` > 1 (a rank of a process group, every rank calling), each rank predicts every
    ``world``-th frame with rank 0's batch-norm statistics and weights (DDP keeps the weights
    equal), and rank 0 scores them all: the result is rank 0's, ``None`` on the other ranks.
    """
    frames = [dataset.scenes[si].frames[fi].visible(visibility_threshold) for si, fi in items]
    mine = frames[rank::world]
    if world > 1:
        import torch.distributed as dist

        for buffer in model.buffers():  # each rank's last step updated its own running stats
            dist.broadcast(buffer, 0)
    # the frame alone (not the wrapper's views): the epochs' validation ranks epochs, at a
    # quarter of the detector's runs
    preds = predict_oriented(model, wrapper, (read_image(dataset.image_path(f)) for f in mine),
                             batch_size, refine=refine, views=())
    if world > 1:
        shares = [None] * world
        dist.all_gather_object(shares, preds)
        if rank != 0:
            return None
        preds = [shares[i % world][i // world] for i in range(len(frames))]
    return score_frames(dataset, wrapper, frames, preds)


def score_frames(dataset: Dataset, wrapper: LoopWrapper, frames, preds: list[dict]) -> dict:
    """:func:`loop_core.evaluation.evaluate` of ``preds`` (one per frame) against ``frames``'
    labels (the validation's protocol: the wrapper's symmetries, the dataset's textured parts)."""
    from loop_core.evaluation import evaluate

    gts = [{"obb": f.obb, "cls": f.cls} for f in frames]
    return evaluate(gts, preds, dataset.num_classes, symmetry=wrapper.codec.symmetry,
                    class_names=dataset.class_names, textured=dataset.textured)


def fit(model: torch.nn.Module, wrapper: LoopWrapper, dataset: Dataset, cfg: TrainConfig,
        out_dir: str | Path, meta: dict, seed: int = 0, resume: bool = False,
        progress: bool = True, log: Callable[[str], None] = print,
        extras: dict | None = None, device=None) -> TrainState:
    """Train ``model`` on ``dataset`` (oriented labels), checkpointing to ``out_dir``.

    :param meta: what rebuilds the model from a checkpoint alone (detector name and config,
        codec, class table, wrapper config); stored in every checkpoint, with
        ``meta["trained_on"]`` (device, precision, processes) added here.
    :param resume: continue from ``out_dir/last.ckpt`` when it exists.
    :param extras: more entries of every checkpoint (e.g. ``{"pose": templates}``), plain values
        and tensors only.
    :param device: ``auto``, ``cpu``, ``cuda`` or ``cuda:N`` (default: the process's device,
        see :mod:`loop_core.device`); the model is moved there.
    :return: the final :class:`TrainState` (history of losses and validation mAP per epoch).
        ``model`` holds the trained weights in one process; with ``cfg.processes`` > 1 the
        ranks train copies of it, and the weights are those of ``out_dir``'s checkpoints.
    """
    from tqdm.auto import tqdm

    if cfg.processes > 1 and int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return _fit_processes(model, wrapper, dataset, cfg, out_dir, meta, seed, resume, progress,
                              log, extras, device)
    device = training_device(device)
    rank, world = distributed_setup(device)
    amp = devices.resolve_amp(cfg.amp, device)
    seed_everything(seed + rank)
    out_dir = Path(out_dir)
    state = TrainState()
    model.to(device)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # one camera: the same input size every step
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scaler = torch.amp.GradScaler("cuda") if amp == "fp16" else None
    last = out_dir / CHECKPOINT_LAST
    if rank == 0:  # what a kill during a checkpoint write left behind (never a final name)
        for name in (CHECKPOINT_LAST, CHECKPOINT_BEST, "history.json", "meta.json"):
            remove_stale_temps(out_dir, name)
    note = contracts.training_note(model, device.type)
    if rank == 0 and note and not (resume and last.is_file()):
        log(f"WARNING: {note}")
    init = (meta.get("detector") or {}).get("init_weights")
    if rank == 0 and init and not (resume and last.is_file()):
        log(f"detector.init_weights={init}: the detector starts from those weights "
            f"(detector.init_weights=null: from random weights)")
    if resume and last.is_file():
        ckpt = read_resume_checkpoint(last, meta)
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])  # its state follows the parameters' device
        state = TrainState(**ckpt["state"])
        torch.set_rng_state(ckpt["torch_rng"])
        if device.type == "cuda" and "cuda_rng" in ckpt:
            torch.cuda.set_rng_state(ckpt["cuda_rng"], device)
        if scaler is not None and "scaler" in ckpt:
            scaler.load_state_dict(ckpt["scaler"])
        if rank == 0:
            log(f"resumed from {last} after epoch {state.epoch} (step {state.step})")
    train_items, val_items = split_frames(dataset, cfg.val_fraction, cfg.val_max_frames)
    if cfg.epochs == "auto":
        cfg = replace(cfg, epochs=resolve_epochs(cfg, len(train_items)))
        if rank == 0 and state.epoch < cfg.epochs:
            log(f"epochs auto: {cfg.epochs} epochs of {len(train_items)} training frames "
                f"(train.auto_images={cfg.auto_images} samples, within {list(cfg.auto_epochs)})")
    if state.epoch >= cfg.epochs:
        return state
    # what a weak model's warning needs to advise (loop_core.model_health)
    meta["schedule"] = {"epochs": cfg.epochs, "train_frames": len(train_items),
                        "val_frames": len(val_items)}
    modes = training_shape_modes(dataset, train_items)
    meta["shape_modes"] = modes.to_state()
    wrapper.shape_modes = modes  # validation decodes as the saved model will
    if rank == 0 and state.epoch == 0:
        log_shape_modes(modes, dataset.classes, log)
    scenes = scene_count(train_items)
    aug = augment_config(cfg.augment, scenes) if cfg.augment is not None else None
    if rank == 0 and aug is not None and cfg.augment.get("background_prob") == "auto":
        log(f"train.augment.background_prob auto: {aug.background_prob} (training frames of "
            f"{scenes} scene(s))")
    samples = DetectionSamples(dataset, train_items, wrapper, aug, seed, cfg.visibility_threshold)
    loader, workers, pinned = make_loader(samples, cfg, seed, device, rank, world)
    meta["trained_on"] = {**devices.info(device), "amp": amp, "processes": world,
                          "num_workers": workers}
    net = model
    if world > 1:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=True)
    total_steps = cfg.epochs * len(loader)
    budget_s = 60.0 * cfg.time_budget_min if cfg.time_budget_min else math.inf
    first_step, paced = state.step, None  # the pace check of pace_warning, once a run

    if rank == 0:
        log(f"device {devices.describe(device)}; precision "
            f"{'float32' if amp == 'off' else amp + ' autocast' + (' + grad scaler' if scaler else '')}; "
            f"{workers} data-loading worker(s)" + (", pinned memory" if pinned else "")
            + (f"; {world} processes ({'nccl' if device.type == 'cuda' else 'gloo'})"
               if world > 1 else ""))
    # The paper freezes an ImageNet backbone while the new head settles; a backbone that starts
    # from random weights has nothing to protect, so it trains from the first step.
    if rank == 0 and cfg.schedule_on == "steps":
        cap = f"; the clock ({cfg.time_budget_min} min) is only a safety cap" if cfg.time_budget_min else ""
        log(f"fixed amount of work: {cfg.epochs} epochs of {len(loader)} batches{cap}")
    freeze = cfg.freeze_backbone_epochs if contracts.backbone_is_pretrained(model) else 0
    if freeze < cfg.freeze_backbone_epochs and rank == 0:
        start = ("LOOP's own init_weights, trained on other parts" if init else "random weights")
        log(f"backbone starts from {start}: not frozen (freeze_backbone_epochs applies to "
            "ImageNet-pretrained backbones)")
    for epoch in range(state.epoch, cfg.epochs):
        frozen = epoch < freeze
        if world == 1:  # DDP needs a fixed set of trainable parameters: it drops their grads instead
            _set_backbone_trainable(model, not frozen)
        samples.set_epoch(epoch)
        # The order is a function of (seed, epoch): a resumed run shuffles as the uninterrupted one.
        loader.sampler.set_epoch(epoch)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        model.train()
        sums: dict[str, float] = {}
        # a bar beside the loader, not around it: tqdm.auto would make (and drop) an iterator of
        # it, which starts and stops the workers once more
        bar = tqdm(total=len(loader),
                   desc=f"epoch {epoch + 1}/{cfg.epochs}" + (" (backbone frozen)" if frozen else ""),
                   disable=not progress or rank != 0, leave=False, dynamic_ncols=True)
        started = time.perf_counter()
        out_of_time, seen = False, 0
        for images, targets in loader:
            if paced is None and state.step - first_step == PACE_SKIP:
                paced = (time.perf_counter(), state.step)  # the pace from here (warmed up)
            factor = _lr_factor(cfg, state, total_steps)
            for group in optimizer.param_groups:
                group["lr"] = cfg.lr * factor
            images, targets = devices.to_device(images, targets, device)
            with devices.autocast(amp, device):
                losses = net(images, targets)
            loss = sum(losses.values())
            # one read-back per step: the total and each term (a GPU is synchronised once)
            values = torch.cat([loss.detach().float().reshape(-1)]
                               + [v.detach().float().reshape(-1) for v in losses.values()]).tolist()
            if not all(math.isfinite(v) for v in values):
                hint = (f" (mixed precision {amp}: try train.amp=off, or bf16 where the card has it)"
                        if amp != "off" else "")
                raise FloatingPointError(f"non-finite loss at epoch {epoch + 1}, step {state.step}: "
                                         f"{dict(zip(losses, values[1:]))}{hint}")
            optimizer.zero_grad(set_to_none=True)
            if scaler is not None:
                scaler.scale(loss).backward()
            else:
                loss.backward()
            if world > 1 and frozen:
                _drop_backbone_grads(model)
            if scaler is not None:
                scaler.unscale_(optimizer)  # clip the true gradients
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            if scaler is not None:
                scaler.step(optimizer)  # skipped when the scaled gradients overflowed
                scaler.update()
            else:
                optimizer.step()
            state.step += 1
            seen += len(images)
            for k, v in zip(losses, values[1:]):
                sums[k] = sums.get(k, 0.0) + v
            bar.update(1)
            bar.set_postfix(loss=f"{values[0]:.3f}", lr=f"{cfg.lr * factor:.1e}")
            if paced and paced[1] >= 0 and rank == 0:
                timed, since = state.step - paced[1], time.perf_counter() - paced[0]
                if timed >= PACE_STEPS or (timed >= 2 and since >= 0.2 * budget_s):
                    elapsed = state.elapsed_s + time.perf_counter() - started
                    warning = pace_warning(cfg, timed, since, total_steps, state.step, elapsed,
                                           cfg.batch_size * world)
                    if warning:
                        log(warning)
                    paced = (0.0, -1)  # once a run
            over = state.elapsed_s + time.perf_counter() - started > budget_s
            if world > 1:  # the ranks stop together, or one would wait for the other for ever
                over = _any_rank(over, device)
            if over:
                out_of_time = True
                break
        bar.close()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if out_of_time and cfg.schedule_on == "steps":
            # A fixed amount of work cut by its safety cap: the part of this epoch is not kept, so
            # the checkpoints stay those of the last whole epoch and a resumed run (a larger cap,
            # a free machine) does this epoch again in full, as the uninterrupted run does.
            state.capped = True
            if rank == 0:
                log(f"WARNING: the safety cap of {cfg.time_budget_min} min stopped training during "
                    f"epoch {epoch + 1} of {cfg.epochs}: the work is not done, and the checkpoints "
                    f"are those of epoch {state.epoch}; run the same command again with a larger "
                    f"train.time_budget_min (or on a free machine) and it resumes from there")
            break
        epoch_s = time.perf_counter() - started
        state.elapsed_s += epoch_s
        state.epoch = epoch + 1
        batches = max(1, -(-seen // cfg.batch_size))
        record = {"epoch": state.epoch, "steps": state.step, "elapsed_s": round(state.elapsed_s, 1),
                  "images_per_s": round(seen * world / max(epoch_s, 1e-9), 2),  # all ranks'
                  "losses": {k: v / batches for k, v in sums.items()}}
        if device.type == "cuda":
            record["gpu_mem_mib"] = devices.peak_memory_mib(device)
        result = None
        if val_items:  # every rank predicts its share of the frames, rank 0 scores them
            result = validate(model, wrapper, dataset, val_items, cfg.visibility_threshold,
                              rank=rank, world=world)
        if rank == 0:
            if result is not None:
                if result["mAP"] is not None:  # None when no validation frame has a part
                    record["val_mAP"] = float(result["mAP"])
                    _store_score_threshold(meta, record, result)
            state.history.append(record)
            _save(out_dir, model, optimizer, state, meta, record.get("val_mAP"), extras, scaler)
            log(f"epoch {state.epoch}/{cfg.epochs}: "
                + ", ".join(f"{k} {v:.3f}" for k, v in record["losses"].items())
                + (f", val mAP {record['val_mAP']:.3f}" if "val_mAP" in record else "")
                + (f", val F {record['val_fscore']:.3f} at score >= {record['val_score_threshold']:g}"
                   if "val_fscore" in record else "")
                + f" ({record['images_per_s']:.1f} img/s, {state.elapsed_s / 60:.1f} min"
                + (f", {record['gpu_mem_mib']:.0f} MiB GPU" if "gpu_mem_mib" in record else "")
                + ")")
        if out_of_time:
            if rank == 0:
                log(f"time budget of {cfg.time_budget_min} min reached after epoch {state.epoch}")
            break
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
    return state


def pace_warning(cfg: TrainConfig, steps_timed: int, seconds: float, total_steps: int,
                 steps_done: int, elapsed_s: float, images_per_step: float) -> str | None:
    """The warning for a run that cannot do its work in its time (``None`` when it can): from
    the pace of its first steps (``steps_timed`` steps in ``seconds``), the time the rest of
    its ``total_steps`` needs, against ``cfg.time_budget_min`` (the budget it is given, or the
    safety cap of a fixed amount of work). Says at which epoch it will stop and what helps."""
    if not cfg.time_budget_min or steps_timed <= 0 or seconds <= 0:
        return None
    per_step = seconds / steps_timed
    need_s = elapsed_s + per_step * max(0, total_steps - steps_done)
    budget_s = 60.0 * cfg.time_budget_min
    if need_s <= 1.5 * budget_s:
        return None
    steps_per_epoch = max(1, total_steps // max(1, cfg.epochs))
    reach = min(cfg.epochs,
                (steps_done + max(0.0, budget_s - elapsed_s) / per_step) / steps_per_epoch)
    cut = ("the schedule follows the clock, so it ends as a model trained on"
           if cfg.schedule_on == "time" else "its safety cap stops it at")
    return (f"WARNING: at {images_per_step / per_step:.1f} images/s, this run's {cfg.epochs} "
            f"epochs need about {need_s / 60:.0f} min, {need_s / budget_s:.1f}x its "
            f"train.time_budget_min of {cfg.time_budget_min:g}: {cut} about {reach:.1f} of "
            f"{cfg.epochs} epochs, and the model will be weak. This detector is too slow for "
            f"this device at this size: on a CPU train yolov3_tiny (the CPU detector), on a GPU "
            f"train=gpu, or give it the time (train.time_budget_min={need_s / 60 * 1.1:.0f}).")


def _any_rank(flag: bool, device: torch.device) -> bool:
    """Whether ``flag`` is set on any rank (one tiny all-reduce)."""
    import torch.distributed as dist

    value = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item() > 0)


def _free_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _fit_processes(model, wrapper, dataset, cfg: TrainConfig, out_dir, meta, seed, resume,
                   progress, log, extras, device) -> TrainState:
    """:func:`fit` in ``cfg.processes`` processes on this machine's CPU (``train.processes``).

    Each process is a rank of a gloo group, as under ``torchrun``, started fresh (``spawn``:
    OpenCV's thread pool does not survive a fork), on ``CPUs / processes`` torch and OpenCV
    threads, with ``batch_size / processes`` images per step; the ranks share the validation
    frames (:func:`validate`), rank 0 scores them, writes the checkpoints and reports. This
    process waits for them and returns rank 0's final state; the ranks die with it.
    """
    import pickle

    import torch.multiprocessing as mp

    spec = devices.parse(device) if device is not None else devices.default_spec()
    if spec != "cpu" and (spec != "auto" or torch.cuda.is_available()):
        raise ConfigError(f"train.processes={cfg.processes} trains on the CPU (device={spec}); "
                          f"for several GPUs use torchrun --nproc-per-node N (docs/gpu.md)")
    n = cfg.processes
    share = TrainConfig(**{**asdict(cfg), "processes": 1, "batch_size": cfg.batch_size // n})
    threads = max(1, (os.cpu_count() or n) // n)
    try:
        pickle.dumps(log)
    except Exception:  # a closure: the ranks print instead
        log = print
    context = mp.get_context("spawn")
    queue = context.SimpleQueue()
    log(f"training in {n} processes of {threads} thread(s), {share.batch_size} images per "
        f"process and step (train.processes)")
    try:
        mp.start_processes(_rank_main, nprocs=n, join=True, start_method="spawn",
                           args=(n, _free_port(), threads, queue, model, wrapper, dataset, share,
                                 str(out_dir), meta, seed, resume, progress, log, extras,
                                 os.getpid()))
    except mp.ProcessRaisedException:
        # a rank's user error (a full disk, a file it read) is this command's: one line
        while not queue.empty():
            got = queue.get()
            if "user_error" in got:
                raise UserError(got["user_error"]) from None
        raise
    except RuntimeError as exc:  # the model's tensors go to the ranks through shared memory
        if "File too large" not in str(exc) and "No space left" not in str(exc):
            raise
        raise UserError(f"train.processes={n}: the model cannot be shared with the ranks "
                        f"({str(exc).strip()}): free /dev/shm or raise the file size limit "
                        f"(ulimit -f), or train in one process (train.processes=1)") from None
    return TrainState(**queue.get())


def _rank_main(rank: int, world: int, port: int, threads: int, queue, model, wrapper, dataset,
               cfg, out_dir, meta, seed, resume, progress, log, extras, parent_pid) -> None:
    """One process of :func:`_fit_processes`; it ends when the process that started it dies
    (``kill -9`` included: :func:`loop_core.processes.die_with_parent`), so no rank goes on
    writing ``out`` beside a rerun."""
    import torch.distributed as dist

    from loop_core.processes import die_with_parent

    die_with_parent(parent_pid)
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "LOCAL_WORLD_SIZE": str(world)})
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    model = own_copy(model)
    try:
        state = fit(model, wrapper, dataset, cfg, out_dir, meta, seed=seed, resume=resume,
                    progress=progress, log=log, extras=extras, device="cpu")
        if rank == 0:
            queue.put(asdict(state))
    except UserError as exc:  # told to the parent, which prints it as one line
        queue.put({"user_error": str(exc)})
        raise
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def own_copy(model: torch.nn.Module) -> torch.nn.Module:
    """``model`` with weights and buffers of this process's own.

    A rank of :func:`_fit_processes` gets its arguments through ``torch.multiprocessing``, which
    moves every tensor into shared memory: all the ranks' models are then one copy of the
    weights, and every rank's optimizer applies its update to it, racing with the others (each
    step applied up to ``processes`` times, differently from run to run). Each rank therefore
    trains its own copy."""
    own = copy.deepcopy(model)
    shared = [name for name, t in [*own.named_parameters(), *own.named_buffers()] if t.is_shared()]
    if shared:
        raise RuntimeError(f"a rank's copy of the model still shares {shared[:3]} with the others")
    return own


def build_training(dataset: Dataset, detector_cfg, codec_cfg, wrapper_cfg, train_cfg):
    """``(codec, wrapper, TrainConfig, model)`` of a training run from its configs, as
    :func:`train_model` trains them (and ``bench/bench_train.py`` times them): the detector
    prepared on the dataset (YOLOv3's anchors by k-means on the training AABBs). Seed first
    (:func:`seed_everything`) for the run's initial weights."""
    from loop_core.model_io import (build_detector, make_codec, make_wrapper, to_plain,
                                    training_boxes_wh)

    codec = make_codec(dataset.classes, codec_cfg)
    wrapper = make_wrapper(dataset.classes, codec, wrapper_cfg)
    cfg = train_cfg if isinstance(train_cfg, TrainConfig) else TrainConfig.from_mapping(
        to_plain(train_cfg))
    model = build_detector(detector_cfg, codec)
    if contracts.has_prepare(model):
        contracts.prepare(model, training_boxes_wh(dataset, wrapper, cfg.visibility_threshold))
    return codec, wrapper, cfg, model


def train_model(dataset: Dataset, detector_cfg, codec_cfg, wrapper_cfg, train_cfg, out_dir,
                seed: int = 0, resume: bool = False, progress: bool = True,
                log: Callable[[str], None] = print, preset: str | None = None,
                device=None) -> TrainState:
    """Build the plugin's detector, codec and wrapper from configs and :func:`fit` it.

    :param device: where to train (``auto``, ``cpu``, ``cuda``, ``cuda:N``; default: the
        process's device, :mod:`loop_core.device`).

    :param preset: the detector preset the user picked (``yolov3_tiny``), named in the log and
        stored in the checkpoint's meta (``detector_preset``); default: the plugin's name.

    A finished run (``out_dir/done.json``) is not trained again when ``resume`` is set: its
    state is returned as it is, so a rerun of a comparison skips finished models. A fixed amount
    of work cut by its safety cap (``state.capped``) is not finished: no ``done.json``, and a
    rerun with ``resume`` continues it from its last whole epoch.
    """
    from loop_core.model_io import make_meta

    out_dir = Path(out_dir)
    done = out_dir / "done.json"
    if resume and done.is_file():
        fix = "remove it (resume=true then continues from last.ckpt)"
        try:
            state = TrainState(**read_record(done, fix))
        except TypeError as exc:  # other keys than a TrainState's
            raise RecordError(f"{done}: not the finished run's state LOOP writes ({exc}): "
                              f"{fix}") from None
        log(f"{out_dir}: already trained ({state.epoch} epochs); skipped")
        return state
    seed_everything(seed)
    codec, wrapper, cfg, model = build_training(dataset, detector_cfg, codec_cfg, wrapper_cfg,
                                                train_cfg)
    meta = make_meta(detector_cfg, codec, dataset.classes, wrapper)
    plugin = meta["detector"]["name"]
    meta["detector_preset"] = preset or plugin
    name = plugin if meta["detector_preset"] == plugin else f"{preset} (plugin {plugin})"
    log(f"training {name} x LOOP_{codec.step_deg:g} ({codec.num_expanded} "
        f"expanded classes) on {len(dataset.scenes)} scenes, "
        f"{sum(len(s) for s in dataset.scenes)} frames -> {out_dir}")
    extras = {}
    pose = learn_pose_stage(dataset, wrapper, cfg, log)
    if pose is not None:
        extras["pose"] = pose
    state = fit(model, wrapper, dataset, cfg, out_dir, meta, seed=seed, resume=resume,
                progress=progress, log=log, extras=extras, device=device)
    if int(os.environ.get("RANK", "0")) == 0 and not state.capped:  # a capped run is not done
        # the box stage, then the views: the pose check and the threshold then measure the
        # model as it runs
        learn_box_stage(out_dir, dataset, cfg, log, device=device, seed=seed, progress=progress)
        check_views(out_dir, dataset, cfg, log, device=device)
        # the validation parts on new tables, made once for both
        views = other_table_views(dataset, cfg, seed) if (
            cfg.pose_check and cfg.pose_check_other_tables and pose is not None) or \
            cfg.threshold == "other_tables" else None
        check_pose_stage(out_dir, dataset, cfg, log, device=device, seed=seed, views=views)
        if cfg.threshold == "other_tables":
            threshold_on_other_tables(out_dir, dataset, cfg, seed, log, device=device,
                                      views=views)
        atomic_write_json(done, asdict(state))
    return state


def check_views(out_dir: str | Path, dataset: Dataset, cfg: TrainConfig,
                log: Callable[[str], None] = print, device=None) -> dict | None:
    """The wrapper's views of ``out_dir/best.ckpt`` measured on the validation frames: the
    detector's mAP without the pose stage on each frame alone and with the views. When they add
    less than ``train.views_min_gain``, the checkpoint's wrapper runs on the frame alone
    (``meta["wrapper"]["views"] = []``). ``meta["views_check"]`` keeps the record
    (:func:`loop_core.views_check.record`), which a rerun measures again with the same views.
    Returns it; ``None`` without ``train.views_check``, views or validation frames."""
    from loop_core.model_io import load_model, read_checkpoint
    from loop_core.views_check import record as views_record, summary

    best = Path(out_dir) / CHECKPOINT_BEST
    if not cfg.views_check or not best.is_file():
        return None
    _, val_items = split_frames(dataset, cfg.val_fraction, cfg.val_max_frames)
    if not val_items:
        return None
    ckpt = read_checkpoint(best)
    model, wrapper, _ = load_model(best, device=device)
    views = tuple(wrapper.config.views) or tuple((ckpt["meta"].get("views_check") or {})
                                                 .get("views", ()))
    if not views:
        return None
    frames = [dataset.scenes[si].frames[fi].visible(cfg.visibility_threshold)
              for si, fi in val_items]
    images = [read_image(dataset.image_path(f)) for f in frames]
    maps = [score_frames(dataset, wrapper, frames, predict_oriented(
        model, wrapper, images, cfg.batch_size, refine=False, views=seen))["mAP"]
        for seen in ((), views)]
    record = views_record(views, maps[0], maps[1], len(frames), cfg.views_min_gain)
    meta = {**ckpt["meta"], "views_check": record}
    meta["wrapper"] = {**meta["wrapper"], "views": list(views) if record["kept"] else []}
    ckpt["meta"] = meta
    atomic_save_torch(ckpt, best)
    log(summary(record))
    return record


def learn_box_stage(out_dir: str | Path, dataset: Dataset, cfg: TrainConfig,
                    log: Callable[[str], None] = print, device=None, seed: int = 0,
                    progress: bool = True) -> dict | None:
    """The box stage of ``out_dir/best.ckpt`` (:mod:`loop_core.box_stage`) learnt from the
    training frames' labels (``train.box_stage_samples`` crops; the scenes in equal shares with
    ``train.scene_balance``), then checked on the validation frames: the detector's mAP without
    the pose stage, with the checkpoint's views, with its own boxes and with the stage's. The
    checkpoint keeps the stage (``ckpt["boxes"]``), switched off (``wrapper.boxes.enabled:
    false``) when it adds less than ``train.box_stage_min_gain``; ``meta["box_check"]`` keeps
    the record (:func:`loop_core.box_stage.check.record`). A rerun learns it again. Returns the
    record; ``None`` without ``train.box_stage``."""
    from loop_core.box_stage import BoxStage, LearnConfig, learn_box_net
    from loop_core.box_stage.check import record as box_record, summary
    from loop_core.model_io import load_model, read_checkpoint

    best = Path(out_dir) / CHECKPOINT_BEST
    if not cfg.box_stage or not best.is_file():
        return None
    train_items, val_items = split_frames(dataset, cfg.val_fraction, cfg.val_max_frames)
    frames = [dataset.scenes[si].frames[fi].visible(cfg.visibility_threshold)
              for si, fi in train_items]
    net, learnt = learn_box_net(frames, [si for si, _ in train_items],
                                lambda frame: read_image(dataset.image_path(frame)),
                                LearnConfig(samples=cfg.box_stage_samples),
                                balance=cfg.scene_balance, seed=seed, log=log, progress=progress,
                                device=devices.resolve(device), num_classes=dataset.num_classes)
    stage = BoxStage(net, record=learnt)
    maps = (None, None)
    if val_items:
        model, wrapper, _ = load_model(best, device=device)
        wrapper.boxes = None  # the detector's own boxes (a rerun's checkpoint has a stage)
        frames = [dataset.scenes[si].frames[fi].visible(cfg.visibility_threshold)
                  for si, fi in val_items]
        images = [read_image(dataset.image_path(f)) for f in frames]
        own = predict_oriented(model, wrapper, images, cfg.batch_size, refine=False)
        wrapper.boxes = stage
        moved = [wrapper.move_boxes(pred, image) for pred, image in zip(own, images)]
        maps = tuple(score_frames(dataset, wrapper, frames, preds)["mAP"] for preds in (own, moved))
    record = box_record(*maps, len(val_items), cfg.box_stage_min_gain, learnt)
    ckpt = read_checkpoint(best)
    meta = {**ckpt["meta"], "box_check": record}
    meta["wrapper"] = {**meta["wrapper"], "boxes": {**dict(meta["wrapper"].get("boxes") or {}),
                                                    "enabled": record["kept"]}}
    ckpt["meta"] = meta
    ckpt["boxes"] = stage.to("cpu").state()
    atomic_save_torch(ckpt, best)
    log(summary(record))
    return record


def check_pose_stage(out_dir: str | Path, dataset: Dataset, cfg: TrainConfig,
                     log: Callable[[str], None] = print, device=None, seed: int = 0,
                     views: list[tuple] | None = None) -> dict | None:
    """The pose stage of ``out_dir/best.ckpt`` checked part by part (:mod:`loop_core.pose.check`)
    on the validation frames and, with ``train.pose_check_other_tables``, on their parts moved
    onto new tables (:func:`other_table_views`): the parts whose usable AP it costs on either (by
    ``pose.check.TOLERANCE`` on the first, by the fraction ``OTHER_TABLES_TOLERANCE`` of it on
    the second) are switched off in the checkpoint (its ``pose`` entry's ``off``), and
    ``meta["pose_check"]`` records the check (with ``fits``: per part, how many of its confident
    detections the stage fitted and accepted, :mod:`loop_core.pose.shift`). Returns that
    record; ``None`` without ``train.pose_check``, a pose stage or validation frames. ``views``: those moved views when
    the caller has made them (``None``: made here). One run of the detector serves both ways."""
    from loop_core.model_io import load_model, read_checkpoint
    from loop_core.other_tables import score_views
    from loop_core.pose.check import parts_off, parts_off_on_other_tables, report, summary
    from loop_core.pose.shift import counts_record, fit_counts

    best = Path(out_dir) / CHECKPOINT_BEST
    if not cfg.pose_check or not best.is_file():
        return None
    ckpt = read_checkpoint(best)
    _, val_items = split_frames(dataset, cfg.val_fraction, cfg.val_max_frames)
    if ckpt.get("pose") is None or not val_items:
        return None
    model, wrapper, _ = load_model(best, device=device)
    if not wrapper.refines_poses:
        return None
    wrapper.pose.off = frozenset()  # every part measured
    frames = [dataset.scenes[si].frames[fi].visible(cfg.visibility_threshold)
              for si, fi in val_items]
    both = predict_oriented_ways(model, wrapper, (read_image(dataset.image_path(f))
                                                  for f in frames), cfg.batch_size)
    results = {refine: score_frames(dataset, wrapper, frames, preds)
               for refine, preds in both.items()}
    # how often the stage accepts its fits of each part's confident detections here: what
    # loop predict compares the new images' share with (loop_core.pose.shift)
    confident = wrapper.pose.config.keep_score
    fits = counts_record(fit_counts(both[True], dataset.num_classes, confident),
                         dataset.class_names, confident)
    off_validation, moved, off_moved = parts_off(results[True], results[False]), None, []
    if cfg.pose_check_other_tables and views is None:
        views = other_table_views(dataset, cfg, seed)
    if cfg.pose_check_other_tables and views:
        both = predict_oriented_ways(model, wrapper, [v[0] for v in views], cfg.batch_size)
        moved = tuple(score_views(both[refine], views, dataset.num_classes,
                                  wrapper.codec.symmetry, dataset.class_names)
                      for refine in (True, False))
        off_moved = parts_off_on_other_tables(*moved)
    off = sorted(set(off_validation) | set(off_moved))
    record = report(results[True], results[False], off_validation, dataset.class_names, moved,
                    off_moved)
    record["fits"] = fits
    ckpt["pose"] = {**ckpt["pose"], "off": off}
    ckpt["meta"] = {**ckpt["meta"], "pose_check": record}
    atomic_save_torch(ckpt, best)
    log(summary(record))
    return record


def other_table_views(dataset: Dataset, cfg: TrainConfig, seed: int = 0) -> list[tuple]:
    """The validation frames' whole parts moved onto new tables (:func:`loop_core.other_tables.
    moved_views` with the training's own ``train.augment`` tables, cut and light, seeded by
    ``seed``); ``[]`` without validation frames."""
    from loop_core.other_tables import moved_views

    train_items, val_items = split_frames(dataset, cfg.val_fraction, cfg.val_max_frames)
    if not val_items:
        return []
    augment = augment_config(cfg.augment, scene_count(train_items))
    return moved_views(dataset, val_items, augment, read_image, seed)


def threshold_on_other_tables(out_dir: str | Path, dataset: Dataset, cfg: TrainConfig,
                              seed: int = 0, log: Callable[[str], None] = print,
                              device=None, views: list[tuple] | None = None) -> dict | None:
    """The score threshold of ``out_dir/best.ckpt`` chosen on the validation frames' whole
    parts moved onto new tables (:func:`other_table_views`: the training's own
    ``train.augment`` tables, cut and light; two views a frame), the F-best there, as
    ``meta["score_threshold"]`` (``source: other tables``; the training tables' threshold kept
    as ``training_tables``). Returns that record; ``None`` without validation frames or a part
    found right. ``views``: those views when the caller has made them (``None``: made here)."""
    from loop_core.evaluation import best_score_threshold
    from loop_core.model_io import load_model, read_checkpoint
    from loop_core.other_tables import scored_views

    best = Path(out_dir) / CHECKPOINT_BEST
    if not best.is_file():
        return None
    views = other_table_views(dataset, cfg, seed) if views is None else views
    if not views:
        return None
    model, wrapper, _ = load_model(best, device=device)
    result = scored_views(lambda images: predict_oriented(model, wrapper, images, cfg.batch_size),
                          views, dataset.num_classes, wrapper.codec.symmetry, dataset.class_names)
    chosen = best_score_threshold(result)
    if chosen is None:
        log("threshold on other tables: no part found right on the validation frames moved onto "
            "new tables; the training tables' threshold is kept")
        return None
    ckpt = read_checkpoint(best)
    prior = dict(ckpt["meta"].get("score_threshold") or {})
    # chosen here before (a rerun of the end of training): the training tables' one is kept
    same = dict(prior.get("training_tables") or {}) if prior.get("source") == "other tables" \
        else prior
    record = {"value": chosen["score_threshold"], "epoch": prior.get("epoch"),
              "source": "other tables", "views": len(views),
              **{k: round(chosen[k], 4) for k in ("fscore", "precision", "recall")},
              "training_tables": {k: same[k] for k in ("value", "fscore", "precision", "recall")
                                  if k in same}}
    ckpt["meta"] = {**ckpt["meta"], "score_threshold": record}
    atomic_save_torch(ckpt, best)
    log(f"threshold on other tables: score >= {record['value']:g} (F {record['fscore']:.3f} on "
        f"{len(views)} views of the validation frames' parts on new tables; on the training "
        f"tables score >= {same.get('value', float('nan')):g}, F "
        f"{same.get('fscore', float('nan')):.3f})")
    return record


def learn_pose_stage(dataset: Dataset, wrapper: LoopWrapper, cfg: TrainConfig,
                     log: Callable[[str], None] = print) -> dict | None:
    """The pose stage's templates (a checkpoint's ``pose`` entry) learnt from the training
    frames' labels, or ``None`` when ``wrapper.pose.enabled`` is false."""
    from loop_core.pose.stage import PoseConfig, learn_refiner

    pose_cfg = PoseConfig.from_mapping(wrapper.config.pose)
    if not pose_cfg.enabled:
        return None
    started = time.perf_counter()
    train_items, _ = split_frames(dataset, cfg.val_fraction, cfg.val_max_frames)
    refiner = learn_refiner(dataset, train_items, pose_cfg, log=log)
    made = sum(t is not None for t in refiner.templates)
    log(f"pose stage: {made}/{len(refiner.templates)} part templates learnt from the training "
        f"labels in {time.perf_counter() - started:.1f} s")
    return refiner.state()


def add_to_checkpoint(checkpoint, dataset, out=None, config=None, log=print):
    """Learn the pose stage for a checkpoint trained without one (an older LOOP, or
    ``wrapper.pose.enabled=false`` at training) from ``dataset`` (its training data: the
    frames of its training split, as ``loop train`` uses them), and write the checkpoint with it
    to ``out`` (default: in place, atomically). Returns the output path.

    :param config: pose options over the checkpoint's own ``wrapper.pose``.
    """
    from loop_core.model_io import read_checkpoint
    from loop_core.pose.stage import learn_refiner

    checkpoint = Path(checkpoint)
    ckpt = read_checkpoint(checkpoint)
    meta = ckpt["meta"]
    names = [c["name"] for c in meta["classes"]]
    if names != dataset.class_names:
        raise ValueError(f"{checkpoint}: its class table {names} is not the dataset's "
                         f"{dataset.class_names}")
    cfg = {**dict(meta["wrapper"].get("pose") or {}), **dict(config or {}), "enabled": True}
    train = TrainConfig()
    items, _ = split_frames(dataset, train.val_fraction, train.val_max_frames)
    ckpt["pose"] = learn_refiner(dataset, items, cfg, log=log).state()
    meta["wrapper"]["pose"] = cfg
    out = Path(out) if out is not None else checkpoint
    atomic_save_torch(ckpt, out)
    return out


def _store_score_threshold(meta: dict, record: dict, result: dict) -> None:
    """The validation's F-maximising score threshold, into the epoch's record and ``meta``
    (so every checkpoint carries the threshold of its own epoch: ``loop predict``'s default)."""
    from loop_core.evaluation import best_score_threshold

    best = best_score_threshold(result)
    if best is None:  # no part found right: no threshold is better than another
        meta.pop("score_threshold", None)
        return
    record["val_score_threshold"] = best["score_threshold"]
    record["val_fscore"] = round(best["fscore"], 4)
    meta["score_threshold"] = {"value": best["score_threshold"], "epoch": record["epoch"],
                               "source": "validation F-score",
                               **{k: round(best[k], 4) for k in ("fscore", "precision", "recall")}}


def _drop_backbone_grads(model) -> None:
    """Freeze the backbone under DDP: its gradients are dropped, so Adam leaves it untouched."""
    for p in contracts.backbone_parameters(model):
        p.grad = None


def plain(obj):
    """``obj`` with NumPy arrays and scalars turned into lists and Python numbers, so that a
    checkpoint holds only what ``torch.load(weights_only=True)`` accepts (tensors, dicts, lists,
    tuples, strings, numbers, booleans, None)."""
    if isinstance(obj, dict):
        return {plain(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(plain(v) for v in obj)
    if isinstance(obj, (np.ndarray, np.generic, Path)):
        return json_default(obj)
    return obj


#: The parts of ``meta`` that a resumed run must share with the checkpoint it resumes.
RESUME_KEYS = ("detector", "codec", "classes")


def read_resume_checkpoint(path: Path, meta: dict) -> dict:
    """``last.ckpt`` for a resume, refused (naming both) when it was trained with another
    detector, codec (angle step, symmetry) or class table than this run's ``meta``."""
    from loop_core.model_io import read_checkpoint

    ckpt = read_checkpoint(path, keys=("model", "meta", "optimizer", "state", "torch_rng"))
    mine, theirs = plain(meta), ckpt["meta"]
    for key in RESUME_KEYS:
        if key == "detector":
            a, b = (m.get("detector", {}).get("name") for m in (theirs, mine))
        else:
            a, b = theirs.get(key), mine.get(key)
        if a != b:
            if key == "classes":
                names = [[c.get("name") for c in x or []] for x in (a, b)]
                if names[0] != names[1]:
                    a, b = names
            raise CheckpointError(
                f"{path} was trained with {key} {a}, this run has {key} {b}: resuming would "
                f"mix two models (fix: resume=false with another out=, or the run's own config)")
    return ckpt


def _save(out_dir: Path, model, optimizer, state: TrainState, meta: dict, val_map,
          extras: dict | None = None, scaler=None) -> None:
    """Write ``best.ckpt`` (when this epoch is the best so far, or without validation) and then
    ``last.ckpt``, each atomically. ``state.best_map`` is updated before either is written and
    ``best.ckpt`` goes first, so after a kill at any point ``last.ckpt``'s ``best_map`` is never
    above the score of the ``best.ckpt`` on disk, and a resumed run never replaces a better one.

    Every tensor is written on the CPU (a model trained on a GPU loads on a machine without one);
    a CUDA run adds its CUDA generator's state (``cuda_rng``) and an fp16 run its gradient
    scaler's (``scaler``), for an exact resume."""
    is_best = val_map is None or val_map > state.best_map
    if val_map is not None and is_best:
        state.best_map = float(val_map)
    weights, moments = model.state_dict(), optimizer.state_dict()
    on = devices.model_device(model)
    if on.type != "cpu":
        weights, moments = devices.to_cpu(weights), devices.to_cpu(moments)
    ckpt = {**plain(extras or {}), "model": weights, "optimizer": moments,
            "state": plain(asdict(state)), "meta": plain(meta), "torch_rng": torch.get_rng_state()}
    if on.type == "cuda":
        ckpt["cuda_rng"] = torch.cuda.get_rng_state(on)
    if scaler is not None:
        ckpt["scaler"] = scaler.state_dict()
    if is_best:
        atomic_save_torch({k: v for k, v in ckpt.items() if k != "optimizer"},
                          out_dir / CHECKPOINT_BEST)
    atomic_save_torch(ckpt, out_dir / CHECKPOINT_LAST)
    atomic_write_json(out_dir / "history.json", state.history)
    atomic_write_json(out_dir / "meta.json", json.loads(json.dumps(meta, default=str)))

"""The box stage at prediction: each oriented detection moved onto its part.

A detector of axis-aligned boxes places an oriented box only as well as its AABB, its angle bin
and the class's shape allow; on photographs of thin tools the box lies loosely on the part (its
centre a fifth of the part's width off, its width 1.5x the part's, BENCHMARKS.md). The stage
crops the image in each detection's frame (:mod:`loop_core.box_stage.crops`), and a small
network (:class:`~loop_core.box_stage.net.BoxNet`, learnt from the labels by
:mod:`loop_core.box_stage.learn`) says where the part's box lies in the crop; the box moves
there (again from the new crop, ``iterations`` times in all: one by default, since each read
from a box already near the part moved it off again on the Rokey photographs, 0.850 test mAP
with one read, 0.828 with two, 0.704 with three, in the uint8 crops' version). With
``mirrors`` the crop is also read mirrored three ways and the four answers averaged. A network
with a class head also says which class the crop shows: each detection's score is multiplied
by ``p(its class | its crop) ** class_weight`` (on the Rokey photographs most false positives
are a part called by another class). Classes and which end is the head are kept; the pose
stage, when there is one, then refines the moved boxes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from loop_core.box_stage.crops import CROP_H, CROP_W, MIRROR_SIGNS, crops, decode
from loop_core.box_stage.net import DELTA_SCALE, BoxNet, normalise

STATE_VERSION = 1
#: The mirrored reads of a crop: the axes of a ``(N, 3, H, W)`` batch flipped, and the deltas'
#: signs for each.
MIRRORS = (((3,), MIRROR_SIGNS["x"]), ((2,), MIRROR_SIGNS["y"]), ((2, 3), MIRROR_SIGNS["xy"]))


@dataclass
class BoxConfig:
    """Options of the box stage (``conf/wrapper/default.yaml``, node ``boxes``).

    :param enabled: run the stage (when the model carries one: ``loop train`` with
        ``train.box_stage``, kept where it adds validation mAP).
    :param iterations: crops read per detection, each from the box the last one gave.
    :param mirrors: also read each crop mirrored left-right, top-bottom and both, and average.
    :param batch: crops per network call.
    :param min_score: detections scoring less keep the detector's boxes and scores (cost
        control; ``loop predict`` raises it to its threshold: the stage moves each box on its
        own and never raises a score, so the detections it outputs are the same).
    :param class_weight: the exponent of the crop's class probability in the rescoring (0: the
        scores are kept; a network without a class head keeps them too).
    """

    enabled: bool = True
    iterations: int = 1
    mirrors: bool = True
    batch: int = 64
    min_score: float = 0.0
    class_weight: float = 0.25

    @classmethod
    def from_mapping(cls, mapping) -> "BoxConfig":
        mapping = dict(mapping or {})
        unknown = sorted(set(mapping) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown box stage option(s) {unknown}; valid: "
                             f"{sorted(cls.__dataclass_fields__)}")
        config = cls(**mapping)
        if not isinstance(config.enabled, bool) or not isinstance(config.mirrors, bool):
            raise ValueError("boxes.enabled and boxes.mirrors are true or false")
        for key in ("iterations", "batch"):
            value = getattr(config, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"boxes.{key}={value!r}: expected a whole number >= 1")
        score = config.min_score
        if isinstance(score, bool) or not isinstance(score, (int, float)) or not 0 <= score <= 1:
            raise ValueError(f"boxes.min_score={score!r}: expected a score in [0, 1]")
        config.min_score = float(score)
        weight = config.class_weight
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not 0 <= weight <= 4:
            raise ValueError(f"boxes.class_weight={weight!r}: expected a number in [0, 4]")
        config.class_weight = float(weight)
        return config


class BoxStage:
    """A learnt :class:`BoxNet` and its options; :meth:`refine` moves one image's boxes."""

    def __init__(self, net: BoxNet, config: BoxConfig | dict | None = None,
                 record: dict | None = None):
        self.net = net.eval()
        self.config = config if isinstance(config, BoxConfig) else BoxConfig.from_mapping(config)
        self.record = dict(record or {})
        self._scale = np.asarray(DELTA_SCALE)

    @property
    def device(self) -> torch.device:
        return next(self.net.parameters()).device

    def to(self, device) -> "BoxStage":
        self.net.to(device)
        return self

    def state(self) -> dict:
        """What a checkpoint keeps (``ckpt["boxes"]``): tensors and plain values only."""
        return {"version": STATE_VERSION, "crop": [CROP_W, CROP_H],
                "classes": self.net.num_classes,
                "weights": {k: v.detach().cpu().clone() for k, v in self.net.state_dict().items()},
                "record": dict(self.record)}

    @classmethod
    def from_state(cls, state: dict, config=None) -> "BoxStage":
        """The stage of :meth:`state`'s dict (``ValueError`` naming what is wrong with it)."""
        problem = state_problem(state)
        if problem:
            raise ValueError(problem)
        net = BoxNet(int(state.get("classes", 0)))
        try:
            net.load_state_dict({k: torch.as_tensor(v) for k, v in state["weights"].items()})
        except RuntimeError as exc:
            raise ValueError(f"holds weights that are not the box stage's network: "
                             f"{str(exc).splitlines()[0][:200]}") from None
        for value in net.state_dict().values():
            if value.is_floating_point() and not torch.isfinite(value).all():
                raise ValueError("holds weights that are not finite")
        return cls(net, config, state.get("record"))

    def configured(self, config=None) -> "BoxStage":
        """This stage's network (shared, not copied) under other options."""
        return BoxStage(self.net, config, self.record)

    @property
    def num_classes(self) -> int:
        """The classes its class head tells apart (0: none)."""
        return self.net.num_classes

    @torch.inference_mode()
    def read(self, crop_batch: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """``(N, CROP_H, CROP_W, 3)`` float32 crops (:func:`~loop_core.box_stage.crops.crops`)
        -> ``(N, 5)`` deltas and ``(N, num_classes)`` class probabilities (``None`` without a
        class head), each the mean of the crop's mirrored reads with ``mirrors``."""
        n, k = len(crop_batch), self.num_classes
        deltas, probs = np.zeros((n, 5)), (np.zeros((n, k)) if k else None)
        step = self.config.batch
        ways = ((None, np.ones(5)),) + (MIRRORS if self.config.mirrors else ())
        for start in range(0, n, step):
            x = normalise(crop_batch[start:start + step]).to(self.device)
            for dims, signs in ways:
                out = self.net(x if dims is None else x.flip(dims)).double()
                deltas[start:start + step] += out[:, :5].cpu().numpy() * signs
                if k:
                    probs[start:start + step] += torch.softmax(out[:, 5:], 1).cpu().numpy()
        deltas *= self._scale / len(ways)
        return deltas, (None if probs is None else probs / len(ways))

    def refine(self, image: np.ndarray, obb: np.ndarray, cls: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray | None]:
        """``(H, W, 3)`` uint8 BGR image, ``(N, 5)`` boxes, ``(N,)`` classes -> ``(N, 5)``
        moved boxes and ``(N,)`` each one's class probability from its first crop (``None``
        without a class head). The heading's end is kept: a box is turned by under a quarter
        turn; a box without area or with a value that is not finite stays as it is (its
        probability 1)."""
        obb = np.asarray(obb, dtype=np.float64).reshape(-1, 5)
        cls = np.asarray(cls, dtype=np.int64).reshape(-1)
        image = np.asarray(image, dtype=np.float32)  # once for every read (crops are float)
        ok = (obb[:, 2] > 0) & (obb[:, 3] > 0) & np.isfinite(obb).all(axis=1)
        probs = np.ones(len(obb)) if self.num_classes else None
        if not ok.any():
            return obb, probs
        out = obb.copy()
        moved = obb[ok]
        for i in range(self.config.iterations):
            deltas, p = self.read(crops(image, moved))
            if i == 0 and p is not None:
                known = (cls[ok] >= 0) & (cls[ok] < self.num_classes)
                probs[np.flatnonzero(ok)[known]] = p[known, cls[ok][known]]
            moved = decode(moved, deltas)
        out[ok] = moved
        return out, probs

    def refine_boxes(self, image: np.ndarray, obb: np.ndarray) -> np.ndarray:
        """``(H, W, 3)`` uint8 BGR image, ``(N, 5)`` boxes -> ``(N, 5)`` moved boxes
        (:meth:`refine` without the classes)."""
        obb = np.asarray(obb, dtype=np.float64).reshape(-1, 5)
        return self.refine(image, obb, np.full(len(obb), -1))[0]


def state_problem(state) -> str | None:
    """What is wrong with a box stage's state as read from a file, or ``None``."""
    if not isinstance(state, dict):
        return f"is a {type(state).__name__}, not a mapping"
    if state.get("version") != STATE_VERSION:
        return f"has version {state.get('version')!r}, not {STATE_VERSION}"
    classes = state.get("classes", 0)
    if isinstance(classes, bool) or not isinstance(classes, int) or classes < 0:
        return f"has classes={classes!r}, not a whole number >= 0"
    if list(state.get("crop") or []) != [CROP_W, CROP_H]:
        return f"has crops of {state.get('crop')!r}, not {[CROP_W, CROP_H]}"
    if not isinstance(state.get("weights"), dict):
        return "has no weights"
    return None

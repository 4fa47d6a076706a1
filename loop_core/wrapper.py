"""The LOOP wrapper: turns any axis-aligned detector into an oriented one (paper sections 3.A-B).

* Targets: ``o2u`` maps each OBB to its AABB and expanded class (base class x angle bin).
* Outputs: NMS across **all bins of one base class** (the original code's per-expanded-class NMS
  let one part survive twice in neighbouring bins), then angle refinement: the score-weighted
  circular mean of the suppressed neighbours' angles within +-``refine_bins`` bins of the keeper,
  for sub-bin accuracy; then ``u2o`` rebuilds the OBB from the AABB, the angle and the class ratio.
* ``nms="per_expanded_class"`` reproduces the paper's behaviour (no refinement), for comparison.
* Box stage (``boxes``, when the model carries one and :meth:`LoopWrapper.decode` gets the
  image): every detection moved onto its part by a network reading the image in its frame
  (``loop_core.box_stage``), before the pose stage.
* Pose stage (``pose``, when the model carries templates and :meth:`LoopWrapper.decode` gets the
  image): every detection aligned to its part's template for a sub-pixel centre and a
  sub-degree heading that cannot stay flipped (``loop_core.pose``).

Only this module and ``loop_core.codec`` / ``loop_core.geometry`` touch angles; the detector
itself sees AABBs and expanded labels only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from loop_core.codec import AngleCodec, fit_obbs, fit_obbs_angles, fit_obbs_modes, o2u
from loop_core.geometry import greedy_nms
from loop_core.shape_modes import ShapeModes
from loop_core.views import check_views, fuse_views, obbs_from_view, view_image

NMS_MODES = ("per_base_class", "per_expanded_class")
SCORE_MODES = ("max", "noisy_or")


@dataclass
class WrapperConfig:
    """Options of the wrapper (``conf/wrapper/default.yaml``).

    :param nms: ``per_base_class`` (LOOP) or ``per_expanded_class`` (the paper's original code).
    :param nms_iou: IoU of AABBs above which a detection suppresses another.
    :param refine: refine the angle with the suppressed neighbours (only with ``per_base_class``).
    :param refine_bins: neighbours within this many bins (circularly) of the keeper take part.
    :param score_threshold: detections below this score are dropped before NMS.
    :param max_detections: at most this many oriented predictions per image.
    :param u2o: ``lsq`` or ``paper`` (see ``loop_core.codec.u2o``).
    :param score: ``max``: a kept detection keeps its own score; ``noisy_or``: it takes
        ``1 - prod(1 - s_i)`` over itself and the suppressed neighbours within ``refine_bins``
        (one part seen in several neighbouring bins is surer than any of its bins says).
    :param shape_modes: a class whose labelled boxes have several shapes (the model's
        ``meta["shape_modes"]``, :mod:`loop_core.shape_modes`) fits each box to the shape its
        AABB shows (:func:`loop_core.codec.fit_obbs_modes`); ``False``: one ratio per class, the
        class table's. Used with ``u2o: lsq`` only.
    :param box_angle: fit each box's heading to its AABB's extents as well as its shape
        (:func:`loop_core.codec.fit_obbs_angles`: within one angle step of the decoded heading,
        a prior of half a step); ``False``: the decoded heading is kept. Used with ``u2o: lsq``
        only. Off by default: on the demo it cost 0.01-0.02 mAP (docs/codec.md).
    :param views: the views of each frame the detector also sees (:mod:`loop_core.views`:
        ``rot90``, ``rot180``, ``rot270``, ``hflip``, ``vflip``); their boxes, mapped back, are
        fused with the frame's own before the pose stage (one detector run per view); empty:
        the frame alone. Run by :func:`loop_core.inference.predict_oriented` (every command's
        prediction); :meth:`LoopWrapper.decode` itself decodes one view.
    :param view_iou: OBB IoU above which two views' detections of one part are fused.
    :param boxes: :class:`loop_core.box_stage.BoxConfig` fields (the box stage).
    :param pose: :class:`loop_core.pose.PoseConfig` fields (the pose stage).
    """

    nms: str = "per_base_class"
    nms_iou: float = 0.5
    refine: bool = True
    refine_bins: int = 2
    score_threshold: float = 0.01
    max_detections: int = 100
    u2o: str = "lsq"
    score: str = "max"
    shape_modes: bool = True
    box_angle: bool = False
    views: tuple = ("rot90", "rot180", "rot270")
    view_iou: float = 0.4
    boxes: dict = field(default_factory=dict)
    pose: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.nms not in NMS_MODES:
            raise ValueError(f"wrapper.nms must be one of {NMS_MODES}, got {self.nms!r}")
        if self.score not in SCORE_MODES:
            raise ValueError(f"wrapper.score must be one of {SCORE_MODES}, got {self.score!r}")
        self.views = check_views(self.views)
        if not 0.0 <= float(self.view_iou) < 1.0:
            raise ValueError(f"wrapper.view_iou must be in [0, 1), got {self.view_iou!r}")
        from loop_core.box_stage.stage import BoxConfig
        from loop_core.pose.stage import PoseConfig

        self.boxes = dict(self.boxes or {})
        BoxConfig.from_mapping(self.boxes)  # a wrong box stage option is an error that names it
        self.pose = dict(self.pose or {})
        PoseConfig.from_mapping(self.pose)  # a wrong pose option is an error that names it


def circular_mean(angles: np.ndarray, weights: np.ndarray, period: float) -> float:
    """Weighted circular mean of ``angles`` (radians) modulo ``period`` (> 0), in ``[0, period)``."""
    phase = angles * (2.0 * np.pi / period)
    z = np.sum(weights * np.exp(1j * phase))
    return float(np.mod(np.angle(z), 2.0 * np.pi) * period / (2.0 * np.pi))


class LoopWrapper:
    """o2u for training targets, bin-aware NMS + refinement + u2o for detector outputs.

    :param codec: the :class:`loop_core.codec.AngleCodec` of the model.
    :param ratios: ``(num_classes,)`` class ratios ``w / h``.
    :param config: :class:`WrapperConfig` (or a mapping with its fields).
    :param shape_modes: the shapes of each class's training boxes (:class:`ShapeModes`;
        ``None``: the class ratios alone).
    """

    def __init__(self, codec: AngleCodec, ratios, config: WrapperConfig | dict | None = None,
                 shape_modes: ShapeModes | None = None):
        self.codec = codec
        self.ratios = np.asarray(ratios, dtype=np.float64)
        if isinstance(config, WrapperConfig):
            self.config = config
        else:
            self.config = WrapperConfig(**dict(config or {}))
        if len(self.ratios) != codec.num_classes:
            raise ValueError(f"{len(self.ratios)} ratios for a codec of {codec.num_classes} classes")
        self.shape_modes = shape_modes
        self.pose = None
        self.boxes = None

    @property
    def shape_modes(self) -> ShapeModes | None:
        """The classes' shapes that :meth:`decode` fits boxes to (``None``: the class ratios)."""
        return self._shape_modes

    @shape_modes.setter
    def shape_modes(self, modes: ShapeModes | None) -> None:
        if modes is not None and len(modes.ratios) != self.codec.num_classes:
            raise ValueError(f"shape modes of {len(modes.ratios)} classes for a codec of "
                             f"{self.codec.num_classes} classes")
        self._shape_modes = modes

    def attach_pose(self, state: dict | None) -> None:
        """Give the wrapper the pose stage of a model (a checkpoint's ``pose`` entry, see
        :func:`loop_core.pose.stage.templates_state`); ``None`` detaches it."""
        from loop_core.pose.stage import PoseRefiner

        self.pose = None if state is None else PoseRefiner.from_state(
            state, self.codec.symmetry, self.config.pose)

    def attach_boxes(self, state: dict | None) -> None:
        """Give the wrapper the box stage of a model (a checkpoint's ``boxes`` entry,
        :meth:`loop_core.box_stage.BoxStage.state`); ``None`` detaches it."""
        from loop_core.box_stage.stage import BoxStage

        self.boxes = None if state is None else BoxStage.from_state(state, self.config.boxes)

    @property
    def refines_boxes(self) -> bool:
        """Whether :meth:`decode` with an image runs the box stage."""
        return self.boxes is not None and self.boxes.config.enabled

    def move_boxes(self, pred: dict, image: np.ndarray | None) -> dict:
        """``pred`` (one image's oriented predictions) through the box stage, when ``image`` is
        given and the stage is attached and enabled: each box moved (its AABB and expanded
        class recomputed) and, with a class head, its score times ``p(class | crop) **
        boxes.class_weight``, sorted again; those scoring under ``boxes.min_score`` keep theirs.
        Else ``pred`` itself."""
        if image is None or not self.refines_boxes or len(pred["obb"]) == 0:
            return pred
        moves = np.asarray(pred["score"]) >= self.boxes.config.min_score
        if not moves.any():
            return pred
        obb = np.array(pred["obb"], dtype=np.float64)
        score = np.array(pred["score"], dtype=np.float64)
        obb[moves], probs = self.boxes.refine(image, obb[moves], np.asarray(pred["cls"])[moves])
        weight = self.boxes.config.class_weight
        if probs is not None and weight > 0:
            score[moves] *= np.clip(probs, 0.0, 1.0) ** weight
        aabb, expanded = o2u(obb, pred["cls"], self.codec)
        out = {**pred, "obb": obb, "score": score, "aabb": aabb, "expanded": expanded}
        order = np.argsort(-score, kind="stable")  # every per-detection array alike
        return {k: (v[order] if isinstance(v, np.ndarray) and v.ndim and len(v) == len(order)
                    else v) for k, v in out.items()}

    @property
    def refines_poses(self) -> bool:
        """Whether :meth:`decode` with an image runs the pose stage."""
        return self.pose is not None and self.pose.config.enabled

    @property
    def num_expanded(self) -> int:
        return self.codec.num_expanded

    def encode_targets(self, obb: np.ndarray, cls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Oriented labels -> detector targets: ``(N,5),(N,) -> aabbs (N,4), expanded (N,)``."""
        return o2u(obb, cls, self.codec)

    def decode(self, boxes, labels, scores, image: np.ndarray | None = None) -> dict:
        """One image's detector output -> oriented predictions.

        :param boxes: ``(M, 4)`` xyxy pixels. :param labels: ``(M,)`` expanded classes.
        :param scores: ``(M,)``.
        :param image: the ``(H, W, 3)`` uint8 BGR frame; with it (and a box or pose stage attached
            and enabled) every detection is moved and refined, see :mod:`loop_core.box_stage`
            and :mod:`loop_core.pose`.
        :return: ``{"obb": (K,5), "cls": (K,), "score": (K,), "aabb": (K,4), "expanded": (K,)}``
            sorted by descending score (plus ``pose_ncc``, ``pose_ok`` when refined).
        """
        pred = self.move_boxes(self._decode(boxes, labels, scores), image)
        return self.refine(pred, image)

    def refine(self, pred: dict, image: np.ndarray | None) -> dict:
        """``pred`` (one image's oriented predictions) through the pose stage, when ``image`` is
        given and the stage is attached and enabled; else ``pred`` itself."""
        if image is not None and self.refines_poses:
            return self.pose.refine(image, pred)
        return pred

    def predict_views(self, images: list[np.ndarray], detect, views=None,
                      refines: tuple[bool, ...] = (True,)) -> dict[bool, list[dict]]:
        """Oriented predictions of BGR uint8 images, each also seen in ``views``.

        :param detect: ``detect(images) -> [(boxes (M, 4), labels (M,), scores (M,)), ...]``, the
            detector's raw outputs for a list of images (numpy).
        :param views: names of :data:`loop_core.views.VIEW_NAMES` (``None``: the config's
            ``views``; ``()``: each image alone). Each view's boxes are mapped back to the image
            and fused with its own (:meth:`fuse_views`); then the pose stage refines them on the
            image itself.
        :param refines: with (``True``) and / or without (``False``) the pose stage (the box
            stage runs either way: it is part of where the detector's boxes lie).
        :returns: ``{refine: one prediction dict per image}``.
        """
        views = self.config.views if views is None else check_views(views)
        seen = [[self._decode(*raw)] for raw in detect(images)]
        for name in views:  # a call of the detector for each view (one orientation a batch)
            for image, raw, mine in zip(images, detect([view_image(im, name) for im in images]),
                                        seen):
                height, width = image.shape[:2]
                pred = self._decode(*raw)
                mine.append({**pred, "obb": obbs_from_view(pred["obb"], name, width, height)})
        fused = [self.move_boxes(mine[0] if len(mine) == 1 else self.fuse_views(mine), image)
                 for mine, image in zip(seen, images)]
        return {refine: [self.refine(pred, image if refine else None)
                         for image, pred in zip(images, fused)] for refine in refines}

    def fuse_views(self, preds: list[dict]) -> dict:
        """One image's predictions in each of its views (the frame's own first, each already in
        the frame's pixels) fused into one (:func:`loop_core.views.fuse_views`), with the
        ``aabb`` and ``expanded`` class of each fused box; those under the score floor
        (``score_threshold``) dropped, at most ``max_detections`` kept."""
        fused = fuse_views(preds, self.codec.periods, self.config.view_iou)
        # the score floor again, on the fused scores: a box one view of four found at 0.02 is
        # a 0.005 detection (evaluation mode refines every detection over the floor)
        keep = fused["score"] >= self.config.score_threshold
        fused = {k: v[keep][: self.config.max_detections] for k, v in fused.items()}
        aabb, expanded = o2u(fused["obb"], fused["cls"], self.codec)
        return {**fused, "aabb": aabb, "expanded": expanded}

    def _decode(self, boxes, labels, scores) -> dict:
        cfg = self.config
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        labels = np.asarray(labels, dtype=np.int64).reshape(-1)
        scores = np.asarray(scores, dtype=np.float64).reshape(-1)
        ok = scores >= cfg.score_threshold
        boxes, labels, scores = boxes[ok], labels[ok], scores[ok]
        if len(scores) == 0:
            return _empty_prediction()
        base, bins = self.codec.split(labels)
        thetas = self.codec.decode(labels)[1]
        groups = base if cfg.nms == "per_base_class" else labels
        keep, owner = greedy_nms(boxes, scores, cfg.nms_iou, groups)
        keep = keep[: cfg.max_detections]
        refined = thetas[keep].copy()
        kept_scores = scores[keep].copy()
        if cfg.nms == "per_base_class" and (cfg.refine or cfg.score == "noisy_or"):
            k_per_class = self.codec.bins_per_class
            periods = self.codec.period(base)
            for j, i in enumerate(keep):
                k = k_per_class[base[i]]
                if k <= 1 or periods[i] <= 0:
                    continue
                members = np.flatnonzero(owner == i)
                dbin = np.abs(bins[members] - bins[i])
                dbin = np.minimum(dbin, k - dbin)
                members = members[dbin <= cfg.refine_bins]
                if len(members) > 1 and cfg.refine:
                    refined[j] = circular_mean(thetas[members], scores[members], periods[i])
                if cfg.score == "noisy_or":
                    kept_scores[j] = 1.0 - np.prod(1.0 - np.clip(scores[members], 0.0, 1.0))
        kept_base = base[keep]
        modes = self._shape_modes
        if cfg.box_angle and cfg.u2o == "lsq":
            if modes is not None and cfg.shape_modes:
                ratios, shares = modes.ratios[kept_base], modes.shares[kept_base]
            else:
                ratios = self.ratios[kept_base][:, None]
                shares = np.ones_like(ratios)
            step = self.codec.step
            span = np.where(self.codec.period(kept_base) > 0, step, 0.0)
            obb = fit_obbs_angles(boxes[keep], refined, ratios, shares, span, 0.5 * step)
        elif modes is not None and cfg.shape_modes and cfg.u2o == "lsq":
            obb = fit_obbs_modes(boxes[keep], refined, modes.ratios[kept_base],
                                 modes.shares[kept_base])
        else:
            obb = fit_obbs(boxes[keep], refined, self.ratios[kept_base], method=cfg.u2o)
        order = np.argsort(-kept_scores, kind="stable")
        return {"obb": obb[order], "cls": kept_base[order], "score": kept_scores[order],
                "aabb": boxes[keep][order], "expanded": labels[keep][order]}


def _empty_prediction() -> dict:
    return {"obb": np.zeros((0, 5)), "cls": np.zeros(0, np.int64), "score": np.zeros(0),
            "aabb": np.zeros((0, 4)), "expanded": np.zeros(0, np.int64)}

"""Propagate the hand-made labels of frame 0 through a video (paper section 3.C).

The camera only rotates about its optical axis and lifts along it, so the image motion from
frame 0 to frame t is a similarity ``T_t`` (3x3, frame-0 pixels -> frame-t pixels, continuous
coordinates: the top-left pixel's centre is (0.5, 0.5), as in ``loop_core.synth``) and the boxes
of frame t are ``transform_obbs(obb0, T_t)``.

How ``T_t`` is found (one ORB detection per frame; features of earlier frames are kept, never
recomputed):

1. Image checks: a black, blank or blurred frame is rejected before any matching.
2. Match the frame against the current *keyframe* ``K`` (initially frame 0): ``T_t = M_{K->t} T_K``.
   Matching against a keyframe rather than the previous frame keeps the error from growing
   frame after frame.
3. When that match is weak (few inliers, or the keyframe's keypoints mostly fall outside the
   frame), the last accepted frame ``P`` becomes the keyframe candidate and is matched too; the
   better-supported motion wins and, if it came from ``P``, ``P`` becomes the keyframe.
4. Refinement: every ``anchor_every`` frames, while frame 0's keypoints still project inside the
   frame (``anchor_overlap``), the frame is also matched against frame 0 directly; a strong match
   replaces the chained estimate and frame 0 becomes the keyframe again (drift goes back to 0).
   Each motion is RANSAC ``estimateAffinePartial2D`` followed by least-squares re-fits on its
   inliers (``motion.estimate_similarity``).
5. Trust: too few inliers, a poor inlier ratio, a large reprojection RMS or an implausible jump
   from the last accepted frame rejects the frame (``None``); the state is left as it was, so
   the next good frame re-anchors on the last good keyframe (or on frame 0 when neither the
   keyframe nor the last accepted frame matches any more).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, fields
from typing import Iterable, Iterator

import cv2
import numpy as np

from loop_core.geometry import as_obbs, obb_to_corners, transform_obbs
from loop_core.labeling import motion, quality
from loop_core.labeling.quality import ACCEPTED, LABELLED, REJECTED, QualityRecord, Rules


@dataclass(frozen=True)
class Options:
    """Every knob of the propagation (defaults tuned on the synthetic tabletop videos).

    ORB: ``nfeatures``, ``scale_factor``, ``nlevels``, ``fast_threshold``, ``detect_scale``
    (detect on a frame resized by this factor, a speed-up; motions stay in full-resolution
    pixels). Matching: ``ratio`` (Lowe). RANSAC: ``ransac_threshold`` / ``refine_threshold``
    (pixels), ``max_iters``. Keyframes: refresh when inliers fall under ``refresh_inliers``, or under
    ``refresh_ratio`` times the inliers of the first frame matched to the keyframe, or the
    overlap (fraction of the keyframe's keypoints mapped inside the frame) under
    ``refresh_overlap``. Keyframes are kept as long as they hold because FAST corners sit on
    whole pixels: matching frames a fraction of a pixel apart is biased towards no motion, so
    chaining every consecutive pair would drift. Refinement against frame 0: every ``anchor_every`` frames (0 = never)
    while frame 0 overlaps at least ``anchor_overlap``; accepted when it has at least
    ``anchor_inliers`` inliers. Hypothesis checks: a homography is fitted every
    ``homography_every`` accepted frames (0 = never); every ``look_every`` accepted frames (0 =
    never) the content of each box is compared with frame 0's (a moved part). ``mask``: an optional ``(H, W)``
    full-resolution mask where features may be detected (nonzero), default everywhere.
    """

    nfeatures: int = 600
    scale_factor: float = 1.2
    nlevels: int = 8
    fast_threshold: int = 12
    detect_scale: float = 0.5
    ratio: float = 0.8
    ransac_threshold: float = 3.0
    refine_threshold: float = 2.0
    max_iters: int = 2000
    refresh_inliers: int = 40
    refresh_ratio: float = 0.5
    refresh_overlap: float = 0.6
    anchor_every: int = 5
    anchor_overlap: float = 0.5
    anchor_inliers: int = 60
    homography_every: int = 10
    look_every: int = 5
    mask: np.ndarray | None = None

    @classmethod
    def from_kwargs(cls, **kwargs) -> tuple["Options", Rules]:
        """Split flat keyword options into :class:`Options` and :class:`Rules`; unknown keys are
        an error that lists the valid ones."""
        from loop_core.schema import check

        own = {f.name for f in fields(cls)}
        rule_keys = {f.name for f in fields(Rules)}
        kwargs = check(propagate_schema(), kwargs, "propagate", TypeError,
                       unknown=lambda bad, valid, where: (f"unknown propagate option(s) {bad}; "
                                                          f"valid: {', '.join(sorted(valid))}"))
        return (cls(**{k: v for k, v in kwargs.items() if k in own}),
                Rules(**{k: v for k, v in kwargs.items() if k in rule_keys}))


@functools.lru_cache(maxsize=1)
def propagate_schema() -> type:
    """The structured-config schema of the labeller's options (:class:`Options` and
    :class:`Rules`; ``schema/propagate`` in the ConfigStore)."""
    from loop_core.schema import schema_of, store

    schema = schema_of("PropagateSchema", Options, Rules)
    store("propagate", schema)
    return schema


@dataclass
class _Key:
    """A frame kept for matching: its index, features, motion from frame 0 (3x3) and the
    inliers of the first frame matched against it (``baseline``, 0 until then)."""

    index: int
    features: motion.Features
    transform: np.ndarray
    baseline: int = 0


def to_gray(frame: np.ndarray, index: int) -> np.ndarray:
    """A BGR ``(H, W, 3)`` (or grey ``(H, W)``) uint8 frame as grey; a bad array is a ValueError
    naming the frame index."""
    if frame is None:
        raise ValueError(f"frame {index}: no image (the file or video frame could not be decoded)")
    arr = np.asarray(frame)
    if arr.dtype != np.uint8:
        raise ValueError(f"frame {index}: expected a uint8 image, got dtype {arr.dtype}")
    if arr.ndim == 2:
        return arr
    if arr.ndim == 3 and arr.shape[2] == 3:
        return cv2.cvtColor(arr, cv2.COLOR_BGR2GRAY)
    if arr.ndim == 3 and arr.shape[2] == 4:
        return cv2.cvtColor(arr, cv2.COLOR_BGRA2GRAY)
    raise ValueError(f"frame {index}: expected an HxWx3 BGR image, got shape {arr.shape}")


class Propagator:
    """Stateful tracker: feed frames in order with :meth:`step`.

    :param first: frame 0 (BGR uint8), the hand-labelled one.
    :param obb0: ``(N, 5)`` its boxes (LOOP convention); ``cls0`` ``(N,)`` their classes (carried
        along unchanged, the tracker does not use them).
    """

    def __init__(self, first: np.ndarray, obb0, cls0=None, options: Options | None = None,
                 rules: Rules | None = None):
        self.options = options or Options()
        self.rules = rules or Rules()
        self.obb0 = as_obbs(obb0).copy()
        self.cls0 = None if cls0 is None else np.asarray(cls0, dtype=np.int64).reshape(-1)
        if self.cls0 is not None and len(self.cls0) != len(self.obb0):
            raise ValueError(f"obb0 has {len(self.obb0)} boxes but cls0 has {len(self.cls0)}")
        o = self.options
        self.extract = motion.FeatureExtractor(o.nfeatures, o.scale_factor, o.nlevels,
                                               o.detect_scale, o.fast_threshold, o.mask)
        self.match = motion.Matcher(o.ratio)
        t0 = time.perf_counter()
        gray = to_gray(first, 0)
        self.shape = gray.shape
        self.diagonal = float(np.hypot(*self.shape))
        mean, std, sharp = quality.image_stats(gray)
        problem = quality.image_problem(mean, std, sharp, float("nan"), self.rules)
        if problem:
            raise ValueError(f"frame 0 (the labelled frame) is unusable: {problem}; label a "
                             "sharp, lit frame")
        feats = self.extract(gray)
        if len(feats) < self.rules.min_inliers:
            raise ValueError(f"frame 0 (the labelled frame) has only {len(feats)} ORB keypoints; "
                             "the scene needs texture, or lower fast_threshold")
        self.anchor = _Key(0, feats, np.eye(3))
        self.look_ref = None
        if o.look_every and len(self.obb0):
            self.look_ref = quality.box_samples(quality.appearance_image(gray), self.obb0)
        self.key = self.anchor
        self.prev = self.anchor
        self.sharp_ref = sharp
        self.index = 0
        self.accepted_since_h = 0
        self.accepted = 0
        self.first_record = QualityRecord(
            0, LABELLED, mean_intensity=mean, sharpness=sharp, keypoints=len(feats), reference=0,
            matches=len(feats), inliers=len(feats), inlier_ratio=1.0, rms=0.0, overlap=1.0,
            step_rotation_deg=0.0, step_scale=1.0, step_translation=0.0, scale=1.0,
            rotation_deg=0.0, seconds=time.perf_counter() - t0)

    # -- matching helpers ----------------------------------------------------------------------
    def _estimate(self, ref: _Key, feats: motion.Features) -> motion.MotionEstimate:
        src, dst = self.match(ref.features, feats)
        o = self.options
        return motion.estimate_similarity(src, dst, o.ransac_threshold, o.refine_threshold,
                                          o.max_iters)

    def _overlap(self, ref: _Key, m: np.ndarray) -> float:
        return motion.inside_fraction(m, ref.features.points, self.shape)

    # -- one frame -------------------------------------------------------------------------------
    def step(self, frame: np.ndarray) -> tuple[np.ndarray | None, QualityRecord]:
        """Boxes of the next frame (``(N, 5)``, or ``None`` when rejected) and its record."""
        self.index += 1
        t0 = time.perf_counter()
        rec = QualityRecord(self.index)
        try:
            boxes = self._step(frame, rec)
        except cv2.error as exc:  # an OpenCV failure on odd input rejects the frame, no crash
            rec.status, rec.reason = REJECTED, f"OpenCV error: {str(exc).strip()[:120]}"
            boxes = None
        rec.seconds = time.perf_counter() - t0
        return boxes, rec

    def _step(self, frame: np.ndarray, rec: QualityRecord) -> np.ndarray | None:
        o, rules = self.options, self.rules
        try:
            gray = to_gray(frame, rec.index)
        except ValueError as exc:  # not an image: reject this frame, keep tracking
            rec.reason = f"unreadable {exc}"
            return None
        if gray.shape != self.shape:
            rec.reason = f"frame size {gray.shape[::-1]} differs from frame 0's {self.shape[::-1]}"
            return None
        rec.mean_intensity, std, rec.sharpness = quality.image_stats(gray)
        problem = quality.image_problem(rec.mean_intensity, std, rec.sharpness, self.sharp_ref,
                                        rules)
        if problem:
            rec.reason = problem
            return None
        feats = self.extract(gray)
        rec.keypoints = len(feats)
        if len(feats) < rules.min_inliers:
            rec.reason = f"too few keypoints ({len(feats)} < {rules.min_inliers})"
            return None

        ref = self.key
        est = self._estimate(ref, feats)
        overlap = self._overlap(ref, est.matrix) if est.matrix is not None else 0.0
        refreshed = False
        floor = max(o.refresh_inliers, o.refresh_ratio * ref.baseline)
        weak = est.inliers < floor or overlap < o.refresh_overlap
        if weak and self.prev.index != ref.index:
            alt = self._estimate(self.prev, feats)
            if alt.inliers > est.inliers:
                ref, est, refreshed = self.prev, alt, True
                overlap = self._overlap(ref, est.matrix)
        if est.inliers < rules.min_inliers and ref is not self.anchor:
            alt = self._estimate(self.anchor, feats)  # lost: try frame 0 before giving up
            if alt.inliers > est.inliers:
                ref, est, refreshed = self.anchor, alt, True
                overlap = self._overlap(ref, est.matrix)
        elif (o.anchor_every and ref is not self.anchor and est.matrix is not None
                and rec.index % o.anchor_every == 0):
            guess = est.matrix @ ref.transform
            if self._overlap(self.anchor, guess) >= o.anchor_overlap:
                alt = self._estimate(self.anchor, feats)
                if alt.matrix is not None and alt.inliers >= o.anchor_inliers:
                    ref, est, refreshed = self.anchor, alt, True
                    overlap = self._overlap(ref, est.matrix)

        rec.reference = ref.index
        rec.matches, rec.inliers = est.matches, est.inliers
        rec.inlier_ratio, rec.rms, rec.overlap = est.inlier_ratio, est.rms, overlap
        if est.matrix is None:
            rec.reason = f"no motion found ({est.matches} matches)"
            return None
        total = est.matrix @ ref.transform
        step = total @ np.linalg.inv(self.prev.transform)
        rot, scale, trans = motion.decompose(step)
        rec.step_rotation_deg, rec.step_scale = float(np.degrees(rot)), scale
        rec.step_translation = float(np.linalg.norm(trans + step[:2, :2] @ self._centre()
                                                    - self._centre()))
        rot_t, scale_t, _ = motion.decompose(total)
        rec.rotation_deg, rec.scale = float(np.degrees(rot_t)), scale_t
        gap = rec.index - self.prev.index - 1
        problem = quality.motion_problem(rec, gap, self.diagonal, rules)
        if problem:
            rec.reason = problem
            return None

        # accepted
        boxes = transform_obbs(self.obb0, total[:2])
        rec.status, rec.keyframe_refreshed = ACCEPTED, refreshed
        if ref.baseline == 0 and ref is not self.anchor:  # frame 0 keeps the absolute floor
            ref.baseline = est.inliers
        self.key = ref
        self.prev = _Key(rec.index, feats, total)
        self.sharp_ref = 0.9 * self.sharp_ref + 0.1 * rec.sharpness
        if len(boxes):
            rec.part_index, rec.part_outlier_ratio, rec.part_support = quality.moved_part(
                est.src, est.dst, est.residuals, obb_to_corners(boxes), o.ransac_threshold)
        self.accepted_since_h += 1
        self.accepted += 1
        if self.look_ref is not None and self.accepted % o.look_every == 0:
            cur = quality.box_samples(quality.appearance_image(gray), boxes)
            change = quality.appearance_change(*self.look_ref, *cur)
            rec.look_part, rec.look_change, rec.look_ratio = quality.odd_box(change)
        if o.homography_every and self.accepted_since_h >= o.homography_every:
            self.accepted_since_h = 0
            rec.homography_gain = motion.homography_gain(est.src, est.dst, est.residuals,
                                                         o.ransac_threshold)
        return boxes

    def _centre(self) -> np.ndarray:
        return np.array([self.shape[1] / 2.0, self.shape[0] / 2.0])


def propagate_with_quality(frames: Iterable[np.ndarray], obb0, cls0=None,
                           **options) -> Iterator[tuple[np.ndarray | None, QualityRecord]]:
    """Stream ``(boxes or None, QualityRecord)`` for every frame, frame 0 included.

    :param frames: iterable of ``(H, W, 3)`` uint8 BGR images; frame 0 is the labelled one.
        Consumed lazily, one frame at a time (a video is never held in memory).
    :param obb0: ``(N, 5)`` boxes of frame 0; ``cls0``: ``(N,)`` classes (unused by the motion).
    :param options: fields of :class:`Options` and :class:`loop_core.labeling.quality.Rules`.
    :raises ValueError: when frame 0 is unusable (a later bad frame is rejected, never raised).
    """
    opts, rules = Options.from_kwargs(**options)
    it = iter(frames)
    try:
        first = next(it)
    except StopIteration:
        raise ValueError("propagate: no frames (the video is empty)") from None
    tracker = Propagator(first, obb0, cls0, opts, rules)
    yield tracker.obb0.copy(), tracker.first_record
    for frame in it:
        yield tracker.step(frame)


def propagate(frames: Iterable[np.ndarray], obb0, cls0=None,
              **options) -> Iterator[np.ndarray | None]:
    """Labels of every frame from the hand-made labels of frame 0 (public API, docs/architecture.md).

    Yields, lazily and in order, one ``(N, 5)`` array per frame (the boxes of ``obb0`` in the same
    order, moved by the estimated camera motion; frame 0 yields ``obb0`` itself) or ``None`` where
    the frame was rejected because its motion could not be trusted. ``list(propagate(...))`` gives
    the whole video's labels. Options: see :func:`propagate_with_quality`.
    """
    for boxes, _ in propagate_with_quality(frames, obb0, cls0, **options):
        yield boxes

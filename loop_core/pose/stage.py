"""The pose stage: every oriented detection aligned to its part's learnt template.

The detector finds a part and gives a coarse pose (its AABB, an angle bin, the class ratio);
:class:`PoseRefiner` turns it into a precise one:

1. a search (:func:`loop_core.pose.align.search`, normalised cross-correlation at half
   resolution) over headings within ``search_deg`` of the detector's and, for a part whose
   heading is meaningful (symmetry order 1), of the opposite one, so a heading cannot stay
   flipped, and over translations within ``search_radius`` of its centre, picks a start at
   each end: every heading is scored at quarter resolution, and the
   :data:`~loop_core.pose.align.SEARCH_EXACT` best of each end are searched whole at half
   resolution (:func:`loop_core.pose.align.search_peaks`; ``reference=True``: every heading);
2. from it, and (``own_start``) from the detection's own centre and size turned to each end,
   :func:`loop_core.pose.align.align` fits centre, heading and scale to the template
   (Gauss-Newton, sub-pixel, sub-degree); the best-correlating fit wins. The starts of all
   the detections of a part in a frame are aligned at once (:func:`loop_core.pose.align.align_many`,
   one stack of patches per level), and a start that correlates :data:`LOSING` below its
   detection's best one after the coarse level is not finished (``PoseRefiner(reference=True)``:
   every start of every detection, one after the other; the same fits to rounding:
   ``SAME_FIT`` in tests/pose/test_pose.py);
3. the fit is accepted when its correlation
   reaches ``min_ncc`` and beats the detector's own pose's, and it stayed near the detection
   (``max_shift``, ``max_scale``),
   otherwise it failed and ``on_fail`` says what happens to the detection: ``keep`` its coarse
   pose, ``lower`` its score (times ``fail_score``) or ``drop`` it;
4. detections of one part that now coincide are merged (oriented NMS per part).

Symmetric parts keep their class period (an order-2 part is not turned by a half turn, an
order-4 part by a quarter turn); round parts (order 0) get centre and scale only.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np

from loop_core.pose.align import (SEARCH_EXACT, Template, align, align_many, correlation,
                                  search)
from loop_core.pose.options import check_pose_config
from loop_core.pose.templates import TemplateConfig, antialias, gray, scale_bucket
from loop_core.pose.threads import parallel_map
from loop_core.pose.warp import obb_from_params, params_from_obb, sample, with_heading

ON_FAIL = ("keep", "lower", "drop")
#: :func:`loop_core.pose.align.align`'s coarse level, which every start runs, and the rest.
COARSE, FINISH = slice(0, 1), slice(1, None)
#: Poses closer than this after the coarse level are one start: centre (px), heading
#: (radians), relative scale.
SAME_POSE = (0.5, np.radians(0.5), 0.01)
#: Correlation by which a fit may fall short of its start's and still count as not worse.
NOT_WORSE = 1e-4
#: A start whose correlation after the coarse level is this much below the best start's is not
#: finished (the default path; ``reference=True`` finishes every start). Over 700 detections of
#: the latency benchmark's frames the winning start was at most 0.05 below the best one after
#: the coarse level; the starts this rules out are another end or a wrong place (0.3-0.7 below),
#: which never converge and would take every iteration of the finer levels.
LOSING = 0.25
STATE_VERSION = 1


@dataclass
class PoseConfig:
    """Options of the pose stage (``conf/wrapper/default.yaml``, node ``pose``).

    :param enabled: run the stage (when the model carries templates).
    :param min_score: detections scoring less are passed through unrefined (cost control). A
        caller that outputs only the detections scoring at least ``t`` (``loop predict`` with
        its threshold) may set it to ``t``: it outputs the same detections, with the same fits
        (the stage never raises a score, and its NMS lets a detection suppress only lower-scoring
        ones), and refines only those; only in :attr:`place_iou`'s arbitration does a detection
        under ``t`` then take no part (one that will not be output takes no place).
    :param flip: also try the opposite heading for parts of symmetry order 1.
    :param quarter_ratio: parts of symmetry order 1 or 2 whose template's top face is less
        elongated than this (length / width) also try the quarter turns (a near-square part's
        length and width look alike to a detector, whose bin can then be a quarter turn off);
        0: never.
    :param search_deg: heading offsets (degrees) around the detector's that the exhaustive search
        tries (and around the opposite heading, with ``flip``).
    :param search_radius: translation search radius, in part widths.
    :param heading_prior: correlation that a start at the edge of ``search_deg`` gives up
        against one at the detector's heading (quadratic in between).
    :param end_margin: every end is aligned from the search's start; an end that the search
        scores this much below the best one gets that start only (not the own and length
        starts). The final choice between the ends is made at full resolution.
    :param ruled_out_lead: the fit of an end that the search ruled out (``end_margin``) wins
        only when it correlates this much better than the best fit of the other ends (0: the
        best correlation wins, whichever end it is). The search's verdict is evidence too: a
        near-symmetric, untextured part can correlate as well at its other end in one view
        (the servo's artifact_black in scene 1, 0.39 against 0.39-0.43).
    :param own_start: also align each end from the detection's own centre and size (turned to
        that end), and keep that fit when it correlates best (the search scores places at half
        resolution by another measure, and can prefer a wrong place near a part to a pose that
        is already right).
    :param length_start: also align each end from the detection's own centre at the part's
        labelled length (its training views' median, ``Template.length_px``) when the
        detection's length differs from it by more than this fraction (0: never). The scale is
        the weak direction of a long, self-similar part: from a box 14% short, the fit can
        slide along a screwdriver's shaft to a wrong place that still correlates well.
    :param min_ncc: a fit whose correlation is lower has failed.
    :param max_shift: a fit whose centre moved more than this fraction of the part's width (the
        larger of the detection's and the fit's) has failed.
    :param max_scale: a fit whose size changed by more than this factor (either way) has failed.
    :param on_fail: ``keep`` (the detector's pose), ``lower`` (score times ``fail_score``) or
        ``drop`` the detection.
    :param fail_score: score factor of a failed fit with ``on_fail: lower``.
    :param keep_score: a failed fit of a detection scoring at least this keeps the detector's
        pose and score whatever ``on_fail`` says: a confident detection is not thrown away
        because its part's template, learnt on the training tables, does not fit it under
        another table's light (above 1: never).
    :param nms_iou: after refinement, detections of one part overlapping more than this
        (exact oriented IoU) are merged into the best-scoring one.
    :param place_iou: after that, fitted detections of different parts overlapping more than
        this (exact oriented IoU) claim one place on the table, where only one part can lie: the
        one whose template correlates best there stays (``pose_ncc``, whatever the scores; on a
        new table the detector often calls a screwdriver a ratchet too, at a lower score but
        not always). A detection without a fit (under ``min_score``, a part the stage is off
        for or without a template) takes no part (1: never).
    :param learn: :class:`loop_core.pose.templates.TemplateConfig` fields.
    """

    enabled: bool = True
    min_score: float = 0.0
    flip: bool = True
    quarter_ratio: float = 1.5
    search_deg: tuple = (-20.0, -15.0, -10.0, -5.0, 0.0, 5.0, 10.0, 15.0, 20.0)
    search_radius: float = 0.6
    end_margin: float = 0.2
    ruled_out_lead: float = 0.05
    own_start: bool = True
    length_start: float = 0.05
    heading_prior: float = 0.1
    min_ncc: float = 0.35
    max_shift: float = 0.6
    max_scale: float = 1.35
    on_fail: str = "drop"
    fail_score: float = 0.5
    keep_score: float = 0.3
    nms_iou: float = 0.5
    place_iou: float = 0.5
    learn: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.on_fail not in ON_FAIL:
            raise ValueError(f"wrapper.pose.on_fail must be one of {ON_FAIL}, got {self.on_fail!r}")
        unknown = set(self.learn) - set(TemplateConfig.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown wrapper.pose.learn option(s) {sorted(unknown)}; valid: "
                             f"{sorted(TemplateConfig.__dataclass_fields__)}")
        check_pose_config(self)  # types and ranges: loop_core.pose.options

    @classmethod
    def from_mapping(cls, mapping) -> "PoseConfig":
        data = dict(mapping or {})
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown wrapper.pose option(s) {unknown}; valid: {sorted(known)}")
        if data.get("learn") is not None:
            data["learn"] = dict(data["learn"])
        if data.get("search_deg") is not None:
            data["search_deg"] = tuple(float(v) for v in data["search_deg"])
        return cls(**data)


@dataclass
class Fit:
    """One detection's refinement: ``obb`` (5,), ``ncc``, ``ok`` (accepted), ``flipped`` (the
    opposite heading won), ``start_ncc`` (the template's correlation at the pose it started
    from)."""

    obb: np.ndarray
    ncc: float
    ok: bool
    flipped: bool
    start_ncc: float = float("nan")


@dataclass
class _Plan:
    """One detection's starts (:meth:`PoseRefiner._plan`): its part, the part's template and
    symmetry order, the detection ``obb`` and its similarity ``p0``, the frame's copy for its
    scale, the starts ``froms`` and their ``(flipped, ruled_out)`` flags."""

    cls: int
    template: Template
    order: int
    obb: np.ndarray
    p0: np.ndarray
    image: np.ndarray
    froms: list
    flags: list


def end_turns(order: int, flip: bool, quarter: bool) -> list[float]:
    """The turns (radians) away from the detector's heading that the search starts from: 0;
    a half turn for an order-1 part with ``flip``; the quarter turns for an order-1 (both) or
    order-2 part (one: the other is the same modulo its period) when ``quarter``. Order 0 and 4
    parts: 0 only (a quarter turn is no turn for them)."""
    turns = [0.0]
    if flip and order == 1:
        turns.append(float(np.pi))
    if quarter and order in (1, 2):
        turns += [np.pi / 2, 3 * np.pi / 2] if order == 1 else [np.pi / 2]
    return turns


def distinct_poses(results: list, tol: tuple = SAME_POSE) -> list:
    """``(AlignResult, flag)`` pairs, best correlation first, less the ones whose pose is within
    ``tol`` (centre px, heading radians, relative scale) of a better one: the coarse level took
    them to the same place, and the finer levels would take them to the same fit."""
    kept = []
    for result, flag in sorted(results, key=lambda rf: -rf[0].ncc):
        a, b, tx, ty = result.params
        if not any(np.hypot(tx - k[0].params[2], ty - k[0].params[3]) <= tol[0]
                   and abs(np.angle(complex(a, b) / complex(*k[0].params[:2]))) <= tol[1]
                   and abs(np.hypot(a, b) / np.hypot(*k[0].params[:2]) - 1.0) <= tol[2]
                   for k in kept):
            kept.append((result, flag))
    return kept


def clear_winners(distinct: list, margin: float) -> list:
    """The ``(AlignResult, (flipped, ruled_out))`` pairs of :func:`distinct_poses` (best first)
    whose correlation is within ``margin`` of the best one's, and the best of those whose end
    the search did not rule out (the stage's choice needs one)."""
    if not distinct:
        return distinct
    floor = distinct[0][0].ncc - margin
    first_kept = next((k for k, (_, (_, ruled)) in enumerate(distinct) if not ruled), None)
    return [rf for k, rf in enumerate(distinct) if rf[0].ncc >= floor or k == first_kept]


class PoseRefiner:
    """Refines oriented detections with per-part templates.

    :param templates: one :class:`loop_core.pose.align.Template` (or ``None`` for a part without
        whole labelled views) per class.
    :param symmetry: symmetry order per class (1, 2, 4 or 0).
    :param config: :class:`PoseConfig` or a mapping of its fields.
    :param reference: search every heading's whole map, align every start on its own
        (:func:`loop_core.pose.align.align`, one start after the other) and finish every
        distinct one, instead of the coarse-to-fine search, all the starts of a detection at
        once (:func:`loop_core.pose.align.align_many`, the default) and only those within
        :data:`LOSING` of the best after the coarse level: the same fits (``SAME_FIT`` in
        tests/pose/test_pose.py), slower; kept for the tests and the latency benchmark that compare
        the two.
    """

    def __init__(self, templates: list, symmetry, config: PoseConfig | dict | None = None,
                 reference: bool = False, off=()):
        self.reference = bool(reference)
        self.templates = list(templates)
        # parts whose detections pass unrefined: the validation check of `loop train` found the
        # stage costing them (loop_core.pose.check); their templates are kept
        self.off = frozenset(int(c) for c in off)
        self.symmetry = [int(s) for s in symmetry]
        if len(self.symmetry) != len(self.templates):
            raise ValueError(f"{len(self.templates)} templates for {len(self.symmetry)} classes")
        self.config = config if isinstance(config, PoseConfig) else PoseConfig.from_mapping(config)

    # -- one detection -------------------------------------------------------------------

    def _align(self, image, template, starts, rotation: bool, levels: slice) -> list:
        """:func:`align` from each start: all at once (:func:`align_many`; ``image`` one image
        or one per start), or one by one with ``reference``."""
        if self.reference:
            return [align(image, template, p, rotation=rotation, levels=levels) for p in starts]
        return align_many(image, template, starts, rotation=rotation, levels=levels)

    def fit_one(self, images: "_ScaledImages", obb: np.ndarray, cls: int) -> Fit | None:
        """Refine one detection; ``None`` when the part has no template."""
        return self.fit_many(images, [obb], [cls])[0]

    def fit_many(self, images: "_ScaledImages", obbs, classes) -> list:
        """Refine the detections ``obbs`` (``(K, 5)``) of parts ``classes`` of one frame: one
        :class:`Fit` each, ``None`` where the part has no template. The starts of all the
        detections of a part are aligned together (one :func:`align_many` per part and level;
        ``reference``: each detection on its own, each start on its own)."""
        items = [(np.asarray(obb, dtype=np.float64), int(cls)) for obb, cls in zip(obbs, classes)]
        if self.reference:
            plans = [self._plan(images, obb, cls) for obb, cls in items]
            return [None if plan is None else self._decide(plan, self._finish(plan, self._align(
                plan.image, plan.template, plan.froms, plan.order != 0, COARSE))) for plan in plans]
        # the detections' searches shared among the stage's threads
        plans = parallel_map(lambda item: self._plan(images, *item), items)
        coarse = self._align_parts(plans, [plan and plan.froms for plan in plans], COARSE)
        distinct = [None if plan is None else self._distinct(plan, results)
                    for plan, results in zip(plans, coarse)]
        finished = self._align_parts(
            plans, [d and [first.params for first, _ in d] for d in distinct], FINISH)
        return [None if plan is None else self._decide(plan, list(zip(done, d)))
                for plan, d, done in zip(plans, distinct, finished)]

    def _align_parts(self, plans: list, starts: list, levels: slice) -> list:
        """``starts[i]`` of each detection ``plans[i]`` aligned over ``levels``: the starts of
        all the detections of one part in one :meth:`_align` (each in its detection's image)."""
        out = [None] * len(plans)
        parts: dict = {}
        for i, plan in enumerate(plans):
            if plan is not None:
                parts.setdefault(plan.cls, []).append(i)
        for members in parts.values():
            first = plans[members[0]]
            froms = [p for i in members for p in starts[i]]
            image = [plans[i].image for i in members for _ in starts[i]]
            results = self._align(image, first.template, froms, first.order != 0, levels)
            at = 0
            for i in members:
                out[i] = results[at:at + len(starts[i])]
                at += len(starts[i])
        return out

    def _distinct(self, plan: "_Plan", coarse: list) -> list:
        """The starts to finish after the coarse level: one per pose the coarse level brought
        them to (the best of them), less (not ``reference``) those :data:`LOSING` below the best."""
        distinct = distinct_poses(list(zip(coarse, plan.flags)))
        return distinct if self.reference else clear_winners(distinct, LOSING)

    def _finish(self, plan: "_Plan", coarse: list) -> list:
        """``(finished, (coarse, flags))`` pairs of one detection's distinct starts."""
        distinct = self._distinct(plan, coarse)
        finished = self._align(plan.image, plan.template, [first.params for first, _ in distinct],
                               plan.order != 0, FINISH)
        return list(zip(finished, distinct))

    def _plan(self, images: "_ScaledImages", obb: np.ndarray, cls: int) -> "_Plan | None":
        """One detection's starts: an exhaustive search over headings near the detector's (and
        the opposite ones) and translations near its centre gives the best start at each end;
        each end that the search could not rule out also starts from the detection's own pose
        (``own_start``) and its labelled length (``length_start``)."""
        template = self.templates[cls]
        if template is None or cls in self.off:
            return None
        cfg = self.config
        order = self.symmetry[cls]
        p0 = params_from_obb(obb, template.top_w)
        image = images.for_scale(float(np.hypot(p0[0], p0[1])))
        offsets = np.radians(np.asarray(cfg.search_deg, dtype=np.float64)) if order != 0 else np.zeros(1)
        turns = end_turns(order, cfg.flip, template.top_w / template.top_h < cfg.quarter_ratio)
        ends = [offsets + t for t in turns]
        # a mild prior for the detector's own heading: an offset of the full search range costs
        # `heading_prior` of correlation (a clutter edge that lines up far away loses to the part)
        span = max(float(np.abs(offsets).max()), 1e-9)
        prior = cfg.heading_prior * (np.abs(offsets) / span) ** 2
        # the default path searches coarse to fine (each end's SEARCH_EXACT best headings with
        # their whole maps, the exhaustive search's peaks); the reference every map whole
        how = ({"batched": False} if self.reference else
               {"exact": SEARCH_EXACT, "prior": np.tile(prior, len(ends)), "group": len(offsets)})
        found = search(image, template, p0, np.concatenate(ends), cfg.search_radius * template.top_h,
                       **how)
        starts = []
        for i in range(len(ends)):
            block = found[i * len(offsets):(i + 1) * len(offsets)]
            j = int(np.argmax([f.score - prior[k] for k, f in enumerate(block)]))
            starts.append(block[j])
        top = max(f.score for f in starts)
        at_length = _at_length(p0, template, cfg.length_start)
        froms_all, flags = [], []
        for end, start in enumerate(starts):
            # every end from the search's best place, and (own_start, length_start) from the
            # detection's own centre and size turned to that end: every end gets the same
            # starts, so the extra ones do not favour the detector's heading over the opposite
            # one. An end that the search scores end_margin below the best gets its search
            # start only (the half-resolution search can rule out the right end: a battery found
            # at score 0.79 correlated 0.25 better at full resolution at the end it ruled out)
            froms = [start.params]
            ruled_out = start.score < top - cfg.end_margin
            if not ruled_out:
                if cfg.own_start:
                    froms.append(with_heading(p0, turns[end]))
                if at_length is not None:
                    froms.append(with_heading(at_length, turns[end]))
            for params in froms:
                froms_all.append(params)
                flags.append((turns[end] == np.pi, ruled_out))
        return _Plan(cls, template, order, obb, p0, image, froms_all, flags)

    def _decide(self, plan: "_Plan", finished: list) -> Fit:
        """The detection's fit from its finished starts (``(result, (coarse, flags))`` pairs):
        the best fit of the ends the search kept and of those it ruled out, kept apart; then
        accepted or not."""
        cfg = self.config
        template, obb, order = plan.template, plan.obb, plan.order
        best = {False: None, True: None}
        for result, (_, (flipped, ruled_out)) in finished:
            if best[ruled_out] is None or result.ncc > best[ruled_out][0].ncc:
                best[ruled_out] = (result, flipped)
        kept, ruled = best[False], best[True]  # the search's best end is never ruled out
        wins = ruled is not None and ruled[0].ncc > kept[0].ncc + cfg.ruled_out_lead
        result, flipped = ruled if wins else kept
        refined = obb_from_params(result.params, template.top_w, template.top_h)
        if order == 0:
            refined[4] = obb[4]
        shift = float(np.hypot(*(refined[:2] - obb[:2])))
        ratio = float(refined[2] / max(obb[2], 1e-9))
        # never worse than the detection by the template's own measure: the fit must correlate
        # at least as well as the detector's pose does (to NOT_WORSE: a pose that is already
        # exact, e.g. a tracker's prediction, is not refused for a rounding-level difference)
        before = correlation(template, sample(plan.image, plan.p0, template.size))[0]
        # the part's width is the larger of the detection's and the fit's: a box found too small
        # (a battery at 0.8 of its width, 21 px off) must not refuse the right pose for that
        width = max(float(obb[3]), float(refined[3]), 1.0)
        ok = (result.ncc >= cfg.min_ncc and result.ncc >= before - NOT_WORSE
              and shift <= cfg.max_shift * width
              and 1.0 / cfg.max_scale <= ratio <= cfg.max_scale)
        return Fit(refined, float(result.ncc), bool(ok), bool(flipped), float(before))

    def fit_pose(self, image: np.ndarray, obb, cls: int) -> Fit | None:
        """:meth:`fit_one` on a frame: the part ``cls`` aligned from the pose ``obb`` ``(5,)``
        px (a detection's, or one predicted otherwise, e.g. by a tracker), ``None`` when the
        part has no template. ``image``: ``(H, W, 3)`` uint8 BGR or ``(H, W)`` grey."""
        return self.fit_one(_ScaledImages(gray(image)), np.asarray(obb, dtype=np.float64),
                            int(cls))

    def find(self, image: np.ndarray, cls: int, length_px: float, min_ncc: float | None = None
             ) -> list[dict]:
        """The part ``cls`` looked for over the whole ``image`` without a detection
        (:func:`loop_core.pose.find.find_part`: its template at every heading and place, the
        best places aligned), for a caller that knows its length in the image ``length_px``;
        ``[]`` when the part has no template. Accepted fits correlate at least ``min_ncc``
        (default: the stage's ``min_ncc``) and have the size of the part (``max_scale``)."""
        from loop_core.pose.find import find_part

        template = self.templates[int(cls)]
        if template is None:
            return []
        cfg = self.config
        return find_part(template, image, length_px, self.symmetry[int(cls)],
                         min_ncc=cfg.min_ncc if min_ncc is None else float(min_ncc),
                         max_scale=cfg.max_scale)

    # -- one image ------------------------------------------------------------------------

    def refine(self, image: np.ndarray, pred: dict) -> dict:
        """One image's oriented predictions refined (a new dict, same keys plus ``pose_ncc``
        ``(K,)`` and ``pose_ok`` ``(K,)`` bool; ``pose_ok`` is False where no fit ran or it
        failed), sorted by descending score.

        :param image: ``(H, W, 3)`` uint8 BGR (or ``(H, W)`` grey) frame the detections come from.
        :param pred: ``{"obb": (K,5), "cls": (K,), "score": (K,), ...}`` as
            :meth:`loop_core.wrapper.LoopWrapper.decode` returns it.
        """
        cfg = self.config
        out = {k: np.array(v, copy=True) for k, v in pred.items()}
        n = len(out["score"])
        ncc = np.full(n, np.nan)
        ok = np.zeros(n, dtype=bool)
        if n == 0 or not cfg.enabled:
            out["pose_ncc"], out["pose_ok"] = ncc, ok
            return out
        images = _ScaledImages(gray(image))
        keep = np.ones(n, dtype=bool)
        chosen = np.flatnonzero(out["score"] >= cfg.min_score)
        fits = self.fit_many(images, out["obb"][chosen], out["cls"][chosen])
        for i, fit in zip(chosen, fits):
            if fit is None:
                continue
            ncc[i] = fit.ncc
            if fit.ok:
                out["obb"][i] = fit.obb
                ok[i] = True
            elif out["score"][i] >= cfg.keep_score:
                continue  # a confident detection keeps the detector's pose
            elif cfg.on_fail == "lower":
                out["score"][i] *= cfg.fail_score
            elif cfg.on_fail == "drop":
                keep[i] = False
        out["pose_ncc"], out["pose_ok"] = ncc, ok
        out = {k: v[keep] for k, v in out.items()}
        return one_part_per_place(_oriented_nms(out, cfg.nms_iou), cfg.place_iou)

    # -- persistence ----------------------------------------------------------------------

    def state(self) -> dict:
        """What a checkpoint stores: plain values and tensors only (``weights_only`` loads it)."""
        return templates_state(self.templates, self.off)

    @classmethod
    def from_state(cls, state: dict, symmetry, config=None) -> "PoseRefiner":
        return cls(templates_from_state(state), symmetry, config, off=state.get("off", ()))


def _at_length(p0: np.ndarray, template: Template, tolerance: float) -> np.ndarray | None:
    """``p0`` ``(4,)`` rescaled about its centre to the part's labelled length, or ``None`` when
    the template does not know it, ``tolerance`` is 0 or ``p0`` is already within it."""
    if not tolerance or not template.length_px:
        return None
    ratio = template.length_px / (float(np.hypot(p0[0], p0[1])) * template.top_w)
    if abs(ratio - 1.0) <= tolerance:
        return None
    return np.array([p0[0] * ratio, p0[1] * ratio, p0[2], p0[3]])


class _ScaledImages:
    """A grey frame and its anti-aliased copies, one per scale bucket, made on first use."""

    def __init__(self, image: np.ndarray):
        self.image = image
        self.copies: dict[float, np.ndarray] = {}
        self._lock = threading.Lock()  # the searches of several threads ask for copies

    def for_scale(self, scale: float) -> np.ndarray:
        key = scale_bucket(scale)
        with self._lock:
            if key not in self.copies:
                self.copies[key] = antialias(self.image, key)
            return self.copies[key]


def _oriented_nms(pred: dict, iou_threshold: float) -> dict:
    """Greedy NMS per part on the refined OBBs (two detections that converged onto one part
    leave one), sorted by descending score (:func:`loop_core.geometry.greedy_nms`)."""
    from loop_core.geometry import greedy_nms

    keep, _ = greedy_nms(pred["obb"], pred["score"], iou_threshold, pred["cls"])
    return {k: v[keep] for k, v in pred.items()}


def one_part_per_place(pred: dict, iou_threshold: float) -> dict:
    """Refined predictions with one part per place: among the fitted detections (a finite
    ``pose_ncc``), whichever part's template correlates best suppresses the others overlapping it
    more than ``iou_threshold`` (exact oriented IoU), whatever their part
    (:func:`loop_core.geometry.greedy_nms` on ``pose_ncc``); the others pass. The order (by
    descending score) is kept.

    :param pred: ``{"obb": (K,5), "cls": (K,), "score": (K,), "pose_ncc": (K,), ...}``.
    """
    from loop_core.geometry import greedy_nms

    fitted = np.flatnonzero(np.isfinite(pred["pose_ncc"]))
    if len(fitted) < 2 or iou_threshold >= 1.0:
        return pred
    won, _ = greedy_nms(pred["obb"][fitted], pred["pose_ncc"][fitted], iou_threshold)
    if len(won) == len(fitted):
        return pred
    keep = np.ones(len(pred["score"]), dtype=bool)
    keep[fitted] = False
    keep[fitted[won]] = True
    return {k: v[keep] for k, v in pred.items()}


def templates_state(templates: list, off=()) -> dict:
    """Templates as plain values and tensors (a checkpoint's ``pose`` entry); ``off``: the parts
    whose detections pass unrefined (:attr:`PoseRefiner.off`)."""
    import torch

    parts = []
    for t in templates:
        if t is None:
            parts.append(None)
            continue
        parts.append({"intensity": torch.from_numpy(np.stack(t.intensity)),
                      "edges": torch.from_numpy(np.stack(t.edges)),
                      "w_intensity": torch.from_numpy(t.w_intensity),
                      "w_edges": torch.from_numpy(t.w_edges),
                      "top_w": float(t.top_w), "top_h": float(t.top_h),
                      **({} if t.length_px is None else {"length_px": float(t.length_px)})})
    return {"version": STATE_VERSION, "templates": parts, "off": sorted(int(c) for c in off)}


def templates_from_state(state: dict) -> list:
    """The inverse of :func:`templates_state` (tensors or arrays accepted)."""
    if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
        raise ValueError(f"not a LOOP pose-template state of version {STATE_VERSION}")
    out = []
    for p in state["templates"]:
        if p is None:
            out.append(None)
            continue
        arr = {k: np.asarray(p[k], dtype=np.float32) for k in
               ("intensity", "edges", "w_intensity", "w_edges")}
        length = p.get("length_px")
        out.append(Template(list(arr["intensity"]), list(arr["edges"]), arr["w_intensity"],
                            arr["w_edges"], float(p["top_w"]), float(p["top_h"]),
                            None if length is None else float(length)))
    return out


def learn_refiner(dataset, items, config=None, log=print) -> PoseRefiner:
    """A :class:`PoseRefiner` learnt from frames ``items`` (``(scene_index, frame_index)``) of a
    LOOP dataset: the detector's training frames, with their (propagated) labels."""
    from loop_core.pose.templates import collect_views, learn_part_template
    from loop_core.data import read_image

    cfg = config if isinstance(config, PoseConfig) else PoseConfig.from_mapping(config)
    tcfg = TemplateConfig(**cfg.learn)
    symmetry = dataset.symmetry
    order = _spread(items)

    def samples():
        for si, fi in order:
            frame = dataset.scenes[si].frames[fi]
            vis = frame.visibility if frame.visibility is not None else np.ones(len(frame.cls))
            yield read_image(dataset.image_path(frame)), frame.obb, frame.cls, vis

    views = collect_views(samples(), dataset.num_classes, tcfg)
    templates = []
    for c, part_views in enumerate(views):
        if len(part_views) < 2:
            templates.append(None)
            log(f"pose stage: {dataset.class_names[c]} has {len(part_views)} whole labelled "
                f"view(s): no template, its detections keep the detector's pose")
            continue
        template, _ = learn_part_template(part_views, tcfg, rotation=symmetry[c] != 0)
        templates.append(template)
    return PoseRefiner(templates, symmetry, cfg)


def _spread(items, max_frames: int = 160) -> list:
    """Frames interleaved across scenes (scene 0 frame 0, scene 1 frame 0, ...), every k-th
    frame, at most ``max_frames``: the views of a part then cover scenes and headings."""
    by_scene: dict[int, list] = {}
    for si, fi in items:
        by_scene.setdefault(si, []).append((si, fi))
    total = sum(len(v) for v in by_scene.values())
    step = max(1, -(-total // max_frames))
    lists = [v[::step] for v in by_scene.values()]
    out = []
    for k in range(max((len(v) for v in lists), default=0)):
        out += [v[k] for v in lists if k < len(v)]
    return out


__all__ = ["PoseConfig", "PoseRefiner", "Fit", "learn_refiner", "templates_state",
           "templates_from_state"]

"""Find a part in a whole image with its learnt template, without a detection to start from.

The pose stage (:mod:`loop_core.pose.stage`) refines a detection: it searches near the
detector's pose. :func:`find_part` searches everywhere instead, for a caller that knows *which*
part it wants and how long it looks in the image, but whose detector has not found it (the
servo's acquisition, :mod:`loop_core.servo.episode`: a cell knows its parts' dimensions and its
camera's height). It is the same correlation as the pose stage's, run over the whole frame:

1. at ``headings`` evenly spaced headings (over the part's period: all of them for an order-1
   part, half of them for an order-2 part, one for a round part), the template's correlation at
   every centre of the image (:func:`loop_core.pose.align.score_map`, half resolution);
2. the ``peaks`` best places of each heading, merged across headings (places closer than half
   the part's width are one place, its best heading kept), the ``candidates`` best overall;
3. each aligned to the template (:func:`loop_core.pose.align.align`, sub-pixel, sub-degree) and
   tested: correlation at least ``min_ncc``, size within ``max_scale`` of the expected length,
   centre inside the image; fits that converged onto one place are merged (the best kept).

Cost: about ``headings`` matchTemplate calls over the frame (tens of milliseconds to a few tenths
of a second on a 640x480 frame, per part), which is why it is a fallback, not a detector.
"""

from __future__ import annotations

import cv2
import numpy as np

from loop_core.pose.align import align, entry_centres, score_map, shifted
from loop_core.pose.templates import antialias, gray, scale_bucket
from loop_core.pose.warp import obb_from_params, params_from_obb, with_heading


def _peaks(scores: np.ndarray, count: int, spacing: int) -> list[tuple[float, int, int]]:
    """The ``count`` best local maxima ``(score, x, y)`` of a score map, at least ``spacing``
    entries apart (greedy: the best, then the best outside its neighbourhood, ...)."""
    work = scores.copy()
    out = []
    for _ in range(count):
        _, value, _, (x, y) = cv2.minMaxLoc(work)
        if not np.isfinite(value) or value <= -1.0:
            break
        out.append((float(value), int(x), int(y)))
        work[max(0, y - spacing):y + spacing + 1, max(0, x - spacing):x + spacing + 1] = -2.0
    return out


def _inside(p: np.ndarray, shape: tuple[int, int], r: int, width: int, height: int) -> np.ndarray:
    """Which entries of a :func:`score_map` of ``p`` (radius ``r``) put the part's centre
    inside a ``width x height`` frame: ``(rows, cols)`` bool."""
    y, x = np.mgrid[0:shape[0], 0:shape[1]]
    cx, cy = entry_centres(p, x, y, r)
    return (cx >= 0) & (cx < width) & (cy >= 0) & (cy < height)


def find_part(template, image: np.ndarray, length_px: float, symmetry: int = 1,
              headings: int = 36, peaks: int = 3, candidates: int = 6, min_ncc: float = 0.35,
              max_scale: float = 1.35) -> list[dict]:
    """Every place of ``image`` where ``template`` (a :class:`loop_core.pose.align.Template`)
    fits, best first.

    :param image: ``(H, W, 3)`` uint8 BGR or ``(H, W)`` grey frame.
    :param length_px: the part's expected length in the image (its OBB's ``w``), pixels.
    :param symmetry: the part's symmetry order (1: headings over 2 pi; k: over 2 pi / k; 0:
        round, one heading and no rotation in the fit).
    :param headings: headings searched over a full turn (spacing ``360 / headings`` degrees;
        the fit converges from half of it).
    :param peaks: places kept per heading. :param candidates: places aligned.
    :return: ``[{"obb": (5,), "ncc": float, "ok": bool}]`` sorted by descending ``ncc``;
        ``ok``: the fit passed the tests of the module docstring.
    """
    if length_px <= 0:
        raise ValueError(f"find_part: length_px must be > 0, got {length_px}")
    grey = gray(image)
    height, width = grey.shape
    scale = float(length_px) / float(template.top_w)
    frame = antialias(grey, scale_bucket(scale))
    order = int(symmetry)
    period = 2 * np.pi / order if order > 0 else 0.0
    count = 1 if order == 0 else max(1, int(round(headings / order)))
    width_px = length_px * template.top_h / template.top_w  # the part's expected width
    p0 = params_from_obb(np.array([width / 2.0, height / 2.0, length_px, width_px, 0.0]),
                         template.top_w)
    radius = float(np.hypot(width, height)) / 2.0 / scale  # every centre of the frame, template px
    spacing = max(1, int(round(template.top_h / 4.0)))  # half the part's width, search px
    places = []
    for k in range(count):
        p = with_heading(p0, k * period / count if order > 0 else 0.0)
        scores, r = score_map(frame, template, p, radius)
        scores[~_inside(p, scores.shape, r, width, height)] = -2.0  # the border is replicated
        for value, x, y in _peaks(scores, peaks, spacing):
            places.append((value, shifted(p, x, y, r)))
    places.sort(key=lambda item: -item[0])
    chosen: list[np.ndarray] = []
    merge = 0.5 * width_px
    for _, params in places:
        if all(np.hypot(*(params[2:] - q[2:])) > merge for q in chosen):
            chosen.append(params)
        if len(chosen) == candidates:
            break
    found = []
    for params in chosen:
        result = align(frame, template, params, rotation=order != 0)
        obb = obb_from_params(result.params, template.top_w, template.top_h)
        ratio = float(obb[2] / length_px)
        inside = 0 <= obb[0] < width and 0 <= obb[1] < height
        ok = (result.ncc >= min_ncc and 1.0 / max_scale <= ratio <= max_scale and inside)
        found.append({"obb": obb, "ncc": float(result.ncc), "ok": bool(ok)})
    found.sort(key=lambda f: -f["ncc"])
    kept: list[dict] = []  # places that converged onto one part are one place
    for f in found:
        if all(np.hypot(*(f["obb"][:2] - g["obb"][:2])) > merge for g in kept):
            kept.append(f)
    return kept


__all__ = ["find_part"]

"""Learn each part's template from labelled frames (no extra hand labels).

Every labelled frame shows its parts at known poses, so each whole instance (visibility >= 0.95)
is resampled into its part's canonical frame (``loop_core.pose.warp``) and the views are
averaged after a photometric normalisation: the template is the part's *mean* appearance over the
headings, lights, scenes and instances of the training data, not one frame's. Averaging is done
twice more after aligning every view to the current mean ("congealing"), which sharpens the
template and removes the label-propagation jitter; the mean correction is taken out, so the
template's frame stays the labels' frame. Pixels whose views disagree (background in the margin,
moving highlights) get low weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import cv2
import numpy as np

from loop_core.geometry import signed_angle_difference
from loop_core.pose.align import LEVELS, Template, align, channels, normalise
from loop_core.pose.warp import params_from_obb, sample


@dataclass
class TemplateConfig:
    """How templates are learnt (``wrapper.pose.learn``).

    :param max_len: longest top-face side of a template, pixels (larger parts are downsampled).
    :param margin: margin around the top face, as a fraction of its width (at least 3 px).
    :param max_views: at most this many views are averaged per part.
    :param congeal: rounds of align-and-average after the first mean.
    :param min_visibility: only instances at least this visible are used (whole parts).
    :param edge_weight: weight of the edge channel against the intensity channel (per pixel).
    """

    max_len: int = 64
    margin: float = 0.3
    max_views: int = 48
    congeal: int = 2
    min_visibility: float = 0.95
    edge_weight: float = 1.0


def gray(image: np.ndarray) -> np.ndarray:
    """BGR uint8 (or grey) -> ``(H, W)`` float32 grey in ``[0, 1]``."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    return image.astype(np.float32) / 255.0


def antialias(image: np.ndarray, scale: float) -> np.ndarray:
    """Blur ``image`` before sampling it at ``scale`` image pixels per template pixel (> 1
    shrinks): sigma ``0.5 * sqrt(scale^2 - 1)``, nothing when it enlarges."""
    if scale <= 1.05:
        return image
    return cv2.GaussianBlur(image, (0, 0), 0.5 * float(np.sqrt(scale * scale - 1.0)))


def scale_bucket(scale: float) -> float:
    """Scales are grouped by 0.25 so one blurred copy of a frame serves many detections."""
    return max(1.0, round(scale * 4.0) / 4.0)


def template_geometry(ws: np.ndarray, hs: np.ndarray, cfg: TemplateConfig):
    """``(top_w, top_h, Wt, Ht)`` of a part from the lengths and widths of its labelled views."""
    med_w, med_h = float(np.median(ws)), float(np.median(hs))
    top_w = min(float(cfg.max_len), med_w)
    top_h = top_w * med_h / med_w
    if top_h > cfg.max_len:  # a part wider than long (ratio < 1)
        top_w, top_h = top_w * cfg.max_len / top_h, float(cfg.max_len)
    margin = max(3.0, cfg.margin * min(top_w, top_h))
    return top_w, top_h, int(round(top_w + 2 * margin)), int(round(top_h + 2 * margin))


def base_weights(top_w: float, top_h: float, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``(top face mask, whole-template mask)``, ``(Ht, Wt)`` float32; the top-face mask is 1
    inside, fading over one pixel at its border (the intensity channel reads the face only)."""
    wt, ht = size
    u = np.abs(np.arange(wt, dtype=np.float32) + 0.5 - wt / 2.0)
    v = np.abs(np.arange(ht, dtype=np.float32) + 0.5 - ht / 2.0)
    fu = np.clip(top_w / 2.0 - 1.0 - u + 0.5, 0.0, 1.0)
    fv = np.clip(top_h / 2.0 - 1.0 - v + 0.5, 0.0, 1.0)
    face = np.outer(fv, fu).astype(np.float32)
    return face, np.ones((ht, wt), np.float32)


def _views_mean(views: list[np.ndarray], face: np.ndarray, whole: np.ndarray,
                top_w: float, top_h: float, edge_weight: float = 1.0) -> Template:
    """The template of a stack of sampled views (each ``(Ht, Wt)`` float32)."""
    intensity, edges = [], []
    spread_i = spread_e = None
    for level, sigma in enumerate(LEVELS):
        ci, ce = [], []
        for v in views:
            i, e = channels(v, sigma)
            ci.append(normalise(i, face)[0])
            ce.append(normalise(e, whole)[0])
        ci, ce = np.stack(ci), np.stack(ce)
        intensity.append(ci.mean(axis=0))
        edges.append(ce.mean(axis=0))
        if level == len(LEVELS) - 1:
            spread_i, spread_e = ci.std(axis=0), ce.std(axis=0)
    # Consistency: a pixel whose views disagree (background, a moving highlight) counts less.
    w_i = face / (1.0 + spread_i ** 2)
    w_e = edge_weight * whole / (1.0 + spread_e ** 2)
    intensity = [normalise(t, w_i)[0].astype(np.float32) for t in intensity]
    edges = [normalise(t, w_e)[0].astype(np.float32) for t in edges]
    return Template(intensity, edges, w_i.astype(np.float32), w_e.astype(np.float32), top_w, top_h)


def learn_part_template(views: list[tuple[np.ndarray, np.ndarray]], cfg: TemplateConfig,
                        rotation: bool = True) -> tuple[Template, int]:
    """The template of one part from ``views``: ``(grey image (H,W) float32, obb (5,))`` pairs.

    :return: ``(template, number of views in the final mean)``.
    """
    obbs = np.array([o for _, o in views])
    top_w, top_h, wt, ht = template_geometry(obbs[:, 2], obbs[:, 3], cfg)
    size = (wt, ht)
    face, whole = base_weights(top_w, top_h, size)
    params = [params_from_obb(o, top_w) for o in obbs]
    ready = [antialias(img, float(np.hypot(p[0], p[1]))) for (img, _), p in zip(views, params)]
    sampled = [sample(img, p, size) for img, p in zip(ready, params)]
    template = _views_mean(sampled, face, whole, top_w, top_h, cfg.edge_weight)
    used = len(sampled)
    for _ in range(cfg.congeal):
        fits = [align(img, template, p, rotation=rotation) for img, p in zip(ready, params)]
        good = [i for i, f in enumerate(fits) if f.ncc > 0.3]
        if len(good) < 2:
            break
        corrections = np.array([_correction(params[i], fits[i].params) for i in good])
        mean = corrections.mean(axis=0)
        moved = [_apply(params[i], corrections[k] - mean) for k, i in enumerate(good)]
        template = _views_mean([sample(ready[i], m, size) for i, m in zip(good, moved)],
                               face, whole, top_w, top_h, cfg.edge_weight)
        used = len(good)
    template.length_px = float(np.median(obbs[:, 2]))
    return template, used


def _correction(p_label: np.ndarray, p_fit: np.ndarray) -> np.ndarray:
    """``(du, dv, dtheta, dlog_s)``: the fit relative to the label, in the label's own frame
    (template pixels along / across the heading)."""
    a, b, tx, ty = p_label
    s2 = a * a + b * b
    d = np.array([p_fit[2] - tx, p_fit[3] - ty])
    # A^-1 d with A = [[a, -b], [b, a]]
    du, dv = (a * d[0] + b * d[1]) / s2, (-b * d[0] + a * d[1]) / s2
    dtheta = float(signed_angle_difference(np.arctan2(p_fit[1], p_fit[0]), np.arctan2(b, a)))
    dlog = 0.5 * np.log((p_fit[0] ** 2 + p_fit[1] ** 2) / s2)
    return np.array([du, dv, dtheta, dlog])


def _apply(p_label: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The inverse of :func:`_correction`: ``p_label`` moved by ``c`` in its own frame."""
    a, b, tx, ty = p_label
    du, dv, dtheta, dlog = c
    t = np.array([tx + a * du - b * dv, ty + b * du + a * dv])
    k = np.exp(dlog)
    cs, sn = np.cos(dtheta), np.sin(dtheta)
    return np.array([k * (a * cs - b * sn), k * (a * sn + b * cs), t[0], t[1]])


def collect_views(samples: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
                  num_classes: int, cfg: TemplateConfig) -> list[list]:
    """Per class, up to ``cfg.max_views`` ``(grey image, obb)`` of whole instances.

    :param samples: ``(image BGR uint8, obb (N,5), cls (N,), visibility (N,))`` per frame; frames
        should be spread over the data (e.g. every k-th frame of every scene).
    """
    views: list[list] = [[] for _ in range(num_classes)]
    for image, obb, cls, vis in samples:
        wanted = [i for i in range(len(cls))
                  if vis[i] >= cfg.min_visibility and len(views[int(cls[i])]) < cfg.max_views]
        if not wanted:
            continue
        g = gray(image)
        for i in wanted:
            views[int(cls[i])].append(crop_around(g, np.asarray(obb[i], dtype=np.float64)))
    return views


def crop_around(image: np.ndarray, obb: np.ndarray, pad: float = 0.6) -> tuple[np.ndarray, np.ndarray]:
    """``(roi, obb in roi coordinates)``: the part's neighbourhood (its circumscribed square
    grown by ``pad`` of its length on each side), so a view keeps kilobytes, not a whole frame."""
    h, w = image.shape[:2]
    r = 0.5 * float(np.hypot(obb[2], obb[3])) * (1.0 + pad) + 4.0
    x0, y0 = max(0, int(np.floor(obb[0] - r))), max(0, int(np.floor(obb[1] - r)))
    x1, y1 = min(w, int(np.ceil(obb[0] + r))), min(h, int(np.ceil(obb[1] + r)))
    moved = obb.copy()
    moved[0] -= x0
    moved[1] -= y0
    return np.ascontiguousarray(image[y0:y1, x0:x1]), moved

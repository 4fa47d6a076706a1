"""Procedural parts for the pretraining corpus: shapes and prints LOOP's 12 parts do not have.

A part is drawn in its own frame in pixels: ``x`` along its **heading** (every family has a
head/tail cue at the ``+x`` end), ``y`` down, the silhouette touching all four sides of its box, so
the box ``(cx, cy, w, h, theta)`` of the placed sprite is the exact oriented box. Eight families
(:data:`FAMILIES`), each with its shape drawn at random within wide limits (length, width, the
head's size and kind) and a random surface: a plain, metallic or coloured body, a cylinder's
shading across it, a print cut from a packaged photograph, printed text, grain.

The corpus (:mod:`loop_core.pretraining`) pastes them onto every table kind the
augmentation knows; the detector pretrained on it is a starting point for a user's own parts
(``detector.init_weights``), not a model of them, so the families are made to be many things,
not any real tool.
"""

from __future__ import annotations

import cv2
import numpy as np

from loop_core.synth.textures import PHOTOS, draw_text, photo_patch, smooth_noise

#: The families, in class order: what a class of the corpus is.
FAMILIES = ("tool", "block", "pliers", "tab_disc", "bracket", "blob", "cylinder", "wedge")

_SS = 4  # supersampling of the silhouette


def _circle(cx: float, cy: float, r: float, n: int = 28, a0: float = 0.0, a1: float = 2 * np.pi
            ) -> np.ndarray:
    a = np.linspace(a0, a1, n, endpoint=False)
    return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)])


def _rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)


def _shape(family: str, rng: np.random.Generator, length: float) -> tuple[list, list]:
    """``(filled, holes)``: polygons ``(M, 2)`` in part-frame pixels (origin anywhere)."""
    L, u = float(length), rng.uniform
    if family == "tool":  # a handle and a head at +x: a ring spanner, a hammer, a screwdriver's blade
        t = L * u(0.07, 0.16)
        handle = _rect(0, -t / 2, L * u(0.6, 0.8), t / 2)
        kind = rng.integers(3)
        if kind == 0:
            r = t * u(1.2, 2.2)
            return [handle, _circle(L - r, 0, r)], [_circle(L - r, 0, r * u(0.35, 0.6), 16)]
        if kind == 1:
            hw = t * u(1.8, 4.0)
            return [handle, _rect(L - t * u(1.0, 2.0), -hw / 2, L, hw / 2)], []
        tip = np.array([[L * 0.7, -t * 0.35], [L, -t * 0.12], [L, t * 0.12], [L * 0.7, t * 0.35]])
        return [_rect(0, -t * u(0.8, 1.4), L * 0.45, t * u(0.8, 1.4)), handle, tip], []
    if family == "block":  # a box or battery with a cap, a notch or a step at +x
        h = L * u(0.25, 0.8)
        body = _rect(0, -h / 2, L, h / 2)
        if rng.random() < 0.5:
            n = min(h, L) * u(0.15, 0.3)
            return [body], [_circle(L, 0, n, 16)]
        cap = _rect(L, -h * u(0.15, 0.35), L + L * u(0.05, 0.12), h * u(0.15, 0.35))
        return [body, cap], []
    if family == "pliers":  # two handles spread at -x, a pivot, closed jaws tapering to +x
        spread, t = L * u(0.12, 0.3), L * u(0.05, 0.09)
        px = L * u(0.55, 0.7)
        arms = []
        for s in (-1, 1):
            arms.append(np.array([[0, s * spread], [0, s * (spread - t)], [px, s * 0.1 * t],
                                  [px, s * 1.2 * t]]))
        jaw = np.array([[px, -1.4 * t], [L, -0.25 * t], [L, 0.25 * t], [px, 1.4 * t]])
        return arms + [jaw, _circle(px, 0, 1.6 * t, 16)], []
    if family == "tab_disc":  # a washer or cap with a tab sticking out at +x
        r = L * u(0.3, 0.42)
        tab = _rect(r, -r * u(0.2, 0.5), L - r, r * u(0.2, 0.5))
        holes = [_circle(r, 0, r * u(0.2, 0.5), 20)] if rng.random() < 0.5 else []
        return [_circle(r, 0, r, 36), tab], holes
    if family == "bracket":  # an L: a bar along x and a leg down at +x
        t = L * u(0.1, 0.22)
        leg = L * u(0.25, 0.6)
        return [_rect(0, 0, L, t), _rect(L - t * u(1.0, 1.8), 0, L, leg)], []
    if family == "blob":  # a star-convex outline with its longest spike along +x
        k = int(rng.integers(7, 13))
        a = np.sort(rng.uniform(0, 2 * np.pi, k))
        a[0] = 0.0
        r = L / 2 * u(0.45, 0.85, k)
        r[0] = L / 2
        squash = u(0.4, 1.0)
        return [np.column_stack([r * np.cos(a), r * np.sin(a) * squash])], []
    if family == "cylinder":  # a rod or bottle: a body and a narrower neck at +x
        h = L * u(0.18, 0.4)
        neck = L * u(0.12, 0.3)
        return [_rect(0, -h / 2, L - neck, h / 2),
                _rect(L - neck, -h * u(0.2, 0.35), L, h * u(0.2, 0.35))], []
    if family == "wedge":  # a trapezoid narrowing towards +x (a chisel, a blade, a bolt's tip)
        h0 = L * u(0.3, 0.7)
        h1 = h0 * u(0.1, 0.5)
        return [np.array([[0, -h0 / 2], [L, -h1 / 2], [L, h1 / 2], [0, h0 / 2]])], []
    raise ValueError(f"unknown part family {family!r}: choose one of {', '.join(FAMILIES)}")


def _surface(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """A random body ``(h, w, 3)`` float32 BGR 0..255."""
    kind = rng.random()
    if kind < 0.35:  # metal: grey, a little tint
        g = rng.uniform(60, 210)
        base = np.array([g, g, g]) * rng.uniform(0.9, 1.1, 3)
    else:  # moulded or painted: any colour
        hsv = np.uint8([[[rng.integers(180), rng.integers(40, 256), rng.integers(40, 256)]]])
        base = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0, 0].astype(np.float64)
    img = np.empty((h, w, 3), np.float32)
    img[:] = base
    if rng.random() < 0.5:  # a cylinder's or a bevel's shading across the part
        y = np.linspace(-1, 1, h, dtype=np.float32)[:, None, None]
        img *= 1.0 - rng.uniform(0.2, 0.5) * y ** 2 + rng.uniform(-0.15, 0.15) * y
    if rng.random() < 0.4:  # a print: a crop of a photograph over part of the body
        pw, ph = max(2, int(w * rng.uniform(0.3, 0.9))), max(2, int(h * rng.uniform(0.3, 0.9)))
        x0, y0 = int(rng.integers(0, w - pw + 1)), int(rng.integers(0, h - ph + 1))
        name = PHOTOS[int(rng.integers(len(PHOTOS)))]
        crop = (rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8))
        img[y0:y0 + ph, x0:x0 + pw] = photo_patch(name, (pw, ph), crop)
    if rng.random() < 0.3 and h > 10:  # printed text along the heading
        words = ("LOT", "M6", "12V", "ACME", "A-07", "PART", "OK", "2x5", "REF", "IN")
        text = " ".join(rng.choice(words, int(rng.integers(1, 3))))
        col = tuple(int(c) for c in rng.integers(0, 256, 3))
        draw_text(img, text, (w * rng.uniform(0.05, 0.4), h * rng.uniform(0.5, 0.8)),
                  h * rng.uniform(0.2, 0.4), col)
    grain = rng.uniform(0, 25)
    if grain > 2:
        img += grain * smooth_noise(rng, (h, w), max(2.0, min(w, h) / 6))[..., None]
    return img


def random_sprite(rng: np.random.Generator, family: int, length_px: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One random part of family ``FAMILIES[family]`` about ``length_px`` long.

    :returns: ``(bgr, mask, obb)``: the sprite ``(H, W, 3)`` uint8, its silhouette ``(H, W)``
        uint8 (0..255, anti-aliased) and its exact oriented box ``(5,)`` in sprite pixels
        (heading 0: the head/tail cue at the box's ``+x`` end).
    """
    filled, holes = _shape(FAMILIES[int(family)], rng, float(length_px))
    pts = np.concatenate(filled)
    lo, hi = pts.min(0), pts.max(0)
    pad = 2.0
    size = np.ceil(hi - lo + 2 * pad).astype(int)
    w, h = int(size[0]), int(size[1])
    shift = pad - lo

    # the silhouette's exact coverage: filled at _SS x the resolution without anti-aliasing (OpenCV
    # puts pixel centres at integers; LOOP's pixel i covers [i, i+1)), then averaged down
    def scaled(polys):
        return [np.round((p + shift) * _SS - 0.5).astype(np.int32) for p in polys]

    big = np.zeros((h * _SS, w * _SS), np.uint8)
    cv2.fillPoly(big, scaled(filled), 255)
    if holes:
        cv2.fillPoly(big, scaled(holes), 0)
    mask = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA)
    body = _surface(rng, w, h)
    if rng.random() < 0.5:  # a second material over the head end (a cap, a grip, a tip)
        x = int(w * rng.uniform(0.6, 0.85))
        body[:, x:] = _surface(rng, w - x, h)
    bgr = np.clip(body, 0, 255).astype(np.uint8)
    centre = (lo + hi) / 2 + shift
    obb = np.array([centre[0], centre[1], hi[0] - lo[0], hi[1] - lo[1], 0.0])
    return bgr, mask, obb

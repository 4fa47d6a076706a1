"""Table surfaces of the four background families of the LOOP dataset.

``homogeneous`` (a matte single colour), ``wood`` (planks with procedural grain), ``black``
(dark cloth) and ``clutter`` (photographs laid on the table under paint drips and splatter, in the
spirit of the paper's Pollock prints). Features are sized in millimetres, so a table looks the
same at any resolution. Every function returns BGR ``uint8`` ``(H, W, 3)``, deterministic for
its generator.
"""

from __future__ import annotations

import cv2
import numpy as np

from loop_core.synth.textures import PHOTOS, photo, photo_patch, smooth_noise

FAMILIES = ("homogeneous", "wood", "black", "clutter")


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(img, 0, 255).astype(np.uint8)


def homogeneous(rng: np.random.Generator, shape: tuple[int, int], px_per_mm: float) -> np.ndarray:
    """A matte table of one colour with soft illumination changes and a fine paper/cloth grain."""
    h, w = shape
    palette = np.array([[200, 200, 198], [178, 196, 212], [214, 200, 170], [170, 190, 175],
                        [150, 150, 152], [196, 180, 200]], np.float32)
    base = palette[rng.integers(len(palette))] * rng.uniform(0.9, 1.08)
    light = 1.0 + 0.07 * smooth_noise(rng, shape, 400 * px_per_mm, 2)
    grain = 4.0 * smooth_noise(rng, shape, 1.5 * px_per_mm, 2)
    return _to_u8(base[None, None, :] * light[..., None] + grain[..., None])


def wood(rng: np.random.Generator, shape: tuple[int, int], px_per_mm: float) -> np.ndarray:
    """Planks along x with growth rings warped by noise, fibres, colour variation and seams."""
    h, w = shape
    tones = np.array([[[60, 105, 160], [35, 70, 120]], [[90, 140, 190], [50, 95, 150]],
                      [[50, 80, 120], [25, 45, 75]], [[110, 160, 205], [70, 115, 165]]], np.float32)
    light, dark = tones[rng.integers(len(tones))]
    plank_px = rng.uniform(90, 160) * px_per_mm
    y = np.arange(h, dtype=np.float32)[:, None]
    x = np.arange(w, dtype=np.float32)[None, :]
    plank = np.floor(y / plank_px)
    warp = smooth_noise(rng, shape, 120 * px_per_mm, 3) * 14 * px_per_mm
    offsets = rng.uniform(0, 1000, int(h / plank_px) + 2).astype(np.float32) * px_per_mm
    period = rng.uniform(3.0, 6.0) * px_per_mm
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (y + warp + offsets[plank.astype(int)][:, :1]
                                            + 0.02 * x) / period)
    rings = rings ** 3
    fibre = smooth_noise(rng, (h, max(w // 25, 4)), 2.0 * px_per_mm, 2)
    fibre = cv2.resize(fibre, (w, h), interpolation=cv2.INTER_LINEAR)
    t = np.clip(0.55 * rings + 0.25 * fibre + 0.2, 0, 1)
    shade = rng.uniform(0.85, 1.12, int(h / plank_px) + 2).astype(np.float32)[plank.astype(int)]
    img = (light[None, None] * (1 - t[..., None]) + dark[None, None] * t[..., None]) * shade[..., None]
    seam = np.abs((y % plank_px) - 0.0) < 0.8 * px_per_mm
    img = np.where(seam[..., None], img * 0.45, img)
    return _to_u8(img)


def black(rng: np.random.Generator, shape: tuple[int, int], px_per_mm: float) -> np.ndarray:
    """Dark cloth: near-black with a fine weave, a faint sheen and a few light specks."""
    base = rng.uniform(14, 30)
    sheen = 10 * smooth_noise(rng, shape, 300 * px_per_mm, 2)
    weave = 3.0 * smooth_noise(rng, shape, 0.8 * px_per_mm, 1)
    img = (base + sheen + weave)[..., None] * np.array([1.0, 1.0, 1.05], np.float32)
    out = _to_u8(img)
    n = int(shape[0] * shape[1] / (px_per_mm ** 2) / 4000)
    ys, xs = rng.integers(0, shape[0], n), rng.integers(0, shape[1], n)
    for yy, xx in zip(ys, xs):
        cv2.circle(out, (int(xx), int(yy)), max(1, int(0.3 * px_per_mm)),
                   (int(rng.uniform(60, 140)),) * 3, -1, cv2.LINE_AA)
    return out


def clutter(rng: np.random.Generator, shape: tuple[int, int], px_per_mm: float) -> np.ndarray:
    """Photographic prints laid on the table, then Pollock-like drips and splatter over them."""
    h, w = shape
    out = homogeneous(rng, shape, px_per_mm)
    area_mm2 = h * w / px_per_mm ** 2
    for _ in range(int(area_mm2 / (200 * 200) * 2.5) + 3):  # prints
        name = PHOTOS[rng.integers(len(PHOTOS))]
        pw, ph = rng.uniform(120, 300, 2) * px_per_mm
        tile = photo_patch(name, (int(pw), int(ph)), (rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.7),
                                                        rng.uniform(0.5, 1.0)))
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        m = cv2.getRotationMatrix2D((pw / 2, ph / 2), rng.uniform(0, 360), 1.0)
        rad = 0.5 * np.hypot(pw, ph) + 2
        x0, y0 = int(max(cx - rad, 0)), int(max(cy - rad, 0))
        x1, y1 = int(min(cx + rad, w)), int(min(cy + rad, h))
        if x1 <= x0 or y1 <= y0:
            continue
        m[:, 2] += [cx - pw / 2 - x0, cy - ph / 2 - y0]
        size = (x1 - x0, y1 - y0)
        warped = cv2.warpAffine(tile, m, size, flags=cv2.INTER_LINEAR)
        mask = cv2.warpAffine(np.full(tile.shape[:2], 255, np.uint8), m, size)
        np.copyto(out[y0:y1, x0:x1], warped, where=(mask > 127)[..., None])
    palette = [(20, 20, 20), (235, 235, 235), (30, 200, 240), (40, 40, 200), (160, 80, 30),
               (60, 140, 60), (200, 200, 60)]
    n_strokes = int(area_mm2 / (100 * 100) * 2) + 10
    for _ in range(n_strokes):  # drips: wandering poured lines of varying width
        color = palette[rng.integers(len(palette))]
        n = int(rng.integers(8, 40))
        step = rng.uniform(6, 25, n) * px_per_mm
        ang = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.normal(0, 0.5, n))
        pts = np.column_stack([rng.uniform(0, w) + np.cumsum(step * np.cos(ang)),
                               rng.uniform(0, h) + np.cumsum(step * np.sin(ang))])
        thick = max(1, int(rng.uniform(0.4, 3.5) * px_per_mm))
        cv2.polylines(out, [np.round(pts * 16).astype(np.int32)], False, color, thick,
                      cv2.LINE_AA, 4)
    n_splats = int(area_mm2 / (100 * 100) * 2) + 5
    for _ in range(n_splats):  # splatter: clusters of drops around a centre
        color = palette[rng.integers(len(palette))]
        c = rng.uniform(0, [w, h])
        k = int(rng.integers(10, 60))
        pts = c + rng.normal(0, rng.uniform(5, 30) * px_per_mm, (k, 2))
        radii = np.maximum(1, rng.exponential(0.8, k) * px_per_mm).astype(int)
        # whole pixels as int() makes them (towards zero), as Python ints: the loop is then not
        # spent converting numpy scalars (a third of a table's time)
        for (px, py), r in zip(pts.astype(np.int64).tolist(), radii.tolist()):
            cv2.circle(out, (px, py), r, color, -1, cv2.LINE_AA)
    return out


_MAKERS = {"homogeneous": homogeneous, "wood": wood, "black": black, "clutter": clutter}


def make_background(family: str, rng: np.random.Generator, shape: tuple[int, int],
                    px_per_mm: float) -> np.ndarray:
    """A table surface of ``family`` (one of :data:`FAMILIES`): BGR uint8 ``shape = (H, W)``."""
    try:
        maker = _MAKERS[family]
    except KeyError:
        raise ValueError(f"unknown background family {family!r}; choose one of: "
                         f"{', '.join(FAMILIES)}") from None
    return maker(rng, (int(shape[0]), int(shape[1])), float(px_per_mm))


def fit_image(img: np.ndarray, shape: tuple[int, int], rng: np.random.Generator | None = None
              ) -> np.ndarray:
    """A user's background photo cropped (randomly if ``rng``) and resized to cover ``(H, W)``."""
    h, w = shape
    ih, iw = img.shape[:2]
    s = max(h / ih, w / iw)
    rw, rh = int(np.ceil(iw * s)), int(np.ceil(ih * s))
    big = cv2.resize(img, (rw, rh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    x0 = 0 if rng is None else int(rng.integers(0, rw - w + 1))
    y0 = 0 if rng is None else int(rng.integers(0, rh - h + 1))
    out = big[y0:y0 + h, x0:x0 + w]
    if out.ndim == 2:
        out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
    return np.ascontiguousarray(out[..., :3])


__all__ = ["FAMILIES", "make_background", "fit_image", "homogeneous", "wood", "black", "clutter",
           "photo"]

"""The 12 parts of the LOOP dataset: designs, sprites and the class table.

Each part is a flat object drawn in its own frame, in millimetres: the origin is the centre of
its nominal box, ``x`` points along the **heading** (the box's first edge ``p0 -> p1``), ``y``
points down (the image convention), and the silhouette touches all four sides of the box
``[-w/2, w/2] x [-h/2, h/2]``. So the box ``(0, 0, w, h, 0)`` seen through any similarity is
the exact ground-truth OBB, and ``ratio = w / h``.

Every part has a heading cue (a handle, a connector, a cap, a notch, printed text that reads
along the heading). ``artifact_orange`` and ``box_brown`` look nearly half-turn symmetric: their
only cues are a small notch (artifact_orange) and a small printed label near one corner
(box_brown). They are *not* symmetric, so, as in the paper, their symmetry order is 1 (every
part has order 1: none of the designs is truly symmetric).

``fill`` in :data:`PARTS` is the area of the silhouette over the area of its box (holes are not
part of the silhouette): the IoU a perfect mask reaches against its OBB polygon.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import cv2
import numpy as np

from loop_core.data.model import ClassInfo
from loop_core.synth.textures import draw_text, photo_patch, text_width

_SHIFT = 4
_ONE = 1 << _SHIFT


def rrect_points(x0: float, y0: float, x1: float, y1: float, r: float, n: int = 6) -> np.ndarray:
    """Polygon ``(M, 2)`` (mm) of a rectangle with rounded corners of radius ``r``, clockwise."""
    r = max(0.0, min(r, (x1 - x0) / 2, (y1 - y0) / 2))
    if r == 0:
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
    pts = []
    for cx, cy, a0 in ((x1 - r, y0 + r, -np.pi / 2), (x1 - r, y1 - r, 0.0),
                       (x0 + r, y1 - r, np.pi / 2), (x0 + r, y0 + r, np.pi)):
        a = a0 + np.linspace(0, np.pi / 2, n)
        pts.append(np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)]))
    return np.concatenate(pts)


class Painter:
    """Draws a part in millimetres onto a sprite of ``px_per_mm`` resolution.

    Sprite pixel ``(i, j)`` covers ``[i, i+1) x [j, j+1)`` (continuous pixel coordinates); the
    part's origin is the sprite's centre. ``color`` is BGR float32 ``(Hs, Ws, 3)`` (0..255) and
    ``alpha`` float32 ``(Hs, Ws)`` (0..1, anti-aliased).
    """

    def __init__(self, w_mm: float, h_mm: float, px_per_mm: float, margin_mm: float = 1.5,
                 print_offset_mm=(0.0, 0.0)):
        self.w, self.h, self.r = float(w_mm), float(h_mm), float(px_per_mm)
        # print (photo patches and text) is laid on the moulded body with this offset (mm, part
        # frame): an instance's print registration (loop_core.synth.realism); the silhouette and
        # the painted (moulded) features do not move
        self.print_offset = np.asarray(print_offset_mm, float).reshape(2)
        self.albedo = None  # the colour before shade(): set by shade()
        self.material: dict = {}
        self.ws = int(np.ceil((w_mm + 2 * margin_mm) * px_per_mm))
        self.hs = int(np.ceil((h_mm + 2 * margin_mm) * px_per_mm))
        self.half = np.array([self.ws / (2 * self.r), self.hs / (2 * self.r)])
        self.color = np.zeros((self.hs, self.ws, 3), np.float32)
        # The silhouette is drawn 4x supersampled without anti-aliasing (OpenCV's filled polygons
        # cover about half a pixel more than the polygon on every side; at 4x that bias is an
        # eighth of a sprite pixel), then area-averaged down: an unbiased coverage alpha.
        self._ss = 4
        self._alpha_ss = np.zeros((self.hs * self._ss, self.ws * self._ss), np.uint8)
        yy, xx = np.mgrid[0:self.hs, 0:self.ws].astype(np.float32)
        self.x = (xx + 0.5) / self.r - self.half[0]  # mm of each pixel centre
        self.y = (yy + 0.5) / self.r - self.half[1]

    # -- coordinates ----------------------------------------------------------------------
    def to_px(self, pts_mm, supersample: int = 1) -> np.ndarray:
        """mm ``(M, 2)`` -> OpenCV fixed-point pixel coordinates (int32, ``_SHIFT`` bits)."""
        p = (np.asarray(pts_mm, float).reshape(-1, 2) + self.half) * self.r * supersample - 0.5
        return np.round(p * _ONE).astype(np.int32)

    @property
    def _alpha(self) -> np.ndarray:
        """The silhouette's coverage at sprite resolution, uint8 0..255."""
        return cv2.resize(self._alpha_ss, (self.ws, self.hs), interpolation=cv2.INTER_AREA)

    # -- silhouette -----------------------------------------------------------------------
    def solid(self, pts_mm) -> None:
        cv2.fillPoly(self._alpha_ss, [self.to_px(pts_mm, self._ss)], 255, cv2.LINE_8, _SHIFT)

    def hole(self, pts_mm) -> None:
        cv2.fillPoly(self._alpha_ss, [self.to_px(pts_mm, self._ss)], 0, cv2.LINE_8, _SHIFT)

    def solid_circle(self, c_mm, r_mm) -> None:
        self.solid(circle_points(c_mm, r_mm))

    def hole_circle(self, c_mm, r_mm) -> None:
        self.hole(circle_points(c_mm, r_mm))

    # -- colour ---------------------------------------------------------------------------
    def fill(self, bgr) -> None:
        self.color[:] = np.asarray(bgr, np.float32)

    def paint(self, pts_mm, bgr) -> None:
        cv2.fillPoly(self.color, [self.to_px(pts_mm)], tuple(float(v) for v in bgr),
                     cv2.LINE_AA, _SHIFT)

    def paint_circle(self, c_mm, r_mm, bgr) -> None:
        self.paint(circle_points(c_mm, r_mm), bgr)

    def line(self, p0_mm, p1_mm, bgr, width_mm: float) -> None:
        a, b = self.to_px([p0_mm, p1_mm])
        cv2.line(self.color, tuple(int(v) for v in a), tuple(int(v) for v in b),
                 tuple(float(v) for v in bgr), max(1, int(round(width_mm * self.r))), cv2.LINE_AA,
                 _SHIFT)

    def patch(self, img_bgr: np.ndarray, x0: float, y0: float, x1: float, y1: float,
              opacity: float = 1.0) -> None:
        """Paste an image (resized) over the rectangle ``[x0, x1] x [y0, y1]`` mm."""
        x0, x1 = x0 + self.print_offset[0], x1 + self.print_offset[0]
        y0, y1 = y0 + self.print_offset[1], y1 + self.print_offset[1]
        ih, iw = img_bgr.shape[:2]
        sx, sy = (x1 - x0) * self.r / iw, (y1 - y0) * self.r / ih
        tx, ty = (x0 + self.half[0]) * self.r, (y0 + self.half[1]) * self.r
        m = np.array([[sx, 0, tx + 0.5 * sx - 0.5], [0, sy, ty + 0.5 * sy - 0.5]])
        warped = cv2.warpAffine(img_bgr.astype(np.float32), m, (self.ws, self.hs),
                                flags=cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR)
        mask = cv2.warpAffine(np.ones((ih, iw), np.float32), m, (self.ws, self.hs))[..., None]
        mask *= opacity
        self.color = self.color * (1 - mask) + warped * mask

    def text(self, text: str, x_mm: float, y_mm: float, height_mm: float, bgr,
             max_width_mm: float | None = None) -> None:
        """Text reading along the heading, baseline-left at ``(x_mm, y_mm)``."""
        h_px = height_mm * self.r
        if max_width_mm is not None:
            tw = text_width(text, h_px)
            if tw > max_width_mm * self.r:
                h_px *= max_width_mm * self.r / tw
        org = (np.array([x_mm, y_mm]) + self.print_offset + self.half) * self.r
        img = np.clip(self.color, 0, 255).astype(np.uint8)
        draw_text(img, text, org, h_px, tuple(int(v) for v in bgr))
        changed = np.any(img != np.clip(self.color, 0, 255).astype(np.uint8), axis=2)
        self.color[changed] = img[changed]

    # -- shading --------------------------------------------------------------------------
    def shade(self, gradient: float = 0.15, bevel_mm: float = 1.2, bevel: float = 0.18,
              specular: float = 0.0, spec_y: float = -0.2, grain: float = 0.0,
              rng: np.random.Generator | None = None) -> None:
        """Material shading: light from the top-left, darker bevelled rims, an optional specular
        band along the heading at ``spec_y`` (fraction of h) and brushed grain along x.

        The unshaded colour and these parameters are kept (``albedo``, ``material``, ``grain``):
        ``loop_core.synth.realism`` replaces this part-frame shading by a lamp fixed in the world."""
        self.albedo = self.color.copy()
        self.material = {"gradient": gradient, "bevel_mm": bevel_mm, "bevel": bevel,
                         "specular": specular, "grain": grain}
        self.grain = None
        f = 1.0 - gradient * (self.x / self.w + self.y / self.h)
        if bevel > 0:
            d = cv2.distanceTransform((self._alpha > 127).astype(np.uint8), cv2.DIST_L2, 3)
            d = np.minimum(d, 1e4)  # no background pixel at all gives FLT_MAX
            f = f * (1.0 - bevel * np.clip(1.0 - d / max(bevel_mm * self.r, 1e-6), 0, 1))
        if specular > 0:
            f = f + specular * np.exp(-((self.y / self.h - spec_y) / 0.12) ** 2)
        if grain > 0:
            rng = rng or np.random.default_rng(0)
            n = rng.standard_normal((self.hs, max(self.ws // 12, 2))).astype(np.float32)
            n = cv2.resize(n, (self.ws, self.hs), interpolation=cv2.INTER_LINEAR)
            f = f * (1.0 + grain * n)
            self.grain = (1.0 + grain * n).astype(np.float32)
        self.color *= f[..., None].astype(np.float32)

    def sprite(self) -> "Sprite":
        a = self._alpha.astype(np.float32) / 255.0
        premul = np.clip(self.color, 0, 255) * a[..., None]
        rgba = np.dstack([premul, a * 255.0]).astype(np.float32)
        return Sprite(rgba, self.r, self.half.copy(), self.w, self.h)


def circle_points(c_mm, r_mm, n: int = 32) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.column_stack([c_mm[0] + r_mm * np.cos(a), c_mm[1] + r_mm * np.sin(a)])


@dataclass(frozen=True)
class Sprite:
    """A rendered part: premultiplied BGRA float32 ``(Hs, Ws, 4)`` (BGR*alpha in 0..255 and
    alpha*255), at ``px_per_mm``; sprite pixel ``p`` (continuous) is part point
    ``p / px_per_mm - half_mm`` (mm)."""

    rgba: np.ndarray
    px_per_mm: float
    half_mm: np.ndarray
    w_mm: float
    h_mm: float

    def sprite_to_part(self) -> np.ndarray:
        """3x3 matrix: continuous sprite pixels -> part mm."""
        s = 1.0 / self.px_per_mm
        return np.array([[s, 0, -self.half_mm[0]], [0, s, -self.half_mm[1]], [0, 0, 1.0]])

    def samples_mm(self, max_points: int = 1500) -> tuple[np.ndarray, np.ndarray]:
        """Points ``(M, 2)`` mm inside the silhouette and their weights ``(M,)`` (alpha): the
        area samples used for visibility fractions."""
        a = self.rgba[..., 3] / 255.0
        ys, xs = np.nonzero(a > 0.02)
        step = max(1, int(np.ceil(np.sqrt(len(xs) / max_points))))
        keep = (xs % step == 0) & (ys % step == 0)
        xs, ys = xs[keep], ys[keep]
        pts = np.column_stack([(xs + 0.5) / self.px_per_mm - self.half_mm[0],
                               (ys + 0.5) / self.px_per_mm - self.half_mm[1]])
        return pts, a[ys, xs].astype(np.float64)


# -- the 12 designs (mm, BGR colours) -------------------------------------------------------

def _artifact_black(p: Painter, rng):
    w, h = p.w, p.h
    p.solid([[-w / 2 + 10, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2],
             [-w / 2, -h / 2 + 7], [-w / 2 + 10, -h / 2 + 7]])  # L-notch at the back-top
    p.hole_circle((w / 2 - 16, 0), 4.5)
    p.fill((34, 32, 30))
    p.paint(rrect_points(-w / 2 + 6, -4, w / 2 - 28, 4, 2), (52, 50, 48))  # a moulded rib
    p.shade(gradient=0.25, bevel=-0.9, bevel_mm=1.5, specular=0.8, spec_y=-0.3, grain=0.03, rng=rng)


def _artifact_metal(p: Painter, rng):
    w, h, c = p.w, p.h, 6.0
    p.solid([[-w / 2, -h / 2], [w / 2 - c, -h / 2], [w / 2, -h / 2 + c], [w / 2, h / 2 - c],
             [w / 2 - c, h / 2], [-w / 2, h / 2]])  # front corners chamfered
    p.hole_circle((-w / 2 + 16, 0), 5.0)
    p.hole_circle((w / 2 - 22, 0), 2.8)
    p.fill((168, 166, 160))
    p.shade(gradient=0.3, bevel=-0.35, bevel_mm=1.0, specular=0.35, spec_y=0.15, grain=0.08, rng=rng)


def _artifact_orange(p: Painter, rng):
    w, h = p.w, p.h
    p.solid(rrect_points(-w / 2, -h / 2, w / 2, h / 2, 6.0))
    p.hole_circle((-w / 2 + 18, 0), 6.0)
    p.hole_circle((w / 2 - 18, 0), 6.0)
    p.hole([[w / 2 - 2.2, -2.5], [w / 2 + 1, -2.5], [w / 2 + 1, 2.5], [w / 2 - 2.2, 2.5]])  # cue
    p.fill((20, 110, 235))
    p.shade(gradient=0.2, bevel=0.25, bevel_mm=2.0, specular=0.12, spec_y=-0.3, rng=rng)


def _artifact_white(p: Painter, rng):
    w, h = p.w, p.h
    p.solid([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2],
             [-w / 2, h / 2 - 6], [-w / 2 + 6, h / 2 - 6], [-w / 2 + 6, -h / 2 + 6],
             [-w / 2, -h / 2 + 6]])  # side notches at the back
    p.fill((222, 226, 228))
    p.paint(rrect_points(w / 2 - 20, -h / 2 + 8, w / 2 - 8, h / 2 - 8, 2.0), (200, 204, 206))
    p.line((-w / 2 + 14, -h / 2 + 10), (-w / 2 + 14, h / 2 - 10), (190, 194, 196), 1.2)
    p.shade(gradient=0.18, bevel=0.2, bevel_mm=1.8, rng=rng)


def _clip(p: Painter, rng):
    w, h = p.w, p.h
    p.solid([[-w / 2, -h / 2], [w / 2 - 8, -h / 2 + 5], [w / 2, -h / 2 + 5], [w / 2, h / 2 - 5],
             [w / 2 - 8, h / 2 - 5], [-w / 2, h / 2]])  # a binder clip: wide back, lip in front
    p.fill((28, 28, 30))
    p.paint([[w / 2 - 8, -h / 2 + 5], [w / 2, -h / 2 + 5], [w / 2, h / 2 - 5],
             [w / 2 - 8, h / 2 - 5]], (60, 60, 64))
    for sgn in (-1, 1):  # the silver wire handles folded over the back
        p.line((-w / 2 + 2, sgn * (h / 2 - 3)), (w / 2 - 14, sgn * 5), (200, 200, 205), 1.4)
    p.line((w / 2 - 14, -5), (w / 2 - 14, 5), (200, 200, 205), 1.4)
    p.shade(gradient=0.2, bevel=-0.6, bevel_mm=1.2, specular=0.5, spec_y=0.25, rng=rng)


def _screwdriver(p: Painter, rng):
    w, h = p.w, p.h
    hx1 = -w / 2 + 58
    p.solid(rrect_points(-w / 2, -h / 2, hx1, h / 2, 6.0))  # handle
    p.solid([[hx1 - 1, -4.5], [hx1 + 6, -3.2], [hx1 + 6, 3.2], [hx1 - 1, 4.5]])  # ferrule
    p.solid([[hx1 + 6, -2.6], [w / 2 - 6, -2.6], [w / 2 - 6, 2.6], [hx1 + 6, 2.6]])  # shaft
    p.solid([[w / 2 - 6, -2.6], [w / 2, -1.2], [w / 2, 1.2], [w / 2 - 6, 2.6]])  # flat tip
    p.fill((185, 188, 190))
    p.paint(rrect_points(-w / 2, -h / 2, hx1, h / 2, 6.0), (30, 40, 200))
    for k in range(5):
        x = -w / 2 + 10 + 9 * k
        p.paint(rrect_points(x, -h / 2 + 3, x + 4, h / 2 - 3, 1.5), (20, 200, 240))
    p.shade(gradient=0.2, bevel=0.3, bevel_mm=1.5, specular=0.3, spec_y=-0.1, rng=rng)


def _battery(color, photo_name, tint, label, band):
    def design(p: Painter, rng):
        w, h = p.w, p.h
        body_x1 = w / 2 - 3.0
        p.solid(rrect_points(-w / 2, -h / 2, body_x1, h / 2, 2.5))
        p.solid(rrect_points(body_x1 - 1, -4.5, w / 2, 4.5, 1.2))  # + terminal nub
        p.fill(color)
        p.patch(photo_patch(photo_name, (int(w * 4), int(h * 4)), (0.4, 0.5, 0.7), tint, 0.8),
                -w / 2 + 6, -h / 2, body_x1 - 12, h / 2, opacity=0.45)
        p.paint([[body_x1 - 9, -h / 2], [body_x1, -h / 2], [body_x1, h / 2], [body_x1 - 9, h / 2]],
                band)
        p.paint(rrect_points(body_x1 - 1, -4.5, w / 2, 4.5, 1.2), (180, 182, 186))
        p.text(label, -w / 2 + 7, 3.6, 8.0, (235, 235, 235), max_width_mm=w - 22)
        p.text("+", body_x1 - 7.5, 2.8, 6.0, (20, 20, 20))
        p.shade(gradient=0.15, bevel=0.35, bevel_mm=4.0, specular=0.45, spec_y=-0.25, rng=rng)
    return design


def _box_brown(p: Painter, rng):
    w, h = p.w, p.h
    p.solid(rrect_points(-w / 2, -h / 2, w / 2, h / 2, 1.5))
    p.fill((70, 120, 165))
    half = photo_patch("gravel", (int(w * 2), int(h * 2)), (0.5, 0.5, 0.8), (60, 110, 170), 0.9)
    full = np.concatenate([half[:, : half.shape[1] // 2],
                           half[::-1, ::-1][:, half.shape[1] // 2:]], axis=1)  # half-turn print
    p.patch(full, -w / 2, -h / 2, w / 2, h / 2, opacity=0.55)
    p.paint([[-w / 2, -4], [w / 2, -4], [w / 2, 4], [-w / 2, 4]], (120, 160, 190))  # tape
    p.paint(rrect_points(w / 2 - 17, h / 2 - 10, w / 2 - 4, h / 2 - 4, 0.8), (225, 230, 232))
    p.text("LOT 7", w / 2 - 16.5, h / 2 - 5.5, 3.4, (40, 40, 40), max_width_mm=12)  # subtle cue
    p.shade(gradient=0.12, bevel=0.12, bevel_mm=1.0, grain=0.04, rng=rng)


def _box_yellow(p: Painter, rng):
    w, h = p.w, p.h
    p.solid(rrect_points(-w / 2, -h / 2, w / 2, h / 2, 1.5))
    p.fill((40, 205, 245))
    p.patch(photo_patch("coffee", (int(w * 3), int(h * 3)), (0.45, 0.5, 0.7)),
            -w / 2 + 4, -h / 2 + 4, -2, h / 2 - 4)
    p.text("LOOP", 2, -3, 12, (30, 60, 160), max_width_mm=w / 2 - 6)
    p.text("TEA", 2, 16, 10, (30, 30, 30), max_width_mm=w / 2 - 6)
    p.shade(gradient=0.12, bevel=0.15, bevel_mm=1.0, rng=rng)


def _glue(p: Painter, rng):
    w, h = p.w, p.h
    cap_x0 = w / 2 - 22
    p.solid(rrect_points(-w / 2, -h / 2 + 1.5, cap_x0 + 1, h / 2 - 1.5, 3.5))
    p.solid(rrect_points(cap_x0, -h / 2, w / 2, h / 2, 2.5))
    p.fill((235, 235, 238))
    p.patch(photo_patch("chelsea", (int(w * 3), int(h * 3)), (0.45, 0.45, 0.8)),
            -w / 2 + 4, -h / 2 + 1.5, cap_x0 - 30, h / 2 - 1.5)
    p.text("GLUE", cap_x0 - 28, 5, 12, (160, 40, 30), max_width_mm=26)
    p.paint(rrect_points(cap_x0, -h / 2, w / 2, h / 2, 2.5), (170, 60, 30))
    p.shade(gradient=0.15, bevel=0.3, bevel_mm=5.0, specular=0.4, spec_y=-0.25, rng=rng)


def _pendrive(p: Painter, rng):
    w, h = p.w, p.h
    body_x1 = w / 2 - 12
    p.solid(rrect_points(-w / 2, -h / 2, body_x1, h / 2, 4.0))
    p.solid([[body_x1 - 1, -6], [w / 2, -6], [w / 2, 6], [body_x1 - 1, 6]])  # USB connector
    p.hole_circle((-w / 2 + 5, 0), 2.2)  # key-ring hole
    p.fill((90, 50, 40))
    p.patch(photo_patch("rocket", (int(w * 3), int(h * 3)), (0.5, 0.45, 0.6)),
            -w / 2 + 10, -h / 2 + 3, body_x1 - 4, h / 2 - 3)
    p.text("16GB", -w / 2 + 11, h / 2 - 4.5, 5, (255, 255, 255), max_width_mm=14)
    p.paint([[body_x1, -6], [w / 2, -6], [w / 2, 6], [body_x1, 6]], (196, 198, 200))
    p.paint(rrect_points(w / 2 - 8, -3.5, w / 2 - 5, -1, 0.3), (60, 60, 60))
    p.paint(rrect_points(w / 2 - 8, 1, w / 2 - 5, 3.5, 0.3), (60, 60, 60))
    p.shade(gradient=0.15, bevel=0.25, bevel_mm=1.5, specular=0.25, spec_y=-0.25, rng=rng)


@dataclass(frozen=True)
class PartDesign:
    """A part: class name, nominal box ``w x h`` mm (w along the heading), textured flag, the
    function that draws it, and its symmetry order (1 for all 12, see the module docstring)."""

    name: str
    w_mm: float
    h_mm: float
    textured: bool
    draw: Callable[[Painter, np.random.Generator], None]
    symmetry: int = 1

    @property
    def ratio(self) -> float:
        return self.w_mm / self.h_mm

    def class_info(self) -> ClassInfo:
        return ClassInfo(self.name, self.ratio, self.symmetry, self.textured)


PARTS: tuple[PartDesign, ...] = (
    PartDesign("artifact_black", 84.0, 44.0, False, _artifact_black),
    PartDesign("artifact_metal", 100.0, 36.0, False, _artifact_metal),
    PartDesign("artifact_orange", 76.0, 50.0, False, _artifact_orange),
    PartDesign("artifact_white", 70.0, 56.0, False, _artifact_white),
    PartDesign("clip", 56.0, 34.0, False, _clip),
    PartDesign("screwdriver", 120.0, 24.0, False, _screwdriver),
    PartDesign("battery_black", 62.0, 26.0, True,
               _battery((40, 38, 36), "hubble_deep_field", (90, 90, 90), "ULTRA", (40, 120, 200))),
    PartDesign("battery_green", 62.0, 26.0, True,
               _battery((50, 140, 40), "grass", (60, 170, 60), "POWER", (30, 30, 30))),
    PartDesign("box_brown", 92.0, 64.0, True, _box_brown),
    PartDesign("box_yellow", 100.0, 58.0, True, _box_yellow),
    PartDesign("glue", 96.0, 30.0, True, _glue),
    PartDesign("pendrive", 58.0, 20.0, True, _pendrive),
)
PART_NAMES: tuple[str, ...] = tuple(p.name for p in PARTS)
CLASSES: list[ClassInfo] = [p.class_info() for p in PARTS]


def part_index(name: str) -> int:
    try:
        return PART_NAMES.index(name)
    except ValueError:
        raise KeyError(f"unknown part {name!r}; parts are: {', '.join(PART_NAMES)}") from None


def draw_part(index: int, px_per_mm: float, print_offset_mm=(0.0, 0.0),
              margin_mm: float = 1.5) -> Painter:
    """The painter of part ``index`` after its design has drawn it (colour, alpha, and the
    unshaded ``albedo`` and ``material`` the realism effects start from)."""
    design = PARTS[index]
    p = Painter(design.w_mm, design.h_mm, px_per_mm, margin_mm, print_offset_mm)
    design.draw(p, np.random.default_rng(1000 + index))  # the class design is the same everywhere
    return p


@lru_cache(maxsize=64)
def _sprite_cached(index: int, px_per_mm_key: int) -> Sprite:
    return draw_part(index, px_per_mm_key / 1000.0).sprite()


def part_sprite(index: int, px_per_mm: float) -> Sprite:
    """The sprite of part ``index`` (into :data:`PARTS`) at ``px_per_mm`` (cached, read-only)."""
    return _sprite_cached(int(index), int(round(px_per_mm * 1000)))


def fill_ratio(index: int, px_per_mm: float = 8.0) -> float:
    """Silhouette area over box area of part ``index`` (measured on its sprite)."""
    s = part_sprite(index, px_per_mm)
    area = s.rgba[..., 3].sum() / 255.0 / px_per_mm ** 2
    return float(area / (PARTS[index].w_mm * PARTS[index].h_mm))


__all__ = ["PARTS", "PART_NAMES", "CLASSES", "PartDesign", "Painter", "Sprite", "part_sprite",
           "part_index", "fill_ratio", "draw_part", "rrect_points", "circle_points"]

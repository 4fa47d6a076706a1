"""Layouts of parts on a table and the renderer that views them through a :class:`Camera`.

``layout = make_layout(rng, parts, region_mm=...)`` places parts (poses in table mm) without
overlap; ``Table(layout, background, px_per_mm)`` composites the background and every *static*
part once into a large table canvas; ``Table.render(camera)`` then makes one frame with a single
``cv2.warpAffine`` of the canvas (``warpPerspective`` under tilt) plus one small warp per
*dynamic* part (a part with a height, which moves with parallax, or a part that moves during the
video). ``render_view(layout, camera, background)`` is the one-call form (it caches the table).

The ground truth is computed, not measured: the corners of each part's nominal box are projected
through the camera's homography of the part's top plane and turned into an OBB with
``loop_core.geometry.corners_to_obb`` (exact for a camera that looks straight down; under tilt the
projected box is not a rectangle and the OBB is its best-fit rectangle). The visibility of a part
is the alpha-weighted fraction of area samples of its silhouette that land inside the image.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass, field

import cv2
import numpy as np

from loop_core.geometry import corners_to_obb, obb_to_corners
from loop_core.synth.backgrounds import fit_image, make_background
from loop_core.synth.camera import Camera, project
from loop_core.synth.parts import PARTS, Sprite, part_sprite
from loop_core.synth.realism import (RealismConfig, make_appearance, shadow_offset_mm,
                                     specular_maps, thickness_mm, wall_shade)


# -- layouts ---------------------------------------------------------------------------------

@dataclass
class Layout:
    """Parts on a planar table.

    :param parts: ``(N,)`` int, indices into :data:`loop_core.synth.parts.PARTS`.
    :param poses: ``(N, 3)`` float: ``x_mm, y_mm`` of each part's box centre on the table and its
        heading ``psi`` (radians, table frame, same convention as theta).
    :param heights: ``(N,)`` mm, height of each part's top face above the table (0: flat parts,
        the paper's hypothesis 3; different heights give parallax).
    """

    parts: np.ndarray
    poses: np.ndarray
    heights: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self):
        self.parts = np.asarray(self.parts, dtype=np.int64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 3)
        if self.heights is None or np.size(self.heights) == 0:
            self.heights = np.zeros(len(self.parts))
        self.heights = np.asarray(self.heights, dtype=np.float64).reshape(-1)
        if not (len(self.parts) == len(self.poses) == len(self.heights)):
            raise ValueError(f"layout: parts, poses and heights lengths differ ({len(self.parts)}, "
                             f"{len(self.poses)}, {len(self.heights)})")
        if len(self.parts) and (self.parts.min() < 0 or self.parts.max() >= len(PARTS)):
            raise ValueError(f"layout: part indices must be in 0..{len(PARTS) - 1}")

    def __len__(self) -> int:
        return len(self.parts)

    def sizes_mm(self) -> np.ndarray:
        """``(N, 2)`` nominal box sizes ``(w, h)`` mm."""
        return np.array([[PARTS[i].w_mm, PARTS[i].h_mm] for i in self.parts]).reshape(-1, 2)

    def obb_mm(self, poses: np.ndarray | None = None) -> np.ndarray:
        """``(N, 5)`` boxes in table mm (LOOP's OBB convention on the table frame)."""
        p = self.poses if poses is None else np.asarray(poses, float).reshape(-1, 3)
        return np.column_stack([p[:, :2], self.sizes_mm(), p[:, 2] % (2 * np.pi)])

    def digest(self) -> str:
        h = hashlib.sha1()
        for a in (self.parts, self.poses, self.heights):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()


def _overlaps(cand: np.ndarray, others: np.ndarray) -> np.ndarray:
    """Separating-axis test of one convex quad ``(4, 2)`` against quads ``(M, 4, 2)`` -> ``(M,)``."""
    if len(others) == 0:
        return np.zeros(0, bool)
    quads = np.concatenate([np.broadcast_to(cand, others.shape)[:, None], others[:, None]], 1)
    edges = np.roll(quads, -1, axis=2) - quads  # (M, 2, 4, 2)
    axes = np.stack([-edges[..., 1], edges[..., 0]], -1)[:, :, :2].reshape(len(others), 4, 2)
    pa = np.einsum("mkd,vd->mkv", axes, cand)  # (M, 4 axes, 4 vertices)
    pb = np.einsum("mkd,mvd->mkv", axes, others)
    sep = (pa.max(2) < pb.min(2)) | (pb.max(2) < pa.min(2))
    return ~sep.any(1)


def make_layout(rng: np.random.Generator, parts=None, region_mm=(480.0, 360.0),
                min_gap_mm: float = 8.0, heights_mm: float | tuple[float, float] = 0.0,
                centre_mm=(0.0, 0.0), max_tries: int = 4000) -> Layout:
    """Random non-overlapping poses of ``parts`` inside a rectangle of the table.

    :param parts: indices into ``PARTS`` or class names (default: all 12, each once).
    :param region_mm: ``(width, height)`` of the rectangle (centred on ``centre_mm``) that must
        contain every part's box.
    :param min_gap_mm: free space kept between any two boxes.
    :param heights_mm: a number (every part's top face at that height) or a range ``(lo, hi)``
        drawn per part (uneven heights: parallax, breaks hypothesis 3).
    :raises ValueError: when the parts do not fit (make the region larger or the gap smaller).
    """
    from loop_core.synth.parts import part_index

    if parts is None:
        idx = np.arange(len(PARTS))
    else:
        idx = np.array([part_index(p) if isinstance(p, str) else int(p) for p in parts], int)
    sizes = np.array([[PARTS[i].w_mm, PARTS[i].h_mm] for i in idx]).reshape(-1, 2)
    order = np.argsort(-sizes.prod(1), kind="stable")  # big parts first
    rw, rh = region_mm
    poses = np.zeros((len(idx), 3))
    placed = np.zeros((0, 4, 2))
    for k in order:
        w, h = sizes[k]
        grown = np.array([[0, 0, w + min_gap_mm, h + min_gap_mm, 0.0]])
        for _ in range(max_tries):
            psi = rng.uniform(0, 2 * np.pi)
            c, s = abs(np.cos(psi)), abs(np.sin(psi))
            hx, hy = 0.5 * (w * c + h * s), 0.5 * (w * s + h * c)
            if hx * 2 > rw or hy * 2 > rh:
                continue
            x = rng.uniform(-rw / 2 + hx, rw / 2 - hx) + centre_mm[0]
            y = rng.uniform(-rh / 2 + hy, rh / 2 - hy) + centre_mm[1]
            grown[0, :2], grown[0, 4] = (x, y), psi
            quad = obb_to_corners(grown)[0]
            if not _overlaps(quad, placed).any():
                poses[k] = (x, y, psi)
                placed = np.concatenate([placed, quad[None]])
                break
        else:
            raise ValueError(f"make_layout: could not place {PARTS[idx[k]].name} without overlap in "
                             f"a {rw:g} x {rh:g} mm region after {max_tries} tries; enlarge "
                             f"region_mm, lower min_gap_mm or lay fewer parts")
    if np.ndim(heights_mm) == 0:
        heights = np.full(len(idx), float(heights_mm))
    else:
        heights = rng.uniform(heights_mm[0], heights_mm[1], len(idx))
    return Layout(idx, poses, heights)


# -- warping helpers (continuous pixel convention -> OpenCV's integer-centre one) -------------

_HALF = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
_MHALF = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1.0]])


def to_cv(m: np.ndarray) -> np.ndarray:
    """A 3x3 map between continuous pixel coordinates, as OpenCV expects it (pixel centres at
    integers)."""
    return _MHALF @ m @ _HALF


def is_affine(h: np.ndarray, tol: float = 1e-12) -> bool:
    return abs(h[2, 0]) < tol and abs(h[2, 1]) < tol


def warp(src: np.ndarray, m: np.ndarray, size: tuple[int, int], border=cv2.BORDER_CONSTANT
         ) -> np.ndarray:
    """Warp ``src`` by the continuous 3x3 map ``m`` (source px -> destination px) into an image of
    ``size = (width, height)`` (bilinear)."""
    mc = to_cv(m)
    if is_affine(mc):
        return cv2.warpAffine(src, (mc / mc[2, 2])[:2], size, flags=cv2.INTER_LINEAR,
                              borderMode=border)
    return cv2.warpPerspective(src, mc, size, flags=cv2.INTER_LINEAR, borderMode=border)


def _pose_matrix(x: float, y: float, psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, x], [s, c, y], [0, 0, 1.0]])


def composite_sprite(dst: np.ndarray, sprite: Sprite, m: np.ndarray, shadow: float = 0.0,
                     shadow_offset_px=(0.0, 0.0), shadow_blur_px: float = 0.0) -> None:
    """Alpha-composite ``sprite`` into ``dst`` (uint8 or float32 BGR, in place) through the
    continuous map ``m`` (sprite px -> dst px), warping only the destination region it covers.
    ``shadow`` (0..1) darkens a blurred, offset copy of the silhouette first."""
    hs, ws = sprite.rgba.shape[:2]
    corners = project(m, np.array([[0, 0], [ws, 0], [ws, hs], [0, hs]], float))
    pad = 2 + (3 * shadow_blur_px + np.abs(shadow_offset_px).max() if shadow > 0 else 0)
    x0, y0 = np.floor(corners.min(0) - pad).astype(int)
    x1, y1 = np.ceil(corners.max(0) + pad).astype(int)
    H, W = dst.shape[:2]
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if x1 <= x0 or y1 <= y0:
        return
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
    size = (x1 - x0, y1 - y0)
    roi = dst[y0:y1, x0:x1].astype(np.float32)
    if shadow > 0:
        off = np.array([[1, 0, shadow_offset_px[0]], [0, 1, shadow_offset_px[1]], [0, 0, 1.0]])
        sa = warp(np.ascontiguousarray(sprite.rgba[..., 3]), shift @ off @ m, size)
        if shadow_blur_px > 0:
            sa = cv2.GaussianBlur(sa, (0, 0), shadow_blur_px)
        roi *= (1.0 - shadow * sa / 255.0)[..., None]
    w = warp(sprite.rgba, shift @ m, size)
    a = w[..., 3:4] / 255.0
    roi = roi * (1.0 - a) + w[..., :3]
    dst[y0:y1, x0:x1] = np.clip(roi, 0, 255) if dst.dtype == np.uint8 else roi


def composite_shadow(dst: np.ndarray, alpha_u8: np.ndarray, m: np.ndarray, strength: float,
                     offset_px, blur_px: float) -> None:
    """Darken ``dst`` (float32 BGR, in place) under a blurred silhouette ``alpha_u8`` placed by
    the map ``m`` (sprite px -> dst px) and moved by ``offset_px``."""
    hs, ws = alpha_u8.shape[:2]
    off = np.array([[1, 0, offset_px[0]], [0, 1, offset_px[1]], [0, 0, 1.0]])
    corners = project(off @ m, np.array([[0, 0], [ws, 0], [ws, hs], [0, hs]], float))
    pad = 2 + 3 * blur_px
    H, W = dst.shape[:2]
    x0, y0 = np.maximum(np.floor(corners.min(0) - pad).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(corners.max(0) + pad).astype(int), [W, H])
    if x1 <= x0 or y1 <= y0:
        return
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
    sa = warp(alpha_u8.astype(np.float32), shift @ off @ m, (int(x1 - x0), int(y1 - y0)))
    if blur_px > 0:
        sa = cv2.GaussianBlur(sa, (0, 0), blur_px)
    dst[y0:y1, x0:x1] *= (1.0 - strength * sa / 255.0)[..., None]


_TWICE = np.diag([2.0, 2.0, 1.0])  # half-resolution map px -> sprite px


def add_highlight(dst: np.ndarray, spec: np.ndarray, m: np.ndarray) -> None:
    """Add a half-resolution highlight map (uint8 grey levels, premultiplied) placed by ``m``
    (sprite px -> dst px) to ``dst`` (uint8 BGR, in place, saturating)."""
    hh, ww = spec.shape
    mm = m @ _TWICE
    corners = project(mm, np.array([[0, 0], [ww, 0], [ww, hh], [0, hh]], float))
    H, W = dst.shape[:2]
    x0, y0 = np.maximum(np.floor(corners.min(0) - 1).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(corners.max(0) + 1).astype(int), [W, H])
    if x1 <= x0 or y1 <= y0:
        return
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
    sw = warp(spec, shift @ mm, (int(x1 - x0), int(y1 - y0)))
    dst[y0:y1, x0:x1] = cv2.add(dst[y0:y1, x0:x1], cv2.merge([sw, sw, sw]))


# -- the prepared table ---------------------------------------------------------------------

@dataclass
class ShadowConfig:
    """A soft contact shadow under each part: ``strength`` 0..1, offset and blur in mm."""

    strength: float = 0.3
    offset_mm: tuple[float, float] = (1.2, 1.8)
    blur_mm: float = 1.6


class Table:
    """A table ready to be filmed: background and static parts composited once into a canvas.

    :param layout: the parts and their poses.
    :param background: a family name (``homogeneous``, ``wood``, ``black``, ``clutter``) or a BGR
        uint8 image stretched over the table extent.
    :param px_per_mm: canvas resolution; use at least the largest image scale the camera reaches
        (``Camera.scale()``) so that warps only shrink.
    :param extent_mm: ``(x0, y0, x1, y1)`` of the table area on the canvas; the camera must stay
        inside it (beyond, the background is mirrored).
    :param dynamic: ``(N,)`` bool, parts drawn per frame instead of baked into the canvas (parts
        with a height are always dynamic).
    :param background_seed: seed of the procedural background.
    """

    def __init__(self, layout: Layout, background="homogeneous", px_per_mm: float = 1.6,
                 extent_mm=(-450.0, -350.0, 450.0, 350.0), dynamic=None,
                 shadow: ShadowConfig | None = ShadowConfig(), background_seed: int = 0,
                 realism: RealismConfig | None = None, instance_seed: int = 0):
        self.realism = realism if realism is not None and realism.active else None
        rz = self.realism
        self.relief = rz is not None and rz.relief > 0
        if self.relief:  # every part is a slab: its top face (the labelled box) is that high
            layout = Layout(layout.parts, layout.poses, layout.heights + np.array(
                [thickness_mm(i, rz) for i in layout.parts]))
        self.layout = layout
        self.r = float(px_per_mm)
        self.extent = np.asarray(extent_mm, float)
        x0, y0, x1, y1 = self.extent
        cw, ch = int(np.ceil((x1 - x0) * self.r)), int(np.ceil((y1 - y0) * self.r))
        self.mm_to_canvas = np.array([[self.r, 0, -x0 * self.r], [0, self.r, -y0 * self.r], [0, 0, 1.0]])
        self.canvas_to_mm = np.linalg.inv(self.mm_to_canvas)
        if isinstance(background, str):
            canvas = make_background(background, np.random.default_rng(background_seed), (ch, cw),
                                     self.r)
        else:
            canvas = fit_image(np.asarray(background, np.uint8), (ch, cw))
        self.shadow = shadow
        self.dynamic = (np.zeros(len(layout), bool) if dynamic is None
                        else np.asarray(dynamic, bool).reshape(-1).copy())
        moving = self.dynamic.copy()  # parts that move on the table (their shadow moves too)
        self.dynamic |= layout.heights != 0
        self.apps = None
        if rz is not None and (rz.lighting > 0 or rz.relief > 0 or rz.instance > 0):
            self.apps = []
            for k, i in enumerate(layout.parts):
                rng = np.random.default_rng([int(instance_seed), 19, k]) if rz.instance > 0 else None
                self.apps.append(make_appearance(int(i), self.r, float(layout.poses[k, 2]),
                                                 layout.poses[k, :2], rz, rng))
            self.sprites = [a.sprite for a in self.apps]
        else:
            self.sprites = [part_sprite(i, self.r) for i in layout.parts]
        self._baked_shadow = np.zeros(len(layout), bool)
        canvas = canvas.astype(np.float32)
        for k in range(len(layout)):
            m = self.mm_to_canvas @ _pose_matrix(*layout.poses[k]) @ self.sprites[k].sprite_to_part()
            if not self.dynamic[k]:
                self._composite(canvas, k, m, self.r)
            elif self.relief and not moving[k] and shadow is not None and shadow.strength > 0:
                # a slab's contact shadow lies on the table, cast away from the lamp: baked
                off = shadow_offset_mm(layout.poses[k, :2], self.apps[k].thickness, rz)
                composite_shadow(canvas, self.apps[k].alpha_u8, m, shadow.strength,
                                 off * self.r, (shadow.blur_mm + 0.1 * self.apps[k].thickness) * self.r)
                self._baked_shadow[k] = True
        self.canvas = np.clip(canvas + 0.5, 0, 255).astype(np.uint8)
        self._samples = [s.samples_mm() for s in self.sprites]

    def _composite(self, dst, k, m, px_per_mm):
        sh = self.shadow
        if sh is None or sh.strength <= 0 or self._baked_shadow[k]:
            composite_sprite(dst, self.sprites[k], m)
        else:
            composite_sprite(dst, self.sprites[k], m, sh.strength,
                             np.asarray(sh.offset_mm) * px_per_mm, sh.blur_mm * px_per_mm)

    def render(self, camera: Camera, poses: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One frame through ``camera``.

        :param poses: optional ``(N, 3)`` poses for this frame (only dynamic parts may differ from
            the layout's).
        :return: ``(image, obb, visibility)``: BGR uint8 ``(H, W, 3)``, ``(N, 5)`` ground-truth
            OBBs in image pixels (layout order) and ``(N,)`` visible fractions in ``[0, 1]``.
        """
        lay = self.layout
        poses = lay.poses if poses is None else np.asarray(poses, float).reshape(-1, 3)
        if poses is not lay.poses:
            moved = np.any(np.abs(poses - lay.poses) > 1e-9, axis=1)
            if np.any(moved & ~self.dynamic):
                bad = [PARTS[lay.parts[k]].name for k in np.nonzero(moved & ~self.dynamic)[0]]
                raise ValueError(f"parts {bad} are baked into the table canvas and cannot move; "
                                 f"pass dynamic=... for them when building the Table")
        size = (camera.width, camera.height)
        h0 = camera.plane_to_image(0.0)
        img = warp(self.canvas, h0 @ self.canvas_to_mm, size, cv2.BORDER_REFLECT)
        dyn = np.nonzero(self.dynamic)[0]
        spec = self._specular(camera, poses)
        planes = {h: camera.plane_to_image(h) for h in np.unique(lay.heights[dyn])}
        for k in dyn[np.argsort(lay.heights[dyn], kind="stable")]:  # taller parts drawn on top
            hk = planes[lay.heights[k]]
            pose = _pose_matrix(*poses[k])
            m = hk @ pose @ self.sprites[k].sprite_to_part()
            if self.relief:
                self._composite_slab(img, k, m, h0 @ pose @ self.sprites[k].sprite_to_part(),
                                     camera, poses[k], spec[k])
            else:
                self._composite(img, k, m, camera.scale(lay.heights[k]))
                if spec[k] is not None:
                    add_highlight(img, spec[k], m)
        for k in np.nonzero(~self.dynamic)[0]:
            if spec[k] is not None:
                m = h0 @ _pose_matrix(*poses[k]) @ self.sprites[k].sprite_to_part()
                add_highlight(img, spec[k], m)
        obb, vis = self.ground_truth(camera, poses)
        return img, obb, vis

    def _specular(self, camera: Camera, poses: np.ndarray) -> list:
        """Per part, its highlight map for this camera (``None`` without lighting)."""
        if self.apps is None or self.realism.lighting <= 0:
            return [None] * len(self.layout)
        centres = np.column_stack([poses[:, :2], self.layout.heights])
        cam = np.array([camera.x_mm, camera.y_mm, camera.height_mm])
        return specular_maps(self.apps, centres, cam, self.realism)

    def _composite_slab(self, dst, k, m_top, m_base, camera, pose, spec) -> None:
        """A part with relief: its side faces (the silhouette at the table swept up to the top
        face: the band that shows towards the image centre) in the wall colour, then its top
        face, then its highlight; one ROI, uint8 warps of the small sprite only."""
        app = self.apps[k]
        hs, ws = app.alpha_u8.shape[:2]
        box = np.array([[0, 0], [ws, 0], [ws, hs], [0, hs]], float)
        c_top, c_base = project(m_top, box), project(m_base, box)
        allc = np.concatenate([c_top, c_base])
        H, W = dst.shape[:2]
        x0, y0 = np.maximum(np.floor(allc.min(0) - 2).astype(int), 0)
        x1, y1 = np.minimum(np.ceil(allc.max(0) + 2).astype(int), [W, H])
        if x1 <= x0 or y1 <= y0:
            return
        shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
        size = (int(x1 - x0), int(y1 - y0))
        roi = dst[y0:y1, x0:x1]
        d = c_top.mean(0) - c_base.mean(0)  # image px, base -> top (at the sprite centre)
        mc = (to_cv(shift @ m_top))[:2]
        w4 = cv2.warpAffine(app.bgra_u8, mc, size, flags=cv2.INTER_LINEAR)
        a_top = cv2.extractChannel(w4, 3)
        top = cv2.cvtColor(w4, cv2.COLOR_BGRA2BGR)
        if np.hypot(*d) > 0.35:
            # the side faces: the silhouette at the table (its own warp: it is smaller than the
            # top face by (Z - t) / Z, which hides the side faces turned away from the nadir)
            # swept along base -> top
            base = warp(app.alpha_u8, shift @ m_base, size)
            n = int(np.ceil(np.abs(d).max()))
            kernel = np.zeros((2 * n + 1, 2 * n + 1), np.uint8)
            # dilate: out(x) = max over kernel offsets o of in(x + o); offsets 0 .. -d sweep the
            # base up to the top face
            cv2.line(kernel, (n, n), (int(round(n - d[0])), int(round(n - d[1]))), 1, 1)
            band = cv2.max(cv2.dilate(base, kernel, anchor=(n, n)), a_top)
            # the visible faces look towards the camera's nadir: lit by the lamp or not
            towards = np.array([camera.x_mm, camera.y_mm]) - pose[:2]
            wall = app.wall_bgr * wall_shade(np.array([*pose[:2], 0.5 * app.thickness]), towards,
                                             self.realism)
            # top over wall over table: roi (1 - band) + wall (band - a) + top  (band >= a)
            inv = cv2.bitwise_not(band)
            wall_a = cv2.subtract(band, a_top)
            roi = cv2.multiply(roi, cv2.merge([inv, inv, inv]), scale=1.0 / 255)
            roi = cv2.add(roi, cv2.multiply(cv2.merge([wall_a, wall_a, wall_a]),
                                            (*wall.tolist(), 0.0), scale=1.0 / 255))
        else:
            inv = cv2.bitwise_not(a_top)
            roi = cv2.multiply(roi, cv2.merge([inv, inv, inv]), scale=1.0 / 255)
        roi = cv2.add(roi, top)
        if spec is not None:
            sw = warp(spec, shift @ m_top @ _TWICE, size)
            roi = cv2.add(roi, cv2.merge([sw, sw, sw]))
        dst[y0:y1, x0:x1] = roi

    def ground_truth(self, camera: Camera, poses: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
        """``(obb (N, 5), visibility (N,))`` of every part through ``camera`` (see module doc)."""
        lay = self.layout
        poses = lay.poses if poses is None else poses
        box = lay.obb_mm(poses)
        corners = obb_to_corners(box)  # (N, 4, 2) table mm
        out_c = np.empty_like(corners)
        vis = np.empty(len(lay))
        W, H = camera.width, camera.height
        for hp in np.unique(lay.heights):
            sel = np.nonzero(lay.heights == hp)[0]
            hk = camera.plane_to_image(hp)
            out_c[sel] = project(hk, corners[sel])
            for k in sel:
                c = out_c[k]
                if c[:, 0].min() >= 0 and c[:, 0].max() <= W and c[:, 1].min() >= 0 \
                        and c[:, 1].max() <= H:
                    vis[k] = 1.0  # the silhouette lies inside its box: all of it is in view
                    continue
                if c[:, 0].max() <= 0 or c[:, 0].min() >= W or c[:, 1].max() <= 0 \
                        or c[:, 1].min() >= H:
                    vis[k] = 0.0
                    continue
                pts, wts = self._samples[k]
                q = project(hk @ _pose_matrix(*poses[k]), pts)
                inside = (q[:, 0] >= 0) & (q[:, 0] < W) & (q[:, 1] >= 0) & (q[:, 1] < H)
                vis[k] = float(wts[inside].sum() / wts.sum())
        return corners_to_obb(out_c), vis


# -- one-call rendering (for other modules, e.g. an eye-in-hand simulator) --------------------

_CACHE: "OrderedDict[tuple, Table]" = OrderedDict()


def _bucket_resolution(scale: float) -> float:
    """Round a resolution up to a power of 1.25 so that small height changes reuse a table."""
    return float(1.25 ** np.ceil(np.log(max(scale, 1e-3)) / np.log(1.25)))


def render_view(layout: Layout, camera: Camera, background="homogeneous", *,
                background_seed: int = 0, px_per_mm: float | None = None,
                shadow: ShadowConfig | None = ShadowConfig(), margin_mm: float = 100.0
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render ``layout`` through ``camera`` over ``background``: ``(bgr, obb (N,5), vis (N,))``.

    Builds (and caches, two entries) a :class:`Table` whose canvas covers the layout and the
    camera's footprint at a resolution of at least the camera's scale; successive views of the
    same layout from nearby poses reuse it, so a moving camera costs one warp per view.
    """
    lay_c = obb_to_corners(layout.obb_mm()).reshape(-1, 2) if len(layout) else np.zeros((0, 2))
    foot = camera.footprint_mm(0.0)
    pts = np.concatenate([lay_c, foot])
    grid = 200.0
    lo = np.floor((pts.min(0) - margin_mm) / grid) * grid
    hi = np.ceil((pts.max(0) + margin_mm) / grid) * grid
    r = px_per_mm if px_per_mm is not None else _bucket_resolution(
        camera.scale(float(layout.heights.max()) if len(layout) else 0.0))
    bkey = background if isinstance(background, str) else hashlib.sha1(
        np.ascontiguousarray(background).tobytes()).hexdigest()
    key = (layout.digest(), bkey, background_seed, r, tuple(lo), tuple(hi), repr(shadow))
    table = _CACHE.get(key)
    if table is None:
        table = Table(layout, background, r, (*lo, *hi), shadow=shadow,
                      background_seed=background_seed)
        _CACHE[key] = table
        while len(_CACHE) > 2:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return table.render(camera)

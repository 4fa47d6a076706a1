"""Training augmentation for oriented labels: pure functions over an image and its OBBs.

Rotation is the augmentation that matters for LOOP: turning the image by a random angle, with the
OBBs turned alike, gives every angle bin examples from few frames (the bin is recomputed from the
new heading by the codec afterwards). Scale and photometric jitter are mild. No flips: a mirrored
part does not exist on the table, and flipping would swap clockwise and counter-clockwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from loop_core.geometry import (as_obbs, iou_pairs, obb_to_aabb, obb_to_corners, overlap_matrix,
                               transform_obbs)


#: Default scale of a generated table, image pixels per millimetre (uniform; the demo camera's
#: is 1.25).
TABLE_PX_PER_MM = (0.9, 1.6)


@dataclass
class AugmentConfig:
    """Options (``train.augment`` in ``conf/train/*.yaml``).

    :param rotate: turn each sample by an angle drawn uniformly from ``[0, 360)`` degrees.
    :param rotate_prob: probability that a sample is rotated at all.
    :param scale: ``(low, high)`` uniform zoom about the image centre.
    :param translate: maximal shift as a fraction of the image size.
    :param brightness: maximal additive brightness change (0..255 scale).
    :param contrast: maximal relative contrast change.
    :param saturation: maximal relative saturation change.
    :param hue: maximal hue shift in OpenCV hue units (0..180).
    :param channel_gain: sd of a per-channel colour gain (white balance, an instance's tint; 0:
        off), drawn per sample and clipped to ``[0.7, 1.3]``.
    :param grey_prob: probability that a sample is turned grey (its three channels the same);
        the detector then cannot rest on a part's colour alone (0: off).
    :param min_visibility: instances less visible than this after the warp are dropped.
    :param paste_prob: probability that a sample gets parts pasted from another training frame
        (copy-paste: each pasted part is cut along its OBB, turned by a random angle and put at a
        random free place; more part/background/neighbour combinations from the same frames).
    :param paste_max: at most this many parts pasted into one sample.
    :param background_prob: probability that a sample's whole parts (visibility >= 0.95) are
        moved onto another table instead of their own (:func:`on_table`), each part turned and
        placed at random. A training video shows a handful of tables; this shows the parts on
        surfaces they were never filmed on (0: off, the default). ``auto`` (in a mapping given
        to :func:`augment_config`): by the number of scenes the training frames come from,
        :data:`AUTO_BACKGROUND_PROB`.
    :param background_tables: the kinds of table drawn from (uniformly) with
        ``background_prob``: ``photo`` (a random crop of one of the packaged photographs,
        :data:`loop_core.synth.textures.PHOTOS`) or one of the generator's background families
        (:data:`loop_core.synth.backgrounds.FAMILIES`: ``homogeneous``, ``wood``, ``black``,
        ``clutter``), each drawn with a seed of its own (a new table every sample); a kind
        listed twice is drawn twice as often.
    :param background_px_per_mm: ``(low, high)`` uniform scale of a generated table (image
        pixels per millimetre of its planks, prints and drips; the demo camera's is 1.25).
    :param cut: how a part is cut out of its frame when it is moved onto another table or
        pasted: ``box`` (its OBB, with the table in the box's corners) or ``mask`` (its
        silhouette inside the OBB, :func:`part_mask`; the OBB where that fails).
    :param table_light: on a sample whose parts were moved onto another table
        (``background_prob``), the probability of a room's light drawn over it
        (:func:`table_light`): a soft shadow under each part cast away from a lamp, the lamp's
        uneven light, a slight blur and sensor noise (0: off).
    """

    rotate: bool = True
    rotate_prob: float = 1.0
    scale: tuple[float, float] = (0.8, 1.2)
    translate: float = 0.05
    brightness: float = 25.0
    contrast: float = 0.2
    saturation: float = 0.3
    hue: float = 4.0
    channel_gain: float = 0.0
    grey_prob: float = 0.0
    min_visibility: float = 0.6
    paste_prob: float = 0.0
    paste_max: int = 4
    background_prob: float = 0.0
    background_tables: tuple = ("photo",)
    background_px_per_mm: tuple[float, float] = TABLE_PX_PER_MM
    cut: str = "box"
    table_light: float = 0.0

    def __post_init__(self):
        from loop_core.synth.backgrounds import FAMILIES

        self.background_tables = tuple(str(t) for t in self.background_tables)
        kinds = ("photo",) + FAMILIES
        wrong = [t for t in self.background_tables if t not in kinds]
        if wrong or not self.background_tables:
            raise ValueError(f"train.augment.background_tables={list(self.background_tables)}: "
                             f"choose one or more of {list(kinds)}")
        if isinstance(self.background_prob, str) or not 0.0 <= float(self.background_prob) <= 1.0:
            raise ValueError(f"train.augment.background_prob={self.background_prob!r}: a "
                             f"probability in [0, 1], or auto (by the training data's scenes)")
        if self.cut not in ("box", "mask"):
            raise ValueError(f"train.augment.cut={self.cut!r}: choose box or mask")
        if not 0.0 <= float(self.table_light) <= 1.0:
            raise ValueError(f"train.augment.table_light={self.table_light}: a probability in [0, 1]")


#: ``background_prob: auto`` (``loop train``'s default): with the training frames from one
#: scene (one video of one table) most samples are moved onto drawn tables, the only other
#: tables the model sees; from several scenes (videos or shoots, on other tables) fewer, so
#: that the real tables' samples keep most of the work. Measured: one video, 0.6 against 0.3
#: and 0.8; real photographs of two shoots, 0.3 against 0.6 (BENCHMARKS.md, issue 36).
AUTO_BACKGROUND_PROB = {"one scene": 0.6, "several scenes": 0.3}


def augment_config(mapping, scenes: int) -> AugmentConfig:
    """The :class:`AugmentConfig` of ``train.augment`` (a mapping), its ``background_prob:
    auto`` resolved for training frames from ``scenes`` scenes (:data:`AUTO_BACKGROUND_PROB`)."""
    options = dict(mapping or {})
    if options.get("background_prob") == "auto":
        key = "one scene" if scenes <= 1 else "several scenes"
        options["background_prob"] = AUTO_BACKGROUND_PROB[key]
    return AugmentConfig(**options)


def random_similarity(rng: np.random.Generator, width: int, height: int,
                      cfg: AugmentConfig) -> np.ndarray:
    """A 2x3 similarity about the image centre: random turn, zoom and shift."""
    angle = rng.uniform(0.0, 360.0) if cfg.rotate and rng.random() < cfg.rotate_prob else 0.0
    scale = rng.uniform(*cfg.scale)
    matrix = cv2.getRotationMatrix2D((width / 2.0, height / 2.0), angle, scale)
    matrix[:, 2] += rng.uniform(-cfg.translate, cfg.translate, 2) * (width, height)
    return matrix


def visible_fraction(obb: np.ndarray, width: int, height: int) -> np.ndarray:
    """Fraction of each OBB's area that lies inside the image ``[0,W]x[0,H]``: ``(N,5) -> (N,)``."""
    obb = as_obbs(obb)
    if len(obb) == 0:
        return np.zeros(0)
    frame = np.tile([width / 2.0, height / 2.0, float(width), float(height), 0.0], (len(obb), 1))
    iou = iou_pairs(obb, frame)
    area_box = obb[:, 2] * obb[:, 3]
    inter = iou / (1.0 + iou) * (area_box + width * height)
    return np.divide(inter, area_box, out=np.zeros_like(inter), where=area_box > 0)


def warp_sample(image: np.ndarray, obb: np.ndarray, matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Warp an image (HxWx3, same size out) and its OBBs by a 2x3 similarity.

    The border is replicated, not mirrored (a mirror would create mirrored parts).
    """
    h, w = image.shape[:2]
    warped = cv2.warpAffine(image, matrix, (w, h), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
    return warped, transform_obbs(obb, matrix)


def photometric(image: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """Brightness, contrast, saturation and hue jitter of a BGR uint8 image; then, when
    configured, a per-channel gain and (with ``grey_prob``) grey. The random draws of an option
    that is off are not made, so the other options' samples stay the same."""
    # in place, one float buffer: the same operations in the same order as the plain expression
    # ((x - 128) * contrast + 128 + brightness), so the same bytes, without its temporaries
    out = image.astype(np.float32)
    out -= 128.0
    out *= 1.0 + rng.uniform(-cfg.contrast, cfg.contrast)
    out += 128.0
    out += rng.uniform(-cfg.brightness, cfg.brightness)
    out = np.clip(out, 0, 255, out=out).astype(np.uint8)
    if cfg.saturation or cfg.hue:
        hsv = cv2.cvtColor(out, cv2.COLOR_BGR2HSV)
        hue = hsv[..., 0].astype(np.float32)
        hue += rng.uniform(-cfg.hue, cfg.hue)
        hsv[..., 0] = np.clip(np.mod(hue, 180.0, out=hue), 0, 255)
        sat = hsv[..., 1].astype(np.float32)
        sat *= 1.0 + rng.uniform(-cfg.saturation, cfg.saturation)
        hsv[..., 1] = np.clip(sat, 0, 255, out=sat)
        out = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    if cfg.channel_gain:
        gain = np.clip(1.0 + rng.normal(0.0, cfg.channel_gain, 3), 0.7, 1.3).astype(np.float32)
        out = np.clip(out * gain, 0, 255).astype(np.uint8)
    if cfg.grey_prob and rng.random() < cfg.grey_prob:
        out = cv2.cvtColor(cv2.cvtColor(out, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    return out


def paste_instances(image: np.ndarray, obb: np.ndarray, cls: np.ndarray,
                    donor_image: np.ndarray, donor_obb: np.ndarray, donor_cls: np.ndarray,
                    rng: np.random.Generator, max_count: int, tries: int = 10,
                    mask_of=None, shadow=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Copy up to ``max_count`` of the donor's instances into ``image`` (copy-paste).

    Each pasted instance is the donor's pixels inside its OBB (edges feathered over ~1 px),
    turned by a uniform random angle about its centre and moved to a uniform random place where
    its OBB lies inside the image and overlaps no instance already there (``tries`` draws, else
    it is skipped). Its label is the moved OBB (the bin follows from the new heading).

    :param image: ``(H, W, 3)`` uint8, with ``obb`` ``(N, 5)`` px and ``cls`` ``(N,)``.
    :param donor_image, donor_obb, donor_cls: the frame the instances come from (any size).
    :param mask_of: ``None`` (cut along the OBB) or ``mask_of(j) -> (x0, y0, roi) | None``: the
        silhouette of donor instance ``j`` (:func:`part_mask`), cut along instead of its OBB
        (``None``: its OBB).
    :param shadow: ``None`` or ``(dx, dy, strength, blur_px)``: each pasted part first darkens
        the image under its silhouette shifted by ``(dx, dy)`` px and blurred, by ``strength``.
    :returns: ``(image, obb (N + k, 5), cls (N + k,))``, the input arrays not modified.
    """
    h, w = image.shape[:2]
    out = image.copy()
    obb, cls = as_obbs(obb), np.asarray(cls, dtype=np.int64).reshape(-1)
    donor_obb = as_obbs(donor_obb)
    added_obb, added_cls = [], []
    for j in rng.permutation(len(donor_obb))[:max(0, int(max_count))]:
        src = donor_obb[j]
        for _ in range(tries):
            angle = rng.uniform(0.0, 360.0)
            matrix = cv2.getRotationMatrix2D((float(src[0]), float(src[1])), angle, 1.0)
            turned = transform_obbs(src[None], matrix)[0]
            x0, y0, x1, y1 = obb_to_aabb(turned[None])[0]
            half_w, half_h = (x1 - x0) / 2.0, (y1 - y0) / 2.0
            if 2 * half_w >= w - 2 or 2 * half_h >= h - 2:
                break  # the part cannot fit at this turn; try the next instance
            cx = rng.uniform(half_w + 1, w - half_w - 1)
            cy = rng.uniform(half_h + 1, h - half_h - 1)
            matrix[:, 2] += (cx - turned[0], cy - turned[1])
            placed = transform_obbs(src[None], matrix)[0]
            others = np.concatenate([obb, np.asarray(added_obb).reshape(-1, 5)])
            if len(others) and overlap_matrix(placed[None], others).any():
                continue
            mask = np.zeros(donor_image.shape[:2], np.uint8)
            cut = mask_of(int(j)) if mask_of is not None else None
            if cut is None:
                cv2.fillPoly(mask, [np.round(obb_to_corners(src[None])[0] * 4).astype(np.int32)],
                             255, lineType=cv2.LINE_AA, shift=2)
            else:
                mx, my, roi_mask = cut
                mask[my:my + roi_mask.shape[0], mx:mx + roi_mask.shape[1]] = roi_mask
            # warp only the placed part's box (ROI), not the whole frame
            bx0, by0, bx1, by1 = obb_to_aabb(placed[None])[0]
            rx0, ry0 = max(int(np.floor(bx0)) - 1, 0), max(int(np.floor(by0)) - 1, 0)
            rx1, ry1 = min(int(np.ceil(bx1)) + 2, w), min(int(np.ceil(by1)) + 2, h)
            local = matrix.copy()
            local[:, 2] -= (rx0, ry0)
            size = (rx1 - rx0, ry1 - ry0)
            patch = cv2.warpAffine(donor_image, local, size, flags=cv2.INTER_LINEAR)
            alpha = cv2.warpAffine(mask, local, size, flags=cv2.INTER_LINEAR)
            alpha = (alpha.astype(np.float32) / 255.0)[..., None]
            if shadow is not None:
                _cast_shadow(out, mask, matrix, shadow)
            roi = out[ry0:ry1, rx0:rx1]
            out[ry0:ry1, rx0:rx1] = (patch * alpha + roi * (1.0 - alpha) + 0.5).astype(np.uint8)
            added_obb.append(placed)
            added_cls.append(int(donor_cls[j]))
            break
    if not added_obb:
        return out, obb, cls
    return (out, np.concatenate([obb, np.asarray(added_obb)]),
            np.concatenate([cls, np.asarray(added_cls, dtype=np.int64)]))


def _cast_shadow(out: np.ndarray, mask: np.ndarray, matrix: np.ndarray, shadow) -> None:
    """Darken ``out`` (in place) under ``mask`` warped by ``matrix`` then shifted and blurred
    (``shadow = (dx, dy, strength, blur_px)``), within the shadow's bounding box."""
    dx, dy, strength, blur = shadow
    h, w = out.shape[:2]
    m = matrix.copy()
    m[:, 2] += (dx, dy)
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return
    corners = np.array([[xs.min(), ys.min()], [xs.max() + 1, ys.min()], [xs.min(), ys.max() + 1],
                        [xs.max() + 1, ys.max() + 1]], np.float64)
    placed = corners @ m[:, :2].T + m[:, 2]
    pad = int(np.ceil(3 * blur)) + 2
    x0, y0 = np.maximum(np.floor(placed.min(0)).astype(int) - pad, 0)
    x1, y1 = np.minimum(np.ceil(placed.max(0)).astype(int) + pad, [w, h])
    if x1 <= x0 or y1 <= y0:
        return
    local = m.copy()
    local[:, 2] -= (x0, y0)
    shade = cv2.warpAffine(mask, local, (int(x1 - x0), int(y1 - y0)), flags=cv2.INTER_LINEAR)
    if blur > 0:
        shade = cv2.GaussianBlur(shade, (0, 0), float(blur))
    gain = 1.0 - float(strength) * (shade.astype(np.float32) / 255.0)
    roi = out[y0:y1, x0:x1]
    out[y0:y1, x0:x1] = (roi * gain[..., None] + 0.5).astype(np.uint8)


def part_mask(image: np.ndarray, obb: np.ndarray, index: int) -> tuple[int, int, np.ndarray] | None:
    """The silhouette of part ``index`` of ``image`` inside its OBB, for cutting it out.

    The table is what lies in a ring around the OBB (the other parts' boxes left out): its
    colours (CIELAB) are summed up by up to four k-means centres. A pixel of the OBB belongs to
    the part when its distance to the nearest table colour is over a threshold: Otsu's on the
    OBB's distances, at least 1.2 times the ring's own 95th percentile and 8. Small specks (under
    a twentieth of the largest piece) are dropped, gaps of a pixel closed, edges softened over
    about a pixel. Costs about 20 ms for a part of 100 x 30 px.

    :param image: ``(H, W, 3)`` uint8 BGR; ``obb`` ``(N, 5)`` px, the frame's parts.
    :returns: ``(x0, y0, roi)``: ``roi`` uint8 ``(h, w)`` (255 inside) at ``(x0, y0)`` of the
        image; ``None`` when the cut is implausible (under 15% or over 97% of the box: a part of
        the table's colour, or a part that fills its box), and the OBB is the better cut.
    """
    obb = as_obbs(obb)
    box = obb[index]
    h, w = image.shape[:2]
    grow = max(6.0, 0.3 * float(box[3]))
    outer = box.copy()
    outer[2:4] += 2 * grow
    x0, y0, x1, y1 = obb_to_aabb(outer[None])[0]
    x0, y0 = max(int(np.floor(x0)) - 2, 0), max(int(np.floor(y0)) - 2, 0)
    x1, y1 = min(int(np.ceil(x1)) + 2, w), min(int(np.ceil(y1)) + 2, h)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    shift = np.array([x0, y0], np.float64)
    size = (y1 - y0, x1 - x0)

    def filled(b) -> np.ndarray:
        out = np.zeros(size, np.uint8)
        cv2.fillPoly(out, [np.round((obb_to_corners(b[None])[0] - shift) * 4).astype(np.int32)],
                     1, shift=2)
        return out
    inside = filled(box)
    ring = filled(outer)
    ring[inside > 0] = 0
    for k, other in enumerate(obb):
        if k != index:
            ring[filled(other) > 0] = 0
    lab = cv2.cvtColor(cv2.GaussianBlur(np.ascontiguousarray(image[y0:y1, x0:x1]), (3, 3), 0),
                       cv2.COLOR_BGR2LAB).astype(np.float32)
    table = lab[ring > 0]
    if len(table) < 20 or inside.sum() < 30:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 10, 1.0)
    cv2.setRNGSeed(0)  # k-means++ starts: the same cut every time
    _, _, centres = cv2.kmeans(table, min(4, len(table) // 10), None, criteria, 1,
                               cv2.KMEANS_PP_CENTERS)
    dist = np.min(np.linalg.norm(lab[:, :, None, :] - centres[None, None], axis=-1), axis=-1)
    within = np.clip(dist[inside > 0], 0, 255).astype(np.uint8).reshape(-1, 1)
    otsu, _ = cv2.threshold(within, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    threshold = max(float(otsu), 1.2 * float(np.percentile(dist[ring > 0], 95)), 8.0)
    fg = ((dist > threshold) & (inside > 0)).astype(np.uint8)
    fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg, connectivity=8)
    if n <= 1:
        return None
    areas = stats[1:, cv2.CC_STAT_AREA]
    fg = np.isin(labels, np.flatnonzero(areas >= 0.05 * areas.max()) + 1).astype(np.uint8)
    if not 0.15 <= fg.sum() / float(inside.sum()) <= 0.97:
        return None
    return x0, y0, cv2.GaussianBlur(fg * 255, (0, 0), 0.7)


def mask_cutter(image: np.ndarray, obb: np.ndarray, cache: dict):
    """``mask_of(j)`` for :func:`paste_instances`: :func:`part_mask` of part ``j`` of ``image``
    (``obb`` ``(N, 5)``), computed once and kept in ``cache`` (keyed by ``j``)."""
    def mask_of(j: int):
        if j not in cache:
            cache[j] = part_mask(image, obb, j)
        return cache[j]
    return mask_of


def table_light(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A room's light over a composite ``(H, W, 3)`` uint8: a lamp's uneven light (a smooth
    gain of 0.75-1.15 peaking at a random place), a slight Gaussian blur (sigma up to 1 px, half
    the samples) and sensor noise (sd up to 4 grey levels)."""
    h, w = image.shape[:2]
    out = image.astype(np.float32)
    cx, cy = rng.uniform(-0.3, 1.3) * w, rng.uniform(-0.3, 1.3) * h
    spread = rng.uniform(0.5, 1.5) * max(w, h)
    low, high = rng.uniform(0.7, 0.9), rng.uniform(1.0, 1.15)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    gain = low + (high - low) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * spread ** 2))
    out *= gain[..., None]
    if rng.random() < 0.5:
        out = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(0.3, 1.0)))
    out += rng.normal(0.0, rng.uniform(0.0, 4.0), out.shape).astype(np.float32)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def photo_canvas(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """A random crop of a random packaged photograph, ``(H, W, 3)`` BGR uint8 of ``shape``:
    crop centre uniform, its side 30-100% of the photo's shorter side, brightness x0.6-1.2."""
    from loop_core.synth.textures import PHOTOS, photo_patch

    h, w = shape
    name = PHOTOS[int(rng.integers(len(PHOTOS)))]
    crop = (rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.8), rng.uniform(0.3, 1.0))
    canvas = photo_patch(name, (w, h), crop).astype(np.float32)
    canvas *= rng.uniform(0.6, 1.2)
    return np.clip(canvas, 0, 255, out=canvas).astype(np.uint8)


def table_canvas(rng: np.random.Generator, shape: tuple[int, int], tables=("photo",),
                 px_per_mm: tuple[float, float] = TABLE_PX_PER_MM) -> np.ndarray:
    """A new table ``(H, W, 3)`` BGR uint8 of ``shape``, of a kind drawn uniformly from
    ``tables`` (no draw for a single kind): ``photo`` (:func:`photo_canvas`) or a background
    family of the generator (:func:`loop_core.synth.backgrounds.make_background`) at a scale
    drawn from ``px_per_mm``, seeded by ``rng``."""
    kind = tables[0] if len(tables) == 1 else tables[int(rng.integers(len(tables)))]
    if kind == "photo":
        return photo_canvas(rng, shape)
    from loop_core.synth.backgrounds import make_background

    return make_background(kind, rng, shape, float(rng.uniform(*px_per_mm)))


def lamp_shadow(rng: np.random.Generator, reach_px: tuple[float, float] = (1.0, 6.0)
                ) -> tuple[float, float, float, float]:
    """One lamp's shadow for every part of a composite, as :func:`paste_instances` takes it:
    ``(dx, dy, strength, blur_px)``, cast a uniform distance in ``reach_px`` (px) in a uniform
    direction, darkening by 0.2-0.55 and blurred by 1-4 px."""
    a, d = rng.uniform(0, 2 * np.pi), rng.uniform(*reach_px)
    return d * np.cos(a), d * np.sin(a), rng.uniform(0.2, 0.55), rng.uniform(1.0, 4.0)


def on_table(image: np.ndarray, obb: np.ndarray, cls: np.ndarray, rng: np.random.Generator,
             tables=("photo",), px_per_mm: tuple[float, float] = TABLE_PX_PER_MM,
             mask_of=None, light: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The parts ``obb`` ``(N, 5)`` / ``cls`` ``(N,)`` of ``image`` moved onto a new table
    (:func:`table_canvas` of the same size), each cut along its OBB (or its silhouette,
    ``mask_of`` as in :func:`paste_instances`), turned and placed at random where it overlaps no
    other (:func:`paste_instances`; a part that finds no place is left out). With probability
    ``light`` the room's light goes over the result: every part's shadow cast away from one lamp,
    then :func:`table_light`. Pass whole parts only: an occluded one would carry its occluder
    along."""
    canvas = table_canvas(rng, image.shape[:2], tables, px_per_mm)
    lit = light > 0 and rng.random() < light
    shadow = lamp_shadow(rng) if lit else None
    out = paste_instances(canvas, np.zeros((0, 5)), np.zeros(0, np.int64), image, obb, cls, rng,
                          max_count=len(as_obbs(obb)), mask_of=mask_of, shadow=shadow)
    if lit:
        out = (table_light(out[0], rng), out[1], out[2])
    return out


def augment(image: np.ndarray, obb: np.ndarray, cls: np.ndarray, rng: np.random.Generator,
            cfg: AugmentConfig, donor=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One augmented sample: ``(HxWx3 uint8, (N,5), (N,))`` -> the same, instances filtered.

    :param donor: ``None`` or ``(image, obb, cls)`` (or ``(image, obb, cls, mask_of)``, see
        :func:`paste_instances`) of another frame whose parts are pasted first
        (:func:`paste_instances`, when ``rng`` draws under ``cfg.paste_prob``), or a
        zero-argument callable that returns that tuple: it is called only when a paste is drawn,
        so the donor frame is read from disk only for the samples that use it.
    """
    if donor is not None and cfg.paste_prob > 0 and rng.random() < cfg.paste_prob:
        donor = donor() if callable(donor) else donor
        donor_image, donor_obb, donor_cls, *mask_of = donor
        image, obb, cls = paste_instances(image, obb, cls, donor_image, donor_obb, donor_cls, rng,
                                          cfg.paste_max, mask_of=mask_of[0] if mask_of else None)
    h, w = image.shape[:2]
    matrix = random_similarity(rng, w, h, cfg)
    image, obb = warp_sample(image, obb, matrix)
    keep = visible_fraction(obb, w, h) >= cfg.min_visibility
    return photometric(image, rng, cfg), obb[keep], np.asarray(cls)[keep]

"""The detection pipeline shared by the handcrafted baselines (SIFT, BOLD): paper section 4.D.

The pipeline of Tombari et al. (BOLD, ICCV 2013), itself Lowe's (IJCV 2004) object recognition
scheme, with any local feature that carries a position, an orientation and optionally a scale:

1. **Model building** (:func:`build_templates`): for each class, templates are cut from labelled
   frames at the *canonical orientation* (the crop is rotated so that the OBB's heading lies along
   +x, LOOP's convention in :mod:`loop_core.geometry`); features are extracted inside the box.
2. **Matching** (:func:`ratio_match`): nearest neighbour in descriptor space (L2) with Lowe's
   ratio test, the second distance being that of the nearest model feature of *another class*
   (several views of one class do not cancel each other).
3. **Generalized Hough voting** (:func:`match_poses`, :func:`hough_clusters`): each match predicts
   the object's centre, rotation and scale; votes go to the two nearest bins in each of
   (template, x, y, angle, log-scale); features without a scale (segments) vote at every scale
   of the lift range; bins with enough votes are the candidate clusters.
4. **Pose** (:func:`ransac_rigid`, :func:`fit_rigid`): RANSAC restricted to a rigid transform
   (rotation + translation; the scale optionally free but clamped to the lift range) from a
   2-point solver, keypoint orientations checked too, then a least-squares refit on all matches
   of the template that agree; features that are segments also get a point-to-line refinement
   (:func:`refine_point_to_line`).
5. **Verification and output** (:func:`detect`): enough inliers, a plausible scale, the centre in
   the image; the OBB is the template box under the pose (heading included); the score is the
   fraction of the template's features found as inliers; greedy suppression of hypotheses that
   share scene features, then OBB NMS between hypotheses of every class.

Conventions: pixel coordinates, x right, y down; angles in radians measured with ``atan2(vy, vx)``
(a positive angle turns clockwise on screen). A pose is a 2x3 matrix ``[s R(phi) | t]`` mapping
template pixels to image pixels. :class:`FeatureDetector` wraps all of it in the baseline plugin
protocol (``fit``, ``predict``, ``save``, ``load``).
"""

from __future__ import annotations

import io as _io
import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from loop_core.geometry import (TWO_PI, as_obbs, greedy_nms, iou_matrix, normalize_angle,
                                obb_to_corners, transform_obbs)
from loop_core.io import atomic_write_bytes

# --------------------------------------------------------------------------------------------
# Features
# --------------------------------------------------------------------------------------------


@dataclass
class Features:
    """Local features of one image (or one template), stored column-wise.

    :param points: ``(N, 2)`` float64 pixel positions (keypoint location, segment midpoint).
    :param angles: ``(N,)`` float64 orientation in radians, ``atan2`` convention (y down).
    :param scales: ``(N,)`` float64 size in pixels (ones when the feature has no scale).
    :param descriptors: ``(N, D)`` float32, compared with the L2 distance.
    :param segments: optional ``(N, 2, 2)`` float64 endpoints ``(start, end)`` for line features,
        the direction ``start -> end`` being ``angles``.
    """

    points: np.ndarray
    angles: np.ndarray
    scales: np.ndarray
    descriptors: np.ndarray
    segments: np.ndarray | None = None

    def __post_init__(self):
        self.points = np.asarray(self.points, np.float64).reshape(-1, 2)
        n = len(self.points)
        self.angles = np.asarray(self.angles, np.float64).reshape(n)
        self.scales = np.asarray(self.scales, np.float64).reshape(n)
        desc = np.asarray(self.descriptors, np.float32)
        dim = desc.shape[-1] if desc.ndim == 2 else (desc.size // n if n else 0)
        self.descriptors = desc.reshape(n, dim)
        if self.segments is not None:
            self.segments = np.asarray(self.segments, np.float64).reshape(n, 2, 2)

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, index) -> "Features":
        seg = None if self.segments is None else self.segments[index]
        return Features(self.points[index], self.angles[index], self.scales[index],
                        self.descriptors[index], seg)

    @staticmethod
    def concatenate(items: list["Features"], dim: int) -> "Features":
        """Stack features; ``dim`` is the descriptor length (used when ``items`` is empty)."""
        if not items:
            return Features(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros((0, dim)))
        seg = None
        if all(f.segments is not None for f in items):
            seg = np.concatenate([f.segments for f in items])
        return Features(np.concatenate([f.points for f in items]),
                        np.concatenate([f.angles for f in items]),
                        np.concatenate([f.scales for f in items]),
                        np.concatenate([f.descriptors for f in items]), seg)


class Extractor(Protocol):
    """What a baseline plugs into the pipeline: ``extractor(image_bgr, mask) -> Features``.

    ``has_scale`` says whether ``Features.scales`` is meaningful (votes then use a scale bin);
    ``descriptor_size`` is D. An extractor may also define ``template_variants(features) ->
    list[Features]``: extra templates made from one view (e.g. BOLD's contrast-reversed twin),
    each kept as a template of its own with the same class and box.
    """

    has_scale: bool
    descriptor_size: int

    def __call__(self, image: np.ndarray, mask: np.ndarray | None = None) -> Features: ...


# --------------------------------------------------------------------------------------------
# Templates
# --------------------------------------------------------------------------------------------


def canonical_crop(image: np.ndarray, obb, margin: float) -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray]:
    """Cut the part under ``obb`` at the canonical orientation (heading along +x).

    :param image: ``(H, W, 3)`` uint8 BGR (or ``(H, W)``).
    :param obb: one OBB ``(5,)`` in LOOP's convention (pixels, radians).
    :param margin: pixels of context kept around the box on every side.
    :return: ``(crop, box, mask)``: the crop ``(h + 2m, w + 2m[, 3])`` uint8; the box as an OBB
        ``(5,)`` in crop pixels (centre of the crop, theta 0); a uint8 mask of the crop, 255
        inside the box.
    """
    cx, cy, w, h, theta = as_obbs(obb)[0]
    out_w = int(np.ceil(w + 2 * margin))
    out_h = int(np.ceil(h + 2 * margin))
    half = np.array([out_w / 2.0, out_h / 2.0])
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    # crop pixel u -> image pixel c + R(theta) (u - half)  (warpAffine samples with this map).
    to_image = np.hstack([rot, (np.array([cx, cy]) - rot @ half)[:, None]])
    crop = cv2.warpAffine(image, to_image, (out_w, out_h),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_REPLICATE)
    box = np.array([half[0], half[1], w, h, 0.0])
    mask = np.zeros((out_h, out_w), np.uint8)
    corners = obb_to_corners(box)[0]
    cv2.fillConvexPoly(mask, np.round(corners * 16).astype(np.int32), 255, cv2.LINE_8, 4)
    return crop, box, mask


@dataclass
class Templates:
    """The model of every class: all template features stacked, with their owners.

    :param features: the stacked :class:`Features` of every template (template pixels).
    :param owner: ``(M,)`` int64 template index of each feature.
    :param template_cls: ``(T,)`` int64 class of each template.
    :param template_box: ``(T, 5)`` float64 box of each template in its own pixels (theta 0).
    :param num_classes: size of the class table.
    :param has_scale: whether the features' scales are meaningful.
    """

    features: Features
    owner: np.ndarray
    template_cls: np.ndarray
    template_box: np.ndarray
    num_classes: int
    has_scale: bool
    source: list[str] = field(default_factory=list)

    @property
    def num_templates(self) -> int:
        return len(self.template_cls)

    @property
    def feature_cls(self) -> np.ndarray:
        return self.template_cls[self.owner]

    @property
    def template_counts(self) -> np.ndarray:
        """``(T,)`` number of features in each template."""
        return np.bincount(self.owner, minlength=self.num_templates)

    def save(self, path: str | Path) -> None:
        """Write the templates to ``path`` (``.npz``) atomically."""
        f = self.features
        arrays = dict(points=f.points, angles=f.angles, scales=f.scales,
                      descriptors=f.descriptors, owner=self.owner,
                      template_cls=self.template_cls, template_box=self.template_box)
        if f.segments is not None:
            arrays["segments"] = f.segments
        meta = {"format": "loop-templates", "version": 1, "num_classes": self.num_classes,
                "has_scale": self.has_scale, "source": self.source}
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        buf = _io.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> "Templates":
        """Read templates written by :meth:`save`."""
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such template file; build it with fit() + save()")
        with np.load(path) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            if meta.get("format") != "loop-templates":
                raise ValueError(f"{path}: not a LOOP template file (format {meta.get('format')!r})")
            seg = z["segments"] if "segments" in z.files else None
            feats = Features(z["points"], z["angles"], z["scales"], z["descriptors"], seg)
            return cls(feats, z["owner"].astype(np.int64), z["template_cls"].astype(np.int64),
                       z["template_box"], int(meta["num_classes"]), bool(meta["has_scale"]),
                       list(meta.get("source", [])))


def template_from_image(image: np.ndarray, obb, extractor: Extractor, margin: float
                        ) -> tuple[Features, np.ndarray]:
    """Features of one template: the canonical crop of ``obb`` and its features inside the box.

    :return: ``(features in crop pixels, box (5,) in crop pixels)``.
    """
    crop, box, mask = canonical_crop(image, obb, margin)
    # Features on the outline itself (corners, edges on the box border) belong to the part.
    mask = cv2.dilate(mask, np.ones((5, 5), np.uint8))
    return extractor(crop, mask), box


def template_views(features: Features, extractor: Extractor) -> list[Features]:
    """The view itself plus the extractor's ``template_variants`` of it, if it defines any."""
    variants = getattr(extractor, "template_variants", None)
    return [features] + (list(variants(features)) if variants is not None else [])


def _overlaps(obb: np.ndarray, others: np.ndarray) -> bool:
    """Whether the OBB ``(5,)`` intersects any of ``others`` ``(K, 5)`` (convex polygons)."""
    if len(others) == 0:
        return False
    return bool((iou_matrix(obb[None], others) > 0).any())


def select_views(dataset, views_per_class: int, splits, min_visibility: float,
                 frames_per_scene: int = 1) -> list[tuple[int, object, int]]:
    """Choose the labelled instances that become templates.

    For each class, instances are taken round-robin over the scenes of ``splits``, the scenes
    ordered so that background families alternate (so several views come from different
    tables), from the first ``frames_per_scene`` frames of each scene
    spread evenly over the scene, keeping instances with ``visibility >= min_visibility`` whose
    box overlaps no other box of the frame. A class with no such instance falls back, with a
    warning, to its most visible unoccluded instance (at least half visible).

    :return: a list of ``(class, frame, instance index)``.
    :raises ValueError: no scene of ``splits``, or a class without any usable instance.
    """
    groups = dataset.split()
    names = [n for s in splits for n in groups.get(s, [])]
    # Interleave background families (homogeneous, wood, black, ...) so that a few views
    # already come from different tables.
    fams: dict[str, list[str]] = {}
    for n in names:
        fams.setdefault(str(dataset.scene(n).meta.get("background", "")), []).append(n)
    names = [n for rnd in range(max((len(v) for v in fams.values()), default=0))
             for v in fams.values() if rnd < len(v) for n in [v[rnd]]]
    if not names:
        raise ValueError(
            f"dataset {dataset.name!r} has no scene with split in {list(splits)} (its splits: "
            f"{sorted(groups)}); set the baseline's `fit_splits` to the scenes to build from")
    per_class: list[list[list[tuple[object, int]]]] = [[] for _ in range(dataset.num_classes)]
    # Second choice, per class: the most visible unoccluded instance anywhere (visibility, item).
    fallback: list[tuple[float, object, int] | None] = [None] * dataset.num_classes
    for name in names:
        scene = dataset.scene(name)
        if not scene.frames:
            continue
        idx = np.unique(np.linspace(0, len(scene.frames) - 1, max(1, frames_per_scene))
                        .round().astype(int))
        found: list[list[tuple[object, int]]] = [[] for _ in range(dataset.num_classes)]
        for fi in idx:
            frame = scene.frames[fi]
            for i in range(len(frame)):
                others = np.delete(frame.obb, i, axis=0)
                if _overlaps(frame.obb[i], others):
                    continue
                c, vis = int(frame.cls[i]), float(frame.visibility[i])
                if vis >= min_visibility:
                    found[c].append((frame, i))
                elif vis >= 0.5 and (fallback[c] is None or vis > fallback[c][0]):
                    fallback[c] = (vis, frame, i)
        for c in range(dataset.num_classes):
            if found[c]:
                per_class[c].append(found[c])
    for c in range(dataset.num_classes):
        if not per_class[c] and fallback[c] is not None:
            vis, frame, i = fallback[c]
            warnings.warn(f"class {dataset.classes[c].name!r}: no instance with visibility >= "
                          f"{min_visibility} in the template frames; using one {vis:.0%} visible "
                          f"({frame.image}); its template lacks the part's hidden side",
                          stacklevel=2)
            per_class[c].append([(frame, i)])
    chosen = []
    for c in range(dataset.num_classes):
        pools = per_class[c]
        if not pools:
            raise ValueError(
                f"class {dataset.classes[c].name!r} has no unoccluded instance at least half "
                f"visible in the first frames of scenes {names}; label it in one of them or "
                f"raise `frames_per_scene`")
        taken, rnd = 0, 0
        while taken < views_per_class and any(rnd < len(p) for p in pools):
            for p in pools:
                if rnd < len(p) and taken < views_per_class:
                    frame, i = p[rnd]
                    chosen.append((c, frame, i))
                    taken += 1
            rnd += 1
    return chosen


def build_templates(dataset, extractor: Extractor, views_per_class: int = 1,
                    splits=("train",), margin: float = 8.0, min_visibility: float = 0.99,
                    frames_per_scene: int = 1, progress: bool = True) -> Templates:
    """Build :class:`Templates` of every class of ``dataset`` (see :func:`select_views`)."""
    from tqdm import tqdm

    views = select_views(dataset, views_per_class, splits, min_visibility, frames_per_scene)
    feats, owners, classes, boxes, sources = [], [], [], [], []
    cache: dict[str, np.ndarray] = {}
    for c, frame, i in tqdm(views, desc="templates", disable=not progress, leave=False):
        path = dataset.image_path(frame)
        if str(path) not in cache:
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                raise FileNotFoundError(f"{path}: cannot read the image of frame {frame.image}")
            cache = {str(path): img}
        view, box = template_from_image(cache[str(path)], frame.obb[i], extractor, margin)
        for v, f in enumerate(template_views(view, extractor)):
            owners.append(np.full(len(f), len(classes), np.int64))
            feats.append(f)
            classes.append(c)
            boxes.append(box)
            sources.append(f"{frame.image}#{i}" + (f"/variant{v}" if v else ""))
    return Templates(Features.concatenate(feats, extractor.descriptor_size),
                     np.concatenate(owners) if owners else np.zeros(0, np.int64),
                     np.asarray(classes, np.int64), np.asarray(boxes, np.float64).reshape(-1, 5),
                     dataset.num_classes, bool(extractor.has_scale), sources)


# --------------------------------------------------------------------------------------------
# Matching
# --------------------------------------------------------------------------------------------


def knn_l2(query: np.ndarray, model: np.ndarray, k: int, chunk: int = 2048
           ) -> tuple[np.ndarray, np.ndarray]:
    """Exact ``k`` nearest neighbours in L2: ``(Q, D), (M, D) -> (index (Q, k), dist (Q, k))``,
    nearest first (squared distances by one matrix product per chunk of queries)."""
    m2 = np.einsum("ij,ij->i", model, model)
    idx = np.empty((len(query), k), np.int64)
    dist = np.empty((len(query), k))
    for start in range(0, len(query), chunk):
        q = query[start:start + chunk]
        d2 = np.einsum("ij,ij->i", q, q)[:, None] + m2[None, :] - 2.0 * (q @ model.T)
        part = np.argpartition(d2, k - 1, axis=1)[:, :k] if k < len(model) else \
            np.broadcast_to(np.arange(len(model)), (len(q), len(model)))
        pd = np.take_along_axis(d2, part, 1)
        order = np.argsort(pd, axis=1, kind="stable")
        idx[start:start + chunk] = np.take_along_axis(part, order, 1)
        dist[start:start + chunk] = np.sqrt(np.maximum(np.take_along_axis(pd, order, 1), 0.0))
    return idx, dist


def ratio_match(query: np.ndarray, model: np.ndarray, model_group: np.ndarray,
                ratio: float = 0.8, knn: int = 8, max_per_query: int = 1
                ) -> tuple[np.ndarray, np.ndarray]:
    """L2 nearest-neighbour matching with Lowe's ratio test across groups (classes).

    For each query descriptor the ``knn`` nearest model descriptors are found; ``d2`` is the
    distance of the nearest one whose group differs from the nearest's group (or the
    ``knn``-th distance when all ``knn`` share it, a conservative bound). Up to ``max_per_query``
    neighbours of the nearest's group with distance ``< ratio * d2`` are kept.

    :param query: ``(Q, D)`` float32; :param model: ``(M, D)`` float32.
    :param model_group: ``(M,)`` int group (class) of each model descriptor.
    :return: ``(query_index (K,), model_index (K,))`` int64.
    """
    query = np.ascontiguousarray(query, np.float32)
    model = np.ascontiguousarray(model, np.float32)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(query) == 0 or len(model) == 0:
        return empty
    k = int(min(max(knn, 2), len(model)))
    idx, dist = knn_l2(query, model, k)
    valid = idx >= 0
    group = np.where(valid, np.asarray(model_group)[np.clip(idx, 0, None)], -1)
    same = (group == group[:, :1]) & valid
    other = ~same & valid
    has_other = other.any(axis=1)
    first_other = np.argmax(other, axis=1)
    d2 = np.where(has_other, dist[np.arange(len(query)), first_other],
                  np.where(np.isfinite(dist[:, -1]), dist[:, -1], np.inf))
    if len(model) == 1 or k == 1:
        d2 = np.full(len(query), np.inf)
    accept = same & (dist < ratio * d2[:, None])
    accept &= np.cumsum(accept, axis=1) <= max_per_query
    q_idx, j_idx = np.nonzero(accept)
    return q_idx.astype(np.int64), idx[q_idx, j_idx]


# --------------------------------------------------------------------------------------------
# Generalized Hough voting
# --------------------------------------------------------------------------------------------


def match_poses(scene_pts, scene_ang, scene_scale, model_pts, model_ang, model_scale,
                model_centre, use_scale: bool = True
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The object pose each correspondence predicts (one vote each).

    :param scene_pts, model_pts: ``(K, 2)`` matched positions (image / template pixels).
    :param scene_ang, model_ang: ``(K,)`` orientations (radians).
    :param scene_scale, model_scale: ``(K,)`` sizes (pixels).
    :param model_centre: ``(K, 2)`` centre of the matched template's box (template pixels).
    :param use_scale: use the scale ratio (else the scale is 1).
    :return: ``(centre (K, 2) image pixels, rotation (K,) in [0, 2pi), scale (K,))``.
    """
    rot = normalize_angle(np.asarray(scene_ang) - np.asarray(model_ang))
    scale = (np.asarray(scene_scale, np.float64) / np.asarray(model_scale, np.float64)
             if use_scale else np.ones(len(rot)))
    d = np.asarray(model_centre, np.float64) - np.asarray(model_pts, np.float64)
    c, s = np.cos(rot), np.sin(rot)
    dx = scale * (c * d[:, 0] - s * d[:, 1])
    dy = scale * (s * d[:, 0] + c * d[:, 1])
    return np.asarray(scene_pts, np.float64) + np.column_stack([dx, dy]), rot, scale


def hough_clusters(template: np.ndarray, centre: np.ndarray, rotation: np.ndarray,
                   scale: np.ndarray, xy_bin: np.ndarray, angle_bin: float,
                   log2_scale_bin: float | None, min_votes: int = 3) -> list[np.ndarray]:
    """Generalized Hough transform over (template, x, y, angle, log2 scale).

    Each vote is cast into the two nearest bins of each continuous dimension (16 bins with a
    scale dimension, 8 without), as in Lowe (2004); the angle dimension is circular.

    :param template: ``(K,)`` int template of each vote.
    :param centre: ``(K, 2)`` predicted centre; :param rotation: ``(K,)`` radians;
        :param scale: ``(K,)`` predicted scale.
    :param xy_bin: ``(K,)`` bin width in pixels for x and y of each vote; it must be the same
        for all votes of one template (e.g. a quarter of the template's longer side).
    :param angle_bin: bin width in radians; :param log2_scale_bin: bin width in log2(scale), or
        ``None`` for no scale dimension.
    :param min_votes: minimum number of distinct votes in a bin.
    :return: index arrays (into the votes) of every bin with ``>= min_votes`` votes, largest first.
    """
    k = len(template)
    if k == 0:
        return []
    n_ang = max(1, int(round(TWO_PI / angle_bin)))
    angle_bin = TWO_PI / n_ang
    fx = centre[:, 0] / xy_bin - 0.5
    fy = centre[:, 1] / xy_bin - 0.5
    fa = normalize_angle(rotation) / angle_bin - 0.5
    dims = [np.floor(fx), np.floor(fy), np.floor(fa)]
    if log2_scale_bin is not None:
        dims.append(np.floor(np.log2(np.maximum(scale, 1e-9)) / log2_scale_bin - 0.5))
    base = np.stack(dims, 1).astype(np.int64)  # (K, d)
    nd = base.shape[1]
    offsets = np.array(np.meshgrid(*[[0, 1]] * nd, indexing="ij")).reshape(nd, -1).T  # (2^d, d)
    cells = base[:, None, :] + offsets[None]  # (K, 2^d, d)
    cells[..., 2] = np.mod(cells[..., 2], n_ang)
    # One int64 key per cell: template, then the bins (x, y clipped to +-2^14, angle, scale).
    key = np.broadcast_to(np.asarray(template, np.int64)[:, None], (k, len(offsets))).copy()
    spans = [1 << 15, 1 << 15, n_ang, 1 << 10]
    for d in range(nd):
        v = cells[..., d]
        if d < 2:
            v = np.clip(v, -(1 << 14), (1 << 14) - 1) + (1 << 14)
        elif d == 3:
            v = np.clip(v, -(1 << 9), (1 << 9) - 1) + (1 << 9)
        key = key * spans[d] + v
    key = key.reshape(-1)
    vote = np.repeat(np.arange(k), len(offsets))
    uniq, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    good = np.nonzero(counts >= min_votes)[0]
    if len(good) == 0:
        return []
    order = np.argsort(inverse.reshape(-1), kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    good = good[np.argsort(-counts[good], kind="stable")]
    return [vote[order[starts[g]:starts[g] + counts[g]]] for g in good]


# --------------------------------------------------------------------------------------------
# Rigid pose: closed form, 2-point RANSAC, point-to-line refinement
# --------------------------------------------------------------------------------------------


def pose_matrix(phi: float, scale: float, t) -> np.ndarray:
    """The 2x3 matrix ``[scale R(phi) | t]``."""
    c, s = np.cos(phi) * scale, np.sin(phi) * scale
    return np.array([[c, -s, t[0]], [s, c, t[1]]], np.float64)


def pose_params(matrix: np.ndarray) -> tuple[float, float, np.ndarray]:
    """``(phi in [0, 2pi), scale, t (2,))`` of a 2x3 similarity matrix."""
    m = np.asarray(matrix, np.float64)
    phi = float(normalize_angle(np.arctan2(m[1, 0], m[0, 0])))
    return phi, float(np.hypot(m[0, 0], m[1, 0])), m[:, 2].copy()


def apply_pose(matrix: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map ``(N, 2)`` points by a 2x3 matrix."""
    return np.asarray(pts, np.float64) @ matrix[:, :2].T + matrix[:, 2]


def fit_rigid(src: np.ndarray, dst: np.ndarray, estimate_scale: bool = False,
              scale_range: tuple[float, float] = (1.0, 1.0), weights=None) -> np.ndarray:
    """Least-squares rotation + translation (+ clamped scale) taking ``src`` onto ``dst``.

    The closed form of Umeyama (1991) in 2D: the rotation is the angle of the weighted sum of
    ``conj(a) * b`` over centred points (as complex numbers); the optimal scale is clamped to
    ``scale_range`` (with ``estimate_scale=False`` the scale is 1).

    :param src, dst: ``(N, 2)`` pixels, N >= 1 (N = 1 gives a pure translation).
    :return: the 2x3 pose ``[s R | t]``.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, np.float64)
    w = w / w.sum()
    ms, md = w @ src, w @ dst
    a = (src - ms) @ np.array([1, 1j])
    b = (dst - md) @ np.array([1, 1j])
    z = np.sum(w * np.conj(a) * b)
    phi = float(np.angle(z)) if abs(z) > 1e-12 else 0.0
    scale = 1.0
    if estimate_scale:
        var = np.sum(w * np.abs(a) ** 2)
        scale = float(abs(z) / var) if var > 1e-12 else 1.0
        scale = float(np.clip(scale, scale_range[0], scale_range[1]))
    c, s = np.cos(phi) * scale, np.sin(phi) * scale
    r = np.array([[c, -s], [s, c]])
    return np.hstack([r, (md - r @ ms)[:, None]])


def ransac_rigid(src: np.ndarray, dst: np.ndarray, src_ang=None, dst_ang=None,
                 threshold: float = 3.0, angle_tol: float = np.deg2rad(20.0),
                 iterations: int = 200, estimate_scale: bool = False,
                 scale_range: tuple[float, float] = (1.0, 1.0), rng=None
                 ) -> tuple[np.ndarray | None, np.ndarray]:
    """RANSAC over rigid (or clamped-similarity) transforms from a 2-point minimal solver.

    Each hypothesis comes from two correspondences: the rotation from the angle between the
    segments ``src[j]-src[i]`` and ``dst[j]-dst[i]``, the scale from their length ratio (1 when
    ``estimate_scale`` is off; hypotheses whose scale leaves ``scale_range`` are discarded), the
    translation from their midpoints. An inlier is within ``threshold`` pixels and, when the
    feature orientations are given, has ``|dst_ang - src_ang - phi| < angle_tol``. All pairs are
    tried when there are fewer than ``iterations``. The best hypothesis is refit by
    :func:`fit_rigid` on its inliers (and inliers recounted once).

    :param src, dst: ``(N, 2)`` pixels; :param src_ang, dst_ang: optional ``(N,)`` radians.
    :return: ``(pose 2x3 or None, inlier mask (N,))``.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    n = len(src)
    if n < 2:
        return None, np.zeros(n, bool)
    rng = np.random.default_rng(0) if rng is None else rng
    n_pairs = n * (n - 1) // 2
    if n_pairs <= iterations:
        i, j = np.triu_indices(n, 1)
    else:
        i = rng.integers(0, n, iterations)
        j = (i + rng.integers(1, n, iterations)) % n
    vs, vd = src[j] - src[i], dst[j] - dst[i]
    ls, ld = np.hypot(*vs.T), np.hypot(*vd.T)
    ok = (ls > 1e-6) & (ld > 1e-6)
    phi = np.arctan2(vd[:, 1], vd[:, 0]) - np.arctan2(vs[:, 1], vs[:, 0])
    scale = np.where(ok, ld / np.maximum(ls, 1e-9), 1.0) if estimate_scale else np.ones(len(i))
    if estimate_scale:
        ok &= (scale >= scale_range[0]) & (scale <= scale_range[1])
    c, s = np.cos(phi) * scale, np.sin(phi) * scale
    ms, md = 0.5 * (src[i] + src[j]), 0.5 * (dst[i] + dst[j])
    tx = md[:, 0] - (c * ms[:, 0] - s * ms[:, 1])
    ty = md[:, 1] - (s * ms[:, 0] + c * ms[:, 1])
    px = c[:, None] * src[None, :, 0] - s[:, None] * src[None, :, 1] + tx[:, None]
    py = s[:, None] * src[None, :, 0] + c[:, None] * src[None, :, 1] + ty[:, None]
    err = np.hypot(px - dst[None, :, 0], py - dst[None, :, 1])  # (H, N)
    inl = err < threshold
    if src_ang is not None and dst_ang is not None:
        dang = np.asarray(dst_ang)[None] - np.asarray(src_ang)[None] - phi[:, None]
        dang = np.abs(np.angle(np.exp(1j * dang)))
        inl &= dang < angle_tol
    inl &= ok[:, None]
    counts = inl.sum(1)
    best = int(np.argmax(counts))
    if counts[best] < 2:
        return None, np.zeros(n, bool)
    mask = inl[best]
    pose = None
    for _ in range(2):
        pose = fit_rigid(src[mask], dst[mask], estimate_scale, scale_range)
        mask = _inliers(pose, src, dst, src_ang, dst_ang, threshold, angle_tol)
        if mask.sum() < 2:
            return None, mask
    return pose, mask


def _inliers(pose, src, dst, src_ang, dst_ang, threshold, angle_tol) -> np.ndarray:
    err = np.hypot(*(apply_pose(pose, src) - dst).T)
    mask = err < threshold
    if src_ang is not None and dst_ang is not None:
        phi = np.arctan2(pose[1, 0], pose[0, 0])
        dang = np.abs(np.angle(np.exp(1j * (np.asarray(dst_ang) - np.asarray(src_ang) - phi))))
        mask &= dang < angle_tol
    return mask


def refine_point_to_line(pose: np.ndarray, model_segments: np.ndarray,
                         scene_segments: np.ndarray, iterations: int = 5,
                         huber: float = 2.0, along_weight: float = 0.05) -> np.ndarray:
    """Gauss-Newton refinement of a pose from segment correspondences (scale kept fixed).

    Residuals per correspondence: the distances of both model endpoints, mapped by the pose, to
    the infinite line of the scene segment (exact under fragmentation), plus the midpoint
    offset along the scene line weighted by ``along_weight`` (keeps the problem well posed when
    all lines are parallel). Huber weights with knee ``huber`` pixels.

    :param pose: 2x3 ``[s R | t]``; :param model_segments, scene_segments: ``(K, 2, 2)``.
    :return: the refined 2x3 pose.
    """
    phi, scale, t = pose_params(pose)
    ms = np.asarray(model_segments, np.float64)
    ss = np.asarray(scene_segments, np.float64)
    if len(ms) < 2:
        return pose
    d = ss[:, 1] - ss[:, 0]
    d = d / np.maximum(np.hypot(*d.T), 1e-9)[:, None]
    nrm = np.column_stack([-d[:, 1], d[:, 0]])
    smid = ss.mean(1)
    pts = np.concatenate([ms[:, 0], ms[:, 1], ms.mean(1)])  # (3K, 2)
    dirs = np.concatenate([nrm, nrm, d * along_weight])
    anchors = np.concatenate([ss[:, 0], ss[:, 1], smid])
    for _ in range(iterations):
        c, s = np.cos(phi) * scale, np.sin(phi) * scale
        rp = np.column_stack([c * pts[:, 0] - s * pts[:, 1], s * pts[:, 0] + c * pts[:, 1]])
        r = np.sum(dirs * (rp + t - anchors), 1)
        drp = np.column_stack([-rp[:, 1], rp[:, 0]])  # d(rp)/dphi
        jac = np.column_stack([np.sum(dirs * drp, 1), dirs[:, 0], dirs[:, 1]])
        a = np.abs(r)
        w = np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-12))
        jw = jac * w[:, None]
        try:
            delta = np.linalg.solve(jw.T @ jac + 1e-9 * np.eye(3), -jw.T @ r)
        except np.linalg.LinAlgError:
            break
        phi += delta[0]
        t = t + delta[1:]
        if np.abs(delta).max() < 1e-6:
            break
    return pose_matrix(phi, scale, t)


# --------------------------------------------------------------------------------------------
# Detection
# --------------------------------------------------------------------------------------------

DEFAULTS = {
    "ratio": 0.8,               # Lowe's ratio test (nearest / nearest of another class)
    "knn": 8,                   # neighbours searched for the ratio test
    "max_matches_per_feature": 2,
    "hough_xy_frac": 0.25,      # x/y bin = this fraction of the template's longer side
    "hough_angle_deg": 30.0,    # angle bin width
    "hough_log2_scale": 1.0,    # log2-scale bin width
    "min_votes": 3,             # votes in a Hough bin to try a pose
    "max_clusters": 12,         # Hough bins tried per template and image
    "estimate_scale": True,     # scale free (within [scale_min, scale_max]) or fixed to 1
    "scale_min": 0.6,           # template-to-frame scale range: the lift range 0.8..1.25 of
                                # the camera path, both ways (0.8 / 1.25 = 0.64, 1.25 / 0.8 = 1.56)
    "scale_max": 1.6,
    "ransac_px": 4.0,           # inlier distance
    "ransac_angle_deg": 20.0,   # inlier orientation agreement
    "ransac_iters": 200,
    "refine_lines": False,      # point-to-line refinement (segment features)
    "min_inliers": 5,           # verification: distinct template features agreeing
    "min_score": 0.0,           # verification: inlier fraction of the template's features
    "max_shared": 0.5,          # a hypothesis sharing more of its scene features is dropped
    "nms_iou": 0.3,             # NMS between hypotheses (all classes)
    "views_per_class": 2,       # templates per class
    "frames_per_scene": 1,      # labelled frames used per training scene
    "margin_px": 8.0,           # context kept around the template box
    "min_visibility": 0.99,     # template instances must be fully in the image
    "fit_splits": ["train"],    # scenes templates are cut from (scene.meta["split"])
    "seed": 0,
}


def _cfg_get(cfg, key):
    if cfg is None:
        return DEFAULTS[key]
    try:
        return cfg[key]
    except (KeyError, TypeError):
        return getattr(cfg, key, DEFAULTS[key])


def resolve_config(cfg) -> dict:
    """The pipeline keys of ``cfg`` (dict or OmegaConf node) completed with :data:`DEFAULTS`.

    The keys present are checked against the pipeline's structured-config schema (typed by
    :data:`DEFAULTS`, ``loop_core.schema``); ``None`` for a key whose default is not ``None``
    is an error naming the key (it used to turn silently into the default). Keys that are not
    the pipeline's (an extractor's own) are left to their owner.
    """
    from loop_core.schema import check, schema_from_defaults

    given = {k: _cfg_get(cfg, k) for k in DEFAULTS}
    for key, value in given.items():
        if value is None and DEFAULTS[key] is not None:
            raise ValueError(f"baseline option {key}=None: give a value (default "
                             f"{DEFAULTS[key]!r}) or leave the key out")
    out = check(schema_from_defaults("FeaturePipelineOptions", DEFAULTS), given, "baseline",
                ValueError)
    out["fit_splits"] = list(out["fit_splits"])
    if not 0 < float(out["ratio"]) <= 1:
        raise ValueError(f"ratio must be in (0, 1], got {out['ratio']}")
    if float(out["scale_min"]) > float(out["scale_max"]):
        raise ValueError(f"scale_min {out['scale_min']} > scale_max {out['scale_max']}")
    return out


def _empty_prediction() -> dict:
    return {"obb": np.zeros((0, 5)), "cls": np.zeros(0, np.int64), "score": np.zeros(0)}


def detect(scene: Features, templates: Templates, cfg: dict, image_shape: tuple[int, int]
           ) -> dict:
    """Detect every class in one image from its features (steps 2 to 5 of the module doc).

    :param scene: the image's :class:`Features`.
    :param cfg: a :func:`resolve_config` dict.
    :param image_shape: ``(height, width)``.
    :return: ``{"obb": (N, 5), "cls": (N,), "score": (N,)}``, scores in ``[0, 1]``.
    """
    if len(scene) == 0 or len(templates.features) == 0:
        return _empty_prediction()
    model = templates.features
    qi, mi = ratio_match(scene.descriptors, model.descriptors, templates.feature_cls,
                         cfg["ratio"], cfg["knn"], cfg["max_matches_per_feature"])
    if len(qi) == 0:
        return _empty_prediction()
    tpl = templates.owner[mi]
    boxes = templates.template_box[tpl]
    use_scale = templates.has_scale
    smin, smax = float(cfg["scale_min"]), float(cfg["scale_max"])
    log2_bin = float(cfg["hough_log2_scale"])
    if use_scale:
        centre, rot, scale = match_poses(scene.points[qi], scene.angles[qi], scene.scales[qi],
                                         model.points[mi], model.angles[mi], model.scales[mi],
                                         boxes[:, :2], True)
        vote = np.arange(len(qi))
        keep = (scale > smin / 1.5) & (scale < smax * 1.5)  # far outside the lift range
    else:
        # Features without a scale vote at every candidate scale of the lift range.
        n_s = int(np.ceil(np.log2(smax / smin) / log2_bin)) + 1 if smax > smin else 1
        cand = np.exp(np.linspace(np.log(smin), np.log(smax), n_s))
        centre1, rot1, _ = match_poses(scene.points[qi], scene.angles[qi], scene.scales[qi],
                                       model.points[mi], model.angles[mi], model.scales[mi],
                                       boxes[:, :2], False)
        off = centre1 - scene.points[qi]
        centre = (scene.points[qi][None] + cand[:, None, None] * off[None]).reshape(-1, 2)
        rot = np.tile(rot1, n_s)
        scale = np.repeat(cand, len(qi))
        vote = np.tile(np.arange(len(qi)), n_s)
        keep = np.ones(len(vote), bool)
    vote, centre, rot, scale = vote[keep], centre[keep], rot[keep], scale[keep]
    if len(vote) == 0:
        return _empty_prediction()
    xy_bin = float(cfg["hough_xy_frac"]) * boxes[vote, 2:4].max(1)
    clusters = hough_clusters(tpl[vote], centre, rot, scale, xy_bin,
                              np.deg2rad(float(cfg["hough_angle_deg"])),
                              log2_bin if (use_scale or smax > smin) else None,
                              int(cfg["min_votes"]))
    rng = np.random.default_rng(int(cfg["seed"]))
    angle_tol = np.deg2rad(float(cfg["ransac_angle_deg"]))
    thr = float(cfg["ransac_px"])
    estimate_scale = bool(cfg["estimate_scale"])
    counts = templates.template_counts
    hyps = []  # (n_inliers, score, template, pose, scene feature set)
    tried = np.zeros(templates.num_templates, np.int64)
    explained = np.zeros(len(qi), bool)  # matches already inliers of a hypothesis
    for cell in clusters:
        members = vote[cell]  # the matches behind this bin (one vote per match and scale)
        t = int(tpl[members[0]])
        # Neighbouring bins of one object share their votes: skip a bin mostly explained.
        if tried[t] >= int(cfg["max_clusters"]) or explained[members].mean() > 0.5:
            continue
        tried[t] += 1
        members = np.unique(members)
        if len(members) < int(cfg["min_votes"]):
            continue
        src, dst = model.points[mi[members]], scene.points[qi[members]]
        pose, mask = ransac_rigid(src, dst, model.angles[mi[members]], scene.angles[qi[members]],
                                  thr, angle_tol, int(cfg["ransac_iters"]), estimate_scale,
                                  (smin, smax), rng)
        if pose is None:
            continue
        # Gather every match of this template that agrees with the pose; refit; recount.
        of_t = np.nonzero(tpl == t)[0]
        args = (model.angles[mi[of_t]], scene.angles[qi[of_t]], thr, angle_tol)
        src_t, dst_t = model.points[mi[of_t]], scene.points[qi[of_t]]
        inl = _inliers(pose, src_t, dst_t, *args)
        if inl.sum() >= 2:
            pose = fit_rigid(src_t[inl], dst_t[inl], estimate_scale, (smin, smax))
            if cfg["refine_lines"] and model.segments is not None and scene.segments is not None:
                pose = refine_point_to_line(pose, model.segments[mi[of_t][inl]],
                                            scene.segments[qi[of_t][inl]], huber=thr / 2)
            inl = _inliers(pose, src_t, dst_t, *args)
        explained[of_t[inl]] = True
        explained[members] = True
        n_model = len(np.unique(mi[of_t][inl]))
        if n_model < int(cfg["min_inliers"]):
            continue
        score = min(1.0, n_model / max(1, counts[t]))
        if score < float(cfg["min_score"]):
            continue
        phi, sc, _ = pose_params(pose)
        if not smin - 1e-9 <= sc <= smax + 1e-9:
            continue
        obb = transform_obbs(templates.template_box[t], pose)[0]
        h, w = image_shape
        if not (0 <= obb[0] < w and 0 <= obb[1] < h):
            continue
        hyps.append((n_model, score, t, obb, set(qi[of_t][inl].tolist())))
    if not hyps:
        return _empty_prediction()
    # Greedy: strongest support first; a hypothesis built mostly on used scene features goes.
    hyps.sort(key=lambda h: (-h[0], -h[1]))
    used: set[int] = set()
    kept = []
    for n_model, score, t, obb, feats in hyps:
        if len(feats & used) > float(cfg["max_shared"]) * len(feats):
            continue
        used |= feats
        kept.append((score, t, obb))
    obb = np.array([k[2] for k in kept]).reshape(-1, 5)
    score = np.array([k[0] for k in kept], np.float64)
    cls = templates.template_cls[np.array([k[1] for k in kept], np.int64)]
    keep, _ = greedy_nms(obb, score, float(cfg["nms_iou"]))
    return {"obb": obb[keep], "cls": cls[keep].astype(np.int64), "score": score[keep]}


def _check_image(image, index: int) -> np.ndarray:
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image {index}: expected an HxWx3 uint8 BGR array, got dtype "
                         f"{img.dtype} and shape {img.shape}")
    return img


class FeatureDetector:
    """A handcrafted baseline: templates + :func:`detect`, in the baseline plugin protocol.

    :param num_classes: size of the class table.
    :param cfg: the baseline's config (keys of :data:`DEFAULTS`, plus the extractor's own).
    :param extractor: the feature extractor (see :class:`Extractor`).
    """

    def __init__(self, num_classes: int, cfg, extractor: Extractor):
        self.num_classes = int(num_classes)
        self.cfg = resolve_config(cfg)
        self.extractor = extractor
        self.templates: Templates | None = None

    def fit(self, dataset, cfg=None) -> "FeatureDetector":
        """Build the templates from ``dataset``'s labelled frames (``cfg`` overrides keys)."""
        if cfg is not None:
            merged = dict(self.cfg)
            for k in DEFAULTS:
                try:
                    merged[k] = cfg[k]
                except (KeyError, TypeError):
                    if hasattr(cfg, k):
                        merged[k] = getattr(cfg, k)
            self.cfg = resolve_config(merged)
        if dataset.num_classes != self.num_classes:
            raise ValueError(f"dataset {dataset.name!r} has {dataset.num_classes} classes but the "
                             f"baseline was built for {self.num_classes}")
        c = self.cfg
        self.templates = build_templates(dataset, self.extractor, int(c["views_per_class"]),
                                         c["fit_splits"], float(c["margin_px"]),
                                         float(c["min_visibility"]), int(c["frames_per_scene"]))
        return self

    def fit_images(self, images: list[np.ndarray], obbs: list[np.ndarray],
                   classes: list[np.ndarray]) -> "FeatureDetector":
        """Build templates from in-memory images and their OBBs (one template per box)."""
        feats, owners, tcls, boxes = [], [], [], []
        for k, (img, ob, cl) in enumerate(zip(images, obbs, classes)):
            img = _check_image(img, k)
            for o, c in zip(as_obbs(ob), np.asarray(cl).reshape(-1)):
                view, box = template_from_image(img, o, self.extractor,
                                                float(self.cfg["margin_px"]))
                for f in template_views(view, self.extractor):
                    owners.append(np.full(len(f), len(tcls), np.int64))
                    feats.append(f)
                    tcls.append(int(c))
                    boxes.append(box)
        self.templates = Templates(Features.concatenate(feats, self.extractor.descriptor_size),
                                   np.concatenate(owners), np.asarray(tcls, np.int64),
                                   np.asarray(boxes).reshape(-1, 5), self.num_classes,
                                   bool(self.extractor.has_scale))
        return self

    def predict(self, images) -> list[dict]:
        """Per image ``{"obb": (N, 5), "cls": (N,), "score": (N,)}`` (LOOP's OBB convention)."""
        if self.templates is None:
            raise RuntimeError("predict() before fit(): build the templates with fit(dataset) or "
                               "load(path)")
        from tqdm import tqdm

        images = list(images)
        out = []
        for k, image in enumerate(tqdm(images, desc="detect", disable=len(images) < 20,
                                       leave=False)):
            img = _check_image(image, k)
            out.append(detect(self.extractor(img), self.templates, self.cfg, img.shape[:2]))
        return out

    def save(self, path: str | Path) -> None:
        """Write the built templates to ``path`` (``.npz``, atomic)."""
        if self.templates is None:
            raise RuntimeError("save() before fit(): nothing to save")
        self.templates.save(path)

    def load(self, path: str | Path) -> "FeatureDetector":
        """Read templates written by :meth:`save`."""
        t = Templates.load(path)
        if t.num_classes != self.num_classes:
            raise ValueError(f"{path}: templates for {t.num_classes} classes, this baseline has "
                             f"{self.num_classes}")
        if t.features.descriptors.shape[1] != self.extractor.descriptor_size and len(t.features):
            raise ValueError(f"{path}: descriptors of size {t.features.descriptors.shape[1]}, "
                             f"this extractor makes {self.extractor.descriptor_size}; the file "
                             f"was built by another baseline or configuration")
        self.templates = t
        return self


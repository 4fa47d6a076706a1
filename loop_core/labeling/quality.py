"""Trust in propagated labels: one :class:`QualityRecord` per frame, the rejection rules, and the
summary that warns when the labeller's hypotheses (paper section 3.C) are broken.

Hypotheses: the camera looks straight down at the table and only rotates about its optical axis
and lifts along it, so frame-to-frame motion is a similarity; the parts do not move. A tilted
camera shows as a homography fitting much better than a similarity; a moved part shows as the
motion's outliers gathering inside that part's box.
"""

from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import asdict, dataclass, fields

import cv2
import numpy as np

# statuses of a frame
LABELLED = "labelled"   # frame 0, labelled by hand
ACCEPTED = "accepted"
REJECTED = "rejected"


@dataclass
class QualityRecord:
    """Everything measured on one frame. Angles in degrees, distances in pixels.

    ``step_*`` describe the motion from the last accepted frame to this one; ``reference`` is the
    frame that this one was matched against (a keyframe, or 0 when matched to the labelled frame).
    ``part_index`` is the box holding the most matches off the camera motion (``-1``: none holds
    enough), ``part_outlier_ratio`` the off fraction of its matches and ``part_support`` how many
    of those agree on a motion of their own (a moved part). ``look_*``: the appearance check
    (every few frames): the box whose content differs most from frame 0's (``look_part``), by
    how much (``look_change``, see :func:`appearance_change`) and its ratio to the other boxes'
    median (``look_ratio``).
    """

    index: int
    status: str = REJECTED
    reason: str = ""
    mean_intensity: float = float("nan")
    sharpness: float = float("nan")
    keypoints: int = 0
    reference: int = -1
    matches: int = 0
    inliers: int = 0
    inlier_ratio: float = 0.0
    rms: float = float("nan")
    overlap: float = float("nan")
    step_rotation_deg: float = float("nan")
    step_scale: float = float("nan")
    step_translation: float = float("nan")
    scale: float = float("nan")
    rotation_deg: float = float("nan")
    homography_gain: float = float("nan")
    part_index: int = -1
    part_outlier_ratio: float = float("nan")
    part_support: int = 0
    look_part: int = -1
    look_change: float = float("nan")
    look_ratio: float = float("nan")
    keyframe_refreshed: bool = False
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status in (LABELLED, ACCEPTED)


CSV_FIELDS = [f.name for f in fields(QualityRecord)]


@dataclass(frozen=True)
class Rules:
    """Thresholds that decide whether a frame's motion can be trusted.

    Image checks: ``min_mean`` (mean grey level, 0..255; darker is "black"), ``min_std`` (grey
    standard deviation; flatter is "blank"), ``blur_ratio`` (Laplacian variance below this fraction
    of the running reference of accepted frames is "blurred") and ``min_sharpness`` (absolute floor
    of the Laplacian variance).
    Motion checks: ``min_inliers``, ``min_inlier_ratio``, ``max_rms`` (pixels); per-frame step
    limits ``max_rotation_deg``, ``max_scale_step`` (ratio, e.g. 1.15 allows 0.87..1.15) and
    ``max_translation`` (fraction of the image diagonal); after a gap of ``g`` rejected frames
    the limits grow ``g + 1`` times (the camera kept moving meanwhile).
    """

    min_mean: float = 12.0
    min_std: float = 4.0
    blur_ratio: float = 0.25
    min_sharpness: float = 2.0
    min_inliers: int = 20
    min_inlier_ratio: float = 0.15
    max_rms: float = 2.5
    max_rotation_deg: float = 10.0
    max_scale_step: float = 1.12
    max_translation: float = 0.15

    def __post_init__(self):
        if self.max_scale_step <= 1:
            raise ValueError(f"max_scale_step must be > 1, got {self.max_scale_step}")
        if not 0 < self.blur_ratio < 1:
            raise ValueError(f"blur_ratio must be in (0, 1), got {self.blur_ratio}")


def image_stats(gray: np.ndarray) -> tuple[float, float, float]:
    """``(mean, std, laplacian variance)`` of a grey ``(H, W)`` uint8 image."""
    mean, std = cv2.meanStdDev(gray)
    lap = cv2.Laplacian(gray, cv2.CV_16S, ksize=1)
    _, lstd = cv2.meanStdDev(lap)
    return float(mean[0, 0]), float(std[0, 0]), float(lstd[0, 0] ** 2)


def image_problem(mean: float, std: float, sharpness: float, reference_sharpness: float,
                  rules: Rules) -> str:
    """Why a frame cannot be used ("black", "blank", "blurred") or ``""`` when it can."""
    if mean < rules.min_mean:
        return f"black (mean grey {mean:.1f} < {rules.min_mean})"
    if std < rules.min_std:
        return f"blank (grey std {std:.2f} < {rules.min_std})"
    if sharpness < rules.min_sharpness:
        return f"blurred (Laplacian variance {sharpness:.1f} < {rules.min_sharpness})"
    if np.isfinite(reference_sharpness) and sharpness < rules.blur_ratio * reference_sharpness:
        return (f"blurred (Laplacian variance {sharpness:.1f} < {rules.blur_ratio} x "
                f"reference {reference_sharpness:.1f})")
    return ""


def motion_problem(rec: QualityRecord, gap: int, diagonal: float, rules: Rules) -> str:
    """Why the motion in ``rec`` cannot be trusted, or ``""``; ``gap`` = frames since the last
    accepted one minus 1."""
    if rec.inliers < rules.min_inliers:
        return f"too few inliers ({rec.inliers} < {rules.min_inliers})"
    if rec.inlier_ratio < rules.min_inlier_ratio:
        return f"inlier ratio {rec.inlier_ratio:.2f} < {rules.min_inlier_ratio}"
    if not rec.rms <= rules.max_rms:
        return f"reprojection RMS {rec.rms:.2f} px > {rules.max_rms}"
    k = gap + 1
    if abs(rec.step_rotation_deg) > rules.max_rotation_deg * k:
        return f"rotation jump {rec.step_rotation_deg:.1f} deg > {rules.max_rotation_deg * k:.1f}"
    if abs(math.log(rec.step_scale)) > math.log(rules.max_scale_step) * k:
        return f"scale jump x{rec.step_scale:.3f} beyond {rules.max_scale_step}^{k}"
    if rec.step_translation > rules.max_translation * k * diagonal:
        return (f"translation jump {rec.step_translation:.0f} px > "
                f"{rules.max_translation * k * diagonal:.0f}")
    return ""


def moved_part(src: np.ndarray, dst: np.ndarray, residuals: np.ndarray, corners: np.ndarray,
               off_threshold: float = 3.0, min_points: int = 8) -> tuple[int, float, int]:
    """The box whose matches most look like a part that moved on its own.

    A match is *off* when the global motion misses it by more than ``off_threshold`` pixels.
    The box holding the most off matches is the candidate; its off matches are then tested for
    a motion of their own (RANSAC similarity, 2 px): a moved part's matches agree with one
    another, random mismatches do not.

    :param src: ``(M, 2)`` matched points in the reference frame; ``dst`` ``(M, 2)`` in the
        current frame; ``residuals`` ``(M,)`` their errors under the global motion, pixels.
    :param corners: ``(N, 4, 2)`` the boxes in the current frame (convex, clockwise).
    :returns: ``(box index, off fraction of its matches, matches agreeing on its own motion)``;
        ``(-1, nan, 0)`` when no box holds ``min_points`` off matches.
    """
    none = (-1, float("nan"), 0)
    if len(dst) == 0 or len(corners) == 0:
        return none
    edges = np.roll(corners, -1, axis=1) - corners                      # (N, 4, 2)
    rel = dst[None, None, :, :] - corners[:, :, None, :]                # (N, 4, M, 2)
    cross = edges[:, :, None, 0] * rel[..., 1] - edges[:, :, None, 1] * rel[..., 0]
    inside = (cross >= 0).all(axis=1) | (cross <= 0).all(axis=1)       # (N, M)
    off = inside & (residuals > off_threshold)[None, :]
    n_off = off.sum(axis=1)
    best = int(np.argmax(n_off))
    if n_off[best] < min_points:
        return none
    sel = off[best]
    _, mask = cv2.estimateAffinePartial2D(src[sel].astype(np.float32), dst[sel].astype(np.float32),
                                          method=cv2.RANSAC, ransacReprojThreshold=2.0)
    support = int(mask.sum()) if mask is not None else 0
    return best, float(n_off[best] / inside[best].sum()), support


APPEARANCE_GRID = (16, 8)  # samples per box, along its width and height


def appearance_image(gray: np.ndarray, scale: float = 0.5, sigma: float = 1.5) -> np.ndarray:
    """The grey image shrunk by ``scale`` and blurred by ``sigma`` (pixels of the small image),
    float32: what :func:`box_samples` reads (blur makes the comparison tolerant to zoom)."""
    small = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return cv2.GaussianBlur(small.astype(np.float32), (0, 0), sigma)


def box_samples(image: np.ndarray, obbs: np.ndarray, scale: float = 0.5,
                grid: tuple[int, int] = APPEARANCE_GRID) -> tuple[np.ndarray, np.ndarray]:
    """Grey levels on a fixed grid of box-local points of each box.

    The same local point of a box in two frames is the same point of the part (if it did not
    move), so comparing the samples of ``obb0`` in frame 0 with those of the propagated boxes in
    frame t tests whether the part is still where its label says.

    :param image: an :func:`appearance_image` (continuous full-resolution coordinates are scaled
        by ``scale``).
    :param obbs: ``(N, 5)`` boxes, full-resolution pixels.
    :returns: ``(values (N, S), valid (N, S) bool)`` with ``S = grid[0] * grid[1]``; samples
        outside the image are invalid.
    """
    gu = (np.arange(grid[0]) + 0.5) / grid[0] - 0.5
    gv = (np.arange(grid[1]) + 0.5) / grid[1] - 0.5
    u, v = (a.ravel() for a in np.meshgrid(gu, gv))
    c, sn = np.cos(obbs[:, 4:5]), np.sin(obbs[:, 4:5])
    du, dv = u[None, :] * obbs[:, 2:3], v[None, :] * obbs[:, 3:4]
    x = obbs[:, 0:1] + c * du - sn * dv
    y = obbs[:, 1:2] + sn * du + c * dv
    xs, ys = x * scale - 0.5, y * scale - 0.5          # continuous -> OpenCV pixel grid
    h, w = image.shape[:2]
    valid = (xs >= 0) & (xs <= w - 1) & (ys >= 0) & (ys <= h - 1)
    vals = cv2.remap(image, xs.astype(np.float32), ys.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    return vals.reshape(obbs.shape[0], -1), valid


def appearance_change(ref: np.ndarray, ref_valid: np.ndarray, cur: np.ndarray,
                      cur_valid: np.ndarray, min_valid: float = 0.5,
                      noise: float = 4.0) -> np.ndarray:
    """Per box, how unlike its frame-0 content the box's current content is: the median
    absolute grey difference of the samples (after compensating a global exposure gain) over
    the box's contrast (mean of the two samples' standard deviations, plus ``noise`` grey
    levels). About 0.1-0.4 for a part that stayed put, near 1 or more for one that left its box.
    ``(N,)``; ``nan`` where fewer than ``min_valid`` of the samples are in both images."""
    ok = ref_valid & cur_valid
    n = ref.shape[0]
    out = np.full(n, np.nan)
    if not ok.any():
        return out
    gain = np.median(cur[ok]) / max(float(np.median(ref[ok])), 1.0)
    ref = gain * ref
    diff = np.where(ok, np.abs(cur - ref), np.nan)
    enough = ok.mean(axis=1) >= min_valid
    if enough.any():
        r, c = np.where(ok, ref, np.nan)[enough], np.where(ok, cur, np.nan)[enough]
        contrast = 0.5 * (np.nanstd(r, axis=1) + np.nanstd(c, axis=1)) + noise
        out[enough] = np.nanmedian(diff[enough], axis=1) / contrast
    return out


def odd_box(change: np.ndarray, min_boxes: int = 3) -> tuple[int, float, float]:
    """The box whose appearance changed most, ``(index, change, change / median of the
    others)``; ``(-1, nan, nan)`` with fewer than ``min_boxes`` comparable boxes."""
    ok = np.isfinite(change)
    if ok.sum() < min_boxes:
        return -1, float("nan"), float("nan")
    idx = int(np.nanargmax(change))
    others = np.delete(change, idx)
    ref = float(np.nanmedian(others[np.isfinite(others)]))
    return idx, float(change[idx]), float(change[idx] / max(ref, 0.02))


@dataclass
class SummaryThresholds:
    """When :func:`summarize` warns.

    :param tilt_gain: homography gain (``n_H / n_S``, see
        :func:`loop_core.labeling.motion.homography_gain`) above which the camera is taken as
        tilted, for the ``tilt_quantile`` quantile of the checked frames (a tilt may wander);
        about 1.0 when the camera looks straight down.
    :param look_change: a box whose content differs from frame 0's this much (see
        :func:`appearance_change`; about 0.1-0.4 for a part that stayed put) ...
    :param look_ratio: ... and this many times more than the median of the other boxes, in at
        least ``look_frames`` checks (one every ``look_every`` frames), has moved.
    :param part_ratio: a box whose matches are off the camera motion this often ...
    :param part_support: ... with at least this many of them agreeing on a motion of their own
        (see :func:`moved_part`) ...
    :param part_frames: ... in at least this many accepted (or checked) frames has moved.
    :param min_accepted: fraction of accepted frames below which the run is flagged.
    """

    tilt_gain: float = 1.08
    tilt_quantile: float = 0.75
    part_ratio: float = 0.5
    part_support: int = 8
    part_frames: int = 5
    look_change: float = 0.6
    look_ratio: float = 2.5
    look_frames: int = 3
    min_accepted: float = 0.95


def summarize(records: list[QualityRecord], thresholds: SummaryThresholds | None = None) -> dict:
    """Counts, medians and the list of warnings over a run's records (JSON-ready)."""
    th = thresholds or SummaryThresholds()
    n = len(records)
    acc = [r for r in records if r.status == ACCEPTED]
    rej = [r for r in records if r.status == REJECTED]
    warnings: list[str] = []

    def med(values):
        arr = np.asarray([v for v in values if np.isfinite(v)], dtype=float)
        return float(np.median(arr)) if len(arr) else float("nan")

    gains = np.asarray([r.homography_gain for r in acc if np.isfinite(r.homography_gain)])
    gain = float(np.quantile(gains, th.tilt_quantile)) if len(gains) else float("nan")
    rms = med(r.rms for r in acc)
    tilted = bool(np.isfinite(gain) and gain > th.tilt_gain)
    if tilted:
        warnings.append(
            f"camera tilted? a homography explains {100 * (gain - 1):.0f}% more matches than a "
            f"similarity ({100 * th.tilt_quantile:.0f}th percentile of the checked frames): the "
            "image plane is not parallel to the table, so the labels drift in perspective; film "
            "straight down")
    also = " (or the camera tilt)" if tilted else ""
    moved: dict[int, list[int]] = {}
    looks: dict[int, list[int]] = {}
    for r in acc:
        if (r.part_index >= 0 and r.part_outlier_ratio >= th.part_ratio
                and r.part_support >= th.part_support):
            moved.setdefault(r.part_index, []).append(r.index)
        if (r.look_part >= 0 and r.look_change >= th.look_change
                and r.look_ratio >= th.look_ratio):
            looks.setdefault(r.look_part, []).append(r.index)
    for part, idx in sorted(moved.items()):
        if len(idx) >= th.part_frames:
            warnings.append(
                f"part {part} moved{also}? in {len(idx)} frames (first at frame {idx[0]}) its "
                "matches follow a motion of their own, not the camera's: its labels are not "
                "trustworthy from there on")
    for part, idx in sorted(looks.items()):
        if len(idx) >= th.look_frames:
            warnings.append(
                f"part {part} moved{also}? in {len(idx)} checked frames (first at frame "
                f"{idx[0]}) its box no longer looks like in frame 0: its labels are not "
                "trustworthy from there on")
    ratio = (len(acc) + (n - len(acc) - len(rej))) / n if n else 0.0
    if n and ratio < th.min_accepted:
        warnings.append(f"only {100 * ratio:.1f}% of frames accepted "
                        f"({len(rej)} rejected); see the reasons in the quality CSV")
    reasons: dict[str, int] = {}
    for r in rej:
        key = reason_key(r.reason)
        reasons[key] = reasons.get(key, 0) + 1
    jumps = sum(v for k, v in reasons.items() if k.endswith("jump"))
    if rej and jumps >= 0.5 * len(rej) and jumps >= 0.05 * n:
        warnings.append(f"{jumps} frames rejected as implausible jumps: if the camera really "
                        "moves that fast, raise max_rotation_deg / max_scale_step / "
                        "max_translation (per-frame limits)")
    # frames = labelled (frame 0, by hand) + accepted (propagated, trusted) + rejected
    return {
        "frames": n,
        "labelled": sum(r.status == LABELLED for r in records),
        "accepted": len(acc),
        "rejected": len(rej),
        "accepted_fraction": ratio,
        "rejection_reasons": reasons,
        "keyframe_refreshes": int(sum(r.keyframe_refreshed for r in acc)),
        "median_inliers": med(r.inliers for r in acc),
        "median_inlier_ratio": med(r.inlier_ratio for r in acc),
        "median_rms": rms,
        "homography_gain": gain,
        "final_scale": acc[-1].scale if acc else float("nan"),
        "final_rotation_deg": acc[-1].rotation_deg if acc else float("nan"),
        "seconds": float(sum(r.seconds for r in records)),
        "warnings": warnings,
    }


def reason_key(reason: str) -> str:
    """The kind of a rejection reason, without its numbers: ``"rotation jump -17.8 deg > 10"``
    -> ``"rotation jump"``."""
    m = re.match(r"[A-Za-z][A-Za-z ]*", reason or "")
    return m.group().strip() if m else "unknown"


def records_to_csv(records: list[QualityRecord]) -> str:
    """The records as CSV text (header ``CSV_FIELDS``)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS, lineterminator="\n")
    writer.writeheader()
    for r in records:
        row = asdict(r)
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    return buf.getvalue()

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
from dataclasses import asdict, dataclass, field, fields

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
    ``part_outlier_ratio`` is the largest fraction of outliers among the matches inside one box,
    ``part_index`` that box (``-1`` when no box holds enough matches).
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


def part_outliers(points: np.ndarray, inlier_mask: np.ndarray, corners: np.ndarray,
                  min_points: int = 8) -> tuple[int, float]:
    """The box whose matches are most often outliers of the global motion.

    :param points: ``(M, 2)`` matched points in the current frame; ``inlier_mask`` ``(M,)`` bool.
    :param corners: ``(N, 4, 2)`` the boxes in the current frame (convex, clockwise).
    :returns: ``(box index, outlier fraction)``; ``(-1, nan)`` when no box holds ``min_points``.
    """
    if len(points) == 0 or len(corners) == 0:
        return -1, float("nan")
    edges = np.roll(corners, -1, axis=1) - corners                      # (N, 4, 2)
    rel = points[None, None, :, :] - corners[:, :, None, :]             # (N, 4, M, 2)
    cross = edges[:, :, None, 0] * rel[..., 1] - edges[:, :, None, 1] * rel[..., 0]
    inside = (cross >= 0).all(axis=1) | (cross <= 0).all(axis=1)       # (N, M)
    counts = inside.sum(axis=1)
    out = (inside & ~inlier_mask[None, :]).sum(axis=1)
    ratio = np.where(counts >= min_points, out / np.maximum(counts, 1), -1.0)
    best = int(np.argmax(ratio))
    if ratio[best] < 0:
        return -1, float("nan")
    return best, float(ratio[best])


@dataclass
class SummaryThresholds:
    """When :func:`summarize` warns.

    :param tilt_gain: median homography gain above which the camera is taken as tilted.
    :param tilt_rms: ... and median reprojection RMS (px) above which that matters.
    :param part_ratio: a box whose matches are outliers this often (and ``part_excess`` more than
        the frame's overall outlier ratio) ...
    :param part_frames: ... in at least this fraction of accepted frames has moved.
    :param min_accepted: fraction of accepted frames below which the run is flagged.
    """

    tilt_gain: float = 2.0
    tilt_rms: float = 0.8
    part_ratio: float = 0.6
    part_excess: float = 0.3
    part_frames: float = 0.2
    min_accepted: float = 0.95
    extra: dict = field(default_factory=dict)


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

    gain = med(r.homography_gain for r in acc)
    rms = med(r.rms for r in acc)
    if np.isfinite(gain) and gain > th.tilt_gain and rms > th.tilt_rms:
        warnings.append(
            f"camera tilted? a homography fits {gain:.1f}x better than a similarity (median "
            f"reprojection RMS {rms:.2f} px): the similarity hypothesis is broken; keep the image "
            "plane parallel to the table")
    moved: dict[int, list[int]] = {}
    for r in acc:
        if r.part_index >= 0 and np.isfinite(r.part_outlier_ratio):
            overall = 1.0 - r.inlier_ratio
            if (r.part_outlier_ratio >= th.part_ratio
                    and r.part_outlier_ratio - overall >= th.part_excess):
                moved.setdefault(r.part_index, []).append(r.index)
    for part, idx in sorted(moved.items()):
        if acc and len(idx) >= th.part_frames * len(acc):
            warnings.append(
                f"part {part} moved? the motion's outliers gather inside its box in {len(idx)} "
                f"frames (first at frame {idx[0]}): its labels are not trustworthy after that")
    ratio = (len(acc) + (n - len(acc) - len(rej))) / n if n else 0.0
    if n and ratio < th.min_accepted:
        warnings.append(f"only {100 * ratio:.1f}% of frames accepted "
                        f"({len(rej)} rejected); see the reasons in the quality CSV")
    reasons: dict[str, int] = {}
    for r in rej:
        key = r.reason.split(" (")[0] if r.reason else "unknown"
        reasons[key] = reasons.get(key, 0) + 1
    return {
        "frames": n,
        "accepted": len(acc),
        "rejected": len(rej),
        "accepted_fraction": ratio,
        "rejection_reasons": reasons,
        "keyframe_refreshes": int(sum(r.keyframe_refreshed for r in acc)),
        "median_inliers": med(r.inliers for r in acc),
        "median_inlier_ratio": med(r.inlier_ratio for r in acc),
        "median_rms": rms,
        "median_homography_gain": gain,
        "final_scale": acc[-1].scale if acc else float("nan"),
        "final_rotation_deg": acc[-1].rotation_deg if acc else float("nan"),
        "seconds": float(sum(r.seconds for r in records)),
        "warnings": warnings,
    }


def records_to_csv(records: list[QualityRecord]) -> str:
    """The records as CSV text (header ``CSV_FIELDS``)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS, lineterminator="\n")
    writer.writeheader()
    for r in records:
        row = asdict(r)
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    return buf.getvalue()

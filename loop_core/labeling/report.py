"""What a labelling run leaves for a person to check: the quality plot and preview images.

(The CSV text is :func:`loop_core.labeling.quality.records_to_csv`.) Every file goes through
:mod:`loop_core.io`, so a killed run never leaves a torn one.
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np

from loop_core.draw import draw_obbs
from loop_core.io import atomic_write_bytes
from loop_core.labeling.quality import REJECTED, QualityRecord


def write_jpeg(path: str | Path, image: np.ndarray, quality: int = 95) -> None:
    """Encode a BGR image as JPEG and write it atomically."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError(f"{path}: OpenCV could not encode the image {image.shape}")
    atomic_write_bytes(path, buf.tobytes())


def preview(frame: np.ndarray, boxes: np.ndarray | None, cls: np.ndarray, names: list[str],
            rec: QualityRecord) -> np.ndarray:
    """A copy of ``frame`` with the boxes (heading arrows, class names) and a status line."""
    img = frame.copy()
    if boxes is not None:
        draw_obbs(img, boxes, cls, names)
        text = (f"#{rec.index} {rec.status} ref {rec.reference} inl {rec.inliers}/{rec.matches} "
                f"rms {rec.rms:.2f}px s {rec.scale:.3f} rot {rec.rotation_deg:.1f}")
        colour = (60, 220, 60)
    else:
        text = f"#{rec.index} REJECTED: {rec.reason}"[:90]
        colour = (40, 40, 240)
    cv2.rectangle(img, (0, 0), (img.shape[1], 22), (0, 0, 0), -1)
    cv2.putText(img, text, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    return img


def plot_quality(records: list[QualityRecord], path: str | Path, title: str = "") -> None:
    """A PNG of inliers, inlier ratio, RMS and the accumulated scale/rotation over the video,
    rejected frames marked in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = np.array([r.index for r in records])
    col = {name: np.array([getattr(r, name) for r in records], dtype=float)
           for name in ("matches", "inliers", "inlier_ratio", "rms", "scale", "rotation_deg")}
    rejected = idx[np.array([r.status == REJECTED for r in records], bool)]
    fig, axes = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    axes[0].plot(idx, col["matches"], lw=0.8, label="matches")
    axes[0].plot(idx, col["inliers"], lw=0.8, label="inliers")
    axes[0].set_ylabel("count")
    axes[1].plot(idx, col["inlier_ratio"], lw=0.8, color="tab:green")
    axes[1].set_ylabel("inlier ratio")
    axes[1].set_ylim(0, 1.05)
    axes[2].plot(idx, col["rms"], lw=0.8, color="tab:purple")
    axes[2].set_ylabel("RMS [px]")
    axes[3].plot(idx, col["scale"], lw=0.8, color="tab:brown", label="scale")
    axes[3].set_ylabel("scale")
    twin = axes[3].twinx()
    twin.plot(idx, col["rotation_deg"], lw=0.8, color="tab:gray")
    twin.set_ylabel("rotation [deg]")
    axes[3].set_xlabel("frame")
    for ax in axes:
        for i in rejected:
            ax.axvline(i, color="red", alpha=0.25, lw=0.8)
    axes[0].legend(loc="upper right", fontsize=8)
    n_rej = len(rejected)
    fig.suptitle(f"{title}  ({len(records)} frames, {n_rej} rejected in red)".strip())
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())

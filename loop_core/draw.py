"""Drawing oriented boxes on images: box, heading arrow, name and score (BGR uint8 in place)."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

from loop_core.geometry import as_obbs, obb_to_corners


def class_colour(index: int) -> tuple[int, int, int]:
    """A distinct, stable BGR colour per class index (golden-ratio hues)."""
    r, g, b = colorsys.hsv_to_rgb((index * 0.618034) % 1.0, 0.85, 1.0)
    return int(b * 255), int(g * 255), int(r * 255)


def draw_obbs(image: np.ndarray, obb, cls=None, names=None, scores=None, thickness: int = 2,
              arrow: bool = True, colour=None) -> np.ndarray:
    """Draw OBBs ``(N,5)`` on ``image`` (modified and returned).

    The heading arrow runs from the centre along the first edge's direction (theta), so a
    half-turned prediction is visible at a glance.
    """
    obb = as_obbs(obb)
    cls = np.zeros(len(obb), int) if cls is None else np.asarray(cls).reshape(-1)
    corners = obb_to_corners(obb)
    for i, box in enumerate(obb):
        col = colour or class_colour(int(cls[i]))
        pts = np.round(corners[i]).astype(np.int32)
        cv2.polylines(image, [pts], True, col, thickness, cv2.LINE_AA)
        cv2.line(image, tuple(pts[0]), tuple(pts[1]), col, thickness + 1, cv2.LINE_AA)
        centre = box[:2]
        if arrow:
            tip = centre + 0.5 * box[2] * np.array([np.cos(box[4]), np.sin(box[4])])
            cv2.arrowedLine(image, tuple(np.round(centre).astype(int)), tuple(np.round(tip).astype(int)),
                            col, thickness, cv2.LINE_AA, tipLength=0.25)
        label = names[int(cls[i])] if names is not None else ""
        if scores is not None:
            label = f"{label} {float(scores[i]):.2f}".strip()
        if label:
            org = (int(pts[:, 0].min()), max(12, int(pts[:, 1].min()) - 4))
            cv2.putText(image, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(image, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, col, 1, cv2.LINE_AA)
    return image


def draw_aabbs(image: np.ndarray, boxes, colour=(200, 200, 200), thickness: int = 1) -> np.ndarray:
    """Draw axis-aligned boxes ``(N,4)`` xyxy (the detector's unoriented output)."""
    for x1, y1, x2, y2 in np.asarray(boxes, dtype=np.float64).reshape(-1, 4):
        cv2.rectangle(image, (int(round(x1)), int(round(y1))), (int(round(x2)), int(round(y2))),
                      colour, thickness, cv2.LINE_AA)
    return image

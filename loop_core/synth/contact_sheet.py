"""Contact sheets: a grid of a scene's frames with the ground truth drawn on them.

Each instance gets its box (green when it counts, i.e. visibility >= threshold, grey otherwise),
a heading arrow from the centre to the middle of the front edge ``p1 p2`` and its class name.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from loop_core.data.model import ClassInfo, Frame, Scene
from loop_core.geometry import obb_to_corners
from loop_core.io import atomic_write_bytes


def draw_ground_truth(img: np.ndarray, frame: Frame, classes: list[ClassInfo],
                      threshold: float = 0.5, scale: float = 1.0, labels: bool = True) -> np.ndarray:
    """Draw ``frame``'s instances on a copy of ``img`` (BGR uint8), its pixel coordinates scaled
    by ``scale`` (the image may be a resized copy of the frame)."""
    out = img.copy()
    if len(frame) == 0:
        return out
    corners = obb_to_corners(frame.obb) * scale
    thick = max(1, int(round(2 * scale)))
    for c, k, vis in zip(corners, frame.cls, frame.visibility):
        colour = (60, 230, 60) if vis >= threshold else (150, 150, 150)
        pts = np.round(c * 16).astype(np.int32)
        cv2.polylines(out, [pts], True, colour, thick, cv2.LINE_AA, 4)
        centre, front = c.mean(0), 0.5 * (c[1] + c[2])
        cv2.arrowedLine(out, tuple(int(v) for v in np.round(centre * 16)),
                        tuple(int(v) for v in np.round(front * 16)), (40, 40, 240), thick,
                        cv2.LINE_AA, 4, 0.25)
        if labels:
            name = classes[int(k)].name
            org = (int(c[:, 0].min()), int(max(c[:, 1].min() - 3, 10)))
            fs = max(0.33, 0.45 * scale)
            cv2.putText(out, name, org, cv2.FONT_HERSHEY_SIMPLEX, fs, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(out, name, org, cv2.FONT_HERSHEY_SIMPLEX, fs, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def contact_sheet(root: str | Path, scene: Scene, classes: list[ClassInfo], cols: int = 4,
                  rows: int = 3, tile_width: int = 320, threshold: float = 0.5,
                  labels: bool = True) -> np.ndarray:
    """A ``rows x cols`` grid of evenly spaced frames of ``scene`` (images read from ``root``)
    with their ground truth drawn; BGR uint8."""
    n = len(scene.frames)
    if n == 0:
        raise ValueError(f"scene {scene.name} has no frames")
    picks = np.unique(np.linspace(0, n - 1, cols * rows).round().astype(int))
    tiles = []
    for i in picks:
        frame = scene.frames[i]
        img = cv2.imread(str(Path(root) / frame.image), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"contact sheet: cannot read {Path(root) / frame.image}")
        s = tile_width / img.shape[1]
        small = cv2.resize(img, (tile_width, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
        tile = draw_ground_truth(small, frame, classes, threshold, s, labels)
        cv2.putText(tile, f"{scene.name} #{i}", (4, tile.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    th, tw = tiles[0].shape[:2]
    sheet = np.full((rows * th, cols * tw, 3), 30, np.uint8)
    for j, tile in enumerate(tiles):
        r, c = divmod(j, cols)
        sheet[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = tile
    return sheet


def write_png(path: str | Path, img: np.ndarray, palette: bool = False) -> Path:
    """Write a PNG atomically (fast zlib level 1: level 9 costs 3 s a sheet for 15% less).
    ``palette=True`` quantises to 256 colours
    (median cut, no dithering; needs Pillow): about half the size, for documentation images."""
    if palette:
        import io

        from PIL import Image

        pil = Image.fromarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        q = pil.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
        buf = io.BytesIO()
        q.save(buf, "PNG", optimize=True)
        atomic_write_bytes(path, buf.getvalue())
        return Path(path)
    ok, enc = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:  # pragma: no cover
        raise RuntimeError(f"PNG encoding failed for {path}")
    atomic_write_bytes(path, enc.tobytes())
    return Path(path)

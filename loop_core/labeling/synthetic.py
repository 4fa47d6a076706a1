"""A self-check video with exact ground truth: a table (a mosaic of photographs shipped inside
scikit-image, or a flat colour) carrying a few coloured rectangular parts, filmed by a camera
that rotates about its axis and lifts, i.e. each frame is the table warped by a known similarity.

Used by the labelling tests; ``loop_core.synth`` is the full tabletop generator. Coordinates are
continuous pixels (the top-left pixel's centre is (0.5, 0.5)), as everywhere in the labeller. Nothing is downloaded: the photographs ship with scikit-image.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import cv2
import numpy as np

from loop_core.geometry import obb_to_corners, transform_obbs

_PHOTOS = ("astronaut", "coffee", "chelsea", "rocket")


def photo_table(size: int = 1600, seed: int = 0) -> np.ndarray:
    """A ``(size, size, 3)`` uint8 BGR mosaic of 2x2 scikit-image photographs."""
    from skimage import data

    half = size // 2
    tiles = []
    for name in _PHOTOS:
        img = np.asarray(getattr(data, name)())[:, :, :3][:, :, ::-1]
        tiles.append(cv2.resize(np.ascontiguousarray(img), (half, half),
                                interpolation=cv2.INTER_CUBIC))
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(tiles))
    top = np.hstack([tiles[order[0]], tiles[order[1]]])
    bottom = np.hstack([tiles[order[2]], tiles[order[3]]])
    return cv2.resize(np.vstack([top, bottom]), (size, size))


def flat_table(size: int = 1600, colour=(150, 160, 170), seed: int = 0) -> np.ndarray:
    """A ``(size, size, 3)`` flat table with faint sensor-like noise (std 2 grey levels)."""
    rng = np.random.default_rng(seed)
    img = np.empty((size, size, 3), np.float32)
    img[:] = colour
    img += rng.normal(0, 2.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)


def draw_parts(table: np.ndarray, obbs: np.ndarray, seed: int = 0) -> np.ndarray:
    """Draw each OBB as a coloured part with a printed pattern (so it has corners to track)."""
    rng = np.random.default_rng(seed)
    out = table.copy()
    corners = obb_to_corners(obbs)
    for i, quad in enumerate(corners):
        colour = tuple(int(c) for c in rng.integers(30, 230, 3))
        pts = np.round((quad - 0.5) * 16).astype(np.int32)  # continuous -> OpenCV pixel grid
        cv2.fillPoly(out, [pts], colour, lineType=cv2.LINE_AA, shift=4)
        c, w, h, th = obbs[i, :2], obbs[i, 2], obbs[i, 3], obbs[i, 4]
        u = np.array([np.cos(th), np.sin(th)])
        v = np.array([-np.sin(th), np.cos(th)])
        for _ in range(6):  # small printed marks inside the part
            a, b = rng.uniform(-0.35, 0.35) * w, rng.uniform(-0.35, 0.35) * h
            r = max(2.0, 0.08 * min(w, h))
            p = c + a * u + b * v
            mark = tuple(int(x) for x in rng.integers(0, 256, 3))
            cv2.circle(out, tuple(int(x) for x in np.round((p - 0.5) * 16)), int(r * 16), mark, -1,
                       lineType=cv2.LINE_AA, shift=4)
    return out


@dataclass(frozen=True)
class CameraPath:
    """Rotate + lift about the table centre: frame t shows the table scaled by ``scale(t)`` and
    turned by ``angle(t)`` (radians, clockwise on screen), with a slow translation wobble."""

    frames: int = 120
    turn: float = np.pi          # total rotation over the video
    scale_start: float = 1.0
    scale_end: float = 0.6       # the camera lifts: the table shrinks
    wobble: float = 20.0         # pixels of translation drift

    def matrix(self, t: int, table_size: int, frame_size: tuple[int, int]) -> np.ndarray:
        """``(3, 3)`` table pixels -> frame pixels at frame ``t`` (continuous coordinates)."""
        u = t / max(self.frames - 1, 1)
        ang = self.turn * u
        s = self.scale_start + (self.scale_end - self.scale_start) * u
        w, h = frame_size
        centre = np.array([w / 2 + self.wobble * np.sin(2 * np.pi * u),
                           h / 2 + self.wobble * np.sin(3 * np.pi * u)])
        c_tab = np.array([table_size / 2] * 2)
        rot = s * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        m = np.eye(3)
        m[:2, :2] = rot
        m[:2, 2] = centre - rot @ c_tab
        return m


def default_parts(table_size: int = 1600, count: int = 5, seed: int = 0) -> np.ndarray:
    """``(count, 5)`` part boxes near the table centre (table pixels)."""
    rng = np.random.default_rng(seed)
    c = table_size / 2
    ang = np.linspace(0, 2 * np.pi, count, endpoint=False) + rng.uniform(0, 1)
    rad = rng.uniform(60, 160, count)
    return np.column_stack([c + rad * np.cos(ang), c + rad * np.sin(ang),
                            rng.uniform(60, 110, count), rng.uniform(30, 60, count),
                            rng.uniform(0, 2 * np.pi, count)])


def warped_video(path: CameraPath | None = None, frame_size: tuple[int, int] = (640, 480),
                 table: np.ndarray | None = None, parts: np.ndarray | None = None,
                 seed: int = 0) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Stream ``(frame BGR (H, W, 3) uint8, ground-truth OBBs (N, 5))`` for every frame.

    :param frame_size: ``(width, height)``.
    :param table: the square table image (default :func:`photo_table`).
    :param parts: ``(N, 5)`` part boxes in table pixels (default :func:`default_parts`).
    """
    path = path or CameraPath()
    table = photo_table(seed=seed) if table is None else table
    size = table.shape[0]
    parts = default_parts(size, seed=seed) if parts is None else parts
    scene = draw_parts(table, parts, seed=seed)
    for t in range(path.frames):
        m = path.matrix(t, size, frame_size)
        # OpenCV samples on pixel centres at integers: conjugate by the half-pixel shift
        m_cv = m.copy()
        m_cv[:2, 2] += m[:2, :2].sum(axis=1) * 0.5 - 0.5
        frame = cv2.warpAffine(scene, m_cv[:2], frame_size, flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT)
        yield frame, transform_obbs(parts, m[:2])

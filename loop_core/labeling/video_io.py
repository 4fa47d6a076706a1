"""Read the frames of a video, streaming: a video file (anything OpenCV's ``VideoCapture`` opens)
or a folder of images (sorted by name, natural order: ``2.jpg`` before ``10.jpg``).

Frames come out as ``(H, W, 3)`` uint8 BGR arrays, one at a time. A file that cannot be opened
is a :class:`VideoError` naming it; an image of a folder that cannot be decoded yields ``None``
(the labeller rejects that frame and goes on) and its index is reported.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from loop_core.errors import UserError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv")


class VideoError(UserError, RuntimeError):
    """A video or image folder that cannot be read; the message names the path and the fix."""


def _natural_key(path: Path):
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", path.name)]


def image_files(folder: str | Path) -> list[Path]:
    """The images of ``folder`` in natural name order."""
    folder = Path(folder)
    return sorted((p for p in folder.iterdir()
                   if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS), key=_natural_key)


def is_image_folder(path: str | Path) -> bool:
    path = Path(path)
    return path.is_dir() and any(p.suffix.lower() in IMAGE_EXTENSIONS for p in path.iterdir())


@dataclass
class VideoSource:
    """One video to label: a file or an image folder.

    :param path: the file or folder.
    :param name: the scene name used in the output (file stem or folder name).
    """

    path: Path
    name: str

    @classmethod
    def of(cls, path: str | Path) -> "VideoSource":
        path = Path(path)
        if not path.exists():
            raise VideoError(f"{path}: no such file or folder (fix: pass video=PATH to a video "
                             "file, an image folder or a folder of videos)")
        name = path.stem if path.is_file() else path.name
        return cls(path, name)

    @property
    def is_folder(self) -> bool:
        return self.path.is_dir()

    def frame_count(self) -> int | None:
        """Number of frames (exact for a folder, OpenCV's estimate for a file, ``None`` unknown)."""
        if self.is_folder:
            return len(image_files(self.path))
        cap = cv2.VideoCapture(str(self.path))
        try:
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
        finally:
            cap.release()
        return n if n > 0 else None

    def frames(self) -> Iterator[np.ndarray | None]:
        """Stream the frames (``None`` for an unreadable image of a folder)."""
        if self.is_folder:
            yield from _folder_frames(self.path)
        else:
            yield from _file_frames(self.path)

    def frame_names(self) -> list[str] | None:
        """File names of a folder's frames (``None`` for a video file)."""
        return [p.name for p in image_files(self.path)] if self.is_folder else None


def _folder_frames(folder: Path) -> Iterator[np.ndarray | None]:
    files = image_files(folder)
    if not files:
        raise VideoError(f"{folder}: no images ({', '.join(IMAGE_EXTENSIONS)}) in this folder")
    from loop_core.data.formats._common import read_color_image

    for path in files:
        img = read_color_image(path)  # over MAX_IMAGE_PIXELS: a FormatError, not a skipped frame
        yield img if img is not None and img.size else None


def _file_frames(path: Path) -> Iterator[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        cap.release()
        raise VideoError(f"{path}: OpenCV cannot open this video (fix: check the file is a "
                         "complete video in a format FFmpeg reads, or pass an image folder)")
    from loop_core.data.formats._common import check_image_pixels

    try:
        check_image_pixels(path, int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                           int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
        index = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            index += 1
            yield frame
        if index == 0:
            raise VideoError(f"{path}: OpenCV opened the file but decoded no frame (fix: the "
                             "file is empty, truncated or in an unsupported codec)")
    finally:
        cap.release()


def find_videos(root: str | Path) -> list[VideoSource]:
    """The videos under ``root``: itself when it is a video file or an image folder, else each
    video file and each image folder directly inside it (sorted by name)."""
    root = Path(root)
    if root.is_file() or is_image_folder(root):
        return [VideoSource.of(root)]
    if not root.is_dir():
        raise VideoError(f"{root}: no such file or folder")
    found = [VideoSource.of(p) for p in sorted(root.iterdir(), key=_natural_key)
             if (p.is_file() and p.suffix.lower() in VIDEO_EXTENSIONS) or is_image_folder(p)]
    if not found:
        raise VideoError(f"{root}: no video files ({', '.join(VIDEO_EXTENSIONS)}) or image "
                         "folders inside")
    names = [v.name for v in found]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise VideoError(f"{root}: several videos share the scene name(s) {dup} (fix: rename "
                         "them, names must be unique)")
    return found

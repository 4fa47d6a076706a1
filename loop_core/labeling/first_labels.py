"""The hand-made labels of frame 0: read them in any supported format and pick each video's.

``first=`` of ``loop label`` is a labelled dataset in any format the core reads (native, original
LOOP, DOTA, CVAT XML, ... through ``loop_core.data.formats.load_labels`` when present, else the
native format). Each video takes the labelled frame of the scene with the same name, or the frame
whose image file has the video's name; a dataset with a single labelled frame serves a single
video whatever the names.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from loop_core.data.model import Dataset, Frame


@dataclass(frozen=True)
class FirstLabels:
    """Frame-0 labels of one video: ``obb (N, 5)``, ``cls (N,)`` and the frame's size."""

    obb: np.ndarray
    cls: np.ndarray
    width: int
    height: int
    source: str


def load_dataset(path: str | Path, format: str | None = None, classes=None) -> Dataset:
    """Read ``path`` with the core's sniffing reader when it exists, else as native."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: first-frame labels not found (fix: first=PATH to a "
                                "labelled dataset, e.g. a native dataset folder)")
    try:
        from loop_core.data.formats import load_labels  # the sniffing reader (formats issue)
    except ImportError:
        load_labels = None
    if load_labels is not None:
        return load_labels(str(path), format=format, classes=classes, check_images=False)
    if format not in (None, "native"):
        raise ValueError(f"format {format!r} is not readable in this build; only 'native' is "
                         "(fix: convert the labels, or omit first_format)")
    from loop_core.data.formats import native

    root = path.parent if path.is_file() and path.name == native.META_FILE else path
    return native.read_dataset(root, check_images=False)


def _labelled_frame(frames: list[Frame]) -> Frame | None:
    return next((f for f in frames if len(f)), frames[0] if frames else None)


def pick(dataset: Dataset, video_names: list[str]) -> dict[str, FirstLabels]:
    """Frame-0 labels for each video name; unmatched names are an error listing the choices."""
    by_scene = {s.name: _labelled_frame(s.frames) for s in dataset.scenes}
    by_image = {Path(f.image).stem: f for s in dataset.scenes for f in s.frames if len(f)}
    labelled = [f for s in dataset.scenes for f in s.frames if len(f)]
    out, missing = {}, []
    for name in video_names:
        frame = by_scene.get(name) or by_image.get(name)
        if frame is None and len(video_names) == 1 and len(labelled) == 1:
            frame = labelled[0]
        if frame is None:
            missing.append(name)
            continue
        out[name] = FirstLabels(frame.obb.copy(), frame.cls.copy(), frame.width, frame.height,
                                frame.image)
    if missing:
        raise ValueError(
            f"no first-frame labels for video(s) {missing}; the labels hold scenes "
            f"{sorted(by_scene)} and labelled images {sorted(by_image)[:20]} (fix: name each "
            "scene, or the labelled image, after its video)")
    return out

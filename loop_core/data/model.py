"""The in-memory dataset model shared by every LOOP module.

A :class:`Dataset` is a class table (:class:`ClassInfo`), a root folder and a list of
:class:`Scene`; a scene is a list of :class:`Frame`; a frame is one image (path relative to the
dataset root, size in pixels) with its instances stored column-wise as arrays:

* ``obb``        ``(N, 5)`` float64, LOOP's OBB convention (``loop_core.geometry``);
* ``cls``        ``(N,)``   int64, index into the class table;
* ``visibility`` ``(N,)``   float64 in ``[0, 1]``, the fraction of the part inside the image.

Readers and writers of on-disk formats live beside this module (``loop_core.data.formats``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from loop_core.geometry import as_obbs

SYMMETRY_ORDERS = (0, 1, 2, 4)


@dataclass(frozen=True)
class ClassInfo:
    """One row of the class table.

    :param name: unique class name, e.g. ``"box_brown"``.
    :param ratio: ``w / h`` of the part's box in its nominal pose (w along the heading).
    :param symmetry: symmetry order: 1 heading distinguishable, 2 half-turn, 4 quarter-turn,
        0 round (no angle).
    :param textured: whether the part carries print/texture (the paper's Textured group).
    """

    name: str
    ratio: float
    symmetry: int = 1
    textured: bool = False

    def __post_init__(self):
        if not self.name or any(ch.isspace() for ch in self.name):
            raise ValueError(f"class name {self.name!r} must be non-empty and contain no spaces")
        if not (np.isfinite(self.ratio) and self.ratio > 0):
            raise ValueError(f"class {self.name!r}: ratio must be a positive number, got {self.ratio}")
        if self.symmetry not in SYMMETRY_ORDERS:
            raise ValueError(
                f"class {self.name!r}: symmetry must be one of {SYMMETRY_ORDERS}, got {self.symmetry}"
            )

    @property
    def period(self) -> float:
        """Angular period in radians (``2*pi / symmetry``; 0 for round parts)."""
        return 0.0 if self.symmetry == 0 else 2.0 * np.pi / self.symmetry


@dataclass
class Frame:
    """One image and its labelled instances (arrays described in the module docstring)."""

    image: str
    width: int
    height: int
    obb: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    cls: np.ndarray = field(default_factory=lambda: np.zeros((0,), dtype=np.int64))
    visibility: np.ndarray | None = None

    def __post_init__(self):
        self.obb = as_obbs(self.obb)
        self.cls = np.asarray(self.cls, dtype=np.int64).reshape(-1)
        if self.visibility is None:
            self.visibility = np.ones(len(self.cls))
        self.visibility = np.asarray(self.visibility, dtype=np.float64).reshape(-1)
        if not (len(self.obb) == len(self.cls) == len(self.visibility)):
            raise ValueError(
                f"frame {self.image}: obb, cls and visibility lengths differ "
                f"({len(self.obb)}, {len(self.cls)}, {len(self.visibility)})"
            )

    def __len__(self) -> int:
        return len(self.cls)

    def visible(self, threshold: float = 0.0) -> "Frame":
        """A copy keeping the instances whose visibility is at least ``threshold``."""
        keep = self.visibility >= threshold
        return Frame(self.image, self.width, self.height, self.obb[keep], self.cls[keep],
                     self.visibility[keep])


@dataclass
class Scene:
    """A video (or image folder) of one table arrangement.

    :param name: unique scene name (also its folder name in the native format).
    :param frames: frames in temporal order.
    :param meta: free metadata, e.g. ``{"background": "wood", "split": "simple"}``.
    """

    name: str
    frames: list[Frame] = field(default_factory=list)
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)


@dataclass
class Dataset:
    """A class table, scenes and the root folder that image paths are relative to."""

    classes: list[ClassInfo]
    scenes: list[Scene] = field(default_factory=list)
    root: Path = Path(".")
    name: str = "dataset"

    def __post_init__(self):
        self.root = Path(self.root)
        names = [c.name for c in self.classes]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate class names in the class table: {names}")

    # -- class table helpers ---------------------------------------------------------------
    @property
    def num_classes(self) -> int:
        return len(self.classes)

    @property
    def class_names(self) -> list[str]:
        return [c.name for c in self.classes]

    @property
    def ratios(self) -> np.ndarray:
        """``(num_classes,)`` float64 class ratios ``w / h``."""
        return np.array([c.ratio for c in self.classes], dtype=np.float64)

    @property
    def symmetry(self) -> list[int]:
        return [c.symmetry for c in self.classes]

    @property
    def textured(self) -> list[bool]:
        return [c.textured for c in self.classes]

    def class_index(self, name: str) -> int:
        try:
            return self.class_names.index(name)
        except ValueError:
            raise KeyError(
                f"unknown class {name!r}; the class table has: {', '.join(self.class_names)}"
            ) from None

    # -- scene helpers -----------------------------------------------------------------------
    def scene(self, name: str) -> Scene:
        for s in self.scenes:
            if s.name == name:
                return s
        raise KeyError(f"no scene {name!r}; scenes are: {', '.join(s.name for s in self.scenes)}")

    def subset(self, scene_names) -> "Dataset":
        """A dataset with the same classes and root and only the named scenes (in that order)."""
        return Dataset(self.classes, [self.scene(n) for n in scene_names], self.root, self.name)

    def split(self, key: str = "split") -> dict[str, list[str]]:
        """Scene names grouped by ``scene.meta[key]`` (scenes without it go under ``"train"``)."""
        groups: dict[str, list[str]] = {}
        for s in self.scenes:
            groups.setdefault(s.meta.get(key, "train"), []).append(s.name)
        return groups

    def frames(self) -> Iterator[tuple[Scene, Frame]]:
        for s in self.scenes:
            for f in s.frames:
                yield s, f

    def image_path(self, frame: Frame) -> Path:
        return self.root / frame.image

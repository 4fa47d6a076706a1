"""Real photographs LOOP's generator did not draw: the Roboflow "Tools segmentation 2" export
in the public repository ``congtongc/Rokey`` (folder ``Calibration&Yolo_v11/Ultralytics/
tools_data1``, licence CC BY 4.0, credited to the Roboflow user of workspace
``reshetnev-university-7yeg6``), turned into a native LOOP dataset.

Only its real top-down photographs of tools on a table are used: the files whose names carry a
shoot's date (``2023-08-14_*``, ``2023-08-17_*``, ``20231102*``); the web images of the export are
left out. Its polygons become oriented boxes (the minimum-area rectangle, ``w`` along the long
side). They carry no head/tail, so every class has symmetry order 2. The ``Hand`` class is not a
part and is dropped (its pixels stay in the photos, as a hand on a real table would).

Each shoot is one scene, split ``train`` or ``test``: the default trains on the shoots of
2023-08-14 (dark metal table) and 2023-11-02 (white table, heaps of small tools) and tests on
the shoot of 2023-08-17 (the dark table three days later, other layouts), so no near-identical
frame is on both sides. The export holds three augmented versions (flips, brightness) of each
training photograph: a training scene keeps all of them, a test scene one per photograph.

This module never ships or downloads the images: point it at a checkout of the repository.

    python -m bench.rokey /path/to/Rokey data/rokey
"""

from __future__ import annotations

import argparse
import re
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

EXPORT = Path("Calibration&Yolo_v11") / "Ultralytics" / "tools_data1"
SHOOTS = ("2023-08-14", "2023-08-17", "20231102")
TEST_SHOOTS = ("2023-08-17",)
DROP = ("Hand",)
LICENCE = ("Tools segmentation 2 (Roboflow Universe, workspace reshetnev-university-7yeg6), "
           "CC BY 4.0, via github.com/congtongc/Rokey")
_SOURCE = re.compile(r"^(?P<source>.+?)_(?:png|jpg|jpeg)\.rf\.[0-9a-f]+$")


def export_root(checkout: str | Path) -> Path:
    """The export's folder in ``checkout`` (the repository, or the export folder itself)."""
    checkout = Path(checkout)
    for root in (checkout / EXPORT, checkout):
        if (root / "data.yaml").is_file() and (root / "train" / "labels").is_dir():
            return root
    raise SystemExit(f"{checkout}: no Roboflow export here (looked for {EXPORT}/data.yaml); "
                     f"point at a checkout of github.com/congtongc/Rokey")


def class_names(root: Path) -> list[str]:
    import yaml

    names = yaml.safe_load((root / "data.yaml").read_text())["names"]
    return list(names.values()) if isinstance(names, dict) else list(names)


def shoot_of(stem: str) -> str | None:
    return next((s for s in SHOOTS if stem.startswith(s)), None)


def source_of(stem: str) -> str:
    """The photograph an augmented export file was made from (``2023-08-14_15-29-21``)."""
    m = _SOURCE.match(stem)
    return m.group("source") if m else stem


def polygon_obb(points: np.ndarray) -> np.ndarray:
    """``(K, 2)`` polygon in pixels -> ``(5,)`` OBB of its minimum-area rectangle, ``w`` along
    the long side, theta in ``[0, pi)`` (symmetry order 2: the half turn is the same pose)."""
    import cv2

    (cx, cy), (a, b), _ = cv2.minAreaRect(points.astype(np.float32))
    corners = cv2.boxPoints(((cx, cy), (a, b), _)).astype(np.float64)
    edges = np.roll(corners, -1, axis=0) - corners
    lengths = np.hypot(edges[:, 0], edges[:, 1])
    long = int(np.argmax(lengths))
    theta = float(np.arctan2(edges[long, 1], edges[long, 0]) % np.pi)
    return np.array([cx, cy, lengths.max(), lengths.min(), theta])


def visible_fraction(obb: np.ndarray, width: int, height: int) -> float:
    """The fraction of the box's area inside the image (1 for a box wholly inside)."""
    from shapely.geometry import Polygon, box

    from loop_core.geometry import obb_to_corners

    poly = Polygon(obb_to_corners(obb[None])[0])
    inside = poly.intersection(box(0, 0, width, height)).area / max(poly.area, 1e-9)
    return float(min(1.0, max(0.0, inside)))


def read_label_file(path: Path, names: list[str], width: int, height: int):
    """One YOLO-seg label file -> ``[(class name, obb, visibility), ...]`` (``Hand`` dropped)."""
    out = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        values = line.split()
        if not values:
            continue
        if len(values) < 7 or len(values) % 2 == 0:
            raise SystemExit(f"{path}:{lineno}: expected a class and at least 3 x,y pairs")
        name = names[int(values[0])]
        if name in DROP:
            continue
        points = np.asarray(values[1:], float).reshape(-1, 2) * (width, height)
        obb = polygon_obb(points)
        if obb[2] < 2 or obb[3] < 2:
            continue  # a degenerate polygon (a click, a line)
        out.append((name.replace(" ", "_"), obb, visible_fraction(obb, width, height)))
    return out


def collect(root: Path) -> dict[str, list[tuple[str, Path, Path]]]:
    """``{shoot: [(source, image, label), ...]}`` over both splits of the export, sorted."""
    shoots = defaultdict(list)
    for split in ("train", "valid", "test"):
        for image in sorted((root / split / "images").glob("*.jpg")):
            shoot = shoot_of(image.stem)
            label = root / split / "labels" / f"{image.stem}.txt"
            if shoot is not None and label.is_file():
                shoots[shoot].append((source_of(image.stem), image, label))
    return {k: sorted(v) for k, v in sorted(shoots.items())}


def build(checkout: str | Path, test_shoots=TEST_SHOOTS):
    """The native :class:`loop_core.data.model.Dataset` of the export's real photographs
    (root: the export folder; image paths relative to it)."""
    import cv2

    from loop_core.data.model import ClassInfo, Dataset, Frame, Scene

    root = export_root(checkout)
    names = class_names(root)
    scenes, shapes = [], defaultdict(list)
    for shoot, files in collect(root).items():
        test = shoot in test_shoots
        seen, frames = set(), []
        for source, image, label in files:
            if test and source in seen:
                continue  # one version of each test photograph
            seen.add(source)
            h, w = cv2.imread(str(image), cv2.IMREAD_REDUCED_GRAYSCALE_8).shape[:2]
            w, h = w * 8, h * 8
            inst = read_label_file(label, names, w, h)
            frames.append((str(image.relative_to(root)), w, h, inst))
            for name, obb, _ in inst:
                shapes[name, test].append(obb[2] / obb[3])
        scenes.append((f"rokey_{shoot}", "test" if test else "train", len(seen), frames))
    # a class's ratio is the median of its training boxes: the test shoot's labels stay unseen
    # (a class only the test shoot has: its own boxes; no model can learn it anyway)
    names = sorted({n for n, _ in shapes})
    classes = [ClassInfo(n, float(np.median(shapes[n, False] or shapes[n, True])), symmetry=2)
               for n in names]
    index = {c.name: i for i, c in enumerate(classes)}
    out = []
    for name, split, photos, frames in scenes:
        made = []
        for rel, w, h, inst in frames:
            obb = np.array([o for _, o, _ in inst]).reshape(-1, 5)
            cls = np.array([index[n] for n, _, _ in inst], dtype=np.int64)
            vis = np.array([v for _, _, v in inst], dtype=np.float64)
            made.append(Frame(rel, w, h, obb, cls, vis))
        out.append(Scene(name, made, {"split": split, "photographs": photos,
                                      "source": LICENCE}))
    return Dataset(classes, out, root, "rokey_tools")


def convert(checkout: str | Path, out: str | Path, test_shoots=TEST_SHOOTS) -> Path:
    """Write the native dataset to ``out`` (images copied); returns its ``dataset.yaml``."""
    from loop_core.data.formats.native import write

    return write(build(checkout, test_shoots), out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.rokey", description=__doc__.split("\n\n")[0])
    parser.add_argument("checkout", help="a checkout of github.com/congtongc/Rokey")
    parser.add_argument("out", help="the native dataset folder to write")
    parser.add_argument("--test", nargs="+", default=list(TEST_SHOOTS), choices=SHOOTS,
                        help="the shoots to test on (the others train)")
    args = parser.parse_args(argv)
    path = convert(args.checkout, args.out, tuple(args.test))
    from loop_core.data.formats.native import read_dataset

    ds = read_dataset(Path(path).parent)
    for s in ds.scenes:
        print(f"{s.name}: {s.meta['split']}, {len(s)} frames of {s.meta['photographs']} "
              f"photographs, {sum(len(f) for f in s.frames)} parts")
    print(f"{len(ds.classes)} classes: {', '.join(ds.class_names)} -> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

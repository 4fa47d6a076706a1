import csv
import io
from pathlib import Path

import numpy as np

from loop_core.kit.formats import (SIDECAR_FILE, FormatError, RawFrame, RawScene, WritePlan,
                                   check_relative, check_writable, finish, read_sidecar,
                                   read_text, sidecar_text)

LABELS = "labels.csv"
HEADER = ["scene", "image", "width", "height", "class", "cx", "cy", "w", "h", "theta"]


def sniff(path):
    path = Path(path)
    return (path / LABELS).is_file() if path.is_dir() else path.name == LABELS


def read(path, classes=None):
    path = Path(path)
    root = path.parent if path.is_file() else path
    labels = root / LABELS
    if not labels.is_file():
        raise FormatError(labels, None, "no labels.csv", "point at a folder written by obb_csv")
    scenes, frames = {}, {}
    for line, row in enumerate(csv.reader(io.StringIO(read_text(labels))), start=1):
        if line == 1:
            if row != HEADER:
                raise FormatError(labels, 1, f"header {row}", f"the header is {','.join(HEADER)}")
            continue
        if len(row) not in (5, 10):  # 5: an image without objects
            raise FormatError(labels, line, f"{len(row)} fields", "give 5 or 10 fields")
        image = check_relative(row[1], labels, line)
        key = (row[0], image)
        if key not in frames:
            frames[key] = RawFrame(image, int(row[2]), int(row[3]), labels)
            scenes.setdefault(row[0], RawScene(row[0])).frames.append(frames[key])
        if len(row) == 10:
            f = frames[key]
            f.names.append(row[4])
            f.obb = np.vstack([f.obb, [float(v) for v in row[5:]]])
            f.visibility = np.append(f.visibility, 1.0)
            f.lines.append(line)
    return finish(scenes.values(), root, root.name, classes, sidecar=read_sidecar(root))


def write(dataset, path):
    check_writable(dataset)
    out = Path(path)
    plan, rows = WritePlan(out), [HEADER]
    for scene in dataset.scenes:
        for frame in scene.frames:
            image = f"images/{scene.name}/{Path(frame.image).name}"
            plan.copy(out / image, dataset.image_path(frame))
            rows.append([scene.name, image, frame.width, frame.height, ""])  # the frame itself
            for c, box in zip(frame.cls, frame.obb):
                rows.append([scene.name, image, frame.width, frame.height,
                             dataset.classes[c].name, *(repr(float(v)) for v in box)])
    text = io.StringIO()
    csv.writer(text, lineterminator="\n").writerows(rows)
    plan.mkdir(out)
    plan.text(out / LABELS, text.getvalue())
    plan.meta(out / SIDECAR_FILE, sidecar_text(dataset))
    plan.commit()

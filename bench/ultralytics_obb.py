"""Ultralytics YOLO11n-OBB from scratch, the transfer benchmark's peer (``bench/bench_transfer.py``).

Run with the bench-only venv's Python (``make ultralytics-venv``: Ultralytics is never a
dependency of LOOP), never imported by LOOP::

    .venv-ultralytics/bin/python bench/ultralytics_obb.py train DATA_YAML OUT --epochs 30 --hours 0.5
    .venv-ultralytics/bin/python bench/ultralytics_obb.py predict OUT/weights/best.pt IMAGES.txt PRED.jsonl

``train`` builds ``yolo11n-obb.yaml`` with random weights (nothing is downloaded) and trains on
the CPU; ``predict`` writes one JSON line per image of ``IMAGES.txt`` (one path a line):
``{"image", "xywhr": [[cx, cy, w, h, r], ...], "cls", "score"}`` in pixels and radians, as
Ultralytics gives them (``r`` clockwise on screen, ``w`` along ``r``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def train(data: str, out: str, epochs: int, hours: float | None, imgsz: int, batch: int,
          seed: int) -> None:
    from ultralytics import YOLO

    out = Path(out).resolve()
    model = YOLO("yolo11n-obb.yaml")  # the architecture only: random weights
    started = time.process_time(), time.perf_counter()
    model.train(data=str(Path(data).resolve()), epochs=epochs, time=hours, imgsz=imgsz,
                batch=batch, device="cpu", workers=0, plots=False, amp=False, seed=seed,
                deterministic=True, pretrained=False, project=str(out.parent), name=out.name,
                exist_ok=True, verbose=False)
    (out / "cost.json").write_text(json.dumps({
        "cpu_s": round(time.process_time() - started[0], 1),
        "wall_s": round(time.perf_counter() - started[1], 1)}))


def predict(weights: str, images: str, out: str, imgsz: int) -> None:
    from ultralytics import YOLO

    model = YOLO(weights)
    rows = []
    started = time.perf_counter()
    paths = [p for p in Path(images).read_text().splitlines() if p.strip()]
    for path in paths:
        r = model.predict(path, imgsz=imgsz, conf=0.001, device="cpu", verbose=False)[0]
        rows.append({"image": path, "xywhr": r.obb.xywhr.tolist(),
                     "cls": [int(c) for c in r.obb.cls.tolist()], "score": r.obb.conf.tolist()})
    ms = 1000 * (time.perf_counter() - started) / max(1, len(paths))
    Path(out).write_text("".join(json.dumps(r) + "\n" for r in rows))
    Path(out).with_suffix(".cost.json").write_text(json.dumps({"ms_per_image": round(ms, 1)}))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="bench/ultralytics_obb.py")
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train")
    t.add_argument("data"), t.add_argument("out")
    t.add_argument("--epochs", type=int, default=60)
    t.add_argument("--hours", type=float, default=None, help="wall-clock cap (Ultralytics' time=)")
    t.add_argument("--imgsz", type=int, default=640)
    t.add_argument("--batch", type=int, default=8)
    t.add_argument("--seed", type=int, default=0)
    p = sub.add_parser("predict")
    p.add_argument("weights"), p.add_argument("images"), p.add_argument("out")
    p.add_argument("--imgsz", type=int, default=640)
    args = parser.parse_args(argv)
    if args.command == "train":
        train(args.data, args.out, args.epochs, args.hours, args.imgsz, args.batch, args.seed)
    else:
        predict(args.weights, args.images, args.out, args.imgsz)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The figures of ``bench/device_check.sh``: one LOOP model trained on a device, measured.

    python -m bench.device_check --run runs/device_check/compare --device cuda --out $OUT

Reads the comparison that the script ran (``loop compare experiment=demo only=[loop_10] ...``):
the training history of ``loop_10`` (images/s per epoch, peak GPU memory) and its held-out mAP
(``cells/eval_loop_10.json``); then measures the prediction latency per frame on the device, one
frame at a time after a warm-up: the detector alone (forward pass, outputs on the host) and the
whole LOOP prediction (decode, bin-aware NMS, u2o and the pose stage). Writes
``device_check.json`` and ``device_check.md`` into ``--out`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path


def _median_ms(times: list[float]) -> float:
    return round(1000.0 * statistics.median(times), 2)


def latency(checkpoint: Path, dataset_root: Path, device: str, frames: int = 50,
            warmup: int = 5) -> dict:
    """Median milliseconds per frame (batch of 1) of the detector alone and of LOOP's whole
    prediction, on held-out frames of ``dataset_root``."""
    import torch

    from loop_core.data.formats.native import read_dataset
    from loop_core.methods import loop_predictor, scene_frames
    from loop_core.inference import bgr_to_tensor, read_image

    dataset = read_dataset(dataset_root)
    split = dataset.split()
    held = split.get("simple", []) + split.get("hard", [])
    chosen = scene_frames(dataset, held, 0.5)
    images = [read_image(dataset.image_path(f)) for f in chosen[:frames + warmup]]
    from loop_core.device import model_device
    from loop_core.model_io import load_model

    predict, _ = loop_predictor(checkpoint, batch_size=1, device=device)
    model, _, _ = load_model(checkpoint, device=device)
    dev = model_device(model)
    detector, whole = [], []
    with torch.inference_mode():
        for i, image in enumerate(images):
            start = time.perf_counter()
            raw = model([bgr_to_tensor(image, dev)])[0]
            _ = {k: v.cpu() for k, v in raw.items()}  # outputs on the host: the device is done
            middle = time.perf_counter()
            predict([image])
            end = time.perf_counter()
            if i >= warmup:
                detector.append(middle - start)
                whole.append(end - middle)
    return {"frames": len(detector), "detector_ms": _median_ms(detector),
            "loop_ms": _median_ms(whole)}


def figures(run: Path, dataset_root: Path, device: str, latency_frames: int,
            warmup: int = 5) -> dict:
    import torch

    from loop_core import device as devices
    from loop_core.cells import Cells
    from loop_core.model_io import read_checkpoint

    cells = Cells(run, log=lambda *_: None)  # its paths are recorded relative to the run folder
    trained, evaluated = cells.load("loop_10"), cells.load("eval_loop_10")
    if trained is None or evaluated is None:
        raise SystemExit(f"{run} has no finished loop_10 and eval_loop_10 cells "
                         f"(cells/loop_10.json, cells/eval_loop_10.json): run the comparison first")
    history = trained["history"]
    checkpoint = Path(trained["checkpoint"])
    meta = read_checkpoint(checkpoint)["meta"]
    dev = devices.resolve(device)
    ips = [h["images_per_s"] for h in history]
    out = {
        "device": devices.describe(dev),
        "trained_on": meta.get("trained_on"),
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "epochs": len(history),
        "train_minutes": trained.get("train_minutes"),
        "images_per_s_median": round(statistics.median(ips), 1),
        "images_per_s_last": ips[-1],
        "gpu_mem_mib_peak": max((h.get("gpu_mem_mib") or 0 for h in history), default=0) or None,
        "val_mAP_last": history[-1].get("val_mAP"),
        "heldout_mAP": {k: round(v, 3) for k, v in evaluated["mAP"].items() if v is not None},
        "eval_seconds_per_frame": evaluated.get("seconds_per_frame"),
        "latency": latency(checkpoint, dataset_root, str(dev), latency_frames, warmup),
    }
    return out


def markdown(f: dict) -> str:
    maps = ", ".join(f"{k} {v:.3f}" for k, v in f["heldout_mAP"].items())
    lat = f["latency"]
    rows = [("device", f["device"]),
            ("precision / workers", f"{(f['trained_on'] or {}).get('amp')} / "
                                    f"{(f['trained_on'] or {}).get('num_workers')}"),
            ("epochs, training minutes", f"{f['epochs']}, {f['train_minutes']}"),
            ("training images/s (median of epochs; last)",
             f"{f['images_per_s_median']}; {f['images_per_s_last']}"),
            ("peak GPU memory (MiB, PyTorch allocator)", str(f["gpu_mem_mib_peak"])),
            ("held-out mAP", maps),
            ("latency per frame, detector alone (ms, median)", str(lat["detector_ms"])),
            ("latency per frame, whole LOOP prediction with the pose stage (ms, median)",
             str(lat["loop_ms"])),
            ("frames timed", str(lat["frames"]))]
    width = max(len(r[0]) for r in rows)
    lines = [f"| {'figure':<{width}} | value |", f"|{'-' * (width + 2)}|-------|"]
    lines += [f"| {k:<{width}} | {v} |" for k, v in rows]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True, help="the comparison's out folder")
    parser.add_argument("--dataset", type=Path, required=True, help="the dataset it used")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--latency-frames", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=5, help="frames run before the timing")
    args = parser.parse_args(argv)
    f = figures(args.run, args.dataset, args.device, args.latency_frames, args.warmup)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "device_check.json").write_text(json.dumps(f, indent=2) + "\n")
    table = markdown(f)
    (args.out / "device_check.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())

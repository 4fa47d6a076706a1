"""Detector plugins side by side: inference latency, training throughput and peak memory.

Each model runs in its own subprocess (``python -m bench.bench_detectors --worker NAME``) so that
its peak RSS is its own. Every model is built for 432 classes (LOOP_10 on 12 parts: 12 x 36 angle
bins) with random weights (the speed does not depend on them), on 2 torch threads. The workers
run with ``OMP_WAIT_POLICY=PASSIVE`` (unless set): on a busy 2-core machine OpenMP's default
spin-waiting made a 2-thread forward pass ~20x slower (1.3 s instead of 72 ms for yolov3_tiny).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

from bench.harness import benchmark
from loop_core import contracts

ROOT = Path(__file__).resolve().parent.parent
NUM_CLASSES = 432
THREADS = 2

#: name -> (plugin, preset file under conf/detector or None for the plugin's defaults)
MODELS = {
    "yolov3_tiny": ("yolov3", "yolov3_tiny"),        # LOOP's default CPU detector
    "yolov3_mobilenet": ("yolov3", "yolov3_mobilenet"),
    "yolov3": ("yolov3", None),                      # Darknet-53, 416 px
    "ssdlite": ("ssd", "ssdlite"),
    "ssd": ("ssd", None),                            # SSD300-VGG16
    "fasterrcnn_mobilenet": ("fasterrcnn", "fasterrcnn_mobilenet"),
    "fasterrcnn": ("fasterrcnn", None),              # ResNet50-FPN at 480 px
}


def plugin_entry(plugin: str):
    """The registry entry of one bundled plugin, registered through its hook (the other installed
    plugins are not imported, so the RSS is this model's)."""
    from importlib import import_module

    from loop_core.plugins import build_registry, make_plugin_manager

    pm = make_plugin_manager(load_entry_points=False)
    pm.register(import_module(f"loop_{plugin}.plugin"))
    return build_registry(pm, store_configs=False).get(plugin)


def detector_config(plugin: str, preset: str | None) -> dict:
    """The plugin's registered defaults with its preset ``detector/<preset>.yaml`` (shipped in
    the plugin's package, ``loop_<plugin>/conf``) applied on top."""
    from importlib.resources import files

    from omegaconf import OmegaConf

    cfg = dict(plugin_entry(plugin).config)
    if preset:
        path = files(f"loop_{plugin}.conf") / "detector" / f"{preset}.yaml"
        node = OmegaConf.to_container(OmegaConf.load(str(path)))
        defaults = node.pop("defaults", [])
        if plugin not in defaults:
            raise ValueError(f"conf/detector/{preset}.yaml: defaults must list {plugin!r}")
        cfg.update(node)
    return cfg


def synthetic_batch(n: int, h: int, w: int, seed: int = 0):
    """``n`` random frames with 6 boxes each (50-150 px at 640x480, scaled with the frame)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    images, targets = [], []
    s = w / 640
    for _ in range(n):
        images.append(torch.rand(3, h, w, generator=g))
        wh = (50 + 100 * torch.rand(6, 2, generator=g)) * s
        xy = torch.rand(6, 2, generator=g) * (torch.tensor([w, h]) - wh)
        targets.append({"boxes": torch.cat([xy, xy + wh], 1),
                        "labels": torch.randint(0, NUM_CLASSES, (6,), generator=g)})
    return images, targets


def measure(name: str, quick: bool = False) -> dict:
    """Figures of one model, in this process: latency (ms/frame), train images/s, peak RSS (MiB),
    on the device of ``LOOP_DEVICE`` (default auto: a GPU when there is one; docs/gpu.md)."""
    import numpy as np
    import torch

    from loop_core.device import resolve

    device = resolve()

    def sync():  # device work is asynchronous: the clock is read once it is done
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    torch.set_num_threads(1 if quick else THREADS)
    torch.manual_seed(0)
    plugin, preset = MODELS[name]
    from loop_core.codec import AngleCodec
    from loop_core.model_io import resolve_class_groups

    codec = AngleCodec(NUM_CLASSES // 36, step_deg=10.0)  # LOOP_10's 36 bins per part
    config = resolve_class_groups(dict(detector_config(plugin, preset)), codec)  # as the core does
    model = plugin_entry(plugin).factory(NUM_CLASSES, config)
    sizes = {"320x240": (240, 320)} if quick else {"320x240": (240, 320), "640x480": (480, 640)}
    images, targets = synthetic_batch(8, 480, 640)
    if contracts.has_prepare(model):  # optional (loop_core.contracts.Detector)
        wh = torch.cat([t["boxes"] for t in targets]).numpy()
        model.prepare(wh[:, 2:] - wh[:, :2], (480, 640))
    out = {"params_M": round(sum(p.numel() for p in model.parameters()) / 1e6, 2)}
    if device.type != "cpu":
        out["device"] = str(device)
    model.to(device)
    model.eval()
    repeats = 1 if quick else 5
    with torch.no_grad():
        for label, (h, w) in sizes.items():
            frame = [torch.rand(3, h, w).to(device)]
            model(frame)  # warm-up
            times = []
            for _ in range(repeats):
                sync()
                t = time.perf_counter()
                model(frame)
                sync()
                times.append(time.perf_counter() - t)
            out[f"latency_ms_{label}"] = round(1000 * float(np.median(times)), 1)
    model.train()
    batch = 2 if quick else 4
    steps = 1 if quick else 3
    opt = torch.optim.SGD(model.parameters(), lr=1e-4)
    imgs, tgts = synthetic_batch(batch, *sizes["320x240" if quick else "640x480"])
    imgs = [im.to(device) for im in imgs]
    tgts = [{k: v.to(device) for k, v in t.items()} for t in tgts]
    times = []
    for _ in range(steps + 1):  # the first step warms up
        sync()
        t = time.perf_counter()
        loss = sum(model(imgs, tgts).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        sync()
        times.append(time.perf_counter() - t)
    out["train_images_per_s"] = round(batch / float(np.median(times[1:])), 2)
    out["peak_rss_MiB"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return out


def _in_subprocess(name: str) -> dict:
    env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}
    proc = subprocess.run([sys.executable, "-m", "bench.bench_detectors", "--worker", name],
                          cwd=ROOT, capture_output=True, text=True, timeout=1800, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark worker {name} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


@benchmark("detectors", "Detector plugins on 432 classes (LOOP_10), 2 threads: latency per frame "
           "(320x240 and 640x480 input), training images/s (batches of 4 640x480 frames), "
           "peak RSS of a process that builds, runs and trains the model")
def bench_detectors(quick: bool) -> dict:
    figures = {"load_average_1min_at_start": round(os.getloadavg()[0], 2),
               "threads": 1 if quick else THREADS}
    if quick:  # in-process, one small model, tiny work: a smoke test
        for k, v in measure("yolov3_tiny", quick=True).items():
            figures[f"yolov3_tiny.{k}"] = v
        return figures
    from tqdm import tqdm

    for name in tqdm(MODELS, desc="detectors", unit="model"):
        for k, v in _in_subprocess(name).items():
            figures[f"{name}.{k}"] = v
    return figures


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--worker":
        print(json.dumps(measure(sys.argv[2])))
    else:
        sys.exit("usage: python -m bench detectors  (the worker mode is internal)")

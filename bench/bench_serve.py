"""``loop serve`` under load on loopback: N concurrent clients x M requests each, a real model on
real photographs (the transfer benchmark's model and test shoot by default), a real uvicorn
server. Figures per N: client latency p50/p99 (ms, request sent -> answer read), throughput
(images per second), the model's own p50 (the service's ``/metrics``), the requests refused as
busy (503, with ``max_waiting``) and the answers that were not their request's image (by the
``sha256`` each answer echoes; must be 0).

Set ``LOOP_SERVE_CHECKPOINT`` and ``LOOP_SERVE_IMAGES`` (a folder of images) for another model;
the benchmark exists when both are there.
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
from pathlib import Path

import numpy as np

from bench.harness import benchmark

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = Path(os.environ.get("LOOP_SERVE_CHECKPOINT",
                                 ROOT / "runs" / "transfer" / "loop_10" / "best.ckpt"))
IMAGES = Path(os.environ.get("LOOP_SERVE_IMAGES",
                             ROOT / "data" / "rokey" / "scenes" / "rokey_2023-08-17" / "images"))


def _server(app):
    import socket

    import uvicorn

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.02)
    return server, thread, f"http://127.0.0.1:{port}"


def load(url: str, bodies: list[bytes], clients: int, requests: int) -> dict:
    """``clients`` threads, each posting ``requests`` bodies in turn; latencies and checks."""
    import httpx

    latencies, statuses, wrong, lock = [], [], [0], threading.Lock()

    def client(k: int):
        with httpx.Client(base_url=url, timeout=120) as c:
            for j in range(requests):
                body = bodies[(k * requests + j) % len(bodies)]
                started = time.perf_counter()
                r = c.post("/predict", content=body)
                ms = 1000 * (time.perf_counter() - started)
                with lock:
                    statuses.append(r.status_code)
                    if r.status_code == 200:
                        latencies.append(ms)
                        if r.json()["sha256"] != hashlib.sha256(body).hexdigest():
                            wrong[0] += 1

    started = time.perf_counter()
    threads = [threading.Thread(target=client, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    elapsed = time.perf_counter() - started
    lat = np.array(latencies)
    return {"p50_ms": round(float(np.percentile(lat, 50)), 1),
            "p99_ms": round(float(np.percentile(lat, 99)), 1),
            "images_per_s": round(len(lat) / elapsed, 2),
            "busy_503": statuses.count(503), "other_errors": sum(s not in (200, 503) for s in statuses),
            "answers_not_their_image": wrong[0]}


if CHECKPOINT.is_file() and IMAGES.is_dir():
    @benchmark("serve", "loop serve on loopback: N concurrent clients x M requests, a real model on "
                        "real photographs; client latency p50/p99, throughput, refusals, mix-ups")
    def serve(quick: bool) -> dict:
        import httpx
        from omegaconf import OmegaConf

        from loop_core.commands.serve import build
        from loop_core.paths import conf_dir

        cfg = OmegaConf.load(conf_dir() / "serve.yaml")
        cfg.pop("defaults")
        cfg.checkpoint = str(CHECKPOINT)
        cfg.progress = False
        app, service = build(cfg)
        paths = sorted(p for p in IMAGES.iterdir() if p.suffix.lower() in (".jpg", ".png"))
        bodies = [p.read_bytes() for p in paths[: 4 if quick else 40]]
        server, thread, url = _server(app)
        figures = {"checkpoint": str(CHECKPOINT.relative_to(ROOT) if CHECKPOINT.is_relative_to(ROOT)
                                     else CHECKPOINT),
                   "images": f"{len(bodies)} of {IMAGES.parent.name if IMAGES.name == 'images' else IMAGES.name}", "max_waiting": service.max_waiting,
                   "load_avg_1min_before": round(os.getloadavg()[0], 2)}
        try:
            load(url, bodies[:2], 1, 2)  # warm-up
            for clients, requests in (((1, 3),) if quick else ((1, 30), (4, 15), (12, 5))):
                got = load(url, bodies, clients, requests)
                figures.update({f"{clients}x{requests}.{k}": v for k, v in got.items()})
            model = httpx.get(url + "/metrics").json()["latency_ms"]
            figures["model_p50_ms"] = model.get("p50")
            figures["model_p99_ms"] = model.get("p99")
        finally:
            server.should_exit = True
            thread.join(10)
        figures["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
        return figures

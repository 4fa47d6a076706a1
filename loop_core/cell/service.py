"""``loop serve``'s HTTP service: a trained model's poses for images sent over HTTP, and (with a
camera source) a stream of poses over WebSocket with a live page. Built on Starlette (an ASGI
toolkit) and served by uvicorn.

Routes
------
* ``POST /predict``: the body is one image's bytes (JPEG, PNG, anything OpenCV decodes); the
  answer is the image's line of ``predictions.jsonl`` (:func:`loop_core.cell.records.frame_record`:
  pixels, and the table pose in mm with a calibration) plus ``sha256`` of the body received and
  ``ms`` (the model's time). ``?name=`` names the image in the answer.
* ``GET /health``: the model, its classes and threshold.
* ``GET /metrics``: images served, errors, refusals, latency percentiles (ms, the last
  :data:`LATENCY_WINDOW` images), the requests waiting for the model now, and the stream's frames
  and drops.
* ``GET /``: the live page (with a source); ``WS /stream``: the poses of the source's frames.

Safety
------
One image at a time reaches the model (a lock); at most ``max_waiting`` requests wait for it,
the others get 503 at once: nothing queues without bound. A body over ``max_bytes`` gets 413, a
body that is not an image 400, a wrong token 401; each with a one-line ``error``, and the service
goes on. A token, when set, is required as ``Authorization: Bearer <token>`` on every route.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

#: the latencies the percentiles of ``/metrics`` are taken over
LATENCY_WINDOW = 1000
#: default largest image body, bytes
MAX_BYTES = 20 * 1024 * 1024
#: default largest image, pixels (width x height)
MAX_PIXELS = 40_000_000
#: hosts that need no token
LOOPBACK = ("127.0.0.1", "localhost", "::1")


class ServiceError(Exception):
    """A request refused: ``status`` and a one-line ``reason``."""

    def __init__(self, status: int, reason: str):
        super().__init__(reason)
        self.status, self.reason = status, reason


@dataclass
class Metrics:
    """What ``/metrics`` reports; updated under the model lock or the event loop."""

    images: int = 0
    errors: int = 0
    refused: dict = field(default_factory=dict)  # status -> count
    waiting: int = 0
    latencies: deque = field(default_factory=lambda: deque(maxlen=LATENCY_WINDOW))
    stream_frames: int = 0
    stream_dropped: int = 0

    def as_dict(self) -> dict:
        lat = np.array(self.latencies, float)
        pct = ({f"p{q}": round(float(np.percentile(lat, q)), 2) for q in (50, 90, 99)}
               if lat.size else {})
        return {"images": self.images, "errors": self.errors,
                "refused": {str(k): v for k, v in sorted(self.refused.items())},
                "waiting": self.waiting, "latency_ms": {"n": int(lat.size), **pct},
                "stream": {"frames": self.stream_frames, "dropped": self.stream_dropped}}


class PoseService:
    """The model behind the routes: ``predictor(images) -> [pred]`` (:func:`loop_core.methods.loop_predictor`).

    :param names: class names. :param threshold: detections scoring less are not returned.
    :param calibration: a :class:`loop_core.cell.calibration.Calibration`, or ``None``.
    """

    def __init__(self, predictor, names: list[str], threshold: float, calibration=None,
                 max_bytes: int = MAX_BYTES, max_pixels: int = MAX_PIXELS, max_waiting: int = 8,
                 model: str = "", handeye=None):
        self.predictor, self.names, self.threshold = predictor, list(names), float(threshold)
        self.calibration, self.model, self.handeye = calibration, model, handeye
        self.max_bytes, self.max_pixels, self.max_waiting = int(max_bytes), int(max_pixels), int(max_waiting)
        self.lock = threading.Lock()
        self.metrics = Metrics()
        self.weak: str | None = None  # loop_core.model_health.warning of the model, if weak
        # the pose stage checked on the images served (loop_core.pose.shift.ShiftCheck), if any
        self.shift = None

    def decode(self, body: bytes) -> np.ndarray:
        """The BGR image of a request body, or :class:`ServiceError` 400/413."""
        import cv2

        if not body:
            raise ServiceError(400, "empty body: send the image's bytes (JPEG or PNG) as the body")
        if len(body) > self.max_bytes:
            raise ServiceError(413, f"body of {len(body)} bytes over max_bytes={self.max_bytes}")
        buf = np.frombuffer(body, np.uint8)
        # the header's size first: a small file may claim a huge image (a decompression bomb)
        size = _header_size(body)
        if size is not None and size[0] * size[1] > self.max_pixels:
            raise ServiceError(413, f"image of {size[0]}x{size[1]} pixels over max_pixels="
                                    f"{self.max_pixels}")
        image = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if image is None:
            raise ServiceError(400, "not an image OpenCV can decode: send JPEG or PNG bytes as "
                                    "the body (Content-Type image/jpeg or image/png)")
        if image.shape[0] * image.shape[1] > self.max_pixels:
            raise ServiceError(413, f"image of {image.shape[1]}x{image.shape[0]} pixels over "
                                    f"max_pixels={self.max_pixels}")
        return image

    def poses(self, image: np.ndarray, name: str) -> dict:
        """The record of one image (runs the model; call it off the event loop)."""
        from loop_core.cell.records import frame_record

        with self.lock:
            started = time.perf_counter()
            pred = self.predictor([image])[0]
            ms = 1000.0 * (time.perf_counter() - started)
            self.metrics.latencies.append(ms)
            self.metrics.images += 1
            if self.shift is not None and (now := self.shift.add([pred])):
                print(self.shift.note(now), flush=True)
        keep = pred["score"] >= self.threshold
        record = frame_record(name, image.shape, pred["obb"][keep], pred["cls"][keep],
                              pred["score"][keep], self.names, self.calibration, self.handeye)
        record["ms"] = round(ms, 2)
        return record

    def refuse(self, status: int) -> None:
        self.metrics.refused[status] = self.metrics.refused.get(status, 0) + 1


def _header_size(body: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG's or JPEG's header, without decoding; ``None`` otherwise."""
    import struct

    if body[:8] == b"\x89PNG\r\n\x1a\n" and len(body) >= 24:
        return struct.unpack(">II", body[16:24])
    if body[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(body):
            if body[i] != 0xFF:
                return None
            marker = body[i + 1]
            length = struct.unpack(">H", body[i + 2:i + 4])[0]
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                h, w = struct.unpack(">HH", body[i + 5:i + 9])
                return w, h
            i += 2 + length
    return None


def check_bind(host: str, token: str | None) -> None:
    """Refuse to listen off loopback without a token (:class:`loop_core.errors.ConfigError`)."""
    from loop_core.errors import ConfigError

    if str(host) not in LOOPBACK and not token:
        raise ConfigError(f"host={host}: a service reachable from other machines needs a token; "
                          f"set token=<a long random string> (clients send 'Authorization: "
                          f"Bearer <token>'), or keep host=127.0.0.1")


def make_app(service: PoseService, token: str | None = None, stream=None):
    """The Starlette app of ``service``; ``stream`` a :class:`loop_core.cell.stream.FrameStream`
    for ``/`` and ``/stream`` (404 without one)."""
    import hmac

    from starlette.applications import Starlette
    from starlette.concurrency import run_in_threadpool
    from starlette.responses import HTMLResponse, JSONResponse
    from starlette.routing import Route, WebSocketRoute

    def authorised(headers, query) -> bool:
        if not token:
            return True
        given = headers.get("authorization", "")
        given = given[7:] if given.lower().startswith("bearer ") else query.get("token", "")
        return hmac.compare_digest(given.encode(), str(token).encode())

    def error(status: int, reason: str) -> JSONResponse:
        service.refuse(status)
        return JSONResponse({"error": reason}, status_code=status)

    def guarded(handler):
        async def route(request):
            if not authorised(request.headers, request.query_params):
                return error(401, "missing or wrong token: send 'Authorization: Bearer <token>'")
            try:
                return await handler(request)
            except ServiceError as err:
                return error(err.status, err.reason)
            except Exception as err:  # the service never dies of one request
                service.metrics.errors += 1
                return JSONResponse({"error": f"{type(err).__name__}: {err}".splitlines()[0]},
                                    status_code=500)
        return route

    async def predict(request):
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > service.max_bytes:
            raise ServiceError(413, f"body of {declared} bytes over max_bytes={service.max_bytes}")
        body = bytearray()
        async for chunk in request.stream():
            body += chunk
            if len(body) > service.max_bytes:
                raise ServiceError(413, f"body over max_bytes={service.max_bytes}")
        image = service.decode(bytes(body))
        if service.metrics.waiting >= service.max_waiting:
            raise ServiceError(503, f"busy: {service.metrics.waiting} requests wait for the model "
                                    f"(max_waiting={service.max_waiting}); retry")
        service.metrics.waiting += 1
        try:
            record = await run_in_threadpool(service.poses, image,
                                             request.query_params.get("name", "image"))
        finally:
            service.metrics.waiting -= 1
        record["sha256"] = hashlib.sha256(body).hexdigest()
        return JSONResponse(record)

    async def health(request):
        return JSONResponse({"status": "ok", "model": service.model, "classes": service.names,
                             "score_threshold": service.threshold,
                             "calibrated": service.calibration is not None,
                             "weak_model": service.weak,
                             "pose_stage_off_here": [] if service.shift is None else
                             [service.names[c] for c in service.shift.shifted],
                             "stream": stream is not None,
                             "stream_error": stream.error if stream is not None else None})

    async def metrics(request):
        return JSONResponse(service.metrics.as_dict())

    async def page(request):
        from loop_core.cell.page import PAGE

        if stream is None:
            raise ServiceError(404, "no live page: start loop serve with source=<camera index, "
                                    "video file, folder, rtsp://... or genicam://...>")
        return HTMLResponse(PAGE)

    async def ws_stream(websocket):
        if not authorised(websocket.headers, websocket.query_params):
            await websocket.close(code=1008)
            return
        if stream is None:
            await websocket.close(code=1011)
            return
        await websocket.accept()
        seen = -1
        try:
            while True:
                message = await stream.next_message(seen)
                if message.get("end"):  # the source ended (or failed: its error)
                    await websocket.send_json(message)
                    break
                seen = message["frame"]
                await websocket.send_json(message)
        except Exception:  # a client gone
            pass
        finally:
            try:
                await websocket.close()
            except Exception:
                pass

    routes = [Route("/predict", guarded(predict), methods=["POST"]),
              Route("/health", guarded(health)), Route("/metrics", guarded(metrics)),
              Route("/", guarded(page)), WebSocketRoute("/stream", ws_stream)]

    @contextlib.asynccontextmanager
    async def lifespan(app):
        if stream is not None:
            stream.start(asyncio.get_running_loop())
        yield
        if stream is not None:
            stream.stop()

    return Starlette(routes=routes, lifespan=lifespan)

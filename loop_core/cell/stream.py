"""A camera source's frames through the model at the model's own rate: a reader thread keeps only
the newest frame (older ones are dropped and counted, never queued), a model thread takes the
newest, and every WebSocket client gets the latest message (``loop serve source=...``)."""

from __future__ import annotations

import asyncio
import base64
import threading
import time


class FrameStream:
    """Frames of ``source`` (a camera index, a video file, an image folder, an ``rtsp://`` URL, or
    a GenICam camera ``genicam://[DEVICE]``, :mod:`loop_core.cell.genicam`) run through ``service`` (:class:`loop_core.cell.service.PoseService`).

    :param fps: the rate the source is read at when it is a file or folder (a camera sets its
        own); frames arriving while the model is busy are dropped.
    :param loop_video: start a file source again at its end (a demo that does not stop).
    :param jpeg_quality: of the frame sent with each message for the live page.
    """

    def __init__(self, source, service, fps: float = 15.0, loop_video: bool = False,
                 jpeg_quality: int = 80, genicam=None):
        self.source, self.service = source, service
        self.genicam = genicam  # a GenICamSource for a genicam:// source (loop_core.cell.genicam)
        self.fps, self.loop_video, self.jpeg_quality = float(fps), bool(loop_video), int(jpeg_quality)
        self._latest = None          # (index, image) not yet taken by the model
        self._frame_ready = threading.Condition()
        self._message = None         # the latest message for the clients
        self._ended = False
        self.error: str | None = None  # why the source stopped, when it failed
        self._stop = threading.Event()
        self._loop = None
        self._changed: asyncio.Event | None = None
        self._threads: list[threading.Thread] = []

    # -- threads -------------------------------------------------------------------------

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop, self._changed = loop, asyncio.Event()
        for target in (self._read, self._run):
            t = threading.Thread(target=target, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        with self._frame_ready:
            self._frame_ready.notify_all()

    def _frames(self):
        """``(index, BGR image)`` of the source, at ``fps`` for files and folders."""
        from loop_core.labeling.video_io import VideoSource

        import cv2

        src = self.source
        live = isinstance(src, int) or str(src).isdigit() or "://" in str(src)
        index = 0
        if str(src).startswith("genicam://"):
            from loop_core.cell import genicam

            for frame in genicam.frames(self.genicam or str(src), self._stop):
                yield index, frame
                index += 1
            return
        while not self._stop.is_set():
            if live:
                cap = cv2.VideoCapture(int(src) if str(src).isdigit() else str(src))
                if not cap.isOpened():
                    raise RuntimeError(f"source={src}: cannot open it with OpenCV's VideoCapture")
                while not self._stop.is_set():
                    ok, frame = cap.read()
                    if not ok:
                        break
                    yield index, frame
                    index += 1
                cap.release()
                return
            for frame in VideoSource.of(src).frames():
                if self._stop.is_set():
                    return
                if frame is not None:
                    yield index, frame
                    index += 1
                time.sleep(1.0 / self.fps)
            if not self.loop_video:
                return

    def _read(self) -> None:
        try:
            for index, frame in self._frames():
                with self._frame_ready:
                    if self._latest is not None:  # the model did not take the last one: dropped
                        self.service.metrics.stream_dropped += 1
                    self._latest = (index, frame)
                    self._frame_ready.notify_all()
        except Exception as err:  # a source that cannot be opened or read: said, not raised
            self.error = f"source={self.source}: {err}".splitlines()[0]
        finally:
            with self._frame_ready:
                self._ended = True
                self._frame_ready.notify_all()

    def _run(self) -> None:
        import cv2

        while not self._stop.is_set():
            with self._frame_ready:
                while self._latest is None and not self._ended and not self._stop.is_set():
                    self._frame_ready.wait(0.5)
                if self._latest is None:
                    break
                index, frame = self._latest
                self._latest = None
            try:
                record = self.service.poses(frame, f"{index:06d}.jpg")
            except Exception as err:  # a frame the model fails on is reported, not fatal
                self.service.metrics.errors += 1
                record = {"error": f"{type(err).__name__}: {err}".splitlines()[0],
                          "instances": []}
            ok, buf = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            record.update({"frame": index, "dropped": self.service.metrics.stream_dropped,
                           "jpeg": base64.b64encode(buf.tobytes()).decode() if ok else None})
            self.service.metrics.stream_frames += 1
            self._publish(record)
        self._publish(None)

    def _publish(self, message) -> None:
        def set_():
            self._message = (message if message is not None else
                             {"end": True, "frame": None, "error": self.error})
            self._changed.set()
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(set_)

    # -- clients -------------------------------------------------------------------------

    async def next_message(self, seen: int) -> dict | None:
        """The latest message newer than frame ``seen`` (waits for one); the end message
        (``{"end": True, "error": ...}``) at the end."""
        while True:
            m = self._message
            if m is not None:
                if m.get("end"):
                    return m
                if m["frame"] > seen:
                    return m
            self._changed.clear()
            m = self._message
            if m is not None and (m.get("end") or m["frame"] > seen):
                continue
            await self._changed.wait()

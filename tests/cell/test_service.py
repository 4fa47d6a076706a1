"""loop_core.cell.service and `loop serve`: poses over HTTP, bad requests refused with one line
and the service going on, a bounded wait for the model, a token off loopback, nothing mixed up
between concurrent clients, and the WebSocket stream of a video source (frames dropped, never
queued, when the model is slower than the source)."""

from __future__ import annotations

import hashlib
import json
import sys
import threading
import time

import cv2
import numpy as np
import pytest

pytest.importorskip("starlette")
pytest.importorskip("httpx")

from starlette.testclient import TestClient  # noqa: E402

from loop_core.cell.service import PoseService, check_bind, make_app  # noqa: E402
from loop_core.cell.stream import FrameStream  # noqa: E402


class BrightnessModel:
    """One detection per image at its brightest pixel, scored by the image's mean grey (so every
    answer can be traced to its image); ``delay`` seconds per call."""

    def __init__(self, delay: float = 0.0):
        self.delay, self.calls = delay, 0

    def __call__(self, images):
        out = []
        for image in images:
            time.sleep(self.delay)
            self.calls += 1
            grey = image.mean(axis=2)
            y, x = np.unravel_index(int(np.argmax(grey)), grey.shape)
            out.append({"obb": np.array([[x + 0.5, y + 0.5, 20.0, 10.0, 0.5],
                                         [5.0, 5.0, 4.0, 4.0, 0.0]]),
                        "cls": np.array([1, 0]),
                        "score": np.array([float(grey.mean()) / 255.0, 0.01])})
        return out


def _png(x: int, y: int, grey: int = 100, size=(64, 48)) -> bytes:
    image = np.full((size[1], size[0], 3), grey, np.uint8)
    image[y, x] = 255
    return cv2.imencode(".png", image)[1].tobytes()


def _service(**kw):
    return PoseService(kw.pop("model", None) or BrightnessModel(), ["small", "large"],
                       kw.pop("threshold", 0.1), **kw)


def test_predict_answers_the_image_it_was_sent():
    client = TestClient(make_app(_service()))
    body = _png(30, 20)
    r = client.post("/predict?name=a.png", content=body, headers={"content-type": "image/png"})
    assert r.status_code == 200
    got = r.json()
    assert got["image"] == "a.png" and (got["width"], got["height"]) == (64, 48)
    assert got["sha256"] == hashlib.sha256(body).hexdigest() and got["ms"] >= 0
    # the threshold leaves the 0.01 detection out; the brightest pixel is the part's centre
    assert [i["class"] for i in got["instances"]] == ["large"]
    assert got["instances"][0]["obb"][:2] == [30.5, 20.5]
    assert client.get("/health").json()["classes"] == ["small", "large"]
    m = client.get("/metrics").json()
    assert m["images"] == 1 and m["latency_ms"]["n"] == 1 and "p99" in m["latency_ms"]


def test_the_pose_stage_is_checked_on_the_images_served(capsys):
    """A part whose confident fits the stage refuses on the images served, where it accepted
    them on the validation frames, keeps the detector's poses from then on; /health says so."""
    from loop_core.pose.shift import MIN_FITS, ShiftCheck
    from loop_core.pose.stage import PoseRefiner

    class Refused(BrightnessModel):
        def __call__(self, images):
            out = super().__call__(images)
            for pred in out:
                pred.update(pose_ncc=np.array([0.2, 0.2]), pose_ok=np.array([False, True]),
                            score=np.array([0.9, 0.9]))
            return out

    refiner = PoseRefiner([None, None], [1, 1])
    service = _service(model=Refused())
    fits = {"min_score": 0.3, "parts": {"small": {"accepted": 10, "fitted": 10},
                                        "large": {"accepted": 10, "fitted": 10}}}
    service.shift = ShiftCheck(refiner, fits, service.names)
    client = TestClient(make_app(service))
    for k in range(MIN_FITS):
        assert client.get("/health").json()["pose_stage_off_here"] == []
        client.post("/predict", content=_png(30, 20), headers={"content-type": "image/png"})
    assert client.get("/health").json()["pose_stage_off_here"] == ["large"]
    assert refiner.off == {1}
    assert "pose stage off for 1 part(s) from here on" in capsys.readouterr().out


def test_bad_requests_get_one_line_and_the_service_goes_on():
    client = TestClient(make_app(_service(max_bytes=5000, max_pixels=10_000)))
    cases = [(b"", 400, "empty body"), (b"GIF89a not really", 400, "not an image OpenCV can decode"),
             (b"\0" * 6000, 413, "over max_bytes=5000"),
             (_png(1, 1, size=(200, 100)), 413, "200x100 pixels over max_pixels=10000")]
    # a PNG header that claims 100000 x 100000 pixels: refused from the header, never decoded
    bomb = bytearray(_png(1, 1))
    bomb[16:24] = (100000).to_bytes(4, "big") * 2
    cases.append((bytes(bomb), 413, "100000x100000 pixels over max_pixels"))
    for body, status, says in cases:
        r = client.post("/predict", content=body)
        assert r.status_code == status and says in r.json()["error"], (says, r.text)
        assert "\n" not in r.json()["error"]
    assert client.post("/predict", content=_png(3, 3)).status_code == 200
    m = client.get("/metrics").json()
    assert m["refused"] == {"400": 2, "413": 3} and m["images"] == 1


def test_a_model_that_raises_gives_500_and_the_service_goes_on():
    class Flaky(BrightnessModel):
        def __call__(self, images):
            if self.calls == 0:
                self.calls += 1
                raise RuntimeError("out of memory\nsecond line")
            return super().__call__(images)

    client = TestClient(make_app(_service(model=Flaky())))
    r = client.post("/predict", content=_png(2, 2))
    assert r.status_code == 500 and r.json()["error"] == "RuntimeError: out of memory"
    assert client.post("/predict", content=_png(2, 2)).status_code == 200
    assert client.get("/metrics").json()["errors"] == 1


def test_a_token_is_required_on_every_route_and_off_loopback():
    from loop_core.errors import ConfigError

    client = TestClient(make_app(_service(), token="s3cret"))
    for method, path in (("post", "/predict"), ("get", "/health"), ("get", "/metrics")):
        r = getattr(client, method)(path)
        assert r.status_code == 401 and "token" in r.json()["error"]
    ok = client.get("/health", headers={"Authorization": "Bearer s3cret"})
    assert ok.status_code == 200
    assert client.get("/health", headers={"Authorization": "Bearer wrong"}).status_code == 401
    with pytest.raises(ConfigError, match="host=0.0.0.0: .*needs a token"):
        check_bind("0.0.0.0", None)
    check_bind("0.0.0.0", "s3cret")
    check_bind("127.0.0.1", None)


def test_concurrent_clients_get_their_own_answers_and_the_wait_is_bounded(live_server):
    import httpx

    service = _service(model=BrightnessModel(delay=0.02), max_waiting=3)
    url = live_server(make_app(service))
    results, lock = [], threading.Lock()

    def client(k):
        with httpx.Client(base_url=url, timeout=30) as c:
            for j in range(5):
                x, y = (7 * k + j) % 64, (3 * k + 2 * j) % 48
                r = c.post("/predict", content=_png(x, y))
                with lock:
                    results.append(((x, y), r.status_code, r.json()))

    threads = [threading.Thread(target=client, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 40
    served = [(xy, body) for xy, status, body in results if status == 200]
    busy = [body for _, status, body in results if status == 503]
    assert len(served) + len(busy) == 40 and served and busy  # 8 clients, 3 may wait
    for (x, y), body in served:  # nothing mixed up: each answer is its own image's
        assert body["instances"][0]["obb"][:2] == [x + 0.5, y + 0.5]
    assert all("busy" in b["error"] and "max_waiting=3" in b["error"] for b in busy)
    m = httpx.get(url + "/metrics").json()
    assert m["images"] == len(served) and m["refused"] == {"503": len(busy)} and m["waiting"] == 0


def test_the_stream_sends_the_newest_frames_and_counts_the_dropped(tmp_path):
    frames = tmp_path / "video"
    frames.mkdir()
    for i in range(30):
        image = np.full((48, 64, 3), 90, np.uint8)
        image[10 + i % 20, 5 + i] = 255
        cv2.imwrite(str(frames / f"{i:04d}.png"), image)
    service = _service(model=BrightnessModel(delay=0.03))
    stream = FrameStream(frames, service, fps=200.0)  # the source 6x faster than the model
    with TestClient(make_app(service, stream=stream)) as client:
        assert "<canvas" in client.get("/").text
        got = []
        with client.websocket_connect("/stream") as ws:
            while True:
                message = ws.receive_json()
                if message.get("end"):
                    break
                got.append(message)
    indices = [m["frame"] for m in got]
    assert indices == sorted(set(indices)) and len(indices) >= 2
    m = service.metrics.as_dict()
    assert m["stream"]["dropped"] > 0 and m["stream"]["frames"] + m["stream"]["dropped"] == 30
    last = got[-1]
    assert last["jpeg"] and last["instances"][0]["class"] == "large"
    i = last["frame"]
    assert last["instances"][0]["obb"][:2] == [5 + i + 0.5, 10 + i % 20 + 0.5]


def test_a_source_that_cannot_be_read_is_said_not_raised(tmp_path):
    service = _service()
    stream = FrameStream(tmp_path / "no_such_video.mp4", service)
    with TestClient(make_app(service, stream=stream)) as client:
        with client.websocket_connect("/stream") as ws:
            message = ws.receive_json()
        assert message["end"] and "no_such_video.mp4" in message["error"]
        assert "no_such_video.mp4" in client.get("/health").json()["stream_error"]


def test_no_page_without_a_source():
    client = TestClient(make_app(_service()))
    r = client.get("/")
    assert r.status_code == 404 and "source=" in r.json()["error"]


# -- loop serve with a real model ---------------------------------------------------------------

from tests import FIXTURE_PLUGIN  # noqa: E402

sys.path.insert(0, str(FIXTURE_PLUGIN))


@pytest.fixture(scope="module")
def trained(training_toy, tmp_path_factory):
    """A small real checkpoint (the fixture plugin, one epoch on the toy data)."""
    import torch

    from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny
    from tests.fcos_tiny import fcos_tiny_setup, register_fcos_tiny

    from loop_core.train import TrainConfig, fit

    register_fcos_tiny("fcos_tiny_serve")
    toy = training_toy
    codec, wrapper, meta = fcos_tiny_setup(toy, "fcos_tiny_serve", 30.0)
    torch.manual_seed(0)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    out = tmp_path_factory.mktemp("model")
    fit(model, wrapper, toy.subset(["toy_00"]), TrainConfig(epochs=1, batch_size=2, val_fraction=0.5,
                                                             val_max_frames=2),
        out, meta, progress=False, log=lambda *_: None)
    return toy, out / "best.ckpt"


def test_loop_serve_serves_a_trained_model_as_loop_predict_writes_it(trained, compose, tmp_path):
    from loop_core.commands import predict, serve

    toy, ckpt = trained
    image_path = toy.image_path(toy.scenes[1].frames[0])
    cfg = compose("serve", [f"checkpoint={ckpt}", "score_threshold=0"])
    app, service = serve.build(cfg)
    client = TestClient(app)
    assert client.get("/health").json()["weak_model"].startswith("WARNING: this model is weak")
    answer = client.post(f"/predict?name={image_path.name}", content=image_path.read_bytes()).json()
    pcfg = compose("predict", [f"checkpoint={ckpt}", f"images={image_path}",
                               f"out={tmp_path / 'pred'}", "render=false", "score_threshold=0"])
    assert predict.main(pcfg) == 0
    line = json.loads((tmp_path / "pred" / "predictions.jsonl").read_text())
    assert [i["class"] for i in answer["instances"]] == [i["class"] for i in line["instances"]]
    assert np.allclose([i["obb"] for i in answer["instances"]] or np.zeros((0, 5)),
                       [i["obb"] for i in line["instances"]] or np.zeros((0, 5)), atol=1e-6)
    for bad in (["max_waiting=0"], ["fps=-1"], ["host=0.0.0.0"]):
        from loop_core.errors import ConfigError

        with pytest.raises(ConfigError):
            serve.build(compose("serve", [f"checkpoint={ckpt}", *bad]))


def test_loop_serve_takes_the_wrapper_overrides_of_loop_predict(trained, compose, monkeypatch):
    """``loop serve +wrapper.views=[]`` builds its model with the override, as ``loop predict``
    does (the frame alone), and a wrong view is refused by name before anything is served."""
    from loop_core import methods
    from loop_core.commands import serve

    toy, ckpt = trained
    loop_predictor = methods.loop_predictor
    seen = []

    def spy(checkpoint, **kwargs):
        predictor, meta = loop_predictor(checkpoint, **kwargs)
        seen.append((kwargs["wrapper_overrides"], predictor.views))
        return predictor, meta

    monkeypatch.setattr(methods, "loop_predictor", spy)
    serve.build(compose("serve", [f"checkpoint={ckpt}", "+wrapper.views=[]"]))
    serve.build(compose("serve", [f"checkpoint={ckpt}"]))
    assert list(seen[0][0]["views"]) == [] and seen[0][1] == ()
    assert seen[1] == (None, ("rot90", "rot180", "rot270"))   # the checkpoint's: the default
    with pytest.raises(ValueError, match="rot45"):
        serve.build(compose("serve", [f"checkpoint={ckpt}", "+wrapper.views=[rot45]"]))

"""A GenICam camera as ``loop serve``'s source (:mod:`loop_core.cell.genicam`): the pixel formats
to BGR, the source and its options checked with one line, and real frames through harvesters
from the GenTL producer that EMVA's ``genicam`` package ships (``viky.cti``: three simulated
cameras, a red, a green and a blue square moving on white)."""

from __future__ import annotations

import itertools
import os

import cv2
import numpy as np
import pytest

from loop_core.cell import genicam as gc


def _colour_image(h=12, w=16):
    image = np.zeros((h, w, 3), np.uint8)  # BGR
    image[:] = (30, 140, 220)
    return image


def test_every_pixel_format_comes_out_as_the_same_bgr_image():
    bgr = _colour_image()
    h, w = bgr.shape[:2]
    rgb = bgr[..., ::-1]
    alpha = np.full((h, w, 1), 255, np.uint8)
    for fmt, data in (("BGR8", bgr), ("RGB8", rgb), ("RGBa8", np.concatenate([rgb, alpha], -1)),
                      ("BGRa8", np.concatenate([bgr, alpha], -1))):
        out = gc.to_bgr(data.reshape(-1), w, h, fmt)
        assert out.shape == (h, w, 3) and out.dtype == np.uint8
        np.testing.assert_array_equal(out, bgr, err_msg=fmt)
    # Bayer: GenICam's BayerRG8 is R G / G B from the top-left pixel
    b, g, r = (int(v) for v in bgr[0, 0])
    mosaic = np.zeros((h, w), np.uint8)
    mosaic[0::2, 0::2], mosaic[0::2, 1::2], mosaic[1::2, 0::2], mosaic[1::2, 1::2] = r, g, g, b
    out = gc.to_bgr(mosaic.reshape(-1), w, h, "BayerRG8")
    np.testing.assert_allclose(out[2:-2, 2:-2].reshape(-1, 3).mean(0), (b, g, r), atol=2)
    # mono: 8 bits as they are, 12 bits scaled down by their depth
    grey = np.arange(h * w, dtype=np.uint16).reshape(h, w) % 256
    np.testing.assert_array_equal(gc.to_bgr(grey.astype(np.uint8).reshape(-1), w, h, "Mono8"),
                                  np.repeat(grey[..., None], 3, -1))
    twelve = gc.to_bgr((grey * 16).reshape(-1), w, h, "Mono12")
    np.testing.assert_array_equal(twelve[..., 0], grey)
    with pytest.raises(ValueError, match="YCbCr422_8.*genicam.pixel_format"):
        gc.to_bgr(bgr.reshape(-1), w, h, "YCbCr422_8")


def test_the_source_and_its_options_are_checked_with_one_line(tmp_path, monkeypatch):
    spec = gc.GenICamSource.parse("genicam://")
    assert spec.device is None and spec.cti == ()
    assert gc.GenICamSource.parse("genicam://2").device == 2
    assert gc.GenICamSource.parse("genicam://SN1234/", cti="/x.cti").device == "SN1234"
    assert gc.GenICamSource.parse("genicam://", cti=["/a.cti", "/b.cti"]).cti == ("/a.cti",
                                                                                 "/b.cti")
    for source, options, words in (
            ("genicam://?cti=/x.cti", {}, "genicam.cti=PATH"),
            ("genicam://", {"pixel_format": "RGB16"}, "pixel_format=RGB16.*Mono8"),
            ("genicam://", {"timeout_s": 0}, "timeout_s"),
            ("genicam://", {"timeout_s": "soon"}, "timeout_s"),
            ("camera://", {}, "genicam://")):
        with pytest.raises(ValueError, match=words):
            gc.GenICamSource.parse(source, **options)
    with pytest.raises(RuntimeError, match="nope.cti not found"):
        gc.GenICamSource.parse("genicam://", cti=str(tmp_path / "nope.cti")).producers()
    monkeypatch.setenv("GENICAM_GENTL64_PATH", str(tmp_path))
    with pytest.raises(RuntimeError, match="no GenTL producer.*GENICAM_GENTL64_PATH"):
        gc.GenICamSource.parse("genicam://").producers()
    (tmp_path / "vendor.cti").write_bytes(b"")
    assert gc.GenICamSource.parse("genicam://").producers() == [str(tmp_path / "vendor.cti")]


def _simulator() -> str:
    pytest.importorskip("harvesters", reason="harvesters (an optional extra) is not installed")
    genicam = pytest.importorskip("genicam")
    cti = os.path.join(os.path.dirname(genicam.__file__), "viky.cti")
    if not os.path.isfile(cti):
        pytest.skip(f"this genicam package ships no simulated producer ({cti})")
    return cti


def _square(image: np.ndarray) -> tuple[int, ...]:
    """The BGR colour of the frame's non-white pixels (the simulator's square)."""
    pixels = image.reshape(-1, 3)
    coloured = pixels[(pixels != 255).any(axis=1)]
    assert len(coloured) > 50
    colours, counts = np.unique(coloured, axis=0, return_counts=True)
    return tuple(int(v) for v in colours[np.argmax(counts)])


def test_frames_of_a_simulated_genicam_camera_through_harvesters():
    cti = _simulator()
    red = list(itertools.islice(gc.frames(gc.GenICamSource.parse("genicam://", cti=cti)), 3))
    assert all(f.shape == (400, 400, 3) and f.dtype == np.uint8 for f in red)
    assert _square(red[-1]) == (0, 0, 255)  # the first camera's square is red: RGBa8 -> BGR
    by_id = next(gc.frames(gc.GenICamSource.parse("genicam://VikyTL_DEV_blue", cti=cti)))
    assert _square(by_id) == (255, 0, 0)
    grey = next(gc.frames(gc.GenICamSource.parse("genicam://1", cti=cti, pixel_format="Mono8")))
    assert (grey[..., 0] == grey[..., 1]).all() and (grey[..., 1] == grey[..., 2]).all()
    with pytest.raises(RuntimeError, match="no camera 'nope'.*VikyTL_DEV_green"):
        next(gc.frames(gc.GenICamSource.parse("genicam://nope", cti=cti)))


def test_the_live_stream_of_a_genicam_camera(monkeypatch):
    """``loop serve source=genicam://``'s stream: the camera's frames through the model, sent
    over the WebSocket, until the service stops (the camera never ends)."""
    cti = _simulator()
    pytest.importorskip("starlette")
    pytest.importorskip("httpx")
    from starlette.testclient import TestClient

    from loop_core.cell.service import PoseService, make_app
    from loop_core.cell.stream import FrameStream

    def model(images):
        return [{"obb": np.array([[200.0, 200.0, 40.0, 20.0, 0.0]]), "cls": np.array([0]),
                 "score": np.array([0.9])} for _ in images]
    service = PoseService(model, ["part"], 0.1)
    stream = FrameStream("genicam://2", service,
                         genicam=gc.GenICamSource.parse("genicam://2", cti=cti))
    with TestClient(make_app(service, stream=stream)) as client:
        got = []
        with client.websocket_connect("/stream") as ws:
            while len(got) < 3:
                message = ws.receive_json()
                assert not message.get("end"), message
                got.append(message)
    assert [m["frame"] for m in got] == sorted({m["frame"] for m in got})
    frame = cv2.imdecode(np.frombuffer(__import__("base64").b64decode(got[-1]["jpeg"]),
                                       np.uint8), cv2.IMREAD_COLOR)
    assert frame.shape == (400, 400, 3) and got[-1]["instances"][0]["class"] == "part"
    assert stream.error is None


def test_loop_serve_refuses_a_bad_genicam_source_before_loading_the_model(compose, tmp_path):
    pytest.importorskip("starlette")
    from loop_core.commands.serve import build
    from loop_core.errors import ConfigError

    missing_model = str(tmp_path / "no_model.ckpt")  # never reached: the source is checked first
    for overrides, words in (
            (["genicam.pixel_format=RGB16"], "genicam.pixel_format=RGB16"),
            ([f"genicam.cti={tmp_path / 'vendor.cti'}"], "vendor.cti not found")):
        cfg = compose("serve", [f"checkpoint={missing_model}", "source=genicam://", *overrides])
        with pytest.raises(ConfigError, match=words):
            build(cfg)

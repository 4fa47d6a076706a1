"""The SIFT baseline: pose recovery of a textured part pasted on a photograph, plugin, persistence."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import skimage.data

from loop_core.data.model import ClassInfo, Dataset, Frame, Scene
from loop_core.geometry import angle_difference
from loop_core.registry import Registry
from loop_sift import plugin
from loop_sift.baseline import CONFIG, build_sift


def photo(name: str, h: int = 480, w: int = 640) -> np.ndarray:
    im = getattr(skimage.data, name)()
    if im.ndim == 2:
        im = np.stack([im] * 3, -1)
    return cv2.resize(cv2.cvtColor(im[..., :3], cv2.COLOR_RGB2BGR), (w, h))


def paste(canvas, patch, cx, cy, phi, scale=1.0):
    """Paste ``patch`` with its centre at ``(cx, cy)``, turned by ``phi`` (clockwise on screen)
    and scaled; returns the image and the true OBB (LOOP's convention)."""
    ph, pw = patch.shape[:2]
    half = np.array([(pw - 1) / 2, (ph - 1) / 2])
    c, s = np.cos(phi) * scale, np.sin(phi) * scale
    rot = np.array([[c, -s], [s, c]])
    m = np.hstack([rot, (np.array([cx, cy]) - rot @ half)[:, None]])
    h, w = canvas.shape[:2]
    warped = cv2.warpAffine(patch, m, (w, h), flags=cv2.INTER_LINEAR)
    alpha = cv2.warpAffine(np.full((ph, pw), 255, np.uint8), m, (w, h))[..., None] / 255.0
    out = canvas * (1 - alpha) + warped * alpha
    return out.round().astype(np.uint8), np.array([cx, cy, pw * scale, ph * scale,
                                                   phi % (2 * np.pi)])


@pytest.fixture(scope="module")
def label_box():
    """A textured part: a crop of skimage's astronaut (face, helmet, flag)."""
    astro = cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2BGR)
    return astro[40:200, 130:350].copy()  # 220 x 160


@pytest.fixture(scope="module")
def fitted(label_box):
    img, box = paste(photo("coffee"), label_box, 250, 200, 0.0)
    return build_sift(1, None).fit_images([img], [box[None]], [np.array([0])])


@pytest.mark.parametrize("cx, cy, deg, scale, background", [
    (380.3, 260.7, 137.0, 1.0, "rocket"),
    (300.0, 240.0, 291.5, 1.0, "chelsea"),
    (330.6, 228.2, 23.0, 1.12, "immunohistochemistry"),
])
def test_sift_recovers_pasted_pose(fitted, label_box, cx, cy, deg, scale, background):
    img, truth = paste(photo(background), label_box, cx, cy, np.deg2rad(deg), scale)
    pred = fitted.predict([img])[0]
    assert len(pred["obb"]) == 1, pred
    obb = pred["obb"][0]
    assert np.hypot(*(obb[:2] - truth[:2])) < 2.0
    assert np.rad2deg(angle_difference(obb[4], truth[4])) < 2.0
    np.testing.assert_allclose(obb[2:4], truth[2:4], rtol=0.02)
    assert pred["cls"].tolist() == [0] and 0 < pred["score"][0] <= 1


def test_sift_finds_nothing_on_a_photo_without_the_part(fitted):
    assert len(fitted.predict([photo("rocket")])[0]["obb"]) == 0


def test_sift_fit_from_dataset_save_load(tmp_path, label_box):
    img, box = paste(photo("coffee"), label_box, 250, 200, 0.3)
    cv2.imwrite(str(tmp_path / "f.png"), img)
    frame = Frame("f.png", 640, 480, box[None], np.array([0]))
    ds = Dataset([ClassInfo("astro", 220 / 160, 1, True)],
                 [Scene("s", [frame], {"split": "train"})], tmp_path)
    det = build_sift(1, {"views_per_class": 1})
    det.fit(ds)
    det.save(tmp_path / "sift.npz")
    other = build_sift(1, None).load(tmp_path / "sift.npz")
    test, _ = paste(photo("rocket"), label_box, 320, 250, 2.0)
    a, b = det.predict([test])[0], other.predict([test])[0]
    np.testing.assert_allclose(a["obb"], b["obb"])
    assert len(a["obb"]) == 1
    with pytest.raises(ValueError, match="classes"):
        build_sift(2, None).load(tmp_path / "sift.npz")


def test_sift_registers_as_a_baseline():
    reg = Registry(store_configs=False)
    plugin.loop_register_plugins(reg)
    entry = reg.get("sift")
    assert entry.kind == "baseline" and entry.factory is build_sift
    assert entry.config["ratio"] == CONFIG["ratio"] and entry.config["name"] == "sift"
    det = entry.factory(3, entry.config)
    assert hasattr(det, "fit") and hasattr(det, "predict") and det.num_classes == 3


def test_detector_override_composes_and_builds():
    from loop_core.config import compose
    from loop_core.plugins import default_registry

    registry = default_registry()
    cfg = compose("config", ["+detector=sift", "detector.ratio=0.7"])
    assert cfg.detector.name == "sift" and cfg.detector.kind == "baseline"
    det = registry.get("sift").factory(12, cfg.detector)
    assert det.cfg["ratio"] == 0.7 and det.cfg["fit_splits"] == ["train"]

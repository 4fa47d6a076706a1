"""Training augmentation (loop_core.augment): the labels follow the pixels; and end to end
(issue 36), a model trained on the frames of one table finds the parts on another when its
training moves the parts onto other tables (``train.augment.background_prob`` with ``cut=mask``
and ``table_light``), and far fewer trained on the one table alone (slow: the fixture plugin's
tiny FCOS, about a minute per model)."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tests import FIXTURE_PLUGIN

sys.path.insert(0, str(FIXTURE_PLUGIN))

from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny  # noqa: E402
from tests.fcos_tiny import fcos_tiny_setup, register_fcos_tiny  # noqa: E402

from loop_core.augment import (AugmentConfig, augment, paste_instances, photometric,  # noqa: E402
                               random_similarity, visible_fraction, warp_sample)
from loop_core.data.formats import native  # noqa: E402
from loop_core.data.model import Dataset, Scene  # noqa: E402
from loop_core.evaluation import evaluate  # noqa: E402
from loop_core.geometry import angle_difference, iou_matrix, obb_to_corners  # noqa: E402
from loop_core.kit.testing import toy_classes, toy_frame  # noqa: E402
from loop_core.synth.backgrounds import make_background  # noqa: E402
from loop_core.train import TrainConfig, fit, predict_oriented, read_image  # noqa: E402

H, W = 120, 160


def painted(obbs, colours, size=(H, W), background=0):
    """A grey image with each OBB filled with its colour."""
    image = np.full((*size, 3), background, np.uint8)
    for o, c in zip(obbs, colours):
        cv2.fillPoly(image, [np.round(obb_to_corners(np.asarray(o)[None])[0]).astype(np.int32)],
                     tuple(int(v) for v in c))
    return image


def mean_inside(image, obb, shrink=0.7):
    """Mean colour inside the central part of ``obb``."""
    o = np.array(obb, dtype=np.float64)
    o[2:4] *= shrink
    mask = np.zeros(image.shape[:2], np.uint8)
    cv2.fillPoly(mask, [np.round(obb_to_corners(o[None])[0]).astype(np.int32)], 1)
    return image[mask.astype(bool)].mean(0)


def test_warp_turns_the_obb_with_the_pixels():
    obb = np.array([[60.0, 50.0, 40.0, 16.0, 0.3]])
    image = painted(obb, [(0, 0, 255)])
    matrix = cv2.getRotationMatrix2D((W / 2, H / 2), 35.0, 1.0)
    warped, moved = warp_sample(image, obb, matrix)
    assert mean_inside(warped, moved[0])[2] > 240
    # cv2's positive angle turns the picture counter-clockwise on screen: the heading follows
    turned = abs(angle_difference(moved[0, 4], obb[0, 4]))
    assert turned == pytest.approx(np.radians(35.0), abs=1e-6)


def test_visible_fraction_and_augment_drop_parts_that_leave_the_image():
    obb = np.array([[80.0, 60.0, 20.0, 10.0, 0.0], [160.0, 60.0, 20.0, 10.0, 0.0]])
    np.testing.assert_allclose(visible_fraction(obb, W, H), [1.0, 0.5])
    image = painted(obb, [(255, 0, 0), (0, 255, 0)])
    cfg = AugmentConfig(rotate=False, scale=(1, 1), translate=0.0, brightness=0, contrast=0,
                        saturation=0, hue=0)
    out, kept, cls = augment(image, obb, np.array([3, 4]), np.random.default_rng(0), cfg)
    assert cls.tolist() == [3] and np.allclose(kept, obb[:1]) and np.array_equal(out, image)


def test_random_rotation_covers_every_angle():
    cfg = AugmentConfig(scale=(1, 1), translate=0.0)
    rng = np.random.default_rng(1)
    angles = [np.degrees(np.arctan2(-m[0, 1], m[0, 0])) % 360
              for m in (random_similarity(rng, W, H, cfg) for _ in range(400))]
    assert np.histogram(angles, bins=12, range=(0, 360))[0].min() > 15


def test_photometric_keeps_the_shape_and_changes_the_values():
    image = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    out = photometric(image, np.random.default_rng(2), AugmentConfig())
    assert out.shape == image.shape and out.dtype == np.uint8 and not np.array_equal(out, image)


def test_grey_and_channel_gain_only_when_configured():
    image = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    still = dict(brightness=0, contrast=0, saturation=0, hue=0)
    greyed = photometric(image, np.random.default_rng(2), AugmentConfig(grey_prob=1.0, **still))
    assert np.array_equal(greyed[..., 0], greyed[..., 1]) and np.array_equal(greyed[..., 1],
                                                                          greyed[..., 2])
    assert np.array_equal(greyed[..., 0], cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
    flat = np.full((H, W, 3), 100, np.uint8)
    tinted = photometric(flat, np.random.default_rng(3), AugmentConfig(channel_gain=0.1, **still))
    gains = tinted.reshape(-1, 3).mean(0) / 100.0
    assert np.ptp(gains) > 0.01 and np.all((gains >= 0.69) & (gains <= 1.31)), gains
    share = np.mean([np.array_equal(*np.split(photometric(image, np.random.default_rng(s),
                                                          AugmentConfig(grey_prob=0.3))[..., :2],
                                              2, axis=-1))
                     for s in range(200)])
    assert 0.2 < share < 0.4, share


def test_paste_copies_the_part_turned_to_a_free_place_with_its_label():
    target_obb = np.array([[40.0, 40.0, 30.0, 14.0, 0.0]])
    target = painted(target_obb, [(0, 255, 0)], background=60)
    donor_obb = np.array([[50.0, 50.0, 36.0, 12.0, 1.0]])
    donor = painted(donor_obb, [(0, 0, 250)], size=(100, 100), background=200)
    out, obb, cls = paste_instances(target, target_obb, np.array([1]), donor, donor_obb,
                                    np.array([7]), np.random.default_rng(5), max_count=3)
    assert cls.tolist() == [1, 7] and len(obb) == 2
    np.testing.assert_allclose(obb[1, 2:4], donor_obb[0, 2:4])
    assert iou_matrix(obb[1:], target_obb).max() == 0.0
    assert mean_inside(out, obb[1]) == pytest.approx([0, 0, 250], abs=3)  # the part, not its
    assert mean_inside(out, obb[0]) == pytest.approx([0, 255, 0], abs=1)  # ... background
    assert (out == 200).all(-1).sum() < 10  # none of the donor's background came along
    assert (target == painted(target_obb, [(0, 255, 0)], background=60)).all()  # input intact
    again = paste_instances(target, target_obb, np.array([1]), donor, donor_obb, np.array([7]),
                            np.random.default_rng(5), max_count=3)
    assert np.array_equal(again[0], out) and np.allclose(again[1], obb)


def test_paste_skips_what_does_not_fit_and_respects_max_count():
    target = np.zeros((H, W, 3), np.uint8)
    big = np.array([[50.0, 50.0, 400.0, 20.0, 0.0]])
    out, obb, cls = paste_instances(target, np.zeros((0, 5)), np.zeros(0, np.int64),
                                    np.zeros((100, 500, 3), np.uint8), big, np.array([2]),
                                    np.random.default_rng(0), max_count=2)
    assert len(obb) == 0 and len(cls) == 0
    many = np.array([[20.0 + 25 * i, 20.0, 12.0, 8.0, 0.0] for i in range(5)])
    _, obb, cls = paste_instances(target, np.zeros((0, 5)), np.zeros(0, np.int64),
                                  painted(many, [(255, 255, 255)] * 5, size=(60, 160)), many,
                                  np.arange(5), np.random.default_rng(0), max_count=2)
    assert len(obb) == 2 and iou_matrix(obb[:1], obb[1:]).max() == 0.0


def test_augment_pastes_only_when_drawn():
    obb = np.array([[80.0, 60.0, 20.0, 10.0, 0.0]])
    image = painted(obb, [(255, 0, 0)])
    donor = (painted(obb, [(0, 0, 255)]), obb, np.array([5]))
    still = dict(rotate=False, scale=(1, 1), translate=0.0)
    off = augment(image, obb, np.array([0]), np.random.default_rng(0), AugmentConfig(**still),
                  donor)
    on = augment(image, obb, np.array([0]), np.random.default_rng(0),
                 AugmentConfig(paste_prob=1.0, **still), donor)
    assert len(off[2]) == 1 and sorted(on[2].tolist()) == [0, 5]


def test_a_donor_given_as_a_callable_is_read_only_when_a_paste_is_drawn():
    obb = np.array([[80.0, 60.0, 20.0, 10.0, 0.0]])
    image = painted(obb, [(255, 0, 0)])
    donor = (painted(obb, [(0, 0, 255)]), obb, np.array([5]))
    calls = []

    def read():
        calls.append(1)
        return donor

    for prob in (0.0, 1.0):
        cfg = AugmentConfig(paste_prob=prob)
        lazy = augment(image, obb, np.array([0]), np.random.default_rng(3), cfg, read)
        eager = augment(image, obb, np.array([0]), np.random.default_rng(3), cfg, donor)
        assert np.array_equal(lazy[0], eager[0]) and np.array_equal(lazy[1], eager[1])
        assert lazy[2].tolist() == eager[2].tolist() and len(calls) == int(prob)


@pytest.mark.parametrize("tables", [("photo",), ("clutter",), ("wood", "black")])
def test_on_table_moves_every_whole_part_onto_a_new_table(tables):
    from loop_core.augment import on_table, photo_canvas

    obb = np.array([[40.0, 40.0, 30.0, 14.0, 0.3], [110.0, 70.0, 24.0, 12.0, 2.0]])
    image = painted(obb, [(0, 255, 0), (0, 0, 250)], background=60)
    out, moved, cls = on_table(image, obb, np.array([3, 8]), np.random.default_rng(4), tables)
    assert out.shape == image.shape and sorted(cls.tolist()) == [3, 8]
    sizes = {3: obb[0, 2:4], 8: obb[1, 2:4]}
    for o, c in zip(moved, cls):  # moved and turned, not resized
        np.testing.assert_allclose(o[2:4], sizes[int(c)])
    colours = {3: (0, 255, 0), 8: (0, 0, 250)}
    for o, c in zip(moved, cls):
        assert mean_inside(out, o) == pytest.approx(colours[int(c)], abs=3)
    assert (out == image).all(-1).mean() < 0.1  # the old table is gone: a new one instead
    canvas = photo_canvas(np.random.default_rng(4), (H, W))
    assert canvas.shape == (H, W, 3) and canvas.dtype == np.uint8 and canvas.std() > 5


def test_table_canvas_draws_the_kind_and_a_new_table_each_time():
    from loop_core.augment import photo_canvas, table_canvas
    from loop_core.synth.backgrounds import make_background

    # one kind: nothing drawn for the choice, so ("photo",) is the photograph of earlier runs
    assert np.array_equal(table_canvas(np.random.default_rng(5), (H, W)),
                          photo_canvas(np.random.default_rng(5), (H, W)))
    rng = np.random.default_rng(6)
    first, second = (table_canvas(rng, (H, W), ("clutter",), (1.2, 1.2)) for _ in range(2))
    assert not np.array_equal(first, second)  # each sample its own seed
    want = make_background("clutter", _after_scale(np.random.default_rng(6)), (H, W), 1.2)
    assert np.array_equal(first, want)
    kinds = {tuple(table_canvas(np.random.default_rng(k), (8, 8), ("black", "homogeneous"))
                   .reshape(-1)[:3]) for k in range(12)}
    assert len(kinds) > 1
    with pytest.raises(ValueError, match="background_tables"):
        AugmentConfig(background_tables=("granite",))


def _after_scale(rng):
    rng.uniform(1.2, 1.2)  # the scale's draw comes first
    return rng


def _tool(size=(120, 160)):
    """A table of two colours' texture with one L-shaped part on it (its mask known): the part
    fills about half of its box, the rest of the box is table."""
    rng = np.random.default_rng(0)
    table = np.clip(rng.normal(190, 6, (*size, 3)), 0, 255).astype(np.uint8)
    table[:, ::7] = 170  # a plank pattern
    part = np.zeros(size, np.uint8)
    part[50:62, 40:120] = 1   # the handle
    part[40:72, 100:120] = 1  # the head
    image = table.copy()
    image[part > 0] = (40, 60, 170)
    obb = np.array([[80.0, 56.0, 80.0, 32.0, 0.0]])
    return image, obb, part


def test_part_mask_finds_the_silhouette_inside_the_box_not_the_table():
    from loop_core.augment import part_mask

    image, obb, part = _tool()
    x0, y0, roi = part_mask(image, obb, 0)
    mask = np.zeros(part.shape, np.uint8)
    mask[y0:y0 + roi.shape[0], x0:x0 + roi.shape[1]] = roi
    cut = mask > 127
    inter, union = (cut & (part > 0)).sum(), (cut | (part > 0)).sum()
    assert inter / union > 0.9  # the part, not its box (the box is twice the part's area)
    assert cut.sum() < 0.7 * 80 * 32
    # a part of the table's own colour cannot be told apart: no cut, the box instead
    flat = np.full_like(image, 190)
    assert part_mask(flat, obb, 0) is None


def test_a_part_cut_by_its_mask_carries_none_of_its_old_table():
    from loop_core.augment import on_table, part_mask

    image, obb, part = _tool()
    cut = part_mask(image, obb, 0)
    rng = np.random.default_rng(2)
    boxed = on_table(image, obb, np.array([1]), np.random.default_rng(2), ("black",))
    masked = on_table(image, obb, np.array([1]), rng, ("black",), mask_of=lambda j: cut)
    assert len(boxed[1]) == len(masked[1]) == 1
    # the old table is pale (about 190): cut by its box, a pale rim comes along; by its mask, not
    pale = [int(((out[0] > 150).all(-1)).sum()) for out in (boxed, masked)]
    assert pale[0] > 500 and pale[1] < 60


def test_shadow_and_light_darken_under_the_part_and_vary_the_table():
    from loop_core.augment import on_table, table_light

    image, obb, _ = _tool()
    plain = on_table(image, obb, np.array([1]), np.random.default_rng(7), ("homogeneous",))
    lit = on_table(image, obb, np.array([1]), np.random.default_rng(7), ("homogeneous",),
                   light=1.0)
    assert len(lit[1]) == 1 and lit[0].shape == image.shape and lit[0].dtype == np.uint8
    assert not np.array_equal(plain[0], lit[0])
    flat = np.full((60, 80, 3), 128, np.uint8)
    out = table_light(flat, np.random.default_rng(1))
    assert out.shape == flat.shape and out.std() > 1.0  # noise and the lamp's falloff
    # light drawn only when asked: light=0 keeps the random stream of a run without it
    again = on_table(image, obb, np.array([1]), np.random.default_rng(7), ("homogeneous",),
                     light=0.0)
    assert np.array_equal(plain[0], again[0])


def test_cut_and_table_light_are_checked():
    with pytest.raises(ValueError, match="cut"):
        AugmentConfig(cut="silhouette")
    with pytest.raises(ValueError, match="table_light"):
        AugmentConfig(table_light=1.5)


# -- a model trained with the parts moved onto other tables finds them on another (issue 36) ------

NAME = "fcos_tiny_transfer"


SIZE = (160, 120)


MOVED = {"background_prob": 0.6, "cut": "mask", "table_light": 0.5,
         "background_tables": ("photo", "clutter", "wood", "black")}


def table_scene(root: Path, name: str, table: str, frames: int, seed: int) -> Scene:
    """``frames`` frames of a plate and a tile (the toy parts, a heading notch each) on a pale
    plain table (``table="pale"``) or a generated wood table (``"wood"``)."""
    rng = np.random.default_rng(seed)
    w, h = SIZE
    out = []
    for i in range(frames):
        if table == "pale":
            image = np.clip(rng.normal(228, 4, (h, w, 3)), 0, 255).astype(np.uint8)
        else:
            image = make_background("wood", rng, (h, w), 1.0)
        out.append(toy_frame(root, name, i, image, rng, (45, 60), (115, 60), (8, 15)))
    return Scene(name, out, {"split": "train"})


@pytest.fixture(scope="module")
def two_tables(tmp_path_factory):
    root = tmp_path_factory.mktemp("tables")
    dataset = Dataset(toy_classes("pair"), [table_scene(root, "pale", "pale", 24, 0),
                                table_scene(root, "wood", "wood", 12, 1)], root, "two_tables")
    native.write_dataset(dataset)
    register_fcos_tiny(NAME)
    return dataset


def recall_on_the_other_table(dataset: Dataset, out: Path, augment: dict) -> float:
    """Train on the pale table's frames only; the recall at score 0.3 on the wood table's."""
    codec, wrapper, meta = fcos_tiny_setup(dataset, NAME, 30.0)
    torch.manual_seed(0)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    cfg = TrainConfig(epochs=60, freeze_backbone_epochs=0, batch_size=4, val_fraction=0.2,
                      val_max_frames=4, augment=augment)
    fit(model, wrapper, dataset.subset(["pale"]), cfg, out, meta, seed=0, progress=False,
        log=lambda *_: None)
    frames = dataset.scene("wood").frames
    preds = predict_oriented(model, wrapper, [read_image(dataset.image_path(f)) for f in frames])
    result = evaluate([{"obb": f.obb, "cls": f.cls} for f in frames], preds, 2,
                      score_threshold=0.3)
    return float(result["groups"]["global"]["recall"])


@pytest.mark.slow
def test_a_model_trained_on_one_table_finds_the_parts_on_another(two_tables, tmp_path):
    moved = recall_on_the_other_table(two_tables, tmp_path / "moved", MOVED)
    alone = recall_on_the_other_table(two_tables, tmp_path / "alone", {})
    assert moved >= 0.8, f"recall on the unseen table {moved:.2f}"
    assert moved >= alone + 0.15, f"moved onto other tables {moved:.2f}, the one table {alone:.2f}"


def test_background_prob_auto_follows_the_training_scenes():
    """``auto``: most samples moved with one scene (one video of one table), fewer with several
    (real tables of their own); a number is kept as given, and checked."""
    from loop_core.augment import AUTO_BACKGROUND_PROB, augment_config

    one = augment_config({"background_prob": "auto", "cut": "mask"}, scenes=1)
    several = augment_config({"background_prob": "auto"}, scenes=3)
    assert one.background_prob == AUTO_BACKGROUND_PROB["one scene"] == 0.6 and one.cut == "mask"
    assert several.background_prob == AUTO_BACKGROUND_PROB["several scenes"] == 0.3
    assert augment_config({"background_prob": 0.45}, scenes=1).background_prob == 0.45
    assert augment_config(None, scenes=2) == AugmentConfig()
    with pytest.raises(ValueError, match="background_prob"):
        AugmentConfig(background_prob="auto")  # resolved by augment_config, never stored
    with pytest.raises(ValueError, match="background_prob"):
        augment_config({"background_prob": 1.2}, scenes=1)

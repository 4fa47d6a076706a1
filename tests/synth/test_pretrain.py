"""The pretraining corpus (loop_core.synth.random_parts, loop_core.pretraining): exact
boxes, a head/tail cue in every family, frames that depend on (seed, index) only, a resumable write."""

import numpy as np
import pytest

from loop_core.pretraining import classes, corpus_frame, write_corpus
from loop_core.synth.random_parts import FAMILIES, random_sprite


@pytest.mark.parametrize("family", range(len(FAMILIES)))
def test_every_family_fills_its_box_and_has_a_head_and_a_tail(family):
    rng = np.random.default_rng(family)
    for _ in range(10):
        bgr, mask, obb = random_sprite(rng, family, float(rng.uniform(40, 200)))
        assert bgr.shape[:2] == mask.shape and bgr.dtype == np.uint8
        ys, xs = np.nonzero(mask > 127)
        cx, cy, w, h, theta = obb
        assert theta == 0.0 and w >= h * 0.95
        # the silhouette touches all four sides of its box (within a pixel of anti-aliasing)
        assert abs(xs.min() - (cx - w / 2)) <= 1.0 and abs(xs.max() + 1 - (cx + w / 2)) <= 1.0
        assert abs(ys.min() - (cy - h / 2)) <= 1.0 and abs(ys.max() + 1 - (cy + h / 2)) <= 1.0
        # the half turn is another shape: the heading can be told from the silhouette
        x0, x1 = int(round(cx - w / 2)), int(round(cx + w / 2))
        y0, y1 = int(round(cy - h / 2)), int(round(cy + h / 2))
        box = mask[y0:y1, x0:x1] > 127
        turned = box[::-1, ::-1]
        iou = (box & turned).sum() / max((box | turned).sum(), 1)
        assert iou < 0.97, (FAMILIES[family], iou)


def test_a_frame_depends_only_on_seed_and_index():
    from loop_core.geometry import overlap_matrix

    a_img, a_obb, a_cls = corpus_frame(3, 5, (320, 240))
    b_img, b_obb, b_cls = corpus_frame(3, 5, (320, 240))
    c_img, _, _ = corpus_frame(3, 6, (320, 240))
    assert np.array_equal(a_img, b_img) and np.array_equal(a_obb, b_obb)
    assert np.array_equal(a_cls, b_cls) and not np.array_equal(a_img, c_img)
    assert a_img.shape == (240, 320, 3) and len(a_obb) >= 1
    assert set(a_cls.tolist()) <= set(range(len(FAMILIES)))
    x, y = a_obb[:, 0], a_obb[:, 1]
    assert (x > 0).all() and (x < 320).all() and (y > 0).all() and (y < 240).all()
    o = overlap_matrix(a_obb, a_obb)
    np.fill_diagonal(o, False)
    assert not o.any()


def test_the_class_table_is_one_oriented_class_per_family():
    table = classes()
    assert [c.name for c in table] == list(FAMILIES)
    assert all(c.symmetry == 1 and c.ratio >= 1 for c in table)


def test_the_corpus_is_a_native_dataset_and_a_killed_write_resumes(tmp_path):
    from loop_core.data.formats.native import read_dataset

    root = tmp_path / "corpus"
    write_corpus(root, frames=5, seed=1, scene_size=3, size=(160, 120), progress=False)
    ds = read_dataset(root)
    assert [s.name for s in ds.scenes] == ["corpus_000", "corpus_001"]
    assert [len(s) for s in ds.scenes] == [3, 2]
    assert all(s.meta["split"] == "train" for s in ds.scenes)
    frames = [f for s in ds.scenes for f in s.frames]
    kept = root / frames[0].image
    before = kept.stat().st_mtime_ns
    lost = root / frames[3].image
    lost.unlink()  # as a kill between the image and its labels leaves it
    write_corpus(root, frames=5, seed=1, scene_size=3, size=(160, 120), progress=False)
    again = [f for s in read_dataset(root).scenes for f in s.frames]
    assert lost.is_file() and kept.stat().st_mtime_ns == before
    for f, g in zip(frames, again):
        assert np.allclose(f.obb, g.obb) and np.array_equal(f.cls, g.cls)

"""The shared handcrafted-baseline pipeline as pure functions (loop_features.pipeline)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from loop_features import pipeline as fp
from loop_core.data.model import ClassInfo, Dataset, Frame, Scene
from loop_core.geometry import angle_difference


def _rand_pose(rng, scale=1.0):
    phi = rng.uniform(0, 2 * np.pi)
    return fp.pose_matrix(phi, scale, rng.uniform(-200, 200, 2)), phi


def test_pose_matrix_roundtrip():
    m = fp.pose_matrix(5.9, 1.1, (3.0, -4.0))
    phi, s, t = fp.pose_params(m)
    assert phi == pytest.approx(5.9) and s == pytest.approx(1.1)
    np.testing.assert_allclose(t, [3, -4])


def test_fit_rigid_exact_rigid_and_clamped_scale():
    rng = np.random.default_rng(1)
    src = rng.uniform(0, 100, (12, 2))
    truth, phi = _rand_pose(rng)
    dst = fp.apply_pose(truth, src)
    np.testing.assert_allclose(fp.fit_rigid(src, dst), truth, atol=1e-9)
    # A 1.5x scaling seen through a rigid fit keeps scale 1; a free fit clamps to the range.
    big = fp.apply_pose(fp.pose_matrix(phi, 1.5, (0, 0)), src)
    assert fp.pose_params(fp.fit_rigid(src, big))[1] == pytest.approx(1.0)
    assert fp.pose_params(fp.fit_rigid(src, big, True, (0.8, 1.25)))[1] == pytest.approx(1.25)
    assert fp.pose_params(fp.fit_rigid(src, big, True, (0.5, 2.0)))[1] == pytest.approx(1.5)


def test_ransac_rigid_recovers_pose_with_outliers():
    rng = np.random.default_rng(2)
    n = 60
    src = rng.uniform(0, 200, (n, 2))
    truth, phi = _rand_pose(rng, 1.1)
    dst = fp.apply_pose(truth, src) + rng.normal(0, 0.3, (n, 2))
    src_ang = rng.uniform(0, 2 * np.pi, n)
    dst_ang = src_ang + phi
    outliers = rng.random(n) < 0.4
    dst[outliers] = rng.uniform(-300, 500, (outliers.sum(), 2))
    pose, mask = fp.ransac_rigid(src, dst, src_ang, dst_ang, threshold=2.0, iterations=300,
                                 estimate_scale=True, scale_range=(0.8, 1.25), rng=rng)
    assert pose is not None
    np.testing.assert_array_equal(mask, ~outliers)
    p_phi, p_s, p_t = fp.pose_params(pose)
    assert angle_difference(p_phi, phi) < np.deg2rad(0.5)
    assert p_s == pytest.approx(1.1, abs=0.01)
    np.testing.assert_allclose(p_t, truth[:, 2], atol=1.0)


def test_ransac_angle_check_rejects_inconsistent_orientation():
    rng = np.random.default_rng(3)
    src = rng.uniform(0, 100, (20, 2))
    truth, phi = _rand_pose(rng)
    dst = fp.apply_pose(truth, src)
    ang = np.zeros(20)
    wrong = ang + phi + np.pi / 2  # positions agree, orientations all disagree by 90 degrees
    pose, mask = fp.ransac_rigid(src, dst, ang, wrong, threshold=2.0)
    assert pose is None and not mask.any()
    pose, mask = fp.ransac_rigid(src, dst, ang, ang + phi, threshold=2.0)
    assert mask.all()


def test_ransac_needs_two_points_and_rejects_scale_out_of_range():
    pose, mask = fp.ransac_rigid(np.zeros((1, 2)), np.zeros((1, 2)))
    assert pose is None and mask.shape == (1,)
    src = np.array([[0.0, 0], [10, 0], [0, 10], [10, 10]])
    pose, _ = fp.ransac_rigid(src, 3 * src, estimate_scale=True, scale_range=(0.8, 1.25))
    assert pose is None


def test_match_poses_agree_for_a_consistent_object():
    rng = np.random.default_rng(4)
    truth, phi = _rand_pose(rng, 0.9)
    model_pts = rng.uniform(0, 80, (10, 2))
    centre_m = np.array([40.0, 30.0])
    model_ang, model_scale = rng.uniform(0, 6, 10), rng.uniform(2, 9, 10)
    centre, rot, scale = fp.match_poses(fp.apply_pose(truth, model_pts), model_ang + phi,
                                        model_scale * 0.9, model_pts, model_ang, model_scale,
                                        np.tile(centre_m, (10, 1)))
    np.testing.assert_allclose(centre, np.tile(fp.apply_pose(truth, centre_m[None]), (10, 1)))
    assert np.all(angle_difference(rot, phi) < 1e-9)
    np.testing.assert_allclose(scale, 0.9)


def test_hough_clusters_separate_objects_and_wrap_the_angle():
    rng = np.random.default_rng(5)
    a = np.column_stack([rng.normal(100, 2, 8), rng.normal(100, 2, 8)])
    b = np.column_stack([rng.normal(300, 2, 6), rng.normal(120, 2, 6)])
    noise = rng.uniform(0, 640, (20, 2))
    centre = np.concatenate([a, b, noise])
    # object a straddles 0 / 2pi: 359 and 1 degree votes must meet
    rot = np.concatenate([np.deg2rad(rng.choice([359.0, 1.0], 8)), np.full(6, 2.0),
                          rng.uniform(0, 2 * np.pi, 20)])
    tpl = np.concatenate([np.zeros(14, int), rng.integers(0, 3, 20)])
    clusters = fp.hough_clusters(tpl, centre, rot, np.ones(34), np.full(34, 40.0),
                                 np.deg2rad(30), None, min_votes=4)
    assert set(clusters[0]) == set(range(8))
    assert any(set(c) == set(range(8, 14)) for c in clusters)
    assert all(len(c) >= 4 for c in clusters)
    assert all(not (set(c) & set(range(8))) or set(c) <= set(range(8)) | set(range(14, 34))
               for c in clusters)
    # another template never shares a bin
    tpl2 = tpl.copy()
    tpl2[:4] = 7
    clusters = fp.hough_clusters(tpl2, centre, rot, np.ones(34), np.full(34, 40.0),
                                 np.deg2rad(30), None, min_votes=5)
    assert not any(set(c) >= set(range(8)) for c in clusters)


def test_hough_scale_dimension_splits_scales():
    centre = np.full((10, 2), 50.0)
    scale = np.array([1.0] * 5 + [4.0] * 5)
    clusters = fp.hough_clusters(np.zeros(10, int), centre, np.zeros(10), scale,
                                 np.full(10, 20.0), np.deg2rad(30), 1.0, min_votes=3)
    assert {frozenset(c) for c in clusters} == {frozenset(range(5)), frozenset(range(5, 10))}


def test_ratio_match_across_classes():
    model = np.array([[0, 0], [0.1, 0], [10, 0], [0, 10]], np.float32)
    group = np.array([0, 0, 1, 1])
    query = np.array([[0.05, 0], [5, 0.0], [10, 0.5]], np.float32)
    qi, mi = fp.ratio_match(query, model, group, ratio=0.8, knn=4, max_per_query=2)
    pairs = set(zip(qi.tolist(), mi.tolist()))
    # query 0: two views of class 0, both kept; query 1 is ambiguous between classes: dropped
    assert pairs == {(0, 0), (0, 1), (2, 2)}
    qi, mi = fp.ratio_match(query, model, group, ratio=0.8, knn=4, max_per_query=1)
    assert set(zip(qi.tolist(), mi.tolist())) == {(0, 0), (2, 2)}
    assert fp.ratio_match(query[:0], model, group)[0].shape == (0,)


def _arrow_image():
    img = np.full((240, 320, 3), 30, np.uint8)
    cv2.rectangle(img, (100, 100), (219, 139), (200, 200, 200), -1)
    cv2.fillConvexPoly(img, np.array([[200, 100], [219, 119], [200, 139]]), (0, 0, 255))
    return img


def test_canonical_crop_puts_heading_along_x():
    img = _arrow_image()
    crop0, box0, mask0 = fp.canonical_crop(img, [160, 120, 120, 40, 0.0], 5)
    assert crop0.shape == (50, 130, 3) and box0[4] == 0 and mask0.max() == 255
    # the same part turned by 120 degrees (clockwise on screen) and cut at its OBB
    m = cv2.getRotationMatrix2D((160, 120), -120, 1.0)
    turned = cv2.warpAffine(img, m, (320, 240), flags=cv2.INTER_LINEAR)
    crop1, _, _ = fp.canonical_crop(turned, [160, 120, 120, 40, np.deg2rad(120)], 5)
    diff = np.abs(crop0[8:-8, 8:-8].astype(int) - crop1[8:-8, 8:-8].astype(int))
    assert np.median(diff) < 3
    assert crop1[25, 115, 0] < 60 and crop1[25, 15, 0] > 150  # red tip (no blue) on the +x side


def test_refine_point_to_line_recovers_from_a_perturbed_pose():
    rng = np.random.default_rng(6)
    seg = rng.uniform(0, 150, (25, 2, 2))
    truth = fp.pose_matrix(1.0, 1.0, (40.0, 20.0))
    scene = fp.apply_pose(truth, seg.reshape(-1, 2)).reshape(-1, 2, 2)
    # scene segments are fragments: shorten them along their own line
    d = scene[:, 1] - scene[:, 0]
    scene = np.stack([scene[:, 0] + 0.2 * d, scene[:, 1] - 0.1 * d], 1)
    start = fp.pose_matrix(1.03, 1.0, (43.0, 17.5))
    out = fp.refine_point_to_line(start, seg, scene, iterations=20)
    phi, _, t = fp.pose_params(out)
    assert abs(phi - 1.0) < 1e-3
    np.testing.assert_allclose(t, [40, 20], atol=0.5)


def test_the_pipelines_nms_keeps_best_of_overlaps():
    from loop_core.geometry import greedy_nms

    obb = np.array([[50, 50, 40, 20, 0], [52, 50, 40, 20, 0.1], [200, 50, 40, 20, 0]], float)
    keep, _ = greedy_nms(obb, np.array([0.5, 0.9, 0.1]), 0.3)
    assert keep.tolist() == [1, 2]
    assert greedy_nms(np.zeros((0, 5)), np.zeros(0), 0.3)[0].shape == (0,)


class _CornerExtractor:
    """A tiny test extractor: Shi-Tomasi corners described by a raw normalised patch."""

    has_scale = False
    descriptor_size = 49

    def __call__(self, image, mask=None):
        gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        pts = cv2.goodFeaturesToTrack(gray, 200, 0.01, 5, mask=mask)
        pts = np.zeros((0, 2)) if pts is None else pts.reshape(-1, 2).astype(np.float64)
        pad = cv2.copyMakeBorder(gray, 3, 3, 3, 3, cv2.BORDER_REFLECT).astype(np.float32)
        ij = np.round(pts).astype(int)
        desc = np.stack([pad[y:y + 7, x:x + 7].ravel() for x, y in ij]) if len(ij) else \
            np.zeros((0, 49))
        desc = desc - desc.mean(1, keepdims=True) if len(desc) else desc
        return fp.Features(pts, np.zeros(len(pts)), np.ones(len(pts)), desc)


def _tiny_dataset(tmp_path, split="train"):
    img = _arrow_image()
    cv2.imwrite(str(tmp_path / "f0.png"), img)
    frame = Frame("f0.png", 320, 240, np.array([[160, 120, 120, 40, 0.0]]), np.array([0]))
    return Dataset([ClassInfo("arrow", 3.0)], [Scene("s0", [frame], {"split": split})], tmp_path)


def test_templates_save_load_roundtrip(tmp_path):
    ds = _tiny_dataset(tmp_path)
    t = fp.build_templates(ds, _CornerExtractor(), progress=False)
    assert t.num_templates == 1 and len(t.features) > 3 and t.template_cls.tolist() == [0]
    np.testing.assert_allclose(t.template_box[0, 2:], [120, 40, 0])
    t.save(tmp_path / "m" / "tpl.npz")
    u = fp.Templates.load(tmp_path / "m" / "tpl.npz")
    np.testing.assert_array_equal(u.features.descriptors, t.features.descriptors)
    np.testing.assert_array_equal(u.owner, t.owner)
    assert u.source == t.source and u.has_scale is False and u.num_classes == 1
    with pytest.raises(FileNotFoundError, match="fit"):
        fp.Templates.load(tmp_path / "missing.npz")


def test_select_views_errors_name_the_fix(tmp_path):
    ds = _tiny_dataset(tmp_path, split="simple")
    with pytest.raises(ValueError, match="fit_splits"):
        fp.select_views(ds, 1, ["train"], 0.99)
    ds.scenes[0].meta["split"] = "train"
    ds.scenes[0].frames[0].visibility[:] = 0.7
    with pytest.warns(UserWarning, match="70% visible"):
        assert len(fp.select_views(ds, 1, ["train"], 0.99)) == 1
    ds.scenes[0].frames[0].visibility[:] = 0.3
    with pytest.raises(ValueError, match="half visible"):
        fp.select_views(ds, 1, ["train"], 0.99)


def test_select_views_alternates_scenes_and_skips_overlaps(tmp_path):
    img = _arrow_image()
    cv2.imwrite(str(tmp_path / "f0.png"), img)
    box = np.array([[160, 120, 120, 40, 0.0]])
    overlapping = np.array([[160, 120, 120, 40, 0.0], [170, 125, 60, 30, 0.5]])
    scenes = [Scene(f"s{k}", [Frame("f0.png", 320, 240, box, [0])],
                    {"split": "train", "background": bg})
              for k, bg in enumerate(["wood", "wood", "black"])]
    scenes.append(Scene("occl", [Frame("f0.png", 320, 240, overlapping, [0, 0])],
                        {"split": "train", "background": "clutter"}))
    ds = Dataset([ClassInfo("arrow", 3.0)], scenes, tmp_path)
    views = fp.select_views(ds, 3, ["train"], 0.99)
    frames = [v[1] for v in views]
    # one view per scene, families alternating (wood, black, then wood again); occluded skipped
    assert [next(s.name for s in scenes if s.frames[0] is f) for f in frames] == ["s0", "s2", "s1"]


def test_detector_protocol_errors(tmp_path):
    det = fp.FeatureDetector(1, None, _CornerExtractor())
    with pytest.raises(RuntimeError, match="fit"):
        det.predict([np.zeros((10, 10, 3), np.uint8)])
    det.fit(_tiny_dataset(tmp_path))
    with pytest.raises(ValueError, match="uint8"):
        det.predict([np.zeros((10, 10), np.float32)])
    with pytest.raises(ValueError, match="classes"):
        fp.FeatureDetector(3, None, _CornerExtractor()).fit(_tiny_dataset(tmp_path))
    with pytest.raises(ValueError, match="ratio"):
        fp.resolve_config({"ratio": 1.5})


def test_detect_on_the_training_image_finds_the_part(tmp_path):
    det = fp.FeatureDetector(1, {"min_inliers": 4}, _CornerExtractor()).fit(_tiny_dataset(tmp_path))
    # the toy extractor is not rotation invariant: a pure shift (SIFT and BOLD tests turn parts)
    m = np.array([[1.0, 0, 15], [0, 1, -10]])
    moved = cv2.warpAffine(_arrow_image(), m, (320, 240), borderValue=(30, 30, 30))
    pred = det.predict([moved, np.full((240, 320, 3), 30, np.uint8)])
    assert len(pred[0]["obb"]) == 1 and len(pred[1]["obb"]) == 0
    best = pred[0]["obb"][0]
    np.testing.assert_allclose(best[:4], [175, 110, 120, 40], atol=1.0)
    assert np.rad2deg(angle_difference(best[4], 0.0)) < 1.0
    pred = pred[0]
    assert 0 < pred["score"].max() <= 1 and pred["cls"].dtype == np.int64


def test_baseline_pipeline_refuses_none_instead_of_replacing_it():
    assert fp.resolve_config({"ratio": 0.7})["ratio"] == 0.7
    with pytest.raises(ValueError, match="ratio=None"):
        fp.resolve_config({**fp.DEFAULTS, "ratio": None})
    with pytest.raises(ValueError, match="baseline.knn='eight'"):
        fp.resolve_config({"knn": "eight"})

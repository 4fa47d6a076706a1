"""The generator's ground truth is exact: parts rendered alone match their OBBs and silhouettes."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from loop_core.geometry import obb_to_corners
from loop_core.synth import CLASSES, PARTS, Camera, Layout, make_layout, part_sprite, render_view
from loop_core.synth.camera import rotate_and_lift
from loop_core.synth.parts import fill_ratio
from loop_core.synth.render import _pose_matrix, warp

BG1 = np.full((64, 64, 3), (255, 0, 255), np.uint8)
BG2 = np.full((64, 64, 3), (0, 255, 0), np.uint8)
CAMS = [(yaw, scale) for yaw in (0.37, 2.1, 4.4) for scale in (0.8, 1.25)]


def _polygon_mask(corners: np.ndarray, shape) -> np.ndarray:
    """Pixels whose centres (continuous convention: ``i + 0.5``) lie inside a polygon."""
    from matplotlib.path import Path

    x0, y0 = np.clip(np.floor(corners.min(0)).astype(int) - 1, 0, None)
    x1, y1 = np.minimum(np.ceil(corners.max(0)).astype(int) + 1, [shape[1], shape[0]])
    ys, xs = np.mgrid[y0:y1, x0:x1]
    centres = np.column_stack([xs.ravel() + 0.5, ys.ravel() + 0.5])
    mask = np.zeros(shape, bool)
    mask[y0:y1, x0:x1] = Path(corners).contains_points(centres).reshape(xs.shape)
    return mask


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _alpha(layout, cam):
    """The rendered part's coverage, measured from two renders over different plain colours."""
    i1, obb, vis = render_view(layout, cam, BG1, shadow=None)
    i2, obb2, _ = render_view(layout, cam, BG2, shadow=None)
    np.testing.assert_array_equal(obb, obb2)
    diff = np.abs(i1.astype(float) - i2.astype(float)).sum(2) / np.abs(
        BG1[0, 0].astype(float) - BG2[0, 0]).sum()
    return 1.0 - np.clip(diff, 0, 1), obb, vis, i1


@pytest.mark.parametrize("k", range(len(PARTS)), ids=[p.name for p in PARTS])
def test_part_alone_matches_its_ground_truth(k):
    design = PARTS[k]
    layout = Layout([k], [[3.0, -2.0, 0.9]])
    for yaw, scale in CAMS:
        cam = Camera.nominal(640, 480, height_mm=480 / scale, yaw=yaw, x_mm=4.0, y_mm=1.5)
        alpha, obb, vis, _ = _alpha(layout, cam)
        mask = alpha > 0.5
        assert vis[0] == 1.0
        # size and heading follow the camera exactly
        px_mm = 600 / (480 / scale)
        np.testing.assert_allclose(obb[0, 2:4], [design.w_mm * px_mm, design.h_mm * px_mm], rtol=1e-9)
        assert np.isclose(obb[0, 4], (0.9 - yaw) % (2 * np.pi))
        # 1) the mask against the OBB polygon: the IoU a perfect mask reaches is the part's fill
        iou_box = _iou(mask, _polygon_mask(obb_to_corners(obb)[0], mask.shape))
        fill = fill_ratio(k)
        assert abs(iou_box - fill) < 0.03, (design.name, iou_box, fill)
        if fill >= 0.96:  # the near-rectangular parts
            assert iou_box >= 0.95
        # 2) the OBB is the mask's tight box along the ground-truth heading
        ys, xs = np.nonzero(mask)
        pts = np.column_stack([xs + 0.5, ys + 0.5]) - obb[0, :2]
        u = np.array([np.cos(obb[0, 4]), np.sin(obb[0, 4])])
        v = np.array([-u[1], u[0]])
        a, b = pts @ u, pts @ v
        tight = np.array([[obb[0, 0] + u[0] * (a.max() + a.min()) / 2 + v[0] * (b.max() + b.min()) / 2,
                           obb[0, 1] + u[1] * (a.max() + a.min()) / 2 + v[1] * (b.max() + b.min()) / 2,
                           a.max() - a.min() + 0.5, b.max() - b.min() + 0.5, obb[0, 4]]])
        p_gt = shapely.Polygon(obb_to_corners(obb)[0])
        p_mask = shapely.Polygon(obb_to_corners(tight)[0])
        assert p_gt.intersection(p_mask).area / p_gt.union(p_mask).area >= 0.95
        # 3) the silhouette drawn at the ground-truth pose (heading included) is the rendered one
        s = part_sprite(k, 4.0)
        scale_px = obb[0, 2] / design.w_mm
        m = _pose_matrix(obb[0, 0], obb[0, 1], obb[0, 4]) @ np.diag([scale_px, scale_px, 1.0]) \
            @ s.sprite_to_part()
        ref = warp(np.ascontiguousarray(s.rgba[..., 3]), m, (640, 480)) / 255.0 > 0.5
        assert _iou(mask, ref) >= 0.95, (design.name, yaw, scale)


def test_heading_is_not_flipped():
    """The rendered colours match the sprite drawn at the ground truth, not at a half turn."""
    for k in range(len(PARTS)):
        layout = Layout([k], [[0.0, 0.0, 1.3]])
        cam = Camera.nominal(640, 480, yaw=0.4)
        _, obb, _, img = _alpha(layout, cam)
        s = part_sprite(k, 4.0)
        scale_px = obb[0, 2] / PARTS[k].w_mm
        errs = []
        for turn in (0.0, np.pi):
            m = _pose_matrix(obb[0, 0], obb[0, 1], obb[0, 4] + turn) @ np.diag(
                [scale_px, scale_px, 1.0]) @ s.sprite_to_part()
            rgba = warp(s.rgba, m, (640, 480))
            a = rgba[..., 3:] / 255.0
            ref = BG1.mean(axis=(0, 1)) * (1 - a) + rgba[..., :3]
            errs.append(np.abs(ref - img).mean())
        assert errs[0] < errs[1], (PARTS[k].name, errs)


def test_class_table():
    assert [c.name for c in CLASSES] == [
        "artifact_black", "artifact_metal", "artifact_orange", "artifact_white", "clip",
        "screwdriver", "battery_black", "battery_green", "box_brown", "box_yellow", "glue",
        "pendrive"]
    assert [c.textured for c in CLASSES] == [False] * 6 + [True] * 6
    assert all(c.symmetry == 1 for c in CLASSES)  # box_brown, artifact_orange: nearly, not truly
    for c, p in zip(CLASSES, PARTS):
        assert c.ratio == pytest.approx(p.w_mm / p.h_mm)
        assert 60 <= p.w_mm * 1.25 <= 150  # longer side in px at 640x480, nominal height


def test_visibility_at_the_border():
    k = [p.name for p in PARTS].index("box_yellow")
    cam = Camera.nominal(640, 480)
    px_mm = cam.scale()
    # the part's centre on the image's left edge: half of it is out of view
    half_out = cam.with_pose(x_mm=cam.cx / px_mm)
    _, obb, vis = render_view(Layout([k], [[0.0, 0.0, 0.0]]), half_out, "homogeneous")
    assert abs(obb[0, 0]) < 1e-9
    assert vis[0] == pytest.approx(0.5, abs=0.02)
    gone = cam.with_pose(x_mm=cam.cx / px_mm + 200)
    assert render_view(Layout([k], [[0.0, 0.0, 0.0]]), gone, "homogeneous")[2][0] == 0.0
    # at any angle the visible fraction of a (box-shaped) part is its box's area inside the image
    image = shapely.box(0, 0, 640, 480)
    for psi in (0.3, 1.1, 2.5):
        lay = Layout([k], [[-cam.cx / px_mm + 10, 20.0, psi]])
        _, obb, vis = render_view(lay, cam, "homogeneous")
        poly = shapely.Polygon(obb_to_corners(obb)[0])
        assert vis[0] == pytest.approx(poly.intersection(image).area / poly.area, abs=0.02)


def test_layout_has_no_overlap_and_stays_in_region():
    rng = np.random.default_rng(3)
    for _ in range(5):
        lay = make_layout(rng, region_mm=(480, 360), min_gap_mm=8)
        polys = [shapely.Polygon(c) for c in obb_to_corners(lay.obb_mm())]
        region = shapely.box(-240, -180, 240, 180).buffer(1e-6)
        assert all(region.contains(p) for p in polys)
        for i in range(len(polys)):
            for j in range(i + 1, len(polys)):
                assert polys[i].distance(polys[j]) >= 8 - 1e-6
    with pytest.raises(ValueError, match="enlarge region_mm"):
        make_layout(rng, region_mm=(150, 150), max_tries=50)


def test_rotate_and_lift_path():
    rng = np.random.default_rng(0)
    cam = Camera.nominal()
    path = rotate_and_lift(rng, 200, cam)
    assert abs(path.yaw[-1] - path.yaw[0]) >= 2 * np.pi * 0.95  # (about) every heading appears
    scale = cam.height_mm / path.height_mm
    assert scale.min() >= 0.8 - 1e-9 and scale.max() <= 1.25 + 1e-9
    assert scale.min() < 0.85 and scale.max() > 1.18
    step = np.abs(np.diff(path.yaw))
    assert step.max() < np.radians(5)  # smooth enough for frame-to-frame matching


def test_tilt_and_heights_keep_ground_truth_consistent():
    k = [p.name for p in PARTS].index("box_brown")
    base = Camera.nominal(640, 480)
    # a part 30 mm high looks bigger (nearer the camera) and moves with parallax
    lay = Layout([k], [[50.0, 30.0, 0.2]], heights=[30.0])
    _, obb, _ = render_view(lay, base, "homogeneous")
    assert obb[0, 2] == pytest.approx(PARTS[k].w_mm * 600 / (480 - 30))
    assert obb[0, 0] == pytest.approx(320 + 50 * 600 / (480 - 30))
    # under tilt the box is the best-fit rectangle of the projected corners; the mask still fits
    tilted = base.with_pose(tilt=(np.radians(8), np.radians(-5)))
    alpha, obb, vis, _ = _alpha(Layout([k], [[10.0, -5.0, 0.7]]), tilted)
    mask = alpha > 0.5
    assert _iou(mask, _polygon_mask(obb_to_corners(obb)[0], mask.shape)) > 0.9


def test_packaged_photographs_read_without_skimage_io_are_skimage_s_own_pixels():
    """The generator reads skimage.data's files with Pillow (no skimage.io / SciPy import in the
    workers): every photograph must be exactly what skimage.data returns."""
    import skimage.data

    from loop_core.synth import textures

    for name in textures.SKIMAGE_PHOTOS:
        fast = textures._skimage_file(name)
        assert fast is not None, name
        ref = getattr(skimage.data, name)()
        assert fast.dtype == ref.dtype and fast.shape == ref.shape, name
        np.testing.assert_array_equal(fast, ref, err_msg=name)

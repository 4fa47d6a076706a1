"""The realism effects (``synth.realism``): each changes what it should with the heading, the
camera or the instance, and nothing else; the ground truth stays the exact OBB of the top face."""

from __future__ import annotations

import json

import numpy as np
import pytest

from loop_core.geometry import obb_to_corners
from loop_core.synth import Camera, Layout, SynthParams, Table, build_scene, plan_scenes
from loop_core.synth.parts import PARTS, part_index, part_sprite
from loop_core.synth.realism import (RealismConfig, defocus_sigma_px, make_appearance,
                                     shadow_offset_mm, specular_maps, thickness_mm)

GLUE, BOX = part_index("glue"), part_index("box_yellow")
ALL_ON = dict(lighting=1.0, relief=1.0, instance=1.0, defocus=6.0, vignetting=0.15)
GREY = np.full((8, 8, 3), 128, np.uint8)


def _scene(frames=4, family="wood", **realism):
    p = SynthParams(frames=frames, scenes={family: 1}, held_out={},
                    realism=RealismConfig(**realism))
    return build_scene(plan_scenes(p)[0], p)


def _table(layout, r=1.6, **realism):
    return Table(layout, GREY, r, (-300, -250, 300, 250), shadow=None,
                 realism=RealismConfig(**realism) if realism else None)


def _inside(sprite, erode=3):
    import cv2

    a = (sprite.rgba[..., 3] > 254).astype(np.uint8)
    return cv2.erode(a, np.ones((2 * erode + 1,) * 2, np.uint8)) > 0


# -- off ---------------------------------------------------------------------------------------

def test_all_off_is_the_plain_renderer():
    cfg = RealismConfig()
    assert not cfg.active
    table = _table(Layout([GLUE], [[0, 0, 0.3]]), lighting=0.0)
    assert table.realism is None and table.apps is None
    # the demo and paper presets switch every effect on
    from loop_core.synth.presets import preset_params

    for preset in ("demo", "paper"):
        p = preset_params(preset)
        assert min(p.realism.lighting, p.realism.relief, p.realism.instance,
                   p.realism.defocus, p.realism.vignetting) > 0
    assert preset_params("paper").frames == 477


def test_bad_strengths_name_the_key():
    with pytest.raises(ValueError, match="realism.print_offset"):
        SynthParams.from_dict({"realism": {"print_offset": 0.1}})
    with pytest.raises(ValueError, match="realism.lighting"):
        SynthParams.from_dict({"realism": {"lighting": -1}})
    with pytest.raises(ValueError, match="unknown synth.realism keys"):
        SynthParams.from_dict({"realism": {"shine": 1}})


# -- lighting ----------------------------------------------------------------------------------

def test_lighting_shading_turns_with_the_heading_and_keeps_the_silhouette():
    cfg = RealismConfig(lighting=1.0)
    r = 4.0
    a0 = make_appearance(GLUE, r, 0.0, (0, 0), cfg, None)
    a1 = make_appearance(GLUE, r, np.pi / 2, (0, 0), cfg, None)
    a2 = make_appearance(GLUE, r, 2 * np.pi, (0, 0), cfg, None)
    plain = part_sprite(GLUE, r)
    # the silhouette (alpha) never changes: lighting only shades the top face
    for a in (a0, a1):
        np.testing.assert_array_equal(a.sprite.rgba[..., 3], plain.rgba[..., 3])
    inside = _inside(plain)
    diff = np.abs(a0.sprite.rgba[..., :3] - a1.sprite.rgba[..., :3]).max(2)[inside]
    assert np.percentile(diff, 90) > 8  # a quarter turn relative to the lamp: other shading
    np.testing.assert_allclose(a0.sprite.rgba, a2.sprite.rgba, atol=1e-3)  # a full turn: same
    # the side of the cylinder facing the lamp is the brighter one, whichever side that is
    lamp_dir = cfg.lamp_mm()[:2] / np.linalg.norm(cfg.lamp_mm()[:2])
    for psi, app in ((0.0, a0), (np.pi / 2, a1)):
        h, w = inside.shape
        ys, xs = np.nonzero(inside)
        u, v = xs / r - w / (2 * r), ys / r - h / (2 * r)  # part-frame mm
        c, s = np.cos(psi), np.sin(psi)
        side = (c * u - s * v) * lamp_dir[0] + (s * u + c * v) * lamp_dir[1]  # towards lamp
        lum = app.sprite.rgba[ys, xs, :3].sum(1) / plain.rgba[ys, xs, :3].sum(1).clip(1)
        assert lum[side > 4].mean() > lum[side < -4].mean() + 0.05


def test_highlight_moves_with_the_camera_and_only_on_the_part():
    cfg = RealismConfig(lighting=1.0)
    apps = [make_appearance(GLUE, 2.0, 0.4, (30, 20), cfg, None)]
    centre = np.array([[30.0, 20.0, 0.0]])
    s1 = specular_maps(apps, centre, np.array([0.0, 0.0, 480.0]), cfg)[0]
    s2 = specular_maps(apps, centre, np.array([-150.0, -90.0, 400.0]), cfg)[0]
    assert s1 is not None and s2 is not None
    assert np.abs(s1.astype(int) - s2.astype(int)).max() > 10
    # the highlight lies on the part (premultiplied by its silhouette), nowhere else
    import cv2

    a = apps[0].alpha_u8
    hh, ww = s1.shape
    ah = cv2.resize(a[:2 * hh, :2 * ww], (ww, hh), interpolation=cv2.INTER_AREA)
    assert s1[ah == 0].max() == 0 and s2[ah == 0].max() == 0


@pytest.mark.parametrize("effect", ["lighting", "instance"])
def test_lighting_and_instances_change_only_the_parts_pixels_and_no_label(effect):
    lay = Layout([GLUE, BOX], [[-60, 0, 0.3], [70, 10, 2.0]])
    cam = Camera.nominal(320, 240, height_mm=480).with_pose(yaw=0.2, x_mm=5)
    off, obb0, vis0 = _table(lay).render(cam)
    on, obb1, vis1 = Table(lay, GREY, 1.6, (-300, -250, 300, 250), shadow=None,
                           realism=RealismConfig(**{effect: 1.0}), instance_seed=3).render(cam)
    np.testing.assert_array_equal(obb0, obb1)
    np.testing.assert_array_equal(vis0, vis1)
    from matplotlib.path import Path as MPath

    ys, xs = np.mgrid[0:240, 0:320]
    pts = np.column_stack([xs.ravel() + 0.5, ys.ravel() + 0.5])
    foot = np.zeros(240 * 320, bool)
    for c in obb_to_corners(obb0):
        grown = c + 2.5 * np.sign(c - c.mean(0))  # the box plus the sprite's anti-aliased rim
        foot |= MPath(grown).contains_points(pts)
    foot = foot.reshape(240, 320)
    changed = np.abs(off.astype(int) - on.astype(int)).max(2) > 0
    assert changed.any() and not (changed & ~foot).any()


# -- relief ------------------------------------------------------------------------------------

def _relief_pair(x_mm, y_mm, cam):
    """The same slab rendered with relief (top face raised, side faces) and as a floating top
    face at the same height without side faces."""
    t = thickness_mm(BOX, RealismConfig(relief=1.0))
    slab = _table(Layout([BOX], [[x_mm, y_mm, 0.5]]), relief=1.0)
    floating = _table(Layout([BOX], [[x_mm, y_mm, 0.5]], [t]))
    return slab.render(cam), floating.render(cam), t


def test_relief_top_face_stays_at_its_label_and_side_faces_show_towards_the_centre():
    cam = Camera.nominal(640, 480, height_mm=400)
    (img, obb, _), (ref, obb_ref, _), t = _relief_pair(150.0, 100.0, cam)
    np.testing.assert_allclose(obb, obb_ref)  # the label: the top face's box at its height
    # the top face's pixels are where the floating top face's are (the same warp, 1 level)
    top = (np.abs(ref.astype(int) - 128).max(2) > 0)
    import cv2

    core = cv2.erode(top.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0  # the AA rim: 2 px
    # (within the rounding of the two renders' resampling: with some package versions a fresh
    # venv takes, 16 of 12634 core pixels differ by 3-6 levels, the rest by <= 2 (the cause not
    # isolated: not OpenCV 4.12-4.14, numpy 2.3/2.4 or scikit-image 0.25/0.26);
    # a top face moved by one pixel leaves 58% within 2 levels, and differs by up to 185)
    diff = np.abs(img.astype(int) - ref.astype(int)).max(2)[core]
    assert (diff <= 2).mean() >= 0.995 and diff.max() <= 8, np.bincount(diff)
    # the side faces: new pixels only between the top face and the image centre, a band of
    # r * t / (Z - t) px (r: image radius of the part)
    extra = (np.abs(img.astype(int) - ref.astype(int)).max(2) > 2) & ~top
    assert extra.sum() > 50
    ys, xs = np.nonzero(extra)
    centre = np.array([320.0, 240.0])
    box_c = obb[0, :2]
    radial = (box_c - centre) / np.linalg.norm(box_c - centre)
    along = (np.column_stack([xs + 0.5, ys + 0.5]) - box_c) @ radial
    assert (along < 0).mean() > 0.97  # on the side that faces the image centre
    band = np.linalg.norm(box_c - centre) * t / (cam.height_mm - t)
    corners = obb_to_corners(obb)[0]
    near = (corners - box_c) @ radial
    assert along.min() > near.min() - band - 1.5  # the rim: one px of coverage + rounding
    # a part under the camera shows no side face
    (img_c, _, _), (ref_c, _, _), _ = _relief_pair(0.0, 0.0, cam)
    assert np.abs(img_c.astype(int) - ref_c.astype(int)).max() <= 2


def test_relief_shadow_follows_the_lamp():
    cfg = RealismConfig(relief=1.0)
    off = shadow_offset_mm(np.array([0.0, 0.0]), 8.0, cfg)
    lamp = cfg.lamp_mm()
    assert off @ lamp[:2] < 0  # cast away from the lamp
    np.testing.assert_allclose(np.linalg.norm(off), 8.0 / np.tan(np.radians(50.0)), rtol=1e-6)
    moved = shadow_offset_mm(np.array([0.0, 0.0]), 8.0, RealismConfig(light_azimuth_deg=215.0))
    np.testing.assert_allclose(moved, -off, atol=1e-9)


def test_relief_labels_are_the_raised_top_faces():
    flat = _scene(relief=0.0)
    raised = _scene(relief=1.0)
    np.testing.assert_array_equal(flat.layout.poses, raised.layout.poses)
    t = np.array([thickness_mm(i, RealismConfig(relief=1.0)) for i in raised.layout.parts])
    np.testing.assert_allclose(raised.layout.heights, t)
    for k in (0, 3):
        cam = raised.path.camera(k)
        a, b = flat.frame(k).obb, raised.frame(k).obb
        # each box scaled about the principal point by Z / (Z - t): the top face is nearer
        pp = np.array([cam.cx, cam.cy])
        s = cam.height_mm / (cam.height_mm - t)
        np.testing.assert_allclose(b[:, :2], pp + (a[:, :2] - pp) * s[:, None], atol=1e-6)
        np.testing.assert_allclose(b[:, 2:4], a[:, 2:4] * s[:, None], rtol=1e-9)
        np.testing.assert_allclose(b[:, 4], a[:, 4], atol=1e-9)


# -- per-instance variation ---------------------------------------------------------------------

def test_two_instances_differ_and_keep_their_silhouette():
    cfg = RealismConfig(instance=1.0)
    r = 3.0
    plain = part_sprite(BOX, r)
    a = make_appearance(BOX, r, 0.0, (0, 0), cfg, np.random.default_rng(1))
    a_again = make_appearance(BOX, r, 0.0, (0, 0), cfg, np.random.default_rng(1))
    b = make_appearance(BOX, r, 0.0, (0, 0), cfg, np.random.default_rng(2))
    np.testing.assert_array_equal(a.sprite.rgba, a_again.sprite.rgba)  # an instance is itself
    for x in (a, b):
        np.testing.assert_array_equal(x.sprite.rgba[..., 3], plain.rgba[..., 3])
    inside = _inside(plain)
    diff = np.abs(a.sprite.rgba[..., :3] - b.sprite.rgba[..., :3]).max(2)[inside]
    assert np.median(diff) > 3  # colour (a gain over the whole part), wear, print


def test_print_offset_is_modest_and_moves_only_the_print():
    from loop_core.synth.parts import draw_part

    cfg = RealismConfig(instance=1.0, colour_jitter=0.0, wear=0.0, print_offset=0.02)
    w = PARTS[BOX].w_mm
    offsets = np.array([make_appearance(BOX, 1.0, 0.0, (0, 0), cfg, np.random.default_rng(s)
                                        ).print_offset_mm for s in range(30)])
    radius = np.linalg.norm(offsets, axis=1)
    assert radius.max() <= 0.02 * w and radius.max() > 0.01 * w and len(np.unique(radius)) == 30
    p0, p1 = draw_part(BOX, 4.0), draw_part(BOX, 4.0, (1.5, -1.0))
    np.testing.assert_array_equal(p0._alpha, p1._alpha)  # the silhouette does not move
    assert np.abs(p0.color - p1.color).max() > 50  # the photo panel and the text did
    # an untextured part has no print: the offset changes nothing
    q0, q1 = draw_part(part_index("artifact_white"), 4.0), draw_part(
        part_index("artifact_white"), 4.0, (1.5, -1.0))
    np.testing.assert_array_equal(q0.color, q1.color)


def test_instance_variation_keeps_every_label():
    a, b = _scene(instance=0.0), _scene(instance=1.0)
    for t in range(4):
        fa, fb = a.frame(t), b.frame(t)
        np.testing.assert_array_equal(fa.obb, fb.obb)
        np.testing.assert_array_equal(fa.visibility, fb.visibility)
    assert fa.jpeg != fb.jpeg


# -- lens: defocus, vignetting --------------------------------------------------------------

def test_defocus_grows_away_from_the_focal_plane():
    cfg = RealismConfig(defocus=6.0)
    s = [defocus_sigma_px(z, 600.0, cfg, 480.0) for z in (384.0, 430.0, 480.0, 540.0, 600.0)]
    assert s[2] == 0.0 and s[0] > s[1] > 0 and s[4] > s[3] > 0
    # thin lens: blur circle A f |Z - Zf| / (Zf Z), sigma a quarter of it
    np.testing.assert_allclose(s[4], 6.0 * 600 * 120 / (480 * 600) / 4)
    assert defocus_sigma_px(600.0, 600.0, RealismConfig(), 480.0) == 0.0


def _sharpness(img):
    import cv2

    return cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.CV_64F).var()


def test_defocus_and_vignetting_touch_pixels_only():
    base, lens = _scene(frames=12), _scene(frames=12, defocus=6.0, vignetting=0.15)
    z = lens.path.height_mm
    far, near = int(np.argmax(np.abs(z - 480))), int(np.argmin(np.abs(z - 480)))
    for t in (far, near):
        a = base.frame(t, encode=False, nuisances=False)
        b = lens.frame(t, encode=False, nuisances=False)
        np.testing.assert_array_equal(a.obb, b.obb)
        np.testing.assert_array_equal(a.visibility, b.visibility)
    a = base.frame(far, encode=False, nuisances=False).image
    b = lens.frame(far, encode=False, nuisances=False).image
    assert _sharpness(b) < 0.8 * _sharpness(a)  # out of focus at the end of the lift
    # vignetting: the centre keeps its level, the corners lose about 15%
    only_v = _scene(frames=12, vignetting=0.15)
    c = only_v.frame(far, encode=False, nuisances=False).image.astype(float)
    a = a.astype(float)
    np.testing.assert_array_equal(c[238:242, 318:322], a[238:242, 318:322])
    ratio = c[:4, :4].sum() / max(a[:4, :4].sum(), 1)
    assert 0.8 < ratio < 0.9


# -- caches ------------------------------------------------------------------------------------

def test_a_changed_generator_is_not_served_from_an_old_cache(tmp_path):
    from loop_core.synth import generate
    from loop_core.synth.generate import GENERATOR_VERSION, dataset_fingerprint, scene_status

    p = SynthParams(frames=2, width=160, height=120, scenes={"wood": 1}, held_out={})
    generate(p, tmp_path, "t", workers=1, progress=False, contact_sheets=False)
    spec = plan_scenes(p)[0]
    assert scene_status(tmp_path, spec, p) == "complete"
    fp = dataset_fingerprint(tmp_path)
    stamp = tmp_path / "scenes" / spec.name / "synth.json"
    st = json.loads(stamp.read_text())
    # what the previous generator wrote: version 2, a recipe without the realism node
    old_params = {k: v for k, v in st["params"].items() if k != "realism"}
    stamp.write_text(json.dumps({**st, "generator": 2, "digest": "0" * 16,
                                 "params": old_params}))
    assert scene_status(tmp_path, spec, p) == "stale"  # same recipe, older generator: redone
    assert dataset_fingerprint(tmp_path) != fp
    stamp.write_text(json.dumps({**st, "generator": 2, "params": {**old_params, "frames": 3}}))
    assert scene_status(tmp_path, spec, p) == "different"  # another recipe: refused
    stamp.write_text(json.dumps({**st, "generator": GENERATOR_VERSION}))
    on = SynthParams(frames=2, width=160, height=120, scenes={"wood": 1}, held_out={},
                     realism=RealismConfig(**ALL_ON))
    assert scene_status(tmp_path, spec, on) == "different"  # realism switched on: refused
    with pytest.raises(FileExistsError, match="overwrite=true"):
        generate(on, tmp_path, "t", workers=1, progress=False, contact_sheets=False)


def test_compare_redoes_cells_computed_on_other_data(tmp_path):
    from loop_core.compare import _forget_other_data
    from loop_core.synth import generate

    data, out = tmp_path / "data", tmp_path / "run"
    p = SynthParams(frames=2, width=160, height=120, scenes={"wood": 1}, held_out={})
    generate(p, data, "t", workers=1, progress=False, contact_sheets=False)
    (out / "cells").mkdir(parents=True)
    (out / "cells" / "labels.json").write_text("{}")
    (out / "methods" / "sift").mkdir(parents=True)
    _forget_other_data(out, data, lambda m: None)
    assert (out / "cells" / "labels.json").is_file()  # the data came first: results kept
    _forget_other_data(out, data, lambda m: None)
    assert (out / "cells" / "labels.json").is_file()
    generate(SynthParams(frames=2, width=160, height=120, scenes={"wood": 1}, held_out={},
                         realism=RealismConfig(vignetting=0.1)), data, "t", workers=1,
             progress=False, contact_sheets=False, overwrite=True)
    said = []
    _forget_other_data(out, data, said.append)
    assert not (out / "cells" / "labels.json").exists() and not (out / "methods").exists()
    assert said and "generated again" in said[0]

"""`loop synth`: presets compose, generation is deterministic and resumable, variants stitch."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from omegaconf import OmegaConf

from loop_core.data.formats import native
from loop_core.synth import CLASSES, SynthParams, build_scene, generate, plan_scenes
from loop_core.synth.presets import BreakConfig

TINY = {"scenes": {"homogeneous": 1, "wood": 1, "black": 1, "clutter": 1}, "frames": 3,
        "width": 160, "height": 120}


def tiny(**kw) -> SynthParams:
    return SynthParams.from_dict({**TINY, **kw})


def _hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("preset", ["demo", "paper"])
def test_presets_compose(compose, preset):
    cfg = compose("synth", [f"dataset={preset}"])
    params = SynthParams.from_dict(OmegaConf.to_container(cfg.dataset.synth, resolve=True))
    specs = plan_scenes(params)
    families = [s.family for s in specs]
    splits = [s.split for s in specs]
    assert splits.count("simple") == 1 and splits.count("hard") == 1
    assert specs[splits.index("simple")].family == "wood"
    assert specs[splits.index("hard")].family == "clutter"
    assert (params.width, params.height) == (640, 480)
    assert 0.0 < cfg.dataset.visibility_threshold < 1.0
    if preset == "paper":
        assert [families.count(f) for f in ("homogeneous", "wood", "black", "clutter")] == [3, 4, 3, 5]
        assert params.frames == 477 and cfg.dataset.root == "data/paper"
    else:
        assert len(specs) <= 10 and 90 <= params.frames <= 130
    assert len({s.seed for s in specs}) == len(specs)


def test_bad_recipe_names_the_fix():
    with pytest.raises(ValueError, match="valid keys"):
        SynthParams.from_dict({"frame": 3})
    with pytest.raises(ValueError, match="unknown background families"):
        SynthParams.from_dict({"scenes": {"marble": 1}})
    with pytest.raises(ValueError, match="has no scene"):
        SynthParams.from_dict({"scenes": {"wood": 1}, "held_out": {"hard": "clutter"}})


def test_generation_is_deterministic_across_runs_and_processes(tmp_path):
    p = tiny(scenes={"wood": 1, "clutter": 1})
    generate(p, tmp_path / "a", "t", workers=1, progress=False)
    generate(p, tmp_path / "b", "t", workers=2, progress=False)
    a, b = _hashes(tmp_path / "a"), _hashes(tmp_path / "b")
    assert len(a) > 12 and a == b
    # one scene split between two processes (frames 0-1 in one, 2 in the other)
    one = tiny(scenes={"wood": 1}, held_out={"simple": "wood"})
    generate(one, tmp_path / "d", "t", workers=1, progress=False, contact_sheets=False)
    generate(one, tmp_path / "e", "t", workers=2, progress=False, contact_sheets=False)
    assert _hashes(tmp_path / "d") == _hashes(tmp_path / "e")
    generate(tiny(seed=1), tmp_path / "c", "t", workers=1, progress=False)
    c = _hashes(tmp_path / "c")
    assert a["scenes/wood_00/images/000000.jpg"] != c["scenes/wood_00/images/000000.jpg"]


def test_written_dataset_reads_back(tmp_path):
    ds = generate(tiny(), tmp_path, "t", workers=1, progress=False)
    back = native.read_dataset(tmp_path)
    assert back.class_names == [c.name for c in CLASSES]
    assert [s.name for s in back.scenes] == [s.name for s in ds.scenes]
    assert back.split() == {"train": ["homogeneous_00", "black_00"], "simple": ["wood_00"],
                            "hard": ["clutter_00"]}
    for scene in back.scenes:
        assert scene.meta["background"] == scene.name.rsplit("_", 1)[0]
        assert isinstance(scene.meta["seed"], int)
        assert len(scene) == 3
        for f in scene.frames:
            assert (f.width, f.height) == (160, 120)
            assert np.all(f.visibility > 0) and np.all(f.visibility <= 1)
            assert np.all((f.obb[:, 4] >= 0) & (f.obb[:, 4] < 2 * np.pi))
            img = cv2.imread(str(tmp_path / f.image))
            assert img.shape == (120, 160, 3)
        assert (tmp_path / "contact_sheets" / f"{scene.name}.png").is_file()


def test_resume_skips_complete_scenes_and_refuses_another_recipe(tmp_path):
    p = tiny()
    generate(p, tmp_path, "t", workers=1, progress=False, contact_sheets=False)
    img = tmp_path / native.image_path("black_00", 0)
    mtime = img.stat().st_mtime_ns
    # a killed run: one scene lost its labels -> only that scene is redone
    (tmp_path / native.labels_path("wood_00")).unlink()
    generate(p, tmp_path, "t", workers=1, progress=False, contact_sheets=False)
    assert img.stat().st_mtime_ns == mtime
    assert (tmp_path / native.labels_path("wood_00")).is_file()
    # a scene stamped by an older generator is regenerated, not refused
    stamp = tmp_path / "scenes" / "black_00" / "synth.json"
    old = json.loads(stamp.read_text())
    stamp.write_text(json.dumps({**old, "generator": -1}))
    generate(p, tmp_path, "t", workers=1, progress=False, contact_sheets=False)
    assert img.stat().st_mtime_ns != mtime
    assert json.loads(stamp.read_text())["generator"] == old["generator"]
    with pytest.raises(FileExistsError, match="overwrite=true"):
        generate(tiny(frames=4), tmp_path, "t", workers=1, progress=False)
    generate(tiny(frames=4), tmp_path, "t", workers=1, progress=False, overwrite=True,
             contact_sheets=False)
    assert len(native.read_dataset(tmp_path).scenes[0]) == 4


def test_ground_truth_follows_the_camera_between_frames():
    """Between two frames every part moves by the same similarity (the labeller's hypothesis)."""
    p = tiny(frames=20)
    video = build_scene(plan_scenes(p)[1], p)
    a, b = video.frame(0, encode=False), video.frame(19, encode=False)
    from loop_core.geometry import obb_to_corners

    m, _ = cv2.estimateAffinePartial2D(obb_to_corners(a.obb).reshape(-1, 2).astype(np.float32),
                                       obb_to_corners(b.obb).reshape(-1, 2).astype(np.float32))
    pred = obb_to_corners(a.obb).reshape(-1, 2) @ m[:, :2].T + m[:, 2]
    assert np.abs(pred - obb_to_corners(b.obb).reshape(-1, 2)).max() < 1e-2


def test_moved_part_breaks_rigidity_for_that_part_only():
    p = tiny(frames=30, breaks={"move_part": True})
    video = build_scene(plan_scenes(p)[0], p)
    moved = np.any(np.abs(video.pose_track[-1] - video.pose_track[0]) > 1e-9, axis=1)
    assert moved.sum() == 1 and video.table.dynamic[moved].all()
    a, b = video.frame(0, encode=False), video.frame(29, encode=False)
    from loop_core.geometry import obb_to_corners

    still = ~moved
    src = obb_to_corners(a.obb[still]).reshape(-1, 2).astype(np.float32)
    dst = obb_to_corners(b.obb[still]).reshape(-1, 2).astype(np.float32)
    m, _ = cv2.estimateAffinePartial2D(src, dst)
    pred = obb_to_corners(a.obb[moved]).reshape(-1, 2) @ m[:, :2].T + m[:, 2]
    assert np.abs(pred - obb_to_corners(b.obb[moved]).reshape(-1, 2)).max() > 5


def test_breaking_options_are_recorded_in_the_recipe():
    p = tiny(breaks={"tilt_deg": 5.0, "uneven_heights_mm": 20.0})
    assert p.breaks == BreakConfig(tilt_deg=5.0, uneven_heights_mm=20.0)
    video = build_scene(plan_scenes(p)[0], p)
    assert video.layout.heights.max() > 0 and np.abs(video.path.tilt).max() > 0
    fr = video.frame(1, encode=False)
    assert fr.image.shape == (120, 160, 3) and np.all(np.isfinite(fr.obb))


def test_loop_synth_command_end_to_end(tmp_path):
    """A user's own preset in an extra config folder, run through the `loop` entry point."""
    from loop_core.cli import main

    conf = tmp_path / "conf"
    (conf / "dataset").mkdir(parents=True)
    (conf / "dataset" / "synth_test_preset.yaml").write_text(
        "defaults:\n  - demo\n  - _self_\nname: synth_test_preset\nroot: " + str(tmp_path / "data") + "\n"
        "synth:\n  scenes: {homogeneous: 1, wood: 1, black: 0, clutter: 1}\n  frames: 3\n"
        "  width: 160\n  height: 120\n")
    args = ["synth", "dataset=synth_test_preset", f"hydra.searchpath=[file://{conf}]",
            f"runs_dir={tmp_path / 'runs'}", "progress=false", "workers=1"]
    assert main(args) == 0
    ds = native.read_dataset(tmp_path / "data")
    assert [s.name for s in ds.scenes] == ["homogeneous_00", "wood_00", "clutter_00"]
    assert sorted(p.name for p in (tmp_path / "data" / "contact_sheets").iterdir()) == [
        "clutter_00.png", "homogeneous_00.png", "wood_00.png"]
    # another recipe over the same folder is refused with the fix, then accepted with overwrite
    assert main(args + ["dataset.synth.frames=4"]) == 2
    assert main(args + ["dataset.synth.frames=4", "overwrite=true"]) == 0
    # LOOP^S of it
    out = tmp_path / "stitched"
    assert main(args + ["dataset.synth.frames=4", "variant=stitched", f"out={out}"]) == 0
    st = native.read_dataset(out)
    assert [s.meta["variant"] for s in st.scenes] == ["stitched"] * 3


def test_stitched_variant_keeps_the_ground_truth(tmp_path):
    from loop_core.synth import stitch_variant

    src = generate(tiny(frames=6, width=320, height=240), tmp_path / "src", "t", workers=1,
                   progress=False, contact_sheets=False)
    st = stitch_variant(native.read_dataset(tmp_path / "src"), tmp_path / "st", progress=False,
                        contact_sheets=False)
    for s0, s1 in zip(src.scenes, st.scenes):
        assert s1.meta["split"] == s0.meta["split"]
        for f0, f1 in zip(s0.frames, s1.frames):
            # every instance that has a template keeps its exact label
            rows = [np.nonzero((np.abs(f0.obb - o) < 1e-9).all(1))[0] for o in f1.obb]
            assert all(len(r) == 1 for r in rows)
            assert len(f1) >= len(f0) - 2
    # the stitched pixels at a label look like the template (homogeneous scene, frame 5)
    from loop_core.synth.stitch import cut_template

    f0, f1 = src.scenes[0].frames[5], st.scenes[0].frames[5]
    i0 = cv2.imread(str(tmp_path / "src" / f0.image))
    i1 = cv2.imread(str(tmp_path / "st" / f1.image))
    j = int(np.argmax(f1.visibility))
    k = int(np.nonzero((np.abs(f0.obb - f1.obb[j]) < 1e-9).all(1))[0][0])
    c0 = cut_template(i0, f0.obb[k], 0, "box").sprite.rgba[..., :3]
    c1 = cut_template(i1, f1.obb[j], 0, "box").sprite.rgba[..., :3]
    err = np.abs(c0 - c1)[4:-4, 4:-4].mean()
    assert err < 25


def test_random_stitch_covers_every_angle_bin(tmp_path):
    from loop_core.synth import stitch_dataset

    generate(tiny(scenes={"homogeneous": 1}, held_out={"simple": None, "hard": None},
                  width=320, height=240, frames=1), tmp_path / "src", "t", workers=1,
             progress=False, contact_sheets=False)
    src = native.read_dataset(tmp_path / "src")
    ds = stitch_dataset(src, None, ["wood", "black"], 12, tmp_path / "out", angle_step_deg=30,
                        progress=False, contact_sheets=False, scale_range=(0.6, 0.7))
    back = native.read_dataset(tmp_path / "out")
    assert len(back.scenes[0]) == 12
    templated = set(int(c) for c in src.scenes[0].frames[0].cls[
        np.asarray(src.scenes[0].frames[0].visibility) >= 1.0])
    bins: dict[int, set] = {}
    for f in ds.scenes[0].frames:
        assert np.all(f.visibility == 1.0)
        for c, th in zip(f.cls, f.obb[:, 4]):
            bins.setdefault(int(c), set()).add(int(np.round(np.degrees(th) / 30)) % 12)
    assert ds.scenes[0].meta["uncovered_bins"] == 0
    assert templated <= set(bins) and all(len(bins[c]) == 12 for c in templated)
    # many crops (two scenes' worth) share the images: coverage grows with n and is reported
    many = stitch_dataset(src, {"a": src.scenes[0].frames[0], "b": src.scenes[0].frames[0]},
                          ["black"], 60, tmp_path / "out2", angle_step_deg=30, progress=False,
                          contact_sheets=False, scale_range=(0.6, 0.7), density=0.1)
    counts = [len(f) for f in many.scenes[0].frames]
    assert max(counts) < 2 * len(templated)  # not every crop fits each image
    assert many.scenes[0].meta["uncovered_bins"] == 0


@pytest.mark.slow
def test_demo_preset_generates_and_covers_every_angle_bin(tmp_path):
    """The whole demo dataset: its training scenes show every part in every 10-degree bin."""
    ds = generate(SynthParams(), tmp_path, "demo", progress=False)
    back = native.read_dataset(tmp_path)
    assert sum(len(s) for s in back.scenes) == sum(len(s) for s in ds.scenes) == 9 * 110
    train = back.subset(back.split()["train"])
    for c in range(len(CLASSES)):
        thetas = np.concatenate([f.obb[(f.cls == c) & (f.visibility >= 0.5), 4]
                                 for _, f in train.frames()])
        bins = np.round(np.degrees(thetas) / 10).astype(int) % 36
        assert len(np.unique(bins)) == 36, CLASSES[c].name


def test_ensure_dataset_generates_once(tmp_path):
    from loop_core.synth import ensure_dataset

    node = OmegaConf.create({"name": "t", "root": str(tmp_path / "d"), "visibility_threshold": 0.5,
                             "synth": {**TINY, "scenes": {"wood": 1}, "held_out": {"hard": None}}})
    root = ensure_dataset(node, progress=False, workers=1)
    labels = root / native.labels_path("wood_00")
    mtime = labels.stat().st_mtime_ns
    assert ensure_dataset(node, progress=False, workers=1) == root
    assert labels.stat().st_mtime_ns == mtime
    user = OmegaConf.create({"name": "mine", "root": str(tmp_path / "mine")})
    assert ensure_dataset(user) == tmp_path / "mine" and not (tmp_path / "mine").exists()


@pytest.mark.parametrize("content", ["[1]", '{"scene": "s', "3", b"\xff"])
def test_a_truncated_or_mistyped_stamp_is_a_missing_scene(tmp_path, content):
    """A scene's ``synth.json`` cut short or not an object: the scene is generated again (a JSON
    list was an ``AttributeError`` traceback) and the fingerprint skips it."""
    import importlib
    from types import SimpleNamespace

    module = importlib.import_module("loop_core.synth.generate")  # the package's `generate`
    spec = SimpleNamespace(name="s", seed=0)                      # is the function
    stamp = module.stamp_path(tmp_path, "s")
    stamp.parent.mkdir(parents=True)
    (tmp_path / native.labels_path("s")).write_text("")
    stamp.write_bytes(content if isinstance(content, bytes) else content.encode())
    assert module.scene_status(tmp_path, spec, None) == "missing"
    assert module.dataset_fingerprint(tmp_path) is not None  # computed, this stamp skipped

"""loop_core.train and `loop train`: the training loop end to end on a toy dataset with a tiny
third-party-style detector (tests/fixture_plugin), resume (after a kill at any checkpoint write,
never past a better best.ckpt, refused for another model), the checked options, the stored score
threshold and the run's name."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from tests import FIXTURE_PLUGIN

sys.path.insert(0, str(FIXTURE_PLUGIN))

from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny  # noqa: E402
from tests.fcos_tiny import fcos_tiny_setup, register_fcos_tiny  # noqa: E402
from tests.kills import killed_at  # noqa: E402
from tests.scored import one_image_result  # noqa: E402

from loop_core.data.errors import FormatError  # noqa: E402
from loop_core.data.formats.native import read_dataset  # noqa: E402
from loop_core.errors import CheckpointError, ConfigError  # noqa: E402
from loop_core.model_io import load_model, read_checkpoint  # noqa: E402
from loop_core.train import (TrainConfig, TrainState, _save, fit, predict_oriented,  # noqa: E402
                             read_image, split_frames)

NAME = "fcos_tiny_inprocess"
LOOP = Path(sys.executable).parent / "loop"


@pytest.fixture(scope="module", autouse=True)
def registered():
    register_fcos_tiny(NAME)


def _setup(toy, step=30.0):
    return fcos_tiny_setup(toy, NAME, step)


def _train(toy, out, epochs, resume=False, seed=0, step=30.0, **train):
    codec, wrapper, meta = _setup(toy, step)
    torch.manual_seed(seed)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    cfg = TrainConfig(epochs=epochs, freeze_backbone_epochs=1, batch_size=2, val_fraction=0.5,
                      val_max_frames=2, **train)
    state = fit(model, wrapper, toy.subset(["toy_00"]), cfg, out, meta, seed=seed, resume=resume,
                progress=False, log=lambda *_: None)
    return model, state


def test_split_frames_holds_out_every_fifth():
    from loop_core.data.model import ClassInfo, Dataset, Frame, Scene

    ds = Dataset([ClassInfo("a", 1.0)], [Scene("s", [Frame(f"{i}.jpg", 4, 4) for i in range(10)])])
    train, val = split_frames(ds, 0.2, 100)
    assert len(val) == 2 and len(train) == 8 and not set(train) & set(val)


def test_fit_writes_checkpoints_history_and_validates(training_toy, tmp_path):
    model, state = _train(training_toy, tmp_path, epochs=2)
    assert state.epoch == 2 and len(state.history) == 2
    assert (tmp_path / "last.ckpt").is_file() and (tmp_path / "best.ckpt").is_file()
    assert all(np.isfinite(v) for h in state.history for v in h["losses"].values())
    assert "val_mAP" in state.history[0]


def test_frozen_backbone_does_not_move_in_the_first_epoch(training_toy, tmp_path):
    codec, wrapper, meta = _setup(training_toy)
    torch.manual_seed(0)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    model.backbone_is_pretrained = True  # only a declared pretrained backbone is frozen
    before = [p.detach().clone() for p in model.backbone_parameters()]
    head_before = [p.detach().clone() for p in model.head.parameters()]
    cfg = TrainConfig(epochs=1, freeze_backbone_epochs=1, batch_size=2, val_fraction=0)
    fit(model, wrapper, training_toy.subset(["toy_00"]), cfg, tmp_path, meta, progress=False,
        log=lambda *_: None)
    conv = [p for p in model.backbone_parameters()]
    assert all(torch.equal(a, b) for a, b in zip(before, conv))
    assert any(not torch.equal(a, b) for a, b in zip(head_before, model.head.parameters()))


def test_an_undeclared_backbone_is_random_and_not_frozen(training_toy, tmp_path):
    """The contract's default (loop_core.contracts.Detector): a model that does not declare
    ``backbone_is_pretrained`` trains its backbone from the first step."""
    from loop_core import contracts

    codec, wrapper, meta = _setup(training_toy)
    torch.manual_seed(0)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    assert not hasattr(model, "backbone_is_pretrained")
    assert contracts.backbone_is_pretrained(model) is False
    before = [p.detach().clone() for p in model.backbone_parameters()]
    cfg = TrainConfig(epochs=1, freeze_backbone_epochs=1, batch_size=2, val_fraction=0)
    fit(model, wrapper, training_toy.subset(["toy_00"]), cfg, tmp_path, meta, progress=False,
        log=lambda *_: None)
    assert any(not torch.equal(a, b) for a, b in zip(before, model.backbone_parameters()))


def test_resume_continues_a_killed_run_exactly(training_toy, tmp_path):
    full, _ = _train(training_toy, tmp_path / "full", epochs=2)
    _train(training_toy, tmp_path / "killed", epochs=1)            # "killed" after epoch 1
    resumed, state = _train(training_toy, tmp_path / "killed", epochs=2, resume=True)
    assert state.epoch == 2
    for (k, a), b in zip(full.state_dict().items(), resumed.state_dict().values()):
        assert torch.allclose(a.float(), b.float(), atol=1e-6), k


def test_a_capped_fixed_amount_of_work_is_not_done_and_resumes_exactly(training_toy, tmp_path):
    """schedule_on: steps makes the clock a safety cap: when it cuts an epoch, that epoch's part
    is not kept (the checkpoint stays the last whole epoch's), the run is marked capped, and a
    resumed run with a larger cap ends as the uninterrupted one."""
    full, _ = _train(training_toy, tmp_path / "full", epochs=2, schedule_on="steps")
    _train(training_toy, tmp_path / "cut", epochs=1, schedule_on="steps")  # epoch 1 done
    _, state = _train(training_toy, tmp_path / "cut", epochs=2, resume=True, schedule_on="steps",
                      time_budget_min=1e-9)                        # the cap cuts epoch 2
    assert state.capped and state.epoch == 1
    kept = torch.load(tmp_path / "cut" / "last.ckpt", weights_only=False)
    assert kept["state"]["epoch"] == 1
    resumed, state = _train(training_toy, tmp_path / "cut", epochs=2, resume=True,
                            schedule_on="steps")
    assert state.epoch == 2 and not state.capped
    for (k, a), b in zip(full.state_dict().items(), resumed.state_dict().values()):
        assert torch.allclose(a.float(), b.float(), atol=1e-6), k


def test_same_seed_same_run(training_toy, tmp_path):
    a, _ = _train(training_toy, tmp_path / "a", epochs=1)
    b, _ = _train(training_toy, tmp_path / "b", epochs=1)
    for x, y in zip(a.state_dict().values(), b.state_dict().values()):
        assert torch.equal(x, y)


def test_training_shape_modes_count_the_whole_parts_of_the_training_frames():
    from loop_core.data.model import ClassInfo, Dataset, Frame, Scene
    from loop_core.train import training_shape_modes

    rng = np.random.default_rng(0)

    def frame(i, ratio, visibility):
        h = rng.uniform(20, 30)
        return Frame(f"{i}.jpg", 640, 480, [[100, 100, ratio * h, h, 0.3]], [0], [visibility])

    # 30 slim and 30 stubby whole parts, 40 stubby ones cut by the frame's edge (not counted),
    # and 40 held-out frames of slim parts (not training frames)
    frames = ([frame(i, 6.0, 1.0) for i in range(30)] + [frame(i, 1.5, 1.0) for i in range(30, 60)]
              + [frame(i, 1.0, 0.5) for i in range(60, 100)]
              + [frame(i, 6.0, 1.0) for i in range(100, 140)])
    ds = Dataset([ClassInfo("tool", 3.0, 2)], [Scene("s", frames)])
    modes = training_shape_modes(ds, [(0, i) for i in range(100)])
    assert modes.counts.tolist() == [2]
    assert np.allclose(modes.ratios[0], [1.5, 6.0], rtol=0.01)
    assert np.allclose(modes.shares[0], [0.5, 0.5])


def test_checkpoint_rebuilds_the_model_and_predicts_oriented(training_toy, tmp_path):
    model, _ = _train(training_toy, tmp_path, epochs=1)
    loaded, wrapper, meta = load_model(tmp_path / "last.ckpt")
    # the training boxes' shapes travel with the model: one a class for the toy's rigid parts
    assert meta["shape_modes"]["ratios"] == [[c.ratio] for c in training_toy.classes]
    assert wrapper.shape_modes is not None and wrapper.shape_modes.counts.tolist() == [1, 1]
    frame = training_toy.scene("toy_01").frames[0]
    image = read_image(training_toy.image_path(frame))
    a = predict_oriented(model, wrapper, [image])[0]
    b = predict_oriented(loaded, wrapper, [image])[0]
    assert a["obb"].shape[1] == 5 and np.allclose(a["obb"], b["obb"])
    assert set(np.unique(a["cls"])).issubset({0, 1})


def test_export_onnx_matches_pytorch(training_toy, tmp_path):
    pytest.importorskip("onnxruntime")
    from loop_core.commands.export import compare_with_onnxruntime
    from loop_core.export import export_onnx, load_sidecar

    _train(training_toy, tmp_path, epochs=1)
    model, _, meta = load_model(tmp_path / "last.ckpt")
    model.score_thresh = 0.0  # keep every candidate so the comparison has boxes to compare
    path = export_onnx(model, meta, tmp_path / "model.onnx", height=96, width=128)
    assert load_sidecar(path)["codec"] == meta["codec"]
    diff, count = compare_with_onnxruntime(model, path, meta, 96, 128)
    assert count > 0 and diff < 1e-3
    frame = training_toy.scenes[0].frames[0]
    diff, count = compare_with_onnxruntime(model, path, meta, 96, 128,
                                           image_path=training_toy.image_path(frame))
    assert count > 0 and diff < 1e-3


def test_set_difference_pairs_detections_whatever_their_order():
    from loop_core.commands.export import set_difference

    a = np.array([[10.0, 20.0, 8.0, 4.0, 0.5], [50.0, 60.0, 8.0, 4.0, 1.0]])
    # two detections whose scores tie can come out of two runtimes in either order
    assert set_difference(a, [0, 1], a[::-1], [1, 0]) == 0.0
    assert set_difference(a, [0, 1], a[::-1] + 0.25, [1, 0]) == pytest.approx(0.25)
    assert set_difference(a, [0, 1], a, [2, 2]) == np.inf  # no partner of the same class
    assert set_difference(a[:0], [], a[:0], []) == 0.0
    assert set_difference(a, [0, 1], a[:0], []) == np.inf


def test_dataset_round_trip_of_toy(training_toy):
    again = read_dataset(training_toy.root)
    assert [s.name for s in again.scenes] == ["toy_00", "toy_01"]


def test_samples_with_copy_paste_gain_labelled_parts(training_toy):
    from loop_core.augment import AugmentConfig
    from loop_core.train import DetectionSamples

    _, wrapper, _ = _setup(training_toy)
    items = [(0, i) for i in range(4)]
    still = dict(rotate=False, scale=(1, 1), translate=0.0)
    plain = DetectionSamples(training_toy, items, wrapper, AugmentConfig(**still), 0, 0.5)
    pasted = DetectionSamples(training_toy, items, wrapper, AugmentConfig(paste_prob=1.0, **still),
                              0, 0.5)
    n_plain = sum(len(plain[i][1]["labels"]) for i in range(4))
    n_pasted = sum(len(pasted[i][1]["labels"]) for i in range(4))
    assert n_pasted > n_plain
    image, target = pasted[0]
    assert image.shape[0] == 3 and target["boxes"].shape == (len(target["labels"]), 4)


def test_samples_on_photos_keep_their_whole_parts_and_leave_the_stream_alone_when_off(training_toy):
    import torch

    from loop_core.augment import AugmentConfig
    from loop_core.train import DONOR_VISIBILITY, DetectionSamples

    _, wrapper, _ = _setup(training_toy)
    items = [(0, i) for i in range(4)]
    still = dict(rotate=False, scale=(1, 1), translate=0.0, brightness=0.0, contrast=0.0,
                 saturation=0.0, hue=0.0)
    plain = DetectionSamples(training_toy, items, wrapper, AugmentConfig(**still), 0, 0.5)
    photo = DetectionSamples(training_toy, items, wrapper,
                             AugmentConfig(background_prob=1.0, **still), 0, 0.5)
    off = DetectionSamples(training_toy, items, wrapper,
                           AugmentConfig(background_prob=0.0, **still), 0, 0.5)
    for i in range(4):
        whole = photo.frame(i).visible(max(0.5, DONOR_VISIBILITY))
        image, target = photo[i]
        assert 1 <= len(target["labels"]) <= len(whole.cls)  # turned: the bins change
        assert not torch.equal(image, plain[i][0])  # another table
        assert torch.equal(off[i][0], plain[i][0])  # 0: not drawn at all, the same samples


def test_epochs_auto_scales_with_the_training_frames():
    from loop_core.errors import ConfigError
    from loop_core.train import resolve_epochs

    cfg = TrainConfig(epochs="auto", auto_images=12000, auto_epochs=(8, 200))
    cfg.check()
    assert resolve_epochs(cfg, 600) == 20 and resolve_epochs(cfg, 601) == 20
    assert resolve_epochs(cfg, 40) == 200 and resolve_epochs(cfg, 10 ** 6) == 8
    assert resolve_epochs(TrainConfig(epochs=7), 40) == 7
    for bad in ({"epochs": "many"}, {"epochs": 0}, {"auto_epochs": (5, 2)},
                {"auto_epochs": (0, 3)}, {"auto_images": 0}):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            TrainConfig.from_mapping(bad)


def test_epochs_auto_trains_that_many_epochs_and_the_checkpoint_records_its_schedule(training_toy,
                                                                                     tmp_path):
    from loop_core.model_io import read_checkpoint

    # toy_00 with val_fraction 0.5, val_max_frames 2: 3 training frames; 7 samples -> 3 epochs
    _, state = _train(training_toy, tmp_path, epochs="auto", auto_images=7, auto_epochs=(1, 10))
    assert state.epoch == 3 and len(state.history) == 3
    meta = read_checkpoint(tmp_path / "last.ckpt")["meta"]
    assert meta["schedule"] == {"epochs": 3, "train_frames": 3, "val_frames": 2}
    # a resumed auto run resolves the same number and has nothing left to do
    _, again = _train(training_toy, tmp_path, epochs="auto", resume=True, auto_images=7,
                      auto_epochs=(1, 10))
    assert again.epoch == 3 and len(again.history) == 3


@pytest.mark.parametrize("content", ['{"epoch": 3, "history": [', '[3]', '{"epochs": 3}'])
def test_a_truncated_or_mistyped_done_json_names_its_file_and_the_fix(tmp_path, content):
    """``resume=true`` reads a finished run's ``done.json``: cut short (a full disk) or not a
    run's state, it is one ``RecordError`` naming the file and the fix (it was a
    ``JSONDecodeError`` or ``TypeError`` traceback)."""
    from loop_core.errors import RecordError
    from loop_core.train import train_model

    (tmp_path / "done.json").write_text(content)
    with pytest.raises(RecordError) as err:
        train_model(None, None, None, None, None, tmp_path, resume=True, log=lambda *_: None)
    message = str(err.value)
    assert message.startswith(f"{tmp_path / 'done.json'}: ") and "\n" not in message
    assert "remove it (resume=true then continues from last.ckpt)" in message


@pytest.mark.parametrize("scenes,prob", [(["toy_00"], 0.6), (["toy_00", "toy_01"], 0.3)])
def test_background_prob_auto_is_resolved_by_the_training_scenes(training_toy, tmp_path, scenes,
                                                                 prob):
    """``train.augment.background_prob: auto`` (``loop train``'s default) trains with 0.6 on
    one scene's frames and 0.3 on several (``loop_core.augment.AUTO_BACKGROUND_PROB``)."""
    codec, wrapper, meta = _setup(training_toy)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    cfg = TrainConfig(epochs=1, batch_size=2, val_fraction=0.5, val_max_frames=2,
                      augment={"background_prob": "auto", "background_tables": ["black"]})
    lines = []
    fit(model, wrapper, training_toy.subset(scenes), cfg, tmp_path, meta, progress=False,
        log=lines.append)
    assert (f"train.augment.background_prob auto: {prob} (training frames of {len(scenes)} "
            f"scene(s))") in lines


def test_moved_views_put_the_whole_parts_on_new_tables_the_same_way_every_time(training_toy):
    from loop_core.augment import AugmentConfig
    from loop_core.other_tables import moved_views

    items = [(0, i) for i in range(3)]
    aug = AugmentConfig(cut="mask", background_tables=("black", "wood"))
    views = moved_views(training_toy, items, aug, read_image, seed=4)
    again = moved_views(training_toy, items, aug, read_image, seed=4)
    assert len(views) == 2 * len(items)  # two views a frame
    for (image, obb, cls), (image2, obb2, cls2), k in zip(views, again, range(len(views))):
        assert np.array_equal(image, image2) and np.allclose(obb, obb2)
        frame = training_toy.scenes[0].frames[k // 2]
        assert sorted(cls.tolist()) == sorted(np.asarray(frame.cls).tolist())
        # another table
        assert not np.array_equal(image, read_image(training_toy.image_path(frame)))
    other = moved_views(training_toy, items, aug, read_image, seed=5)
    assert not np.array_equal(other[0][0], views[0][0])


def test_threshold_on_other_tables_stores_the_f_best_threshold_of_the_moved_views(training_toy,
                                                                                 tmp_path,
                                                                                 monkeypatch):
    import loop_core.train as train_module
    from loop_core.commands.predict import resolve_threshold
    from loop_core.model_io import read_checkpoint
    from loop_core.train import threshold_on_other_tables

    _train(training_toy, tmp_path, epochs=1)

    def scored(model, wrapper, images, batch_size=8, refine=False):
        # a model that finds every part at score 0.3 and adds a wrong box at 0.6 on new tables
        out = []
        for image in images:
            ok = found.pop(0)
            obb = np.concatenate([ok[0], [[10.0, 10.0, 8.0, 4.0, 0.0]]])
            out.append({"obb": obb, "cls": np.concatenate([ok[1], [0]]),
                        "score": np.concatenate([np.full(len(ok[1]), 0.3), [0.6]])})
        return out
    from loop_core.augment import AugmentConfig
    from loop_core.other_tables import moved_views
    cfg = TrainConfig(val_fraction=0.5, val_max_frames=2, augment={"background_tables": ["black"]})
    _, val_items = train_module.split_frames(training_toy.subset(["toy_00"]), 0.5, 2)
    found = [(v[1], v[2]) for v in moved_views(training_toy.subset(["toy_00"]), val_items,
                                               AugmentConfig(background_tables=("black",)),
                                               read_image, 0)]
    monkeypatch.setattr(train_module, "predict_oriented", scored)
    record = threshold_on_other_tables(tmp_path, training_toy.subset(["toy_00"]), cfg, 0,
                                       lambda *_: None)
    assert record["source"] == "other tables" and record["views"] == 2 * len(val_items)
    # every part is kept at score <= 0.3 and lost above it: the middle of that run of thresholds
    assert 0.0 < record["value"] <= 0.3 and record["recall"] == 1.0 and record["precision"] < 1
    meta = read_checkpoint(tmp_path / "best.ckpt")["meta"]
    assert meta["score_threshold"] == record
    value, how = resolve_threshold("auto", meta)
    assert value == record["value"] and "moved onto tables the model never saw" in how
    # the end of training rerun on the same checkpoint keeps the training tables' threshold
    from loop_core.io import atomic_save_torch

    ckpt = read_checkpoint(tmp_path / "best.ckpt")
    own = {"value": 0.45, "fscore": 0.5, "precision": 0.6, "recall": 0.4}
    ckpt["meta"]["score_threshold"] = {**record, "training_tables": own}
    atomic_save_torch(ckpt, tmp_path / "best.ckpt")
    found = [(v[1], v[2]) for v in moved_views(training_toy.subset(["toy_00"]), val_items,
                                               AugmentConfig(background_tables=("black",)),
                                               read_image, 0)]
    again = threshold_on_other_tables(tmp_path, training_toy.subset(["toy_00"]), cfg, 0,
                                      lambda *_: None)
    assert again == {**record, "training_tables": own}
    with pytest.raises(Exception, match="threshold"):
        TrainConfig(threshold="median").check()


def test_a_run_too_slow_for_its_budget_is_told_so_from_its_first_steps(training_toy, tmp_path):
    """The pace of the first steps against the time given: a run that would need far more says
    so at once (at which epoch it will stop, what helps); a run that fits says nothing."""
    from loop_core.train import pace_warning

    cfg = TrainConfig(epochs=30, time_budget_min=12, batch_size=8)
    # 1 s a step, 100 steps an epoch: 3000 steps need 50 min, 4.2x the 12 minutes
    warning = pace_warning(cfg, 10, 10.0, 3000, 12, 12.0, 8)
    assert warning and "8.0 images/s" in warning and "4.2x" in warning
    assert "about 7.2 of 30 epochs" in warning and "yolov3_tiny" in warning
    assert pace_warning(cfg, 10, 1.0, 3000, 12, 1.2, 8) is None  # 5 min: it fits
    assert pace_warning(TrainConfig(epochs=30, time_budget_min=None), 10, 10.0, 3000, 12, 12.0,
                        8) is None  # no budget: nothing to warn of
    said = []
    codec, wrapper, meta = _setup(training_toy)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    # thousands of epochs in 6 s: far too slow however fast the machine (the check needs 4 steps)
    cfg = TrainConfig(epochs=5000, freeze_backbone_epochs=0, batch_size=2, val_fraction=0.5,
                      val_max_frames=2, time_budget_min=0.1)
    fit(model, wrapper, training_toy.subset(["toy_00"]), cfg, tmp_path, meta, progress=False,
        log=said.append)
    assert sum("WARNING: at" in s and "train.time_budget_min of 0.1" in s for s in said) == 1


def test_a_detectors_training_note_for_the_device_is_a_warning_once(training_toy, tmp_path):
    """A model's ``training_note(device_type)`` (a GPU detector on a CPU) is printed as a warning
    at the start of its training, once, and not again when the run resumes; a model without one,
    or with nothing to say, gives none (``loop_core.contracts``)."""
    from loop_core import contracts

    codec, wrapper, meta = _setup(training_toy)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    assert contracts.training_note(model, "cpu") is None  # the contract's default
    asked = []
    model.training_note = lambda device: asked.append(device) or (
        "a GPU detector: use the CPU one" if device == "cpu" else None)
    assert contracts.check_detector(model) == []
    said = []
    cfg = TrainConfig(epochs=1, freeze_backbone_epochs=0, batch_size=2, val_fraction=0)
    fit(model, wrapper, training_toy.subset(["toy_00"]), cfg, tmp_path, meta, progress=False,
        log=said.append)
    assert asked == ["cpu"] and said.count("WARNING: a GPU detector: use the CPU one") == 1
    said.clear()
    fit(model, wrapper, training_toy.subset(["toy_00"]), replace(cfg, epochs=2), tmp_path, meta,
        progress=False, log=said.append, resume=True)
    assert not any("GPU detector" in s for s in said)
    assert contracts.training_note(model, "cuda") is None
    model.training_note = "not a method"
    assert contracts.check_detector(model) == ["training_note must be a method"]


# -- resume: a kill at any checkpoint write, never past a better best.ckpt, one model -------------

class _Model(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(2))


def test_resume_never_overwrites_a_better_best_ckpt(tmp_path):
    model = _Model()
    opt = torch.optim.Adam(model.parameters())
    meta = {"detector": {"name": "m"}, "codec": {}, "classes": []}
    state = TrainState(epoch=1, history=[{"epoch": 1, "val_mAP": 0.8}])
    _save(tmp_path, model, opt, state, meta, 0.8)
    # a resumed run starts from last.ckpt's state, as fit() does
    resumed = TrainState(**read_checkpoint(tmp_path / "last.ckpt")["state"])
    assert resumed.best_map == pytest.approx(0.8)
    resumed.epoch = 2
    resumed.history.append({"epoch": 2, "val_mAP": 0.5})
    _save(tmp_path, model, opt, resumed, meta, 0.5)
    best = read_checkpoint(tmp_path / "best.ckpt")["state"]
    assert best["epoch"] == 1 and best["best_map"] == pytest.approx(0.8)


def test_resume_with_another_angle_step_or_class_table_is_refused(training_toy, tmp_path):
    _train(training_toy, tmp_path, epochs=1, step=30.0)
    with pytest.raises(CheckpointError, match="codec"):
        _train(training_toy, tmp_path, epochs=2, resume=True, step=45.0)


def test_temporaries_of_a_kill_9_are_removed_by_the_resume(training_toy, tmp_path):
    """A real ``kill -9`` runs no clean-up, so atomic_open's temporary stays: the resume drops it."""
    _train(training_toy, tmp_path, epochs=1)
    stale = [tmp_path / ".last.ckpt.k9xyz.tmp", tmp_path / ".best.ckpt.k9xyz.tmp"]
    for p in stale:
        p.write_bytes(b"half a checkpoint")
    keep = tmp_path / "notes.tmp"
    keep.write_text("not LOOP's")
    _train(training_toy, tmp_path, epochs=2, resume=True)
    assert not any(p.exists() for p in stale) and keep.exists()


def test_a_kill_at_every_checkpoint_write_resumes(training_toy, tmp_path, monkeypatch):
    _, clean = _train(training_toy, tmp_path / "clean", epochs=2)
    n = 0
    while True:
        n += 1
        out = tmp_path / f"kill_{n}"
        if not killed_at(monkeypatch, n, lambda: _train(training_toy, out, epochs=2)):
            break  # n is past the last write of a whole run
        for name in ("last.ckpt", "best.ckpt"):  # whatever is on disk is whole
            if (out / name).exists():
                read_checkpoint(out / name)
        _, state = _train(training_toy, out, epochs=2, resume=True)
        assert state.epoch == 2
        assert not list(out.glob(".*.tmp")), "a temporary file survived the resume"
        best = read_checkpoint(out / "best.ckpt")["state"]
        assert best["best_map"] == pytest.approx(clean.best_map)
    assert n > 4  # every write of the run was killed once


# -- wrong values are one clear error -------------------------------------------------------------

@pytest.mark.parametrize("key,value", [("epochs", "abc"), ("epochs", -1), ("epochs", 0),
                                       ("batch_size", 2.5), ("lr", 0), ("val_fraction", 1.5),
                                       ("lr_schedule", "linear"), ("epochs", True)])
def test_bad_train_values_are_config_errors(key, value):
    with pytest.raises(ConfigError, match=f"train.{key}"):
        TrainConfig.from_mapping({key: value})


@pytest.mark.parametrize("value", ["abc", pytest.param("-1", marks=pytest.mark.slow)])
def test_cli_train_bad_epochs_is_one_line_and_nonzero(tmp_path, training_toy, value):
    out = subprocess.run([str(LOOP), "train", f"dataset.root={training_toy.root}",
                          f"train.epochs={value}", f"out={tmp_path}/run"],
                         capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert out.returncode == 2, out.stdout + out.stderr
    assert "Traceback" not in out.stderr and "train.epochs" in out.stderr
    assert not (tmp_path / "run" / "done.json").exists()


def test_training_a_frame_whose_image_broke_later_is_a_format_error(toy):
    from loop_core.train import read_image

    path = toy.image_path(toy.scenes[0].frames[0])
    path.write_bytes(b"")
    with pytest.raises(FormatError, match="cannot read image"):
        read_image(path)


# -- the score threshold of validation, stored with the model; the run's name ---------------------

def test_training_stores_the_threshold_in_the_epoch_record_and_meta():
    from loop_core.train import _store_score_threshold

    meta, record = {}, {"epoch": 3}
    # F = 1 for every threshold from 0.05 to 0.2: the middle of that run
    _store_score_threshold(meta, record, one_image_result([0.3, 0.2], [0.02]))
    assert record["val_score_threshold"] == pytest.approx(0.1)
    assert meta["score_threshold"]["value"] == pytest.approx(0.1)
    assert meta["score_threshold"]["epoch"] == 3 and meta["score_threshold"]["fscore"] == 1.0
    record = {"epoch": 4}  # a later epoch that finds nothing right carries no threshold
    _store_score_threshold(meta, record, one_image_result([], [0.4]))
    assert "score_threshold" not in meta and "val_score_threshold" not in record


def test_train_names_the_detector_preset(compose):
    from hydra.core.hydra_config import HydraConfig

    from loop_core.commands._common import detector_preset
    from loop_core.commands.train import default_out

    cfg = compose("train", [])
    assert cfg.out is None and cfg.detector.name == "yolov3"
    assert detector_preset(cfg) == "yolov3"  # outside a Hydra run: the plugin's name
    from loop_core.config import compose as loop_compose

    full = loop_compose("train", ["codec.angle_step=20"], return_hydra_config=True)
    HydraConfig.instance().set_config(full)
    try:
        assert detector_preset(full) == "yolov3_tiny"
        assert default_out(full, detector_preset(full)) == "runs/models/yolov3_tiny_20"
    finally:
        HydraConfig.instance().cfg = None


def test_balanced_order_gives_each_scene_an_equal_share():
    """``train.scene_balance``: 90 frames of one scene and 10 of another make an epoch of 100
    samples, 50 of each; the short scene's frames 5 times each, the long one's at most once; the
    order depends on the generator's seed alone."""
    import collections

    from loop_core.train import balanced_order

    groups = [0] * 90 + [1] * 10
    order = balanced_order(groups, torch.Generator().manual_seed(3))
    assert len(order) == 100
    count = collections.Counter(order)
    assert sum(1 for i in order if groups[i] == 1) == 50
    assert all(count[i] == 5 for i in range(90, 100))
    assert max(count[i] for i in range(90)) == 1
    assert order == balanced_order(groups, torch.Generator().manual_seed(3))
    assert order != balanced_order(groups, torch.Generator().manual_seed(4))
    # three scenes, 10 samples: shares 4, 3, 3 in some order
    shares = collections.Counter(balanced_order([0] * 6 + [1] * 2 + [2] * 2,
                                                torch.Generator().manual_seed(0)))
    per_scene = sorted(sum(v for i, v in shares.items() if g[0] <= i < g[1])
                       for g in ((0, 6), (6, 8), (8, 10)))
    assert per_scene == [3, 3, 4]


def test_balanced_shuffle_splits_one_order_over_the_ranks():
    """Two ranks take every other index of the one balanced order of their epoch (padded to an
    even length, as ``DistributedSampler`` pads), and the order changes with the epoch."""
    from loop_core.train import BalancedShuffle, balanced_order

    groups = [0] * 7 + [1] * 2
    ranks = [BalancedShuffle(groups, seed=5, rank=r, world=2) for r in (0, 1)]
    for sampler in ranks:
        sampler.set_epoch(2)
    parts = [list(s) for s in ranks]
    assert [len(p) for p in parts] == [5, 5] == [len(s) for s in ranks]
    whole = balanced_order(groups, torch.Generator().manual_seed(5 * 1000 + 2))
    whole += whole[:1]
    assert parts[0] == whole[0::2] and parts[1] == whole[1::2]
    ranks[0].set_epoch(3)
    assert list(ranks[0]) != parts[0]


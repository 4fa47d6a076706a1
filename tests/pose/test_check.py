"""loop_core.pose.check and train.check_pose_stage: the pose stage is switched off for the parts
whose validation AP it costs, those parts' detections then pass unrefined, and the choice
travels with the checkpoint and its ONNX export."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from tests.pose.test_pose import learnt, part_texture, render

from loop_core.pose.check import (OTHER_TABLES_TOLERANCE, TOLERANCE, costs, parts_off,
                                  parts_off_on_other_tables, report, summary)
from loop_core.pose.stage import PoseConfig, PoseRefiner


def _result(aps, m):
    return {"per_class": [{"ap": a} for a in aps], "mAP": m, "num_images": 7}


def test_on_new_tables_a_cost_is_a_fraction_of_the_part_s_usable_ap():
    """On the moved views a part is off when the stage costs it more than
    OTHER_TABLES_TOLERANCE of its usable AP: the demo's clip (0.976 -> 0.958, 1.8%) stays on,
    the Rokey screwdriver (0.102 -> 0.079, 22%) goes off; on the validation frames the absolute
    TOLERANCE rules."""
    assert OTHER_TABLES_TOLERANCE == 0.10
    with_stage = _result([0.958, 0.079, 0.5 * (1 - OTHER_TABLES_TOLERANCE) + 1e-6, 0.9, None], 0)
    without = _result([0.976, 0.102, 0.5, 0.8, 0.4], 0)
    assert parts_off_on_other_tables(with_stage, without) == [1]
    assert parts_off(with_stage, without) == [0, 1, 2]  # the validation frames' rule
    assert costs(0.44, 0.5, 0.0, 0.1) and not costs(0.46, 0.5, 0.0, 0.1)
    assert costs(0.48, 0.5) and not costs(0.495, 0.5) and not costs(None, 0.5)
    assert not costs(0.44, 0.5, 0.1, 0.1)  # both must hold


def test_a_part_whose_usable_ap_falls_is_off_and_the_rest_stay_on():
    with_stage = _result([0.90, 0.30, 0.50 - TOLERANCE / 2, None, 0.2, 0.80], 0.5)
    without = _result([0.85, 0.45, 0.50, None, None, 0.90], 0.6)
    # part 5 loses AP with the stage, but the stage turns its flipped headings round
    without["pose"] = {"per_class": [{"flip_rate": 0.0}] * 5 + [{"flip_rate": 0.3}]}
    with_stage["pose"] = {"per_class": [{"flip_rate": 0.0}] * 5 + [{"flip_rate": 0.0}]}
    off = parts_off(with_stage, without)
    assert off == [1]  # 2 fell by less than the tolerance; 3 and 4 have nothing to compare
    record = report(with_stage, without, off, ["a", "b", "c", "d", "e", "f"])
    assert record["parts"]["b"] == {"ap_with": 0.3, "ap_without": 0.45, "usable_ap_with": 0.3,
                                    "usable_ap_without": 0.45, "on": False}
    assert record["parts"]["f"]["usable_ap_without"] == pytest.approx(0.63)
    assert record["parts"]["d"]["on"] and record["parts"]["f"]["on"] and record["frames"] == 7
    line = summary(record)
    assert "on for 5 parts, off for 1" in line and "b 0.450 -> 0.300" in line
    assert "off for" not in summary(report(with_stage, without, [], list("abcdef")))


@pytest.fixture(scope="module")
def template():
    return learnt("print")[1]


def test_a_part_that_is_off_passes_unrefined(template):
    rng = np.random.default_rng(3)
    true = np.array([160.0, 120.0, 90.0, 36.0, 0.3])
    image = render(part_texture("print", rng), true, rng)
    detection = true + [4.0, -3.0, 8.0, 0.0, np.radians(7)]
    pred = {"obb": detection[None], "cls": np.array([0]), "score": np.array([0.9])}
    on = PoseRefiner([template], [1], PoseConfig(min_score=0.0)).refine(image, pred)
    off = PoseRefiner([template], [1], PoseConfig(min_score=0.0), off=[0]).refine(image, pred)
    assert np.abs(on["obb"][0, :2] - true[:2]).max() < 1.0  # refined
    assert np.array_equal(off["obb"], pred["obb"]) and np.array_equal(off["score"], pred["score"])
    state = PoseRefiner([template], [1], off=[0]).state()
    assert state["off"] == [0] and PoseRefiner.from_state(state, [1]).off == {0}


def test_the_off_list_is_checked_and_exported(template, tmp_path):
    from loop_core.export import read_pose_templates, write_pose_templates
    from loop_core.model_io import pose_state_problem

    state = PoseRefiner([template, None], [1, 1], off=[1]).state()
    assert pose_state_problem(state, 2) is None
    for bad in ([2], [-1], ["0"], "0", [True]):
        assert "parts off" in pose_state_problem({**state, "off": bad}, 2)
    onnx = tmp_path / "m.onnx"
    write_pose_templates(onnx, state)
    assert read_pose_templates(onnx, 2)["off"] == [1]


def test_check_pose_stage_switches_off_what_costs_ap(tmp_path, monkeypatch):
    """The check on a real checkpoint: the validation runs both ways, the parts it costs are
    written into best.ckpt (templates kept) with the record, and a reloaded model skips them."""
    import torch

    from loop_core import train
    from loop_core.model_io import load_model, read_checkpoint

    from tests import FIXTURE_PLUGIN

    sys.path.insert(0, str(FIXTURE_PLUGIN))
    from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny
    from tests.fcos_tiny import fcos_tiny_setup, register_fcos_tiny

    from loop_core.kit.testing import make_toy_dataset

    register_fcos_tiny("fcos_tiny_check")
    toy = make_toy_dataset(tmp_path / "toy", frames=6, layout="pair")
    codec, wrapper, meta = fcos_tiny_setup(toy, "fcos_tiny_check", 30.0)
    cfg = train.TrainConfig(epochs=1, batch_size=2, val_fraction=0.5, val_max_frames=2)
    pose = train.learn_pose_stage(toy, wrapper, cfg, log=lambda *_: None)
    assert pose is not None
    torch.manual_seed(0)
    model = build_fcos_tiny(codec.num_expanded, CONFIG)
    out = tmp_path / "model"
    train.fit(model, wrapper, toy, cfg, out, meta, progress=False, log=lambda *_: None,
              extras={"pose": pose})
    # the validation, told apart: with the stage class 1 loses AP, class 0 gains
    calls, refined = [], []
    ways = train.predict_oriented_ways

    def tagged_ways(model, wrapper, images, batch_size, refines=(True, False)):
        out = ways(model, wrapper, images, batch_size, refines)
        calls.append(sorted(out))  # one run of the detector for both ways
        refined.extend(out[True])
        return {r: [{**p, "refined": r} for p in preds] for r, preds in out.items()}

    def fake_evaluate(gts, preds, num_classes, **_):
        aps = [0.6, 0.2] if preds[0]["refined"] else [0.5, 0.4]
        return {"per_class": [{"ap": a} for a in aps], "mAP": float(np.mean(aps)),
                "num_images": len(gts)}

    import loop_core.evaluation

    monkeypatch.setattr(train, "predict_oriented_ways", tagged_ways)
    monkeypatch.setattr(loop_core.evaluation, "evaluate", fake_evaluate)
    said = []
    record = train.check_pose_stage(out, toy, cfg, log=said.append, views=[])
    assert calls == [[False, True]] and record["frames"] == 2 and "other_tables" not in record
    assert [p["on"] for p in record["parts"].values()] == [True, False]
    assert "off for 1" in said[0]
    # how often each part's confident fits were accepted, for loop predict's own check
    from loop_core.pose.stage import PoseConfig

    keep = PoseConfig().keep_score
    fits = record["fits"]
    assert fits["min_score"] == keep and list(fits["parts"]) == toy.class_names
    for c, name in enumerate(toy.class_names):
        mine = [(p["pose_ok"][k], p["score"][k]) for p in refined for k in range(len(p["cls"]))
                if p["cls"][k] == c and np.isfinite(p["pose_ncc"][k]) and p["score"][k] >= keep]
        assert fits["parts"][name] == {"accepted": sum(bool(ok) for ok, _ in mine),
                                       "fitted": len(mine)}
    ckpt = read_checkpoint(out / "best.ckpt")
    assert ckpt["pose"]["off"] == [1] and ckpt["meta"]["pose_check"] == record
    assert sum(t is not None for t in ckpt["pose"]["templates"]) == sum(
        t is not None for t in pose["templates"])  # templates kept
    _, reloaded, _ = load_model(out / "best.ckpt")
    assert reloaded.pose.off == {1}
    assert train.check_pose_stage(out, toy, train.TrainConfig(pose_check=False)) is None


def test_a_part_the_stage_costs_on_new_tables_is_off(tmp_path, monkeypatch):
    """With ``pose_check_other_tables`` the check also runs on the validation parts moved onto
    new tables: a part the stage serves on the training tables' frames but costs on the new
    tables is switched off, and the record and the log line say where."""
    import torch

    from loop_core import other_tables, train
    from loop_core.model_io import read_checkpoint

    from tests import FIXTURE_PLUGIN

    sys.path.insert(0, str(FIXTURE_PLUGIN))
    from loop_fcos_tiny.plugin import CONFIG, build_fcos_tiny
    from tests.fcos_tiny import fcos_tiny_setup, register_fcos_tiny

    from loop_core.kit.testing import make_toy_dataset

    register_fcos_tiny("fcos_tiny_moved")
    toy = make_toy_dataset(tmp_path / "toy", frames=6, layout="pair")
    codec, wrapper, meta = fcos_tiny_setup(toy, "fcos_tiny_moved", 30.0)
    cfg = train.TrainConfig(epochs=1, batch_size=2, val_fraction=0.5, val_max_frames=2,
                            pose_check_other_tables=True)
    pose = train.learn_pose_stage(toy, wrapper, cfg, log=lambda *_: None)
    torch.manual_seed(0)
    out = tmp_path / "model"
    train.fit(build_fcos_tiny(codec.num_expanded, CONFIG), wrapper, toy, cfg, out, meta,
              progress=False, log=lambda *_: None, extras={"pose": pose})
    views = train.other_table_views(toy, cfg, seed=0)
    assert len(views) == 2 * 2 and all(v[0].ndim == 3 and len(v[1]) for v in views)
    assert [v[1].tolist() for v in train.other_table_views(toy, cfg, seed=0)] == [
        v[1].tolist() for v in views]  # the same views every time

    def fake_evaluate(gts, preds, num_classes, **_):
        return {"per_class": [{"ap": 0.6}, {"ap": 0.5}], "mAP": 0.55, "num_images": len(gts)}

    moved_calls = []

    def fake_scored(preds, views, num_classes, symmetry, class_names=None):
        refined = preds[0]
        moved_calls.append(len(views))
        # part 0 loses usable AP on the new tables with the stage; part 1 gains
        with_stage = moved_calls == [len(views)]
        aps = [0.3, 0.7] if with_stage else [0.5, 0.6]
        assert isinstance(refined, dict)
        return {"per_class": [{"ap": a} for a in aps], "mAP": float(np.mean(aps)),
                "num_images": len(views)}

    import loop_core.evaluation

    monkeypatch.setattr(loop_core.evaluation, "evaluate", fake_evaluate)
    monkeypatch.setattr(other_tables, "score_views", fake_scored)
    said = []
    record = train.check_pose_stage(out, toy, cfg, log=said.append)
    assert moved_calls == [len(views)] * 2
    assert [p["on"] for p in record["parts"].values()] == [False, True]
    assert record["other_tables"]["views"] == len(views)
    assert record["other_tables"]["parts"][toy.class_names[0]]["usable_ap_with"] == 0.3
    assert "views of their parts on new tables" in said[0]
    assert f"{toy.class_names[0]} 0.500 -> 0.300 new tables" in said[0]
    assert record["other_tables"]["tolerance_fraction"] == OTHER_TABLES_TOLERANCE
    assert read_checkpoint(out / "best.ckpt")["pose"]["off"] == [0]
    assert train.other_table_views(toy, train.TrainConfig(val_fraction=0.0), seed=0) == []
    # by default the check stays on the validation frames: no views made, part 0 stays on
    moved_calls.clear()
    default = train.TrainConfig(epochs=1, batch_size=2, val_fraction=0.5, val_max_frames=2)
    assert not default.pose_check_other_tables
    record = train.check_pose_stage(out, toy, default, log=said.append)
    assert moved_calls == [] and "other_tables" not in record
    assert read_checkpoint(out / "best.ckpt")["pose"]["off"] == []
    with pytest.raises(Exception, match="pose_check_other_tables"):
        train.TrainConfig(pose_check_other_tables="yes").check()

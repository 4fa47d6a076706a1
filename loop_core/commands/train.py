"""``loop train``: train a LOOP model on a labelled dataset (checkpoints in ``out``)."""

from __future__ import annotations

HELP = "train a LOOP model (any detector plugin x angle codec) on a labelled dataset"


def main(cfg) -> int:
    from pathlib import Path

    from loop_core.data.formats.native import read_dataset
    from loop_core.model_io import (build_detector, make_codec, make_meta, make_wrapper,
                                    to_plain, training_boxes_wh)
    from loop_core.train import TrainConfig, fit, seed_everything

    seed_everything(int(cfg.seed))
    dataset = read_dataset(cfg.dataset.root)
    names = list(cfg.scenes) if cfg.scenes else dataset.split().get("train", [])
    if not names:
        raise SystemExit(f"no training scenes in {cfg.dataset.root} (no scene has split 'train'); "
                         f"pass scenes=[...]")
    train_set = dataset.subset(names)
    codec = make_codec(dataset.classes, cfg.codec)
    wrapper = make_wrapper(dataset.classes, codec, cfg.wrapper)
    train_cfg = TrainConfig.from_mapping(to_plain(cfg.train))
    model = build_detector(cfg.detector, codec.num_expanded)
    if hasattr(model, "prepare"):  # e.g. YOLOv3's anchors from k-means on the training AABBs
        model.prepare(training_boxes_wh(train_set, wrapper, train_cfg.visibility_threshold))
    meta = make_meta(cfg.detector, codec, dataset.classes, wrapper)
    print(f"training {cfg.detector.name} x LOOP_{codec.step_deg:g} ({codec.num_expanded} expanded "
          f"classes) on {len(names)} scenes, {sum(len(s) for s in train_set.scenes)} frames -> {cfg.out}")
    state = fit(model, wrapper, train_set, train_cfg, Path(cfg.out), meta, seed=int(cfg.seed),
                resume=bool(cfg.resume), progress=bool(cfg.progress))
    best = max((h.get("val_mAP", -1) for h in state.history), default=-1)
    print(f"done: {state.epoch} epochs, {state.elapsed_s / 60:.1f} min"
          + (f", best val mAP {best:.3f}" if best >= 0 else "") + f"; checkpoints in {cfg.out}")
    return 0

"""``loop eval``: the paper's protocol for one method on held-out scenes."""

from __future__ import annotations

HELP = "evaluate a trained model or a baseline on held-out scenes (P/R/F/IoU/OIoU/mAP tables)"


def self_checked(predictor, meta: dict, dataset, scene: str, trained_off, cfg):
    """``predictor`` as ``loop predict`` runs it on the frames of ``scene`` (a video of its
    own): the pose stage as trained (``trained_off``), checked on the scene's first
    ``cfg.self_check`` frames and then on every frame scored (:func:`loop_core.pose.shift.
    self_checked`); the predictor itself where the checkpoint records no fits or has no pose
    stage."""
    from loop_core.inference import read_image
    from loop_core.methods import scene_frames
    from loop_core.pose.shift import self_checked as checked

    refiner = getattr(predictor, "pose_refiner", None)
    if refiner is None:
        return predictor
    refiner.off = trained_off  # each scene starts from the stage as trained
    frames = scene_frames(dataset, [scene], cfg.visibility_threshold,
                          int(cfg.every))[:int(cfg.self_check)]
    scored, _ = checked(predictor, (read_image(dataset.image_path(f)) for f in frames),
                        (meta.get("pose_check") or {}).get("fits"), dataset.class_names,
                        log=lambda line: print(f"{scene}: {line}"))
    return scored


def main(cfg) -> int:
    from pathlib import Path

    from loop_core import report
    from loop_core.data.formats.native import read_dataset
    from loop_core.model_io import check_class_table
    from loop_core.methods import (baseline_predictor, evaluate_scenes, first_frames,
                                   loop_predictor)

    if (cfg.checkpoint is None) == (cfg.method is None):
        raise SystemExit("give exactly one of checkpoint=PATH (a LOOP model) or method=NAME "
                         "(a baseline plugin, see `loop plugins`)")
    from loop_core.commands._common import require_dataset

    dataset = read_dataset(require_dataset(cfg, "eval"))
    split = dataset.split()
    scenes = list(cfg.scenes) if cfg.scenes else split.get("simple", []) + split.get("hard", [])
    if not scenes:  # a user's own held-out dataset (`loop label` of videos kept out of training)
        scenes = [s.name for s in dataset.scenes]
        if not scenes:
            raise SystemExit(f"{cfg.dataset.root} has no scenes to score")
        print(f"no held-out (simple/hard) scenes in {cfg.dataset.root}: scoring all its "
              f"{len(scenes)} scene(s) ({', '.join(scenes)}; scenes=[...] picks some). They must "
              f"be videos the model was not trained on, or the figures are its training frames'.")
    if cfg.checkpoint is not None:
        from loop_core.device import announce

        announce()
        predictor, meta = loop_predictor(cfg.checkpoint, wrapper_overrides=cfg.wrapper)
        check_class_table(meta, dataset, cfg.checkpoint)
        name = Path(cfg.checkpoint).parent.name
    else:
        fit = first_frames(dataset, split.get("train", []), cfg.visibility_threshold)
        predictor = baseline_predictor(cfg.method, None, fit)
        name = cfg.method
    results = {}
    trained_off = getattr(getattr(predictor, "pose_refiner", None), "off", None)
    for scene in scenes:  # scene by scene, each table printed as soon as it is scored
        scored = predictor
        if cfg.checkpoint is not None and int(cfg.get("self_check", 0)) > 0:
            scored = self_checked(predictor, meta, dataset, scene, trained_off, cfg)
        run = evaluate_scenes(scored, dataset, {scene: [scene]}, cfg.visibility_threshold,
                              int(cfg.every), iou_threshold=cfg.iou_threshold,
                              score_threshold=cfg.score_threshold, name=name,
                              progress=bool(cfg.progress))[scene]
        results[scene] = run.result
        print(f"\n## {name} on {scene} (mAP {results[scene]['mAP'] or 0:.3f})\n")
        print(report.to_markdown(report.metrics_table({name: results[scene]})))
    if cfg.out:
        out = Path(cfg.out)
        for scene, result in results.items():
            report.write_report(out / scene, {name: result}, name=scene)
        print(f"\nwrote {out}")
    return 0

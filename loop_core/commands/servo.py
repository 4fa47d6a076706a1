"""``loop servo``: the paper's visual-servo pick-and-place in a simulated eye-in-hand cell."""

from __future__ import annotations

HELP = "simulate the paper's visual-servo pick-and-place (both laws) and report grasp success"


def make_detector_factory(cfg, score_floor: float):
    """``(rng -> detector, description dict)`` from the config (oracle, checkpoint or baseline);
    real detectors return their detections down to ``score_floor`` (``ServoConfig.score_floor``)."""
    from loop_core.model_io import to_plain
    from loop_core.servo.detectors import baseline_detector, checkpoint_detector
    from loop_core.servo.oracle import OracleDetector, OracleNoise

    if cfg.checkpoint:
        from loop_core.device import announce

        announce()
        wrapper = to_plain(cfg.get("wrapper") or {})
        det = checkpoint_detector(cfg.checkpoint, score_floor, wrapper)
        return (lambda rng: det), {"kind": "checkpoint", "checkpoint": str(cfg.checkpoint),
                                   "score_floor": score_floor, "wrapper": wrapper}
    if cfg.method == "oracle":
        o = to_plain(cfg.oracle)
        try:
            noise = OracleNoise(**{**o, "flip_parts": tuple(o.get("flip_parts", ()))})
        except (TypeError, ValueError) as err:
            raise SystemExit(f"conf/servo.yaml: {err}") from None
        return (lambda rng: OracleDetector(noise, rng)), {"kind": "oracle", **noise.as_dict()}
    det = baseline_detector(str(cfg.method), cfg.dataset.root,
                            float(cfg.dataset.get("visibility_threshold", 0.5)),
                            score_floor)
    return (lambda rng: det), {"kind": "baseline", "method": str(cfg.method),
                               "dataset": str(cfg.dataset.root)}


def main(cfg) -> int:
    from pathlib import Path

    from loop_core.model_io import to_plain
    from loop_core.servo.control import LAWS
    from loop_core.servo.episode import ServoConfig
    from loop_core.servo.grasp import Gripper
    from loop_core.servo.run import CellConfig, run_cell, scene_indices, summarize
    from loop_core.servo.report import write_outputs

    def tuples(d: dict) -> dict:
        return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}

    try:
        servo = ServoConfig(**tuples(to_plain(cfg.servo)))
        cell = CellConfig(**tuples(to_plain(cfg.cell)))
        gripper = Gripper(**to_plain(cfg.gripper))
    except (TypeError, ValueError) as err:
        raise SystemExit(f"conf/servo.yaml: {err}") from None
    laws = [str(law) for law in cfg.laws]
    if not laws or any(law not in LAWS for law in laws):
        raise SystemExit(f"conf/servo.yaml: laws={laws}; choose among {', '.join(LAWS)}")
    factory, detector_info = make_detector_factory(cfg, servo.score_floor)
    strip = (int(cfg.strip.scene), str(cfg.strip.part)) if cfg.get("strip") else None
    chosen = not isinstance(cfg.scenes, (int, str))  # a list of scene indices, not a count
    try:
        scenes = scene_indices([int(s) for s in cfg.scenes] if chosen else int(cfg.scenes))
    except (TypeError, ValueError) as err:
        raise SystemExit(f"conf/servo.yaml: scenes={cfg.scenes}: give a count (scenes=20) or a "
                         f"list of scene indices ('scenes=[4,9]') ({err})") from None
    result = run_cell(factory, cell, servo, laws, scenes, int(cfg.seed), gripper, strip,
                      progress=bool(cfg.progress))
    summary = summarize(result, servo.symmetric_parts)
    config = {"detector": detector_info, "servo": to_plain(cfg.servo), "cell": to_plain(cfg.cell),
              "gripper": to_plain(cfg.gripper), "scenes": scenes if chosen else len(scenes),
              "seed": int(cfg.seed),
              "laws": laws}
    table = write_outputs(Path(cfg.out), result, summary, config, list(cfg.plot_parts or []))
    print(table)
    print(f"results -> {cfg.out}/servo.json, servo.md, errors_*.png"
          + (", strip.png" if result.strip is not None else ""))
    return 0

"""Robot guidance (paper section 4.E): grasp success of the simulated visual-servo cell.

``servo_oracle`` runs ``loop_core.servo.run_cell`` with the noisy oracle detector over 20 scenes;
in each scene every one of the 12 parts is servoed once from a random start (random yaw, target
off-centre), with the plain law and with the symmetric law (``e_theta_sym`` for artifact_orange
and box_brown), from the same start with the same noise draws. The camera is the demo data's
(640x480, focal 600 px, 480 mm: 1.25 px/mm), the settings are ``conf/servo.yaml``'s defaults and
the oracle's noise is recorded in the figures (``oracle.*``). Figures: per part and overall
grasp success (``grasped``: centre within the jaw tolerance, heading within 10 degrees modulo
pi), success with the right heading (modulo 2 pi), and mean steps to converge. The full table is
written to ``bench/results/servo_oracle.md``.

``servo_loop10`` is the same with the trained demo LOOP_10 model instead of the oracle
(``runs/demo/methods/loop_10/best.ckpt``, or the file named by ``LOOP_SERVO_CHECKPOINT``); it is
registered only when that checkpoint exists (run ``make demo`` first). The paper: 92.5 % with the
plain law, 100 % with the symmetric law.
"""

from __future__ import annotations

import os
from pathlib import Path

from bench.harness import RESULTS_DIR, benchmark

ROOT = Path(__file__).resolve().parent.parent
CHECKPOINT = Path(os.environ.get("LOOP_SERVO_CHECKPOINT",
                                 ROOT / "runs" / "demo" / "methods" / "loop_10" / "best.ckpt"))


def _settings():
    """The defaults of conf/servo.yaml as the dataclasses run_cell takes."""
    from omegaconf import OmegaConf

    from loop_core.servo.episode import ServoConfig
    from loop_core.servo.grasp import Gripper
    from loop_core.servo.oracle import OracleNoise
    from loop_core.servo.run import CellConfig

    raw = OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "servo.yaml"))

    def tuples(d):
        return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}

    return (ServoConfig(**tuples(raw["servo"])), CellConfig(**tuples(raw["cell"])),
            Gripper(**raw["gripper"]), OracleNoise(**tuples(raw["oracle"])), raw)


def _figures(summary: dict) -> dict:
    fig = {}
    for law, table in summary.items():
        o = table["overall"]
        fig[f"{law}.overall.success"] = round(o["success"], 4)
        fig[f"{law}.overall.right_heading"] = round(o["right_heading"], 4)
        steps = o["steps_mean"]
        fig[f"{law}.overall.steps_mean"] = None if steps is None else round(steps, 2)
    for law, table in summary.items():
        for name, row in table["parts"].items():
            fig[f"{law}.{name}.success"] = round(row["success"], 4)
    return fig


def _run(make_detector, quick: bool, detector_figures: dict, table_name: str) -> dict:
    from dataclasses import replace

    from loop_core.io import atomic_write_text
    from loop_core.servo.report import markdown_table
    from loop_core.servo.run import run_cell, summarize

    servo, cell, gripper, _, raw = _settings()
    scenes = 20
    if quick:
        scenes = 1
        cell = replace(cell, width=320, height=240, parts=("glue", "box_brown"),
                       region_mm=(260.0, 200.0), backgrounds=("black",))
        servo = replace(servo, max_steps=20)
    result = run_cell(make_detector, cell, servo, raw["laws"], scenes, seed=0, gripper=gripper,
                      progress=not quick)
    summary = summarize(result, servo.symmetric_parts)
    figures = {"scenes": scenes, "runs_per_law": len(next(iter(result.episodes.values()))),
               "camera": f"{cell.width}x{cell.height}, {cell.height_mm:g} mm, "
                         f"{cell.camera().scale():.3g} px/mm",
               "servo": f"k_t {servo.k_t}, k_theta {servo.k_theta}, tol {servo.tol_px} px / "
                        f"{servo.tol_deg} deg, settle {servo.settle}, budget {servo.max_steps}",
               **detector_figures, **_figures(summary)}
    if not quick:
        atomic_write_text(RESULTS_DIR / f"{table_name}.md",
                          f"# {table_name}\n\n{scenes} scenes per part, "
                          f"{figures['camera']}; {figures['servo']}\n\n" + markdown_table(summary))
    return figures


@benchmark("servo_oracle", "simulated visual-servo pick-and-place, noisy oracle detector: grasp "
                           "success per part, plain vs symmetric law, 20 scenes per part")
def bench_servo_oracle(quick: bool) -> dict:
    from loop_core.servo.oracle import OracleDetector

    noise = _settings()[3]
    info = {f"oracle.{k}": (", ".join(v) if isinstance(v, list) else v)
            for k, v in noise.as_dict().items()}
    return _run(lambda rng: OracleDetector(noise, rng), quick, info, "servo_oracle")


if CHECKPOINT.is_file():
    @benchmark("servo_loop10", "simulated visual-servo pick-and-place driven by the trained demo "
                               "LOOP_10 model: grasp success per part, plain vs symmetric law, 20 "
                               "scenes per part")
    def bench_servo_loop10(quick: bool) -> dict:
        from loop_core.servo.detectors import checkpoint_detector

        threshold = 0.1  # loop servo's default (docs/servo.md)
        det = checkpoint_detector(CHECKPOINT, score_threshold=threshold)
        shown = CHECKPOINT.relative_to(ROOT) if CHECKPOINT.is_relative_to(ROOT) else CHECKPOINT
        return _run(lambda rng: det, quick, {"checkpoint": str(shown),
                                             "score_threshold": threshold}, "servo_loop10")

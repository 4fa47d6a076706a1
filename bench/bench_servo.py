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
    """The defaults of conf/servo.yaml (composed as `loop servo` does: the cell's realism is the
    demo dataset's) as the dataclasses run_cell takes."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from loop_core.paths import conf_dir
    from loop_core.servo.episode import ServoConfig
    from loop_core.servo.grasp import Gripper
    from loop_core.servo.oracle import OracleNoise
    from loop_core.servo.run import CellConfig

    from loop_core.config import activate

    activate()  # LOOP's search path (the plugins' config folders) for Hydra
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        raw = OmegaConf.to_container(compose(config_name="servo"), resolve=True)

    def tuples(d):
        return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}

    return (ServoConfig(**tuples(raw["servo"])), CellConfig(**tuples(raw["cell"])),
            Gripper(**raw["gripper"]), OracleNoise(**tuples(raw["oracle"])), raw)


def _demo_detector(score: str = "score_floor"):
    """``(servo, cell, detector)``: conf/servo.yaml's settings and the demo checkpoint's model
    as `loop servo` drives it (its ``wrapper`` overrides), returning detections down to the
    ServoConfig threshold named by ``score`` (``score_floor`` or ``acquire_score``)."""
    from loop_core.servo.detectors import checkpoint_detector

    servo, cell, _, _, raw = _settings()
    det = checkpoint_detector(CHECKPOINT, getattr(servo, score), raw.get("wrapper") or None)
    return servo, cell, det


def _shown(path: Path) -> str:
    """``path`` relative to the repository when it is inside it (as the figures record it)."""
    return str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)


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
    from loop_core.servo.failures import failure_tables, markdown_failures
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
    failures = failure_tables(result.episodes, servo.tol_px, servo.tol_deg)
    figures = {"scenes": scenes, "runs_per_law": len(next(iter(result.episodes.values()))),
               "camera": f"{cell.width}x{cell.height}, {cell.height_mm:g} mm, "
                         f"{cell.camera().scale():.3g} px/mm",
               "servo": f"k_t {servo.k_t}, k_theta {servo.k_theta}, tol {servo.tol_px} px / "
                        f"{servo.tol_deg} deg, settle {servo.settle}, budget {servo.max_steps}, "
                        f"search {servo.search_deg:g} deg, verify {'on' if servo.verify else 'off'}"
                        f", coast {'on' if servo.coast else 'off'}, find after {servo.find_after}"
                        f" (ncc {servo.find_ncc:g}), a first pick under {servo.confirm_below:g} "
                        f"needs ncc {servo.confirm_ncc:g}, grey retry "
                        f"{'on' if servo.grey_retry else 'off'}",
               **detector_figures, **_figures(summary)}
    for law, eps in result.episodes.items():  # views whose observation was the pose stage's fit
        figures[f"{law}.verified_views_per_run"] = round(
            float(sum(e.verified for e in eps)) / max(1, len(eps)), 2)
    for law, table in failures.items():
        runs = max(1, sum(table["overall"].values()))
        figures.update({f"{law}.failures.{mode}": round(n / runs, 4)
                        for mode, n in table["overall"].items()})
    if not quick:  # every run with its trace, for the failure analysis (as `loop servo` writes)
        from loop_core.servo.report import write_outputs

        write_outputs(ROOT / "runs" / "bench" / table_name, result, summary,
                      {"detector": detector_figures, "servo": raw["servo"], "cell": raw["cell"],
                       "gripper": raw["gripper"], "scenes": scenes, "seed": 0,
                       "laws": list(raw["laws"])})
        atomic_write_text(RESULTS_DIR / f"{table_name}.md",
                          f"# {table_name}\n\n{scenes} scenes per part, "
                          f"{figures['camera']}; {figures['servo']}\n\n" + markdown_table(summary)
                          + "\nWhy runs fail (`loop_core.servo.failures`):\n\n"
                          + markdown_failures(failures))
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
        servo, _, det = _demo_detector()
        return _run(lambda rng: det, quick, {"checkpoint": _shown(CHECKPOINT),
                                             "acquire_score": servo.acquire_score,
                                             "track_score": servo.track_score}, "servo_loop10")


def centre_sweep(detector, cell, scenes: int, offsets_px, parts=None, seed: int = 0) -> list[dict]:
    """The detected centre of each part seen by a camera aligned on it (image heading 0) and then
    shifted by each of ``offsets_px`` along the image x axis and along the y axis, in ``scenes``
    servo scenes (``detector`` as in :mod:`loop_core.servo.detectors`): one record
    ``{"part", "axis", "offset", "true", "obs"}`` per view (``true`` and
    ``obs``: the true and detected centre minus the image centre, px; ``obs`` is ``None`` when
    the part was not detected within 30 px)."""
    import numpy as np

    from loop_core.servo.run import scene_simulator
    from loop_core.servo.sim import Pose, camera_to_table_velocity
    from loop_core.synth.parts import PART_NAMES

    records = []
    for s in range(scenes):
        sim, _, _ = scene_simulator(seed, s, cell, rng=np.random.default_rng([seed, s, 7]),
                                    realism=None)  # the flat parts
        layout = sim.layout
        for k, cls in enumerate(layout.parts):
            name = PART_NAMES[int(cls)]
            if parts is not None and name not in parts:
                continue
            x, y, psi = layout.poses[k]
            for axis in (0, 1):
                for off in offsets_px:
                    shift = np.zeros(2)
                    shift[axis] = off
                    d = camera_to_table_velocity(shift / sim.px_per_mm, psi)
                    sim.reset(Pose(float(x - d[0]), float(y - d[1]), float(psi)))
                    image, gt, vis = sim.view()
                    det = detector(image, (gt, layout.parts, vis))
                    true = gt[k, :2] - sim.centre
                    obs = None
                    sel = np.flatnonzero(det["cls"] == cls)
                    if len(sel):
                        dist = np.linalg.norm(det["obb"][sel, :2] - gt[k, :2], axis=1)
                        if dist.min() <= 30.0:
                            obs = det["obb"][sel[np.argmin(dist)], :2] - sim.centre
                    records.append({"part": name, "axis": "xy"[axis], "offset": float(off),
                                    "true": true.tolist(),
                                    "obs": None if obs is None else obs.tolist()})
    return records


def centre_figures(records: list[dict], tol_px: float) -> dict:
    """Centre error statistics of :func:`centre_sweep`'s records: detected share, ``|obs - true|``
    mean / median / 90th percentile (px, overall and per shift axis), and ``pass_rate``: of the
    detected views whose true centre is within ``tol_px / 2`` of the image centre, the share
    whose observed centre passes the servo's ``|e_t| <= tol_px`` test."""
    import numpy as np

    found = [r for r in records if r["obs"] is not None]
    fig = {"views": len(records), "detected": round(len(found) / max(1, len(records)), 4)}
    if not found:
        return fig
    err = np.array([np.hypot(*np.subtract(r["obs"], r["true"])) for r in found])
    fig.update({"centre_err_px.mean": round(float(err.mean()), 2),
                "centre_err_px.median": round(float(np.median(err)), 2),
                "centre_err_px.p90": round(float(np.percentile(err, 90)), 2)})
    for i, axis in enumerate("xy"):
        e = [abs(r["obs"][i] - r["true"][i]) for r in found if r["axis"] == axis]
        if e:
            fig[f"shift_{axis}.axis_err_px.mean"] = round(float(np.mean(e)), 2)
    near = [r for r in found if np.hypot(*r["true"]) <= tol_px / 2]
    if near:
        fig["pass_rate"] = round(float(np.mean([np.hypot(*r["obs"]) <= tol_px for r in near])), 4)
    return fig


if CHECKPOINT.is_file():
    @benchmark("servo_centre", "centre precision of the trained demo LOOP_10 model in servo views: "
                               "detected centre vs true, camera aligned on each part and shifted "
                               "-6..6 px along x and y, 2 scenes")
    def bench_servo_centre(quick: bool) -> dict:
        import numpy as np

        servo, cell, det = _demo_detector("acquire_score")
        offsets = np.linspace(-6.0, 6.0, 5 if quick else 9)
        records = centre_sweep(det, cell, 1 if quick else 2, offsets,
                               parts=("glue", "screwdriver") if quick else None)
        return {"checkpoint": _shown(CHECKPOINT),
                "offsets_px": f"{offsets[0]:g}..{offsets[-1]:g} ({len(offsets)} per axis)",
                "tol_px": servo.tol_px,
                **centre_figures(records, servo.tol_px)}


def start_views(cell, scenes, seed: int = 0):
    """The start view of every run of ``scenes`` servo scenes, as the servo's first pick sees
    it: yields ``(scene, background family, part name, part index, the target's index in the
    layout, image, ground-truth obb (N, 5), near)``, ``near`` the distance (px) within which a
    place counts as the target's (0.3 part lengths + 3 px)."""
    from loop_core.servo.run import run_start, scene_simulator, sensor_rng
    from loop_core.synth.parts import PARTS, part_index

    px_per_mm = cell.camera().scale(0.0)
    for s in scenes:
        sim, family, _ = scene_simulator(seed, s, cell)
        for name in cell.target_names():
            cls = part_index(name)
            k, start = run_start(seed, s, sim.layout, name, cell)
            sim.reset(start, sensor_rng(seed, s, name))
            image, gt, _ = sim.view()
            yield s, family, name, cls, k, image, gt, 0.3 * PARTS[cls].h_mm * px_per_mm + 3.0


def find_records(detector, cell, scenes, seed: int = 0, acquire_score: float = 0.05) -> list[dict]:
    """The template's find (``PoseRefiner.find``, every place scored) in the start view of every
    run of ``scenes`` servo scenes (the views the servo's first pick sees): per run, the best
    correlation at the target (``-1`` when it is not among the places), the best elsewhere, and
    whether the detector already has the target (its class >= ``acquire_score``)."""
    import numpy as np

    from loop_core.synth.parts import PARTS

    px_per_mm = cell.camera().scale(0.0)
    records = []
    for s, family, name, cls, k, image, gt, near in start_views(cell, scenes, seed):
        det = detector(image)
        found = detector.refiner.find(image, detector.model_class(cls),
                                      PARTS[cls].w_mm * px_per_mm, 0.0)
        at = other = -1.0
        for f in found:
            dist = np.hypot(*(gt[:, :2] - f["obb"][:2]).T)
            if int(np.argmin(dist)) == k and dist[k] < near:
                at = max(at, f["ncc"])
            else:
                other = max(other, f["ncc"])
        records.append({"scene": s, "background": family, "part": name,
                        "detected": bool(np.any((det["cls"] == cls)
                                                & (det["score"] >= acquire_score))),
                        "at_target": float(at), "elsewhere": float(other)})
    return records


if CHECKPOINT.is_file():
    @benchmark("servo_find", "the template's whole-view find (servo.find_after) in the start "
                             "views of the servo benchmark's runs, demo LOOP_10 model: "
                             "correlation at the target vs the best wrong place, 20 scenes")
    def bench_servo_find(quick: bool) -> dict:
        import numpy as np

        servo, cell, det = _demo_detector()
        scenes = range(1) if quick else range(20)
        if quick:
            from dataclasses import replace
            cell = replace(cell, targets=("glue", "artifact_black"))
        records = find_records(det, cell, scenes, acquire_score=servo.acquire_score)
        at = np.array([r["at_target"] for r in records])
        other = np.array([r["elsewhere"] for r in records])
        missed = ~np.array([r["detected"] for r in records])
        thr = servo.find_ncc
        return {"checkpoint": _shown(CHECKPOINT), "runs": len(records), "find_ncc": thr,
                "elsewhere_max": round(float(other.max()), 3),
                "elsewhere_median": round(float(np.median(other)), 3),
                "at_target_median": round(float(np.median(at[at > -1])), 3) if (at > -1).any()
                else None,
                "target_not_among_places": int((at == -1).sum()),
                "found_at_target": round(float(np.mean(at >= thr)), 4),
                "wrong_place_accepted": int(np.sum((other >= thr) & (other > at))),
                "first_view_missed_by_detector": int(missed.sum()),
                "of_those_found": int(np.sum(missed & (at >= thr)))}


def confirm_records(detector, cell, scenes, seed: int = 0, acquire_score: float = 0.05
                    ) -> list[dict]:
    """Every detection of the target's class scoring at least ``acquire_score`` in the start
    view of every run of ``scenes`` servo scenes (the candidates of the first pick): its score,
    its pose-stage correlation (``pose_ncc``) and whether it is at the target (within
    :func:`start_views`' ``near``)."""
    import numpy as np

    records = []
    for s, _, name, cls, k, image, gt, near in start_views(cell, scenes, seed):
        det = detector(image)
        ncc = det.get("pose_ncc", np.full(len(det["score"]), np.nan))
        for j in np.flatnonzero((det["cls"] == cls) & (det["score"] >= acquire_score)):
            records.append({"scene": int(s), "part": name, "score": float(det["score"][j]),
                            "ncc": float(ncc[j]),
                            "at_target": bool(np.hypot(*(det["obb"][j, :2] - gt[k, :2])) < near)})
    return records


def confirm_figures(records: list[dict], confirm_below: float, confirm_ncc: float) -> dict:
    """What servo.confirm_below / confirm_ncc do to ``confirm_records``: candidates at the
    target and elsewhere, the weak ones (score < ``confirm_below``) and their least / greatest
    correlation, and how many of each the test refuses."""
    import numpy as np

    fig = {}
    for where, at in (("at_target", True), ("elsewhere", False)):
        rows = [r for r in records if r["at_target"] == at]
        weak = np.array([r["ncc"] for r in rows if r["score"] < confirm_below])
        fig[f"{where}.candidates"] = len(rows)
        fig[f"{where}.weak"] = len(weak)
        if len(weak):
            fig[f"{where}.weak_ncc_min"] = round(float(weak.min()), 3)
            fig[f"{where}.weak_ncc_max"] = round(float(weak.max()), 3)
        fig[f"{where}.refused"] = int(np.sum(weak < confirm_ncc))
    return fig


if CHECKPOINT.is_file():
    @benchmark("servo_confirm", "the first pick's fit test (servo.confirm_below, confirm_ncc) "
                                "on the target-class detections of the servo benchmark's 240 "
                                "start views, demo LOOP_10 model: refused at the target vs "
                                "elsewhere")
    def bench_servo_confirm(quick: bool) -> dict:
        servo, cell, det = _demo_detector("acquire_score")
        if quick:
            from dataclasses import replace
            cell = replace(cell, targets=("glue", "artifact_black"))
        records = confirm_records(det, cell, range(1 if quick else 20),
                                  acquire_score=servo.acquire_score)
        return {"checkpoint": _shown(CHECKPOINT), "confirm_below": servo.confirm_below,
                "confirm_ncc": servo.confirm_ncc,
                **confirm_figures(records, servo.confirm_below, servo.confirm_ncc)}


#: What ``miss_records`` changes in a missed run's views, one thing at a time:
#: ``(background family or None: the scene's, background seed offset, realism fields set,
#: whether the detector gets the view in grey, as servo.grey_retry's second look)``.
MISS_VARIANTS = {
    "as_run": (None, 0, {}, False),
    "no_instance_variation": (None, 0, {"instance": 0.0}, False),
    "no_lamp": (None, 0, {"lighting": 0.0}, False),
    "homogeneous_background": ("homogeneous", 0, {}, False),
    "other_background_seed": (None, 7, {}, False),
    "grey": (None, 0, {}, True),
}


def miss_records(detector, cell, cases, views: int = 6, turn_deg: float = 60.0, seed: int = 0,
                 acquire_score: float = 0.05, variants=None) -> list[dict]:
    """Why the detector misses a part in servo views: for each ``(scene, part)`` of ``cases``,
    its start view and ``views - 1`` more turned by ``turn_deg`` about the optical axis (the
    search's views), rendered as the run saw them and with one thing changed
    (:data:`MISS_VARIANTS`: no per-instance variation, no lamp, a homogeneous background,
    another background seed, the last also drawing other instances, whose seed is the
    background's; or the view given to the detector in grey). Per case and variant: in how many views the detector has the target (its
    class, centre within 20 px, score >= ``acquire_score``) and its best score there."""
    import dataclasses

    import numpy as np

    from loop_core.servo.episode import grey_view
    from loop_core.servo.run import make_scene, run_start, scene_simulator, sensor_rng
    from loop_core.servo.sim import Pose
    from loop_core.synth.parts import part_index

    records = []
    for s, name in cases:
        layout, family, bseed = make_scene(seed, s, cell)
        cls = part_index(name)
        k, start = run_start(seed, s, layout, name, cell)
        row = {"scene": int(s), "part": name, "background": family}
        for vname, (fam, seed_offset, realism, grey) in (variants or MISS_VARIANTS).items():
            rz = (dataclasses.replace(cell.realism, **realism)
                  if cell.realism is not None and realism else cell.realism)
            sim, _, _ = scene_simulator(seed, s, cell, background=fam or family,
                                        background_seed=bseed + seed_offset, realism=rz)
            best = []
            for j in range(views):
                sim.reset(Pose(start.x_mm, start.y_mm, start.yaw + j * np.radians(turn_deg)),
                          sensor_rng(seed, s, name))
                image, gt, _ = sim.view()
                det = detector(grey_view(image) if grey else image)
                near = (det["cls"] == cls) & (np.hypot(*(det["obb"][:, :2] - gt[k, :2]).T) < 20)
                best.append(float(det["score"][near].max()) if near.any() else 0.0)
            row[vname] = {"views_detected": int(sum(b >= acquire_score for b in best)),
                          "best_score": round(max(best), 3)}
        records.append(row)
    return records


def never_detected_runs(servo_json: Path, law: str = "symmetric") -> list[tuple[int, str]]:
    """The ``(scene, part)`` runs of ``law`` that a servo run (``servo.json``) classed as never
    detected."""
    import json

    from loop_core.servo.failures import failure_mode

    data = json.loads(Path(servo_json).read_text())
    tol = data["config"]["servo"]
    return [(r["scene"], r["part"]) for r in data["runs"][law]
            if failure_mode(r, tol["tol_px"], tol["tol_deg"]) == "never_detected"]


#: the servo runs whose never-detected runs ``servo_miss`` re-renders: the ``servo_loop10``
#: benchmark's, or the ``servo.json`` files named by ``LOOP_SERVO_RUNS`` (``os.pathsep``-separated,
#: e.g. the two halves of a run split by ``cell.targets``)
SERVO_RUNS = [Path(p) for p in os.environ.get(
    "LOOP_SERVO_RUNS", str(ROOT / "runs/bench/servo_loop10/servo.json")).split(os.pathsep) if p]

if CHECKPOINT.is_file() and SERVO_RUNS and all(p.is_file() for p in SERVO_RUNS):
    @benchmark("servo_miss", "why the demo LOOP_10 model never detects some parts in the servo: "
                             "each never-detected run of a servo.json re-rendered with one thing "
                             "changed (instance variation, lamp, background family, background "
                             "seed, the view in grey), detector hits in 6 turned views")
    def bench_servo_miss(quick: bool) -> dict:
        servo, cell, det = _demo_detector()
        cases = [c for path in SERVO_RUNS for c in never_detected_runs(path)][:2 if quick else None]
        records = miss_records(det, cell, cases, views=2 if quick else 6,
                               acquire_score=servo.acquire_score)
        figures = {"checkpoint": _shown(CHECKPOINT), "runs": " ".join(_shown(p) for p in SERVO_RUNS),
                   "cases": len(records)}
        for v in MISS_VARIANTS:
            figures[f"{v}.cases_detected"] = sum(r[v]["views_detected"] > 0 for r in records)
        for r in records:
            figures[f"s{r['scene']}.{r['part']}"] = " ".join(
                f"{v} {r[v]['views_detected']}" for v in MISS_VARIANTS)
        return figures

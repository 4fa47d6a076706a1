"""One servo run: render, detect, pick and track the target, apply the law, stop, grasp.

Each control step renders the eye-in-hand view, runs the detector and picks the target:

* the first time, the most confident detection of ``target_class`` (the user's choice) or, with
  no class given, the most confident detection of any class (whose class then becomes the
  target's), among those scoring at least ``acquire_score``;
* afterwards, the detection of the target's class whose centre, in table coordinates, is nearest
  to the target's last known table position, if within ``gate_mm`` (the camera moves, so image
  positions are not comparable across steps; table positions are), among those scoring at least
  ``track_score``. When the detector has none and ``verify`` is on, the target's pose predicted
  in this view (its last observed table pose seen through the moved camera: the part has not
  moved, the camera's motion is known) is handed to the model's pose stage, which aligns the
  part's template from there (:meth:`loop_core.servo.detectors.PredictorDetector.verify`); an
  accepted fit is the view's observation. A step with neither is a *miss*: the camera holds
  still, or with ``coast`` moves on the predicted pose, and the step counts against the budget.

A weak first pick must also be a good fit: a LOOP model's detections carry the correlation of
their pose stage's template fit (``pose_ncc``), and one scoring under ``confirm_below`` is picked
only when that correlation is at least ``confirm_ncc``. Two weak signals together are how the
servo picked another part as the target (box_brown in scene 4: score 0.12, correlation 0.39;
screwdriver in scene 9: 0.05 and 0.36), while every weak first pick at the target of the
benchmark's 240 start views correlated 0.44 or more (docs/servo.md). A detection with no fit
(a baseline, an oracle, ``pose_ncc`` ``nan``) is not held to it.

Two thresholds, as ByteTrack associates its low-score detections with existing tracks: a part
already tracked is known to be there, so a weak detection of its class at the place it was is
evidence enough, while a new target needs a confident one. A LOOP model spreads a part's score
over neighbouring angle bins and some views of a part score 0.02-0.09; with one threshold of 0.1
those views were misses, and as the camera waits on a miss the target stayed lost (12% of the
runs of the 20-minute model; see docs/servo.md).

Then, once the target has been aligned (:func:`loop_core.servo.control.is_aligned`) in ``settle``
consecutive views, the run stops and the last detection gives the grasp pose; otherwise the law's
``(v, omega)`` moves the camera. After ``max_steps`` steps without that the run fails (no grasp is
attempted).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from loop_core.schema import Flag, Num, check_values
from loop_core.servo.control import LAWS, heading_misalignment, is_aligned, velocity_command
from loop_core.servo.grasp import Gripper, GraspResult, judge_grasp
from loop_core.servo.oracle import DEFAULT_SYMMETRIC
from loop_core.servo.sim import EyeInHand, image_to_table, obb_to_table, table_to_image
from loop_core.synth.parts import PART_NAMES, PARTS


#: A proportional step converges only for a gain in (0, 2).
GAIN = Num(0, 2, lo_open=True, hi_open=True)
#: The types and ranges of :class:`ServoConfig`'s options (checked when it is made).
SERVO_RULES = {
    "k_t": GAIN, "k_theta": GAIN, "tol_px": Num(0, 1000, lo_open=True),
    "tol_deg": Num(0, 180, lo_open=True), "max_steps": Num(0, 100000, whole=True),
    "gate_mm": Num(0, lo_open=True), "settle": Num(1, 1000, whole=True),
    "acquire_score": Num(0, 1), "track_score": Num(0, 1), "search_deg": Num(0, 360, hi_open=True),
    "verify": Flag(), "track_fit": Flag(), "coast": Flag(), "grey_retry": Flag(),
    "find_after": Num(-1, whole=True), "find_ncc": Num(-1, 1), "confirm_below": Num(0, 1),
    "confirm_ncc": Num(-1, 1)}
SERVO_NOTES = {"k_t": "a proportional step converges only for a gain under 2",
               "k_theta": "a proportional step converges only for a gain under 2",
               "settle": "consecutive aligned views", "find_after": "-1: never"}


# The paper's loop: what :class:`ServoConfig` changes from it, each for a failure the servo
# cells showed (conf/servo.yaml says which)
PAPER_SERVO = {"symmetric_parts": DEFAULT_SYMMETRIC, "acquire_score": 0.0, "track_score": 0.0,
               "search_deg": 0.0, "verify": False, "track_fit": False, "coast": False,
               "find_after": -1, "find_ncc": 0.6, "confirm_ncc": -1.0, "grey_retry": False}


@dataclass(frozen=True)
class ServoConfig:
    """The control loop's settings; the defaults are what ``loop servo`` runs (``conf/servo.yaml``
    comments each one), :meth:`paper` the paper's loop.

    :param law: ``plain`` (the paper's first law for every part) or ``symmetric`` (the symmetric
        law for the parts in ``symmetric_parts``, the plain law for the others).
    :param symmetric_parts: part names, or ``"all"`` (every part: the paper's corrected model
        "treats objects as symmetric", and a parallel gripper grasps a part the same at either
        end); kept as the tuple of names.
    :param k_t: translational gain (1/step): ``v = k_t * e_t`` converted to mm.
    :param k_theta: rotational gain (rad/step per unit of error).
    :param tol_px, tol_deg: alignment tolerances on ``|e_t|`` and on the heading (modulo the law's
        goal: 2*pi plain, pi symmetric).
    :param max_steps: the step budget (camera moves).
    :param gate_mm: the tracker's gate.
    :param settle: consecutive aligned views needed to stop (1: stop on the first aligned view;
        2, the default, also asks the next view to agree, as a cell would before it commits to a
        grasp; the camera keeps following the law meanwhile).
    :param acquire_score: the least score of the first pick of the target.
    :param track_score: the least score of a detection that continues the track (see the module
        docstring); detectors must return detections down to ``min(acquire_score, track_score)``.
    :param search_deg: while no target has been picked, each missed view turns the camera about
        its optical axis by this many degrees before the next view (a search that keeps an
        off-centre part in view and shows it at other headings, under another part of the
        lamp's light); 0: the camera holds still, as after a miss of a tracked target.
    :param verify: when the detector misses a tracked target, fit the model's pose stage from
        the target's predicted pose (needs a detector with ``verify``, a LOOP model with
        templates; ignored otherwise).
    :param track_fit: when the detector does have a tracked target, also fit the model's pose
        stage from the target's predicted pose, and take that fit instead of the detection's
        when it correlates better (needs a detector with ``verify``). The fit from a
        detection can stop in a wrong optimum that the last view's pose does not: a glue stick
        was fitted 7 degrees off in every other view (correlation 0.68 against 0.77), and the
        camera turned back and forth between two headings until the step budget ran out.
    :param coast: after a miss of a tracked target, move on its predicted pose (the law's
        command for it, or, from the second miss in a row once that pose is aligned, a
        ``search_deg`` turn) instead of holding still: the next view shows the part elsewhere in
        the image and at another heading.
    :param find_after: before the first pick, once this many views have missed the target
        (a round of search turns), each further missed view looks for it with the model's
        template over the whole view (:meth:`loop_core.servo.detectors.PredictorDetector.find`,
        the part's length from its dimensions and the camera's scale); -1: never. Needs a
        target class and a detector with templates.
    :param find_ncc: the least template correlation of such a find (stricter than the pose
        stage's ``min_ncc``: there is no detection behind it).
    :param grey_retry: a view whose detections have no target (none to pick, or none near the
        track) is given to the detector again in grey (:func:`grey_view`) before the pose
        stage's check of the prediction and the find; a detector reading the truth (the oracle)
        is not asked twice.
    :param confirm_below, confirm_ncc: a first pick scoring under ``confirm_below`` needs a pose
        stage correlation (``pose_ncc``) of at least ``confirm_ncc`` (see the module docstring;
        ``confirm_ncc`` -1: no such test).
    """

    law: str = "plain"
    k_t: float = 0.7
    k_theta: float = 1.0
    tol_px: float = 4.0
    tol_deg: float = 5.0
    max_steps: int = 60
    gate_mm: float = 40.0
    settle: int = 2
    symmetric_parts: tuple[str, ...] | str = "all"
    acquire_score: float = 0.05
    track_score: float = 0.03
    search_deg: float = 35.0
    verify: bool = True
    track_fit: bool = True
    coast: bool = True
    find_after: int = 5
    find_ncc: float = 0.72
    confirm_below: float = 0.2
    confirm_ncc: float = 0.42
    grey_retry: bool = True

    @classmethod
    def paper(cls, **overrides) -> ServoConfig:
        """The paper's loop (section 4.E): the first law's symmetric variant for its two flipping
        parts only, every detection taken, a camera that holds still after a miss, no pose-stage
        fits, finds or grey retries; ``loop servo servo=paper`` (``conf/servo/paper.yaml``)."""
        return cls(**{**PAPER_SERVO, **overrides})

    def __post_init__(self):
        if self.law not in LAWS:
            raise ValueError(f"servo law={self.law!r}; choose one of {', '.join(LAWS)}")
        check_values(self, "servo", SERVO_RULES, note=SERVO_NOTES)
        if isinstance(self.symmetric_parts, str):
            names = PART_NAMES if self.symmetric_parts == "all" else (self.symmetric_parts,)
            object.__setattr__(self, "symmetric_parts", tuple(names))
        unknown = [n for n in self.symmetric_parts if n not in PART_NAMES]
        if unknown:
            raise ValueError(f"symmetric_parts: unknown parts {unknown}; parts are: "
                             f"{', '.join(PART_NAMES)}")

    @property
    def score_floor(self) -> float:
        """The least score a detector must return for this loop."""
        return min(self.acquire_score, self.track_score)


@dataclass
class Episode:
    """What one run did. Trace arrays have one entry per view (``steps + 1`` at most); ``nan``
    where the target was missed.

    ``trace`` keys: ``e_t_px`` (observed ``|e_t|``), ``theta_obs`` (observed heading),
    ``e_theta`` (the law's error), ``true_e_t_px`` and ``true_heading_deg`` (the true target's
    offset from the image centre and its heading misalignment modulo the law's goal, degrees),
    ``true_theta`` (its true image heading), ``pose`` ``(T, 3)``, ``source`` (0: missed, 1:
    the detector's, 2: the pose stage's fit from the track's prediction, 3: the template found
    over the whole view before the first pick, ``find_after``; 4: the detector's in the view
    looked at again in grey, ``grey_retry``; 5: the pose stage's fit from the track's prediction
    that correlated better than the detection's own, ``track_fit``); ``score`` and
    ``pose_ncc``: the picked detection's score and template-fit correlation (``nan`` unless
    ``source`` is 1, 4 or 5, and ``pose_ncc`` for a detector without fits).
    """

    part: int | None
    law: str
    symmetric: bool
    converged: bool
    steps: int
    misses: int
    trace: dict
    estimate: np.ndarray | None = None
    grasp: GraspResult | None = None
    frames: list = field(default_factory=list)

    @property
    def verified(self) -> int:
        """Views whose observation was the pose stage's fit from the track's prediction."""
        return int(np.count_nonzero(np.asarray(self.trace.get("source", ())) == 2))

    @property
    def found(self) -> bool:
        """Whether the first pick was the template's find over the whole view (``find_after``)."""
        return bool(np.any(np.asarray(self.trace.get("source", ())) == 3))

    @property
    def success(self) -> bool:
        return bool(self.converged and self.grasp is not None and self.grasp.grasped)

    @property
    def right_heading(self) -> bool:
        return bool(self.success and self.grasp.right_heading)

    def summary(self) -> dict:
        return {"part": None if self.part is None else PART_NAMES[self.part], "law": self.law,
                "symmetric_law_used": self.symmetric, "converged": self.converged,
                "steps": self.steps, "misses": self.misses, "verified": self.verified,
                "found": self.found,
                "success": self.success,
                "right_heading": self.right_heading,
                "estimate": None if self.estimate is None else [float(v) for v in self.estimate],
                "grasp": None if self.grasp is None else self.grasp.as_dict()}


def grey_view(image: np.ndarray) -> np.ndarray:
    """``image`` ``(H, W, 3)`` uint8 BGR as grey in all three channels (ITU-R 601 luma, as
    ``cv2.COLOR_BGR2GRAY``): the same view without its colours, for a detector whose colour cues
    failed it (a tinted metal part on a coloured table, docs/servo.md)."""
    import cv2

    luma = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGR2GRAY)
    return np.repeat(luma[..., None], 3, axis=2)


def select_target(det: dict, camera, target_class: int | None, track_xy, gate_mm: float,
                  acquire_score: float = 0.0, track_score: float = 0.0,
                  confirm_below: float = 0.0, confirm_ncc: float = -1.0) -> int | None:
    """Index of the target among ``det``'s detections, or ``None`` (see the module docstring).

    :param track_xy: the target's last table position ``(2,)`` mm, or ``None`` before the first
        pick (then the most confident detection of ``target_class``, or of any class, scoring
        at least ``acquire_score`` wins; afterwards detections need ``track_score``).
    :param confirm_below, confirm_ncc: before the first pick, a detection scoring under
        ``confirm_below`` also needs ``det["pose_ncc"]`` >= ``confirm_ncc`` (where ``det`` has
        that key and the value is finite).
    """
    cls = np.asarray(det["cls"]).reshape(-1)
    score = np.asarray(det["score"], dtype=np.float64).reshape(-1)
    ok = score >= (acquire_score if track_xy is None else track_score)
    if track_xy is None and confirm_ncc > -1 and "pose_ncc" in det:
        ncc = np.asarray(det["pose_ncc"], dtype=np.float64).reshape(-1)
        ok &= (score >= confirm_below) | ~np.isfinite(ncc) | (ncc >= confirm_ncc)
    if target_class is not None:
        ok &= cls == target_class
    cand = np.flatnonzero(ok)
    if len(cand) == 0:
        return None
    if track_xy is None:
        return int(cand[np.argmax(np.asarray(det["score"])[cand])])
    xy = image_to_table(camera, np.asarray(det["obb"])[cand, :2])
    d = np.linalg.norm(xy - np.asarray(track_xy), axis=1)
    j = int(np.argmin(d))
    return int(cand[j]) if d[j] <= gate_mm else None


def predicted_obb(camera, track: np.ndarray) -> np.ndarray:
    """The target's OBB ``(5,)`` px in ``camera``'s view from its table pose ``track``
    ``(x_mm, y_mm, psi, w_px, h_px)`` (a camera at fixed height: the size in pixels holds)."""
    xy = table_to_image(camera, np.asarray(track[:2], dtype=np.float64))
    theta = float(np.mod(track[2] - camera.yaw, 2 * np.pi))
    return np.array([xy[0], xy[1], track[3], track[4], theta], dtype=np.float64)


def _track_fit(detector, image, guess: np.ndarray, target_class: int, det: dict, i: int,
               sim: EyeInHand) -> np.ndarray | None:
    """The pose stage's fit from the track's prediction ``guess`` ``(5,)`` px, when it is in
    view, accepted, and correlates better than the fit behind detection ``i`` of ``det`` (a
    detection without a correlation, ``pose_ncc`` missing or ``nan``, is kept); else ``None``."""
    own = float(det["pose_ncc"][i]) if "pose_ncc" in det else float("nan")
    if not np.isfinite(own) or not _in_view(sim, guess):
        return None
    fit = detector.fit(image, guess, target_class)
    if fit is None or not fit.ok or fit.ncc <= own:
        return None
    return np.asarray(fit.obb, dtype=np.float64)


def _in_view(sim: EyeInHand, obb: np.ndarray) -> bool:
    return bool(0 <= obb[0] < sim.base.width and 0 <= obb[1] < sim.base.height)


def run_episode(sim: EyeInHand, detector, cfg: ServoConfig, target_class: int | None = None,
                true_index: int | None = None, gripper: Gripper = Gripper(),
                keep_frames: bool = False) -> Episode:
    """Servo ``sim``'s camera onto one target with ``detector`` (see the module docstring).

    :param target_class: index into ``PARTS`` of the part to pick, or ``None`` for the most
        confident detection.
    :param true_index: the target's index in ``sim.layout`` (for the true-error trace and the
        grasp check); ``None``: the part nearest to the first pick.
    :param keep_frames: keep every view with its target OBB (for the image strip).
    """
    layout = sim.layout
    track, symmetric = None, False  # track: the target's last observed (x_mm, y_mm, psi, w, h)
    misses = steps = settled = streak = 0  # streak: consecutive misses
    converged, estimate = False, None
    can_verify = cfg.verify and bool(getattr(detector, "can_verify", False))
    can_find = cfg.find_after >= 0 and bool(getattr(detector, "can_verify", False))
    can_track_fit = cfg.track_fit and bool(getattr(detector, "can_verify", False))
    can_grey = cfg.grey_retry and not getattr(detector, "needs_truth", False)
    rows = {k: [] for k in ("e_t_px", "theta_obs", "e_theta", "true_e_t_px", "true_heading_deg",
                            "true_theta", "pose", "source", "score", "pose_ncc")}
    frames = []
    while True:
        camera = sim.camera
        image, gt, vis = sim.view()
        det = detector(image, (gt, layout.parts, vis))
        pick = (camera, target_class, None if track is None else track[:2], cfg.gate_mm,
                cfg.acquire_score, cfg.track_score, cfg.confirm_below, cfg.confirm_ncc)
        i = select_target(det, *pick)
        source = 0 if i is None else 1
        if i is None and can_grey:  # the second look: the same view without its colours
            grey = grey_view(image)
            det = detector(grey, (gt, layout.parts, vis))
            i = select_target(det, *pick)
            source = 0 if i is None else 4
        obs = None if i is None else np.asarray(det["obb"][i], dtype=np.float64)
        if i is not None and track is None:
            target_class = int(det["cls"][i])
        if obs is not None and track is not None and can_track_fit:  # the track's own fit
            better = _track_fit(detector, image, predicted_obb(camera, track), target_class,
                                det, i, sim)
            if better is not None:
                obs, source = better, 5
        # where the track puts the target in this view (the part has not moved)
        guess = None if obs is not None or track is None else predicted_obb(camera, track)
        if guess is not None and can_verify and _in_view(sim, guess):  # the prediction, checked
            obs = detector.verify(image, guess, target_class)
            source = 0 if obs is None else 2
        if (obs is None and track is None and can_find and target_class is not None
                and misses >= cfg.find_after):  # not found yet: the template over the view
            obs = detector.find(image, target_class,
                                PARTS[target_class].w_mm * sim.px_per_mm, cfg.find_ncc)
            source = 0 if obs is None else 3
        if obs is not None and track is None:  # the first pick
            symmetric = cfg.law == "symmetric" and PART_NAMES[target_class] in cfg.symmetric_parts
            if true_index is None:
                pick = image_to_table(camera, obs[None, :2])[0]
                same = np.nonzero(layout.parts == target_class)[0]
                pool = same if len(same) else np.arange(len(layout))
                dist = np.linalg.norm(layout.poses[pool, :2] - pick, axis=1)
                true_index = int(pool[np.argmin(dist)])
        if true_index is not None:
            t = gt[true_index]
            rows["true_e_t_px"].append(float(np.hypot(*(t[:2] - sim.centre))))
            miss_deg = np.degrees(heading_misalignment(t[4], symmetric))
            rows["true_heading_deg"].append(float(miss_deg))
            rows["true_theta"].append(float(t[4]))
        else:
            for k in ("true_e_t_px", "true_heading_deg", "true_theta"):
                rows[k].append(np.nan)
        rows["pose"].append(sim.pose.as_array())
        rows["source"].append(float(source))
        rows["score"].append(np.nan if i is None else float(det["score"][i]))
        rows["pose_ncc"].append(float(det["pose_ncc"][i]) if i is not None and "pose_ncc" in det
                                else np.nan)
        if keep_frames:
            frames.append((image, obs))
        streak = streak + 1 if obs is None else 0
        if obs is None:
            misses += 1
            settled = 0
            for k in ("e_t_px", "theta_obs", "e_theta"):
                rows[k].append(np.nan)
            if steps >= cfg.max_steps:
                break
            if track is None and cfg.search_deg:  # nothing picked yet: look again, turned
                sim.move(np.zeros(2), float(np.radians(cfg.search_deg)))
            elif track is not None and cfg.coast:  # move on the predicted pose
                v, omega = velocity_command(guess[:2], guess[4], sim.centre, sim.px_per_mm,
                                            cfg.k_t, cfg.k_theta, symmetric)
                if streak >= 2 and is_aligned(guess[:2] - sim.centre, guess[4], cfg.tol_px,
                                              np.radians(cfg.tol_deg), symmetric):
                    omega = np.radians(cfg.search_deg)  # there by the prediction: look turned
                sim.move(v, float(omega))
            steps += 1  # a miss costs a step (the camera waits, or searches, for the next view)
            continue
        track = np.r_[obb_to_table(camera, obs[None])[0], obs[2:4]]
        e_t = obs[:2] - sim.centre
        v, omega = velocity_command(obs[:2], obs[4], sim.centre, sim.px_per_mm, cfg.k_t,
                                    cfg.k_theta, symmetric)
        rows["e_t_px"].append(float(np.hypot(*e_t)))
        rows["theta_obs"].append(float(obs[4]))
        rows["e_theta"].append(float(omega) / cfg.k_theta)
        settled = settled + 1 if is_aligned(e_t, obs[4], cfg.tol_px, np.radians(cfg.tol_deg),
                                            symmetric) else 0
        if settled >= cfg.settle:
            converged = True
            estimate = track[:3].copy()
            break
        if steps >= cfg.max_steps:
            break
        sim.move(v, float(omega))
        steps += 1
    result = None
    if converged and true_index is not None:
        result = judge_grasp(estimate, layout.poses[true_index], int(layout.parts[true_index]),
                             gripper)
    trace = {k: np.asarray(v, dtype=np.float64) for k, v in rows.items()}
    return Episode(target_class, cfg.law, symmetric, converged, steps, misses, trace, estimate,
                   result, frames)


__all__ = ["ServoConfig", "Episode", "grey_view", "select_target", "predicted_obb", "run_episode"]

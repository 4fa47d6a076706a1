"""One image's poses as a JSON record: the line of ``predictions.jsonl`` that ``loop predict``
writes, the answer of ``loop serve``, the table and robot poses of :meth:`loop_core.Model.predict`.
"""

from __future__ import annotations

#: The keys of an instance's ``"table"`` pose (mm, degrees) and ``"robot"`` pose (m, degrees).
TABLE_KEYS = ("x_mm", "y_mm", "heading_deg", "length_mm", "width_mm")
ROBOT_KEYS = ("x_m", "y_m", "z_m", "yaw_deg")


def frame_record(name: str, shape, obb, cls, score, names: list[str], calib=None,
                 handeye=None) -> dict:
    """One image's line of ``predictions.jsonl`` (and ``loop serve``'s answer): ``{"image",
    "width", "height", "instances": [{"class", "obb", "score"[, "table"]}]}``; ``obb`` ``(N, 5)``
    pixels (``loop_core.geometry``), ``"table"`` with a calibration (:func:`add_table_poses`)."""
    instances = [{"class": names[c], "obb": [float(v) for v in o], "score": round(float(s), 5)}
                 for o, c, s in zip(obb, [int(c) for c in cls], score)]
    if calib is not None:
        add_table_poses(instances, obb, calib, name, shape, handeye)
    return {"image": name, "width": int(shape[1]), "height": int(shape[0]), "instances": instances}


def add_table_poses(instances: list[dict], obb, calib, name: str, shape, handeye=None) -> None:
    """Give each instance its pose on the table (``"table": {x_mm, y_mm, heading_deg, length_mm,
    width_mm}``, :meth:`loop_core.cell.calibration.Calibration.poses`); an image of another size
    than the calibration's is refused, naming both."""
    from loop_core.cell.calibration import CalibrationError

    if (shape[1], shape[0]) != tuple(calib.image_size):
        raise CalibrationError(f"{name}: {shape[1]}x{shape[0]} pixels, the calibration's camera "
                               f"{calib.image_size[0]}x{calib.image_size[1]}; calibrate the camera "
                               f"that took these images at this resolution (loop calibrate)")
    for inst, pose in zip(instances, calib.poses(obb)):
        inst["table"] = {k: round(float(v), 3) for k, v in zip(TABLE_KEYS, pose)}
    if handeye is not None:  # the robot's base frame too (easy_handeye's camera pose)
        for inst, pose in zip(instances, calib.robot_poses(obb, handeye)):
            inst["robot"] = {k: round(float(v), 6 if k != "yaw_deg" else 3)
                             for k, v in zip(ROBOT_KEYS, pose)}

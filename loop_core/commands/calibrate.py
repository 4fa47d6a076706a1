"""``loop calibrate``: the cell camera's calibration and the table plane (:mod:`loop_core.cell.calibration`)."""

from __future__ import annotations

HELP = "calibrate the cell's camera from checkerboard images: intrinsics, distortion, table millimetres"


def main(cfg) -> int:
    from loop_core.cell.calibration import Board, CalibrationError, calibrate

    try:
        board = Board(int(cfg.board.cols), int(cfg.board.rows), float(cfg.board.square_mm))
    except (TypeError, ValueError) as err:
        if isinstance(err, CalibrationError):
            raise
        raise CalibrationError(f"board: cols, rows and square_mm must be numbers ({err})") from None
    calib = calibrate(cfg.images, cfg.table_image, board, float(cfg.max_rms_px),
                      progress=bool(cfg.progress))
    calib.save(cfg.out)
    fx, fy = calib.K[0, 0], calib.K[1, 1]
    print(f"{calib.views} views: reprojection error {calib.rms_px:.3f} px; fx {fx:.1f} fy {fy:.1f} "
          f"cx {calib.K[0, 2]:.1f} cy {calib.K[1, 2]:.1f}; table: {calib.mm_per_px():.4f} mm per "
          f"pixel at the image centre, error {calib.table_rms_mm:.3f} mm -> {cfg.out}")
    return 0

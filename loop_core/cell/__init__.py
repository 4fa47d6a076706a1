"""The cell's side: the camera's calibration and poses in table millimetres
(:mod:`loop_core.cell.calibration`)."""

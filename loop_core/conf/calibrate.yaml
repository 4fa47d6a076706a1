# `loop calibrate images=calib/ table_image=calib/table.png out=calibration.yaml`
# The cell camera's intrinsics and lens distortion (OpenCV) from checkerboard views, and the table
# plane (millimetres) from one view of the board lying flat on the table. See docs/cell.md.
defaults:
  - config
  - _self_

images: ???               # folder of checkerboard views by the cell's camera (>= 3; 10-20 tilted every way)
table_image: ???          # one image of the board lying flat on the table, the camera in its working pose
board:
  cols: 9                 # inner corners along one side (a board of 10 x 7 squares: 9 x 6)
  rows: 6                 # inner corners along the other; one side needs an even number of squares, the other odd
  square_mm: 25.0         # the side of one square, millimetres (measure the printed board)
max_rms_px: 1.0           # refuse a calibration whose reprojection error (RMS, pixels) is larger
out: calibration.yaml     # the YAML file written (K, dist, table_from_pixels, errors)

# LOOP's angle codec (docs/codec.md): the heading becomes part of the class.
angle_step: 10           # degrees per bin (LOOP_10)
use_symmetry: true       # per-class symmetry orders from the class table (false: every class order 1, as the paper)
u2o: lsq                 # lsq: least squares on both AABB extents; paper: the leftmost-vertex scaling

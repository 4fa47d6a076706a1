# The paper's codec, for comparison: no symmetry handling, the leftmost-vertex u2o.
angle_step: 10
use_symmetry: false
u2o: paper

# The paper-sized synthetic dataset (section 4.A): 15 scenes (3 homogeneous, 4 wood, 3 black,
# 5 clutter), 477 frames each at 640x480; one wood scene is the held-out Simple scene and one
# clutter scene the held-out Hard scene (section 4.B). Generate it with `loop synth dataset=paper`.
defaults:
  - demo                     # every generator key documented there
  - _self_

name: paper
root: data/paper
synth:
  seed: 0
  scenes: {homogeneous: 3, wood: 4, black: 3, clutter: 5}
  frames: 477

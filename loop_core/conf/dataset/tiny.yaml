# A few small frames of each kind: for smoke tests of the whole pipeline (not for accuracy).
defaults:
  - demo
  - _self_
name: tiny
root: data/tiny
synth:
  scenes: {homogeneous: 1, wood: 2, black: 0, clutter: 2}
  frames: 10
  width: 320
  height: 240

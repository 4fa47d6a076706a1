# The small embedded default: generated on first use by `loop synth` (see conf/synth.yaml).
name: demo
root: data/demo

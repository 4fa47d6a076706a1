"""The box stage: each oriented detection moved onto its part by a network that reads the
image in the detection's frame (docs/boxes.md).

* :mod:`loop_core.box_stage.crops` - the crop of a box, a box as deltas from another, the start
  boxes the stage learns from;
* :mod:`loop_core.box_stage.net` - :class:`BoxNet`, crop and class in, deltas out;
* :mod:`loop_core.box_stage.learn` - :func:`learn_box_net` from a dataset's labels;
* :mod:`loop_core.box_stage.stage` - :class:`BoxStage`, what the wrapper runs.
"""

from loop_core.box_stage.learn import LearnConfig, learn_box_net
from loop_core.box_stage.net import BoxNet
from loop_core.box_stage.stage import BoxConfig, BoxStage

__all__ = ["BoxConfig", "BoxNet", "BoxStage", "LearnConfig", "learn_box_net"]

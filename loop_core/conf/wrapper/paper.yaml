# The paper's original post-processing, for the ablation: NMS per expanded class, no refinement.
defaults:
  - default
  - _self_
nms: per_expanded_class
refine: false
pose:
  enabled: false         # the paper had no pose stage
shape_modes: false        # one ratio per class (the paper)
box_angle: false          # the heading of the decoded bin (the paper)

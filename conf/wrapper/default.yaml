# The LOOP wrapper around the detector (loop_core/wrapper.py).
nms: per_base_class      # per_base_class: NMS across all bins of a part; per_expanded_class: the paper's code
nms_iou: 0.5             # AABB IoU above which one detection suppresses another
refine: true             # score-weighted circular mean of the suppressed neighbours' angles
refine_bins: 2           # ... within +-2 bins of the kept detection
score_threshold: 0.01    # detections below this are dropped before NMS
max_detections: 100
u2o: ${codec.u2o}        # lsq (both AABB extents) or paper (leftmost vertex)
score: max               # max: the kept detection's score; noisy_or: 1 - prod(1 - s) over it and its neighbours

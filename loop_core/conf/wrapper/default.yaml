# The LOOP wrapper around the detector (loop_core/wrapper.py).
nms: per_base_class      # per_base_class: NMS across all bins of a part; per_expanded_class: the paper's code
nms_iou: 0.5             # AABB IoU above which one detection suppresses another
refine: true             # score-weighted circular mean of the suppressed neighbours' angles
refine_bins: 2           # ... within +-2 bins of the kept detection
score_threshold: 0.01    # detections below this are dropped before NMS
max_detections: 100
u2o: ${codec.u2o}        # lsq (both AABB extents) or paper (leftmost vertex)
score: max               # max: the kept detection's score; noisy_or: 1 - prod(1 - s) over it and its neighbours
shape_modes: true        # a class whose training boxes have several shapes (a kind of tool, not one part): each box fitted to the nearest
views: [rot90, rot180, rot270]   # the detector also sees each frame turned (loop_core/views.py): their boxes, mapped
                         # back, fused with the frame's own (Rokey photographs mAP 0.55 -> 0.67; 4x the detector's time); []: the frame alone.
                         # loop train keeps them in a checkpoint only where they add train.views_min_gain validation mAP
view_iou: 0.4            # OBB IoU above which two views' detections of one part are fused
box_angle: false         # true: each box's heading fitted to its AABB's extents too, within one angle step (docs/codec.md: measured, not the default)
boxes:                   # the box stage (loop_core/box_stage, docs/boxes.md): each detection moved onto its part
  enabled: true          # learnt by `loop train` with train.box_stage (the default preset's), kept on where it helps
  iterations: 1          # crops read per detection, each from the box the last one gave (Rokey test mAP 0.850 with 1, 0.828 with 2)
  mirrors: true          # each crop also read mirrored three ways, the four answers averaged
  batch: 64              # crops per network call
  min_score: 0.0         # detections scoring less keep the detector's boxes (loop predict: its threshold)
  class_weight: 0.25     # each score times p(its class | its crop) ** this, from the stage's class head (0: scores kept)
pose:                    # the pose stage (loop_core/pose, docs/pose.md): each detection aligned to its part's template
  enabled: true          # templates are learnt by `loop train` from the training labels and saved with the model
  min_score: 0.0         # detections scoring less are passed through unrefined (0: all that the wrapper keeps)
  flip: true             # order-1 parts: also try the opposite heading (no heading stays flipped)
  quarter_ratio: 1.5     # order-1/2 parts less elongated than this (top face length / width) also try
                         # the quarter turns (a near-square part's bin can be a quarter turn off); 0: never
  search_deg: [-20.0, -15.0, -10.0, -5.0, 0.0, 5.0, 10.0, 15.0, 20.0]   # heading offsets (deg) searched around the detection's
  search_radius: 0.6     # ... and translations within this many part widths of its centre
  heading_prior: 0.1     # correlation a start at the edge of search_deg gives up (a far-off clutter edge loses to the part)
  own_start: true        # also align from the detection's own pose (the search can prefer a wrong place nearby)
  length_start: 0.05     # ... and from its centre at the part's labelled length when its box is off by more than this; 0: never
  end_margin: 0.2        # an end the search scores this much below the best gets its search start only ...
  ruled_out_lead: 0.05   # ... and its fit wins only when it correlates this much better than the others
  min_ncc: 0.35          # a fit whose template correlation is lower has failed ...
  max_shift: 0.6         # ... or whose centre moved more than this fraction of the part's width
  max_scale: 1.35        # ... or whose size changed by more than this factor
  on_fail: drop          # drop (measured best: fewest flips, best F), keep (the detector's pose) or lower (score x fail_score)
  fail_score: 0.5
  keep_score: 0.3        # ... but a failed fit of a detection scoring at least this keeps the detector's pose
                         # (its template, learnt on the training tables, may not fit under another light); > 1: never
  nms_iou: 0.5           # refined detections of one part overlapping more than this are merged
  place_iou: 0.5         # fitted detections of different parts overlapping more than this claim one place:
                         # the part whose template correlates best there stays; 1: never
  learn:                 # how templates are learnt (loop_core.pose.templates.TemplateConfig)
    max_len: 64          # longest top-face side of a template, pixels
    margin: 0.3          # margin around the top face (fraction of its width): the silhouette's edges
    max_views: 48        # labelled views averaged per part
    congeal: 2           # align-and-average rounds (sharpen, remove label jitter)
    min_visibility: 0.95 # whole parts only
    edge_weight: 1.0     # weight of the edge channel against the intensity channel

# `loop label video=PATH first=LABELS out=DIR`: label every frame of a video from the hand-made
# labels of its frame 0 (paper section 3.C). See docs/labeling.md.
defaults:
  - config
  - _self_

video: ???                # a video file, an image folder, or a folder of videos / image folders
first: ???                # frame-0 labels: a labelled dataset (native, original LOOP, DOTA, CVAT, YOLO-OBB),
                          # or a folder of exports, one per video, named after it (labels/<video>.xml or labels/<video>/)
first_format: null        # force the labels' format instead of sniffing it (e.g. native, dota)
classes: null             # optional class file / list overriding the labels' class table (e.g. loop.yaml: textured flags)
out: ???                  # the native dataset to write (plus labeling/ reports)
name: null                # dataset name in dataset.yaml (default: the out folder's name)
workers: null             # processes for a folder of videos (null: one per CPU)
force: false              # redo videos already finished (default: a killed run resumes)
corrections: null         # corrected frames exported from CVAT (an XML, or a folder of <video>.xml): they
                          # replace the propagated labels; each video's labeling/<video>/review.xml is what to correct
preview_every: 50         # a preview image with the boxes every N frames (0: none)
jpeg_quality: 95

# The motion estimate and the trust rules (loop_core.labeling.Options and .Rules).
propagate:
  nfeatures: 600          # ORB keypoints per frame
  scale_factor: 1.2       # ORB pyramid ratio
  nlevels: 8              # ORB pyramid levels
  fast_threshold: 12
  detect_scale: 0.5       # detect on the frame resized by this (speed); motion stays full-res
  ratio: 0.8              # Lowe's ratio test
  ransac_threshold: 3.0   # px
  refine_threshold: 2.0   # px, least-squares re-fits on the inliers
  refresh_inliers: 40     # refresh the keyframe under this many inliers ...
  refresh_ratio: 0.5      # ... or under this fraction of the keyframe's first inlier count
  refresh_overlap: 0.6    # ... or when less of the keyframe stays in view
  anchor_every: 5         # re-match against frame 0 every N frames while it is in view (0: never)
  anchor_overlap: 0.5
  anchor_inliers: 60
  homography_every: 10    # check the similarity hypothesis every N accepted frames (0: never)
  look_every: 5           # compare each box's content with frame 0 every N accepted frames (0: never)
  # rejection rules
  min_mean: 12.0          # darker frames are "black"
  min_std: 4.0            # flatter frames are "blank"
  blur_ratio: 0.25        # sharpness under this fraction of the running reference is "blurred"
  min_sharpness: 2.0
  min_inliers: 20
  min_inlier_ratio: 0.15
  max_rms: 2.5            # px
  max_rotation_deg: 10.0  # per frame
  max_scale_step: 1.12    # per frame
  max_translation: 0.15   # per frame, fraction of the image diagonal


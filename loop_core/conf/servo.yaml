# `loop servo method=oracle scenes=20 out=runs/servo`: the paper's visual-servo pick-and-place
# (section 4.E), simulated. `loop servo checkpoint=runs/demo/methods/loop_10/best.ckpt` drives it
# with a trained LOOP model instead, `loop servo method=sift` with a baseline plugin. See
# docs/servo.md. (The key is `method`, as in `loop eval`: `detector=` is the plugin group.)
defaults:
  - config
  - _self_
  - servo: null             # a preset over the servo block below: paper (conf/servo/paper.yaml)

method: oracle            # oracle (noisy ground truth, see `oracle` below), or a baseline plugin name
                          # (`loop plugins`, fitted on the dataset's training scenes); ignored when
                          # checkpoint is set
checkpoint: null          # a checkpoint written by `loop train`: drive the cell with that LOOP model
wrapper: {}               # override that model's wrapper options, as `loop eval`'s wrapper (e.g.
                          # +wrapper.pose.on_fail=lower: a detection whose template fit failed is kept
                          # at half its score instead of dropped)
scenes: 20                # scenes; every target part is servoed once per scene, with every law; or a
                          # list of scene indices ('scenes=[4,9,13]'): those scenes alone, run for run
                          # as in the 20-scene cell (each scene is seeded by its index)
laws: [plain, symmetric]  # plain: the paper's first law for all parts; symmetric: e_theta_sym for
                          # servo.symmetric_parts, the plain law for the others
out: runs/servo           # servo.json, servo.md, errors_<part>.png, strip.png
plot_parts: [box_brown, glue]   # one errors-over-steps plot per part (all its runs, both laws)
strip: {scene: 0, part: box_brown}   # the run (with the last law) drawn as an image strip

oracle:                   # the noisy oracle (method=oracle)
  position_px: 1.0        # Gaussian noise on the centre, pixels per axis
  angle_deg: 1.0          # Gaussian noise on the heading, degrees
  flip_prob: 0.4          # probability of a half-turn flip per view, for flip_parts only
  flip_parts: [artifact_orange, box_brown]   # the symmetric-looking parts
  miss_prob: 0.05         # probability that a part is not detected in a view
  min_visibility: 0.5     # parts less visible than this are never detected
  score_low: 0.6          # score = visibility * U(score_low, 1)

servo:                    # LOOP's loop: loop_core.servo.episode.ServoConfig's defaults; servo=paper: the paper's
  k_t: 0.7                # translational gain: v = k_t * e_t (pixels -> mm with the known height)
  k_theta: 1.0            # rotational gain: omega = k_theta * e_theta (rad per step)
  tol_px: 4.0             # aligned when |e_t| <= tol_px ...
  tol_deg: 5.0            # ... and the heading within tol_deg of the law's goal (0; 0 or 180 sym)
  settle: 2               # consecutive aligned views before the grasp
  max_steps: 60           # step budget (camera moves, misses included)
  gate_mm: 40.0           # the tracker's gate (nearest detection in table coordinates)
  symmetric_parts: all    # parts that get e_theta_sym under law=symmetric: all (the paper's corrected
                          # model "treats objects as symmetric"; a parallel gripper grasps either end the
                          # same), or a list, e.g. [artifact_orange, box_brown] (the paper's two flipping parts)
  acquire_score: 0.05     # least score of the first pick of the target; a LOOP model spreads a part's
                          # score over neighbouring bins and baselines score by inlier fraction, so
                          # true detections often score 0.05-0.3 (0.3 lost most targets); a LOOP
                          # model's detections have passed its pose stage's template fit (on_fail:
                          # drop), so a weak one is still a confirmed one
  confirm_below: 0.2      # a first pick scoring under this ...
  confirm_ncc: 0.42       # ... needs its pose-stage fit to correlate at least this (-1: off); the wrong
                          # parts the servo picked scored 0.05-0.12 and correlated 0.36-0.39, every weak
                          # first pick at the target of 240 start views 0.44 or more (docs/servo.md)
  grey_retry: true        # a view with no target in it is given to the detector again in grey: the demo
                          # model misses a tinted metal part on a coloured table in colour and finds it
                          # in grey (3 of the 7 runs it never detected, docs/servo.md)
  track_score: 0.03       # least score of a detection that continues the track (near its last place,
                          # same class): views of a tracked part that score 0.03-0.09 are not misses
  search_deg: 35.0        # before the first pick, each missed view turns the camera by this much
                          # about its axis (the part stays in view, seen at another heading and
                          # light); not a divisor of 360, so that later turns show new headings
                          # (30 repeated the same 12); 0: hold still and wait, the paper's loop
  verify: true            # a tracked target the detector misses: fit the model's pose stage from its
                          # predicted pose (its last table pose through the moved camera); an accepted
                          # fit is the view's observation (LOOP models with templates; false: a miss)
  track_fit: true         # a tracked target the detector has: also fit the pose stage from its predicted
                          # pose, and keep that fit when it correlates better than the detection's (a
                          # detection's fit stuck in a wrong optimum made the camera turn back and forth)
  coast: true             # after a miss of a tracked target, move on its predicted pose (or, once that
                          # pose is aligned, turn by search_deg) instead of holding still
  find_after: 5           # before the first pick, after this many missed views, each further missed view
                          # looks for the target with the model's template over the whole view (its
                          # length from the part's dimensions and the camera's scale); -1: never
  find_ncc: 0.72          # least template correlation of such a find (no detection behind it): above
                          # the best wrong place of 240 servo start views (0.70; docs/servo.md)

gripper:
  jaw_tol_mm: 8.0         # the true centre must be this close to the gripper centre
  heading_tol_deg: 10.0   # heading error modulo pi (the gripper's period) for a grasp
  max_opening_mm: 80.0    # the part's short side must fit

cell:                     # the eye-in-hand camera (the demo data's camera by default) and the scenes
  width: 640
  height: 480
  focal_per_width: 0.9375 # focal length in pixels / image width
  height_mm: 480.0        # camera height above the table (known to the controller)
  parts: null             # parts laid on the table (null: all 12)
  targets: null           # parts servoed in each scene (null: every laid part)
  region_mm: [480.0, 360.0]
  min_gap_mm: 8.0
  backgrounds: [homogeneous, wood, black, clutter]
  background_seed: 7919   # offset of the background seeds: backgrounds unseen in training
  shadow: 0.3
  noise_sigma: 2.0        # sensor noise, grey levels
  start_offset: 0.5       # start: target centre up to this fraction of the image half-size off-centre
  realism: ${oc.select:dataset.synth.realism,null}   # the generator's appearance effects in every view
                          # (lamp fixed in the room, relief, per-instance variation, lens): the
                          # dataset's own by default (the demo's: on); null or all 0: flat parts

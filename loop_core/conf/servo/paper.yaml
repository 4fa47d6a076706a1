# `loop servo servo=paper`: the paper's visual servo (section 4.E) instead of LOOP's; the values
# of loop_core.servo.episode.PAPER_SERVO (conf/servo.yaml says what each one changed)
symmetric_parts: [artifact_orange, box_brown]   # the symmetric law for the two flipping parts only
acquire_score: 0.0        # every detection may be the first pick ...
track_score: 0.0          # ... and continue the track
search_deg: 0.0           # a missed view: hold still and wait
verify: false             # no pose-stage fit of a missed tracked target ...
track_fit: false          # ... nor of a detected one
coast: false              # hold still after a miss
find_after: -1            # never look for the target with its template
find_ncc: 0.6
confirm_ncc: -1.0         # no correlation test of a weak first pick
grey_retry: false         # no second look in grey

# `loop compare`: the paper's comparison (section 4) end to end, resumable cell by cell.
#   loop compare                                   # LOOP_5..45, LOOP_10^S, SIFT, BOLD on the demo data
#   loop compare experiment=demo                  # the demo (what `make demo` runs)
#   loop compare detectors=[yolov3_tiny,ssdlite,fasterrcnn_mobilenet]   # one report, a column per detector
#   loop compare -m detector=yolov3_tiny,ssdlite   # one comparison per detector (Hydra multirun;
#                                                  # each job in <out>/detector=<name>)
#   loop compare rerun=[loop_10]                   # redo one cell
# Each cell (labels, a trained model, an evaluation) records the inputs it was computed from
# (<out>/cells/<cell>.json); a rerun reuses it only with the same inputs (see on_change).
defaults:
  - config
  - detector: yolov3_tiny
  - train: cpu
  - wrapper: default
  - _self_
  - optional experiment: null

out: runs/compare/${dataset.name}/${detector.name}
detectors: null                 # several detector presets in one run and one report, e.g.
                                # [yolov3_tiny,ssdlite,fasterrcnn_mobilenet]: models loop_<step>@<name>
                                # (null: the run's `detector`, models loop_<step>)
steps: [5, 10, 20, 30, 45]      # LOOP_<step> models (degrees per angle bin)
synthetic: true                 # also LOOP_<synthetic_step>^S, trained on the stitched variant
synthetic_step: 10
baselines: [sift, bold]
train_on: auto_labels           # auto_labels: labels propagated from each scene's first frame (the
                                # paper); ground_truth: the generator's exact labels (an upper bound)
only: null                      # run only these cells/methods, e.g. [loop_10, sift]
baselines_beside: auto          # evaluate the baselines in a second process while the LOOP models
                                # are evaluated (they hold about one core each); auto: where the
                                # machine has two cores or more. Their ms/frame are then one core's
rerun: null                     # redo these cells, e.g. [loop_10] (its evaluation follows)
gather: null                    # DIR or [DIR, ...]: no new cells; one report in `out` from finished
                                # comparisons, or folders of them (the jobs of `-m detector=a,b
                                # out=OUT`: gather=OUT); same held-out data and protocol required
on_change: auto                 # a finished cell recorded with other inputs than this run's:
                                # stop (say which differ; keep both with another out=), recompute
                                # (replace it), auto: stop for labels and trained models, recompute
                                # evaluations
iou_threshold: 0.5
visibility_threshold: ${oc.select:dataset.visibility_threshold,0.5}       # ground truth less visible than this is not counted
every: 1                        # evaluate every n-th frame of the held-out scenes
qualitative: 2                  # side-by-side images per held-out scene
label:                          # auto-labelling of the training scenes (see conf/label.yaml)
  workers: null
  propagate: {}                 # overrides of loop_core.labeling's options

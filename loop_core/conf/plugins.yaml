# `loop plugins`: list the installed plugins. Nothing to configure; no run folder is written.
defaults:
  - config
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

hydra:
  output_subdir: null
  run:
    dir: .

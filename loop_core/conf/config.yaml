# The configuration every `loop` command starts from (each command's conf/<command>.yaml lists
# this file first in its defaults). Plain on purpose: what you read here is what runs.
# Override anything from the command line, e.g. `loop train codec.angle_step=20 seed=1`.
defaults:
  - dataset: demo        # conf/dataset/*.yaml: which data (and, for synthetic data, how to make it)
  - codec: default       # conf/codec/*.yaml: angle step, symmetry handling, u2o method
  - _self_

# Options of every command (`loop <command> --help` lists them under "options of every command"):
seed: 0                  # seed of numpy and torch in training and evaluation (the generator has its own: dataset.synth.seed)
progress: true           # progress bars (false: none, e.g. in logs and CI)
runs_dir: runs           # Hydra writes each run's resolved config and log below this folder
device: ${oc.env:LOOP_DEVICE,auto}  # where models train and predict: auto (CUDA when there is a GPU, else the CPU), cpu, cuda, cuda:N (docs/gpu.md)

hydra:
  job:
    chdir: false         # commands never change the working directory; paths are as you type them
  run:
    dir: ${runs_dir}/${hydra.job.name}/${now:%Y%m%d-%H%M%S}
  sweep:
    dir: ${runs_dir}/${hydra.job.name}-multirun/${now:%Y%m%d-%H%M%S}
    subdir: ${hydra.job.num}

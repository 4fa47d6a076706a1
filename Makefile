# LOOP's entry points. A newcomer needs only `make demo` and `make test`; both set up first.
# `make install` is idempotent: stamps in .venv/ make a second run do no work.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip --disable-pip-version-check
PLUGINS := plugins/yolov3 plugins/ssd plugins/fasterrcnn baselines/features baselines/sift baselines/bold
PYTEST_ARGS ?=

.PHONY: install demo test test-slow pretrained-weights bench ultralytics-venv wheels clean-venv

install: $(VENV)/.loop-installed

$(PY):
	$(PYTHON) -m venv $(VENV)

# Pinned third-party requirements (torch==2.14.1, torchvision==0.29.1, ...).
$(VENV)/.requirements: requirements.txt | $(PY)
	$(PIP) install -q -r requirements.txt
	touch $@

# The core and every bundled plugin, editable: each plugin is its own distribution with its own
# entry point in the group `loop.plugins`, exactly as a third-party plugin is installed.
$(VENV)/.loop-installed: $(VENV)/.requirements pyproject.toml $(addsuffix /pyproject.toml,$(PLUGINS))
	$(PIP) install -q --no-deps --no-build-isolation -e . $(addprefix -e ,$(PLUGINS))
	touch $@

# The main job: generate the demo data, auto-label its training scenes from their first frames,
# train LOOP_10 with the default CPU detector, run SIFT and BOLD, evaluate on the held-out Simple
# and Hard scenes, print the comparison and write the report (runs/demo/report/). Resumable.
demo: install
	$(VENV)/bin/loop compare experiment=demo $(DEMO_ARGS)

test: install
	$(PY) -m pytest $(PYTEST_ARGS)

# Slow end-to-end tests only; exit 5 (nothing collected) is not a failure here.
test-slow: install
	$(PY) -m pytest -m slow $(PYTEST_ARGS) || [ $$? -eq 5 ]

# Rebuild yolov3_tiny's shipped starting point (plugins/yolov3/loop_yolov3/weights/): the
# pretraining corpus, the training on it, the export. Resumable: run it again to go on.
pretrained-weights: install
	$(PY) -m bench.pretrain $(PRETRAIN_ARGS)

bench: install
	$(PY) -m bench $(BENCH_ARGS)

# The bench-only venv of the transfer benchmark's peer, Ultralytics YOLO11n-OBB
# (bench/bench_transfer.py): never a dependency of LOOP, never imported by it.
ULTRA_VENV := .venv-ultralytics
ultralytics-venv: $(ULTRA_VENV)/.installed
$(ULTRA_VENV)/.installed:
	$(PYTHON) -m venv $(ULTRA_VENV)
	$(ULTRA_VENV)/bin/python -m pip --disable-pip-version-check install -q torch==2.14.1 torchvision==0.29.1 ultralytics
	touch $@

# The wheels a GPU machine without a package registry lacks (its image has PyTorch but no Hydra):
# pure-Python wheels into .wheels/ (ignored), which bench/device_check.sh installs with --no-index
# (docs/gpu.md). Carry .wheels with the tree to that machine.
WHEELS := .wheels
HYDRA_WHEELS := hydra-core==1.3.8 omegaconf==2.3.1
wheels: | $(PY)
	$(PIP) download -q --no-deps --only-binary=:all: -d $(WHEELS) $(HYDRA_WHEELS)
	$(PIP) wheel -q --no-deps -w $(WHEELS) antlr4-python3-runtime==4.9.3
	ls $(WHEELS)

clean-venv:
	rm -rf $(VENV)

# LOOP's entry points. A newcomer needs only `make demo` and `make test`; both set up first.
# `make install` is idempotent: stamps in .venv/ make a second run do no work.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip --disable-pip-version-check
PLUGINS := plugins/yolov3 plugins/ssd plugins/fasterrcnn baselines/sift baselines/bold
PYTEST_ARGS ?=

.PHONY: install demo test test-slow bench clean-venv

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

bench: install
	$(PY) -m bench $(BENCH_ARGS)

clean-venv:
	rm -rf $(VENV)

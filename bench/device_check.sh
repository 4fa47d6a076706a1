#!/usr/bin/env bash
# LOOP on a GPU machine, in one call of at most 10 minutes (issue 16; docs/gpu.md):
#   1. installs LOOP with --no-deps over the machine's own PyTorch, and the wheels it lacks
#      (Hydra, OmegaConf, ANTLR) from .wheels/ with --no-index (made here by `make wheels`);
#   2. runs the device tests (tests/test_device.py: the CUDA ones run there);
#   3. trains the demo's LOOP_10 on the GPU for a fixed number of epochs (the demo's schedule:
#      `loop compare experiment=demo steps=[10]`, auto-labels included) and evaluates it on
#      the held-out Simple and Hard scenes;
#   4. records training images/s, peak GPU memory, the held-out mAP and the prediction latency
#      per frame (bench/device_check.py) into $OUT/device_check.{json,md}, and prints the table.
#
# On the device machine (the tree travels with .wheels carried):
#   run(command="bash bench/device_check.sh", carry=[".wheels"], timeout_s=600)
# Here, on the CPU, the same code path on tiny data (dataset=tiny, 1 epoch, device=cpu):
#   make wheels && nice -n 19 bash bench/device_check.sh --dry-run
# Environment: PY (python with PyTorch; default python3, .venv/bin/python for --dry-run),
# EPOCHS (default 10, the demo's), OUT (results; default runs/device_check[_dry]).
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
DRY=0
if [ "${1:-}" = "--dry-run" ]; then DRY=1; elif [ -n "${1:-}" ]; then
  echo "usage: bash bench/device_check.sh [--dry-run]" >&2; exit 2; fi
if [ $DRY = 1 ]; then
  PY=${PY:-.venv/bin/python}; DEVICE=cpu; DATASET=tiny; EPOCHS=${EPOCHS:-1}
  OUT=${OUT:-runs/device_check_dry}; LATENCY=(--latency-frames 3 --warmup 1)
else
  PY=${PY:-python3}; DEVICE=cuda; DATASET=demo; EPOCHS=${EPOCHS:-10}
  OUT=${OUT:-runs/device_check}; LATENCY=(--latency-frames 50 --warmup 5)
fi
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
WORK=runs/device_check_work    # the comparison's folder (data stay in data/$DATASET)
START=$(date +%s)
step() { echo; echo "== [$(( $(date +%s) - START )) s] $*"; }
export PYTHONUNBUFFERED=1 MPLBACKEND=Agg

step "machine"
"$PY" - <<'PYEOF'
import os, platform, torch
print(f"python {platform.python_version()} ({os.path.realpath(os.sys.executable)}), torch {torch.__version__}, "
      f"cuda available: {torch.cuda.is_available()}, {os.cpu_count()} CPUs")
for i in range(torch.cuda.device_count()):
    p = torch.cuda.get_device_properties(i)
    print(f"cuda:{i} {p.name} {p.total_memory / 2**30:.1f} GiB, bf16: {torch.cuda.is_bf16_supported()}")
PYEOF
if [ $DRY = 0 ]; then
  "$PY" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 'no CUDA device: run with --dry-run on a CPU')"
fi

step "install LOOP over this PyTorch (--no-deps; Hydra & co from .wheels, --no-index)"
ls .wheels/*.whl >/dev/null 2>&1 || { echo "no .wheels/: run \`make wheels\` where pip reaches PyPI, then carry .wheels" >&2; exit 1; }
SITE=$(mktemp -d /tmp/loop_site.XXXXXX)
"$PY" -m pip install -q --disable-pip-version-check --no-index --no-deps --no-build-isolation \
  --no-compile --no-cache-dir --target "$SITE" --find-links .wheels \
  hydra-core omegaconf antlr4-python3-runtime \
  . plugins/yolov3 plugins/ssd plugins/fasterrcnn baselines/features baselines/sift baselines/bold
# setuptools' build folders of the non-editable installs (ignored; nothing else is in them)
rm -rf build plugins/*/build baselines/*/build
export PYTHONPATH="$SITE"  # the configs are package data (loop_core/conf, the plugins' presets)
LOOP=("$PY" -m loop_core.cli)
"${LOOP[@]}" plugins

step "device tests (tests/test_device.py)"
TESTS_RC=0   # a failing test does not stop the measurement; the script's status says it at the end
"$PY" -m pytest tests/test_device.py -q -p no:cacheprovider > "$OUT/tests.txt" 2>&1 || TESTS_RC=$?
tail -n 12 "$OUT/tests.txt"

step "data: loop synth dataset=$DATASET"
"${LOOP[@]}" synth "dataset=$DATASET" progress=false contact_sheets=false

step "train and evaluate LOOP_10 on $DEVICE: loop compare experiment=demo steps=[10] ($EPOCHS epochs)"
"${LOOP[@]}" compare experiment=demo "dataset=$DATASET" "device=$DEVICE" "out=$WORK" \
  steps=[10] synthetic=false baselines=[] qualitative=0 progress=false on_change=recompute \
  "train.epochs=$EPOCHS" "runs_dir=$WORK/hydra" 2>&1 | tee "$OUT/compare.txt" | tail -n 25

step "figures"
"$PY" -m bench.device_check --run "$WORK" --dataset "data/$DATASET" --device "$DEVICE" \
  --out "$OUT" "${LATENCY[@]}"
cp "$WORK/methods/loop_10/history.json" "$OUT/history.json"
step "done in $(( $(date +%s) - START )) s; results in $OUT; device tests: $([ $TESTS_RC = 0 ] && echo passed || echo "FAILED (status $TESTS_RC, $OUT/tests.txt)")"
exit $TESTS_RC

#!/usr/bin/env bash
# STTR on one CUDA GPU: endostereo against the published implementation on the same card, inference
# and training steps, float32 and endostereo's reduced precision. One short run, about 8 minutes.
#
#   bash benchmarks/cuda_check.sh PUBLISHED_CHECKOUT [OUT_DIR]
#
# PUBLISHED_CHECKOUT: a checkout of mli0603/stereo-transformer (only its .py files are needed).
# Needs torch with CUDA and numpy (and torchvision for the published code, or TORCHVISION_SRC=DIR
# naming an unpacked torchvision); endostereo runs from this checkout (PYTHONPATH), so nothing is
# installed. Every table also goes to OUT_DIR/*.md (the comparisons to benchmarks/results/cuda_*.json,
# for docs/benchmarks.md); a table that fails is noted and the rest run.
set -euo pipefail
cd "$(dirname "$0")/.."
PUBLISHED=${1:?usage: bash benchmarks/cuda_check.sh PUBLISHED_CHECKOUT [OUT_DIR]}
OUT=${2:-cuda_check}
mkdir -p "$OUT"
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.md"
python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)" | tee -a "$OUT/gpu.md"

TV_ARGS=()
if [ -n "${TORCHVISION_SRC:-}" ]; then TV_ARGS=(--torchvision-src "$TORCHVISION_SRC"); fi
compare() {  # NAME ARGS...: one interleaved table
  local name=$1; shift
  python3 benchmarks/sttr_vs_published.py --published "$PUBLISHED" "${TV_ARGS[@]}" --device cuda "$@" --results-name "cuda_$name" \
    | tee "$OUT/$name.md" || echo "$name failed" | tee -a "$OUT/failed.md"
}
# Inference at the issue's size, exact and fast, 5 timed passes per process.
compare infer_960x540_exact --size 960x540 --stride 3 --rounds 3 --runs 5
compare infer_960x540_fast --size 960x540 --stride 3 --rounds 3 --runs 5 --ours-mode fast
# Training steps: 512 x 128 crops, batch 2, the published configuration.
compare train_512x128_exact --train --size 512x128 --batch 2 --rounds 3 --runs 5
compare train_512x128_fast --train --size 512x128 --batch 2 --rounds 3 --runs 5 --ours-mode fast
# Accuracy of the reduced precision on the shared samples (evaluate runs STTR on the GPU when one
# is there). Needs the samples under shared/data and opencv (carry its wheel where none is
# installed: pip download opencv-contrib-python-headless --python-version 3.12 --only-binary=:all:).
DATA=${DATA:-shared/data}
if [ -d "$DATA" ] && python3 -c "import cv2" 2>/dev/null; then
  for sample in middlebury2014_motorcycle_quarter:middlebury sceneflow_flyingthings3d_A0032_0006:sceneflow \
                scared_d1_keyframe1_rectified:scared; do
    for mode in exact fast; do
      python3 -m endostereo evaluate "$DATA/${sample%%:*}" --dataset "${sample##*:}" --mode $mode \
        --json "$OUT/eval_${sample##*:}_$mode.json" | tail -n 3 || echo "evaluate $sample $mode failed" | tee -a "$OUT/failed.md"
    done
  done
else
  echo "accuracy skipped: needs $DATA and opencv" | tee "$OUT/accuracy_skipped.md"
fi

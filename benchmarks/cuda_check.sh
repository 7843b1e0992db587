#!/usr/bin/env bash
# STTR on one CUDA GPU: endostereo against the published implementation on the same card, inference
# and training steps, float32 and endostereo's reduced precision, then the default pipeline on a
# held-out 1280 x 1024 recording beside --matcher sgbm. One short run, about 10 minutes.
# On a machine without a CUDA GPU it stops at once, saying so (exit 2).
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
if ! python3 -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" 2>/dev/null; then
  echo "benchmarks/cuda_check.sh: no CUDA GPU is present here (torch.cuda.is_available() is False, or torch is" >&2
  echo "missing): run it on a machine with an NVIDIA GPU and a CUDA build of torch. Nothing was measured." >&2
  exit 2
fi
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
      python3 -m endostereo evaluate "$DATA/${sample%%:*}" --dataset "${sample##*:}" --matcher sttr --mode $mode \
        --json "$OUT/eval_${sample##*:}_$mode.json" | tail -n 3 || echo "evaluate $sample $mode failed" | tee -a "$OUT/failed.md"
    done
  done
else
  echo "accuracy skipped: needs $DATA and opencv" | tee "$OUT/accuracy_skipped.md"
fi

# The default pipeline at users' size: a held-out recording (never used for tuning), 1280 x 1024,
# 8 frames, reconstructed on the GPU by the default matcher and by SGBM alone; frames/s of each.
if python3 -c "import cv2, open3d" 2>/dev/null; then
  python3 -m endostereo synth "$OUT/heldout_1280" --family heldout --size 1280x1024 --frames 8 --seed 11 \
    --overwrite --quiet || echo "synth failed" | tee -a "$OUT/failed.md"
  for matcher in sttr+sgbm sgbm; do
    python3 -m endostereo reconstruct "$OUT/heldout_1280" --out "$OUT/run_${matcher/+/_}" --matcher "$matcher" \
      --device cuda --rerun off --overwrite --quiet || echo "reconstruct $matcher failed" | tee -a "$OUT/failed.md"
  done
  python3 - "$OUT" <<'PY' || echo "pipeline figures failed" | tee -a "$OUT/failed.md"
import json, sys
from pathlib import Path
from endostereo.benchmarking import write_result
out = Path(sys.argv[1])
rows = []
for matcher in ("sttr+sgbm", "sgbm"):
    timing = json.loads((out / f"run_{matcher.replace('+', '_')}" / "report.json").read_text())["timing"]
    rows.append({"matcher": matcher, "frames/s": timing["frames_per_s"], "matcher alone frames/s": timing["matcher_frames_per_s"]})
print(rows)
write_result("cuda_pipeline_1280", {"rows": rows}, command="bash benchmarks/cuda_check.sh PUBLISHED_CHECKOUT",
             about="the default pipeline and SGBM alone on synth --family heldout --size 1280x1024 --frames 8 --seed 11, on the GPU")
PY
else
  echo "pipeline skipped: needs opencv and open3d" | tee "$OUT/pipeline_skipped.md"
fi

#!/usr/bin/env bash
# Continue training the shipped weights' line on one CUDA GPU, for a given number of minutes.
#   needs: training/mixed/checkpoint_last.pt (the resume state kept in the repository)
#   run:   bash scripts/train_gpu.sh MINUTES [DEST]
# Resumes training/mixed from its checkpoint with a larger batch and bfloat16 autocast, stops with
# a checkpoint after MINUTES, and copies the checkpoint, log and loss curve to DEST when given.
set -euo pipefail
cd "$(dirname "$0")/.."
MINUTES=${1:?usage: bash scripts/train_gpu.sh MINUTES [DEST]}
DEST=${2:-}
python3 -m pip install -q --no-deps -e . >/dev/null 2>&1 || true
export PYTHONUNBUFFERED=1
python3 -m endostereo train --out training/mixed --data mixed --lr 2e-4 --seed 1 --crop 512x128 --device cuda --precision bf16 \
  --batch-size 8 --workers 8 --steps 1000000 --save-every 200 --max-minutes "$MINUTES"
if [ -n "$DEST" ]; then
  mkdir -p "$DEST"
  cp training/mixed/checkpoint_last.pt training/mixed/log.csv training/mixed/loss.png "$DEST/"
fi

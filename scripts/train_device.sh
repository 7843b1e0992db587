#!/usr/bin/env bash
# One training run on a single CUDA GPU, within a time limit.
#   needs: training/mixed/checkpoint_last.pt (the resume state) in the working tree
#   run:   bash scripts/train_device.sh 9      # minutes of training
# Resumes training/mixed (the run the shipped weights come from) from its checkpoint, trains for the
# given minutes on CUDA with a larger batch, and copies the checkpoint, log and loss curve to $OUT
# (default /tmp/out).
set -euo pipefail
cd "$(dirname "$0")/.."
MINUTES=${1:-9}
python3 -m pip install -q --no-deps -e . >/dev/null 2>&1 || true
export PYTHONUNBUFFERED=1
python3 -m endostereo train --out training/mixed --data mixed --lr 2e-4 --seed 1 --crop 512x128 --device cuda --precision bf16 \
  --batch-size 8 --workers 8 --steps 1000000 --save-every 200 --max-minutes "$MINUTES"
mkdir -p "${OUT:-/tmp/out}"
cp training/mixed/checkpoint_last.pt training/mixed/log.csv training/mixed/loss.png "${OUT:-/tmp/out}/"

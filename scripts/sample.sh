#!/usr/bin/env bash
# The main job on the built-in sample: installs what is missing, renders the synthetic sample
# recording (8 frames, 320x256, exact ground truth) and reconstructs it.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
[ -f sample/endoscope_calibration.yaml ] || python3 -m endostereo synth sample --frames 8 --size 320x256 --seed 0
# The sample's camera moves as a handheld scope does: it is tracked, as a recording without poses
# would be (its ground truth is for scoring; docs/reconstruct.md, "Poses").
python3 -m endostereo reconstruct sample --poses estimate "$@"
echo "Outputs in sample/endostereo/ (mesh.ply, depth/, recording.rrd, report.json)."
echo "Review them with: endostereo review sample/endostereo"

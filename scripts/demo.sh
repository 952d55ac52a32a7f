#!/usr/bin/env bash
# One command: set everything up, then run the main job (fuse a scan sequence) on the bundled
# example data and compare the result with the ground truth.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${1:-out/demo}
PY=${PYTHON:-python3}
"$PY" -m surfkf fuse meshes/example/manifest.json -o "$OUT"
"$PY" scripts/evaluate.py "$OUT/surface.ply" meshes/example/ground_truth.ply

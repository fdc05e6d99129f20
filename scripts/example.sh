#!/usr/bin/env bash
# The main job on the built-in example: a generated dynamic scene (3 moving objects,
# handheld camera), then poses + motion masks, evaluated against the exact ground truth.
# Safe to run again: outputs go to out/example (replaced).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
OUT=${OUT:-out/example}
mkdir -p "$OUT"
wp-synth --motion handheld --dynamic 3 --frames 90 --seed 7 --height 240 --width 320 \
  --out "$OUT/scene" --overwrite
read -r FX FY CX CY < <(grep -v '^#' "$OUT/scene/intrinsics.txt" | head -1)
wp-pose "$OUT/scene/rgb.mp4" --intrinsics "$FX" "$FY" "$CX" "$CY" --out "$OUT/pose" --overwrite
python3 scripts/score_example.py "$OUT/scene" "$OUT/pose"

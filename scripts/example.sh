#!/usr/bin/env bash
# The main job on the built-in example: a generated dynamic scene (3 moving objects,
# handheld camera) written in the TUM layout with exact ground truth, then wp-depth (poses,
# motion masks, consistent depth, fused mesh, COLMAP + nerfstudio exports), then a score
# against the ground truth. Safe to run again: everything goes to out/example (replaced).
set -euo pipefail
cd "$(dirname "$0")/.."
[ "${SKIP_SETUP:-0}" = 1 ] || bash scripts/setup.sh
source scripts/venv.sh   # python3 and the wp-* commands come from the project virtualenv
OUT=${OUT:-out/example}
mkdir -p "$OUT"
wp-synth --motion handheld --dynamic 3 --coverage 0.25 --frames 40 --seed 7 --height 240 --width 320 \
  --out "$OUT/scene" --overwrite
wp-depth "$OUT/scene" --intrinsics "$OUT/scene/intrinsics.txt" --out "$OUT/result" \
  --mesh --export colmap,nerfstudio --overwrite
"$PY" scripts/score_example.py "$OUT/scene" "$OUT/result"
echo "See it: wp-view $OUT/result, or open $OUT/result/report.html"

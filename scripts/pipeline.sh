#!/usr/bin/env bash
# The main job end to end on the embedded defaults: look at a house, write the evaluation
# episodes, record human-like demonstrations on grid-train houses, and turn them into a
# Where2Imagine (O_t, P_t+T) dataset. Everything lands in ${OUT:-out}/.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-out}
J=${J:-2}
IMAGINENAV=.venv/bin/imaginenav
[ -x "$IMAGINENAV" ] || { echo "pipeline: run 'bash scripts/setup.sh' first" >&2; exit 1; }

$IMAGINENAV sim show --seed 0 --out "$OUT/house-0" --overwrite
$IMAGINENAV sim episodes --split grid-val --out "$OUT/episodes/grid-val.json.gz" --overwrite
$IMAGINENAV collect-demos --split grid-train --episodes "${EPISODES:-200}" -j "$J" --out "$OUT/demos" --overwrite
$IMAGINENAV build-dataset "$OUT/demos" --out "$OUT/where2imagine" -j "$J" --overwrite
echo "pipeline: done — see $OUT/house-0/map.png, $OUT/where2imagine/card.json and its plots"

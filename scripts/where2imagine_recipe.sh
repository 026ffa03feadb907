#!/usr/bin/env bash
# A stronger model of the Where2Imagine label than the quickstart's, for a few more CPU minutes:
# 1,000 human-like demonstrations (grid-train houses 1000-1099, 5x the quickstart's) and the Δθ
# classification head, 3 epochs at 64 px; then its int8 copy and the memory thresholds calibrated to its
# encoder, so it drops into `imaginenav eval --w2i OUT/where2imagine-int8 --memory-thresholds
# OUT/memory-thresholds/thresholds.json`; last, `eval label-ceiling` scores it against what the view decides
# on unseen grid-val houses. CPU cost here: about 25 min on 2 cores shared with two eval workers
# (demos 6.4 min, pairs 0.7, training 13.2, label-ceiling 1.5); the figures are in docs/train.md
# ("How much of the label the view decides"). Downstream it is level with the quickstart's model on Table 2
# row 3 (200 grid-val ObjectNav episodes: 52.0 against 51.5 % SR).
#
#   bash scripts/where2imagine_recipe.sh [OUT]     # OUT defaults to runs/w2i-recipe
#
# A step whose folder holds its card is skipped, so an interrupted run can be started again.
set -euo pipefail
R=${1:-runs/w2i-recipe}
IN=${IMAGINENAV:-imaginenav}
mkdir -p "$R"
done_() { [ -f "$1/card.json" ] || [ -f "$1/summary.json" ] || [ -f "$1/thresholds.json" ]; }
done_ "$R/demos" || "$IN" collect-demos --out "$R/demos" -n 1000 --episodes-per-house 10 --size 128 -j 2 --no-progress
done_ "$R/pairs" || "$IN" build-dataset "$R/demos" --out "$R/pairs" --image-size 128 -j 2
done_ "$R/where2imagine" || "$IN" train where2imagine --data "$R/pairs" --out "$R/where2imagine" --epochs 3 \
    --image-size 64 --batch-size 64 --workers 0 --threads 2 --dtheta-head classes --no-progress
done_ "$R/where2imagine-int8" || "$IN" train quantize "$R/where2imagine" --out "$R/where2imagine-int8" \
    --calibration-images 256 --val-images 512 --no-progress
done_ "$R/memory-thresholds" || "$IN" memory calibrate --trajectories "$R/demos" \
    --encoder "w2i:$R/where2imagine-int8" --episodes 60 --out "$R/memory-thresholds/thresholds.json" --no-progress
done_ "$R/label-ceiling" || "$IN" eval label-ceiling --draw-states 0 --w2i "$R/where2imagine" --no-progress \
    --out "$R/label-ceiling"
echo "Where2Imagine: $R/where2imagine-int8 (eval --w2i), thresholds: $R/memory-thresholds/thresholds.json"

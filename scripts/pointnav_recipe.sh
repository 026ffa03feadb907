#!/usr/bin/env bash
# The recipe that made the bundled PointNav policy (imaginenav_eval/models/pointnav-grid-v1), step by step:
# behaviour cloning of a wide policy on 1,600 shortest-path demonstrations with DART-style action noise,
# then three aggregated DAgger rounds (the policy drives in houses 1800-1999, which the demonstrations never
# used; the shortest-path expert labels every state it visits; each round fine-tunes on all the data so far).
# Each step is evaluated on the same 200 grid-val point goals (houses 0-19, unseen), so the log shows what
# every step gave. CPU cost here: about 1.5 h on 2 cores (bench sim ~1,600 frames/s); the figures of each
# step are in docs/pointnav.md.
#
#   bash scripts/pointnav_recipe.sh [OUT]     # OUT defaults to runs/pointnav-recipe; OUT/dagger3-ft is the policy
#
# A step whose folder holds its card.json is skipped, so an interrupted run can be started again.
set -euo pipefail
R=${1:-runs/pointnav-recipe}
IN=${IMAGINENAV:-imaginenav}
mkdir -p "$R"
WIDE=(--channels 16,32,64,64 --feature-dim 256 --hidden 256 --threads 2 -j 2 --eval-episodes 0 --no-progress)
done_() { [ -f "$1/card.json" ] || [ -f "$1/summary.json" ]; }
ev() { done_ "$R/$1-eval" || "$IN" eval pointnav --ckpt "$R/$1" --split grid-val -j 2 --no-progress --out "$R/$1-eval"; }
# 1. 1,600 demonstrations in 800 grid-train houses: 1000-1399 (the quickstart's pointnav-demos stage) and 1400-1799
done_ "$R/demos-a" || "$IN" collect-demos --demonstrator shortest-path --task pointnav --noise 0.25 -n 800 \
    --episodes-per-house 2 --size 128 -j 2 --no-progress --out "$R/demos-a"
done_ "$R/demos-b" || "$IN" collect-demos --demonstrator shortest-path --task pointnav --noise 0.25 --split grid-train \
    --seeds 1400..1799 -n 800 --episodes-per-house 2 --size 128 -j 2 --no-progress --out "$R/demos-b"
DATA=(--data "$R/demos-a" --data "$R/demos-b")
# 2. behaviour cloning of the wide policy, 8 epochs
done_ "$R/bc-wide" || "$IN" train pointnav "${DATA[@]}" --epochs 8 "${WIDE[@]}" --out "$R/bc-wide"
ev bc-wide
# 3. three aggregated DAgger rounds: rollouts of the previous policy in houses 1800-1999, then fine-tuning on
#    everything from the previous weights at lr 5e-4 (4, 3, 2 epochs)
prev=bc-wide
for k in 1 2 3; do
  per=$([ "$k" = 1 ] && echo 2 || echo 3)
  epochs=$((5 - k))
  done_ "$R/dagger$k-rollouts" || "$IN" eval pointnav --ckpt "$R/$prev" --split grid-train --seeds 1800..1999 \
      --per-scene "$per" --max-steps 250 --dagger-out "$R/dagger$k" -j 2 --no-progress --out "$R/dagger$k-rollouts"
  DATA+=(--data "$R/dagger$k")
  done_ "$R/dagger$k-ft" || "$IN" train pointnav "${DATA[@]}" --init "$R/$prev" --epochs "$epochs" --lr 5e-4 \
      "${WIDE[@]}" --out "$R/dagger$k-ft"
  ev "dagger$k-ft"
  prev=dagger$k-ft
done
echo "the policy: $R/dagger3-ft (use it with: imaginenav eval --controller learned --pointnav $R/dagger3-ft ...)"

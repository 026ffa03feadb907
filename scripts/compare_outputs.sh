#!/usr/bin/env bash
# Same command, same seed, two code trees: are the outputs byte-identical?
#
#   bash scripts/compare_outputs.sh OLD_TREE NEW_TREE [WORK_DIR]
#
# Runs a few `collect-demos` and `sim episodes` commands with each tree's code (PYTHONPATH=TREE,
# the venv of $IMAGINENAV, default .venv/bin/imaginenav of the new tree or /work/main) and compares
# every output file by sha256 (parquet, trajectories.png, goal images; episode .json.gz files
# uncompressed, as the gzip header of the previous code held a random name); card.json
# without its "created_utc" (both sides write to the same path, so even the command matches).
# Outputs of the old tree are kept in WORK_DIR/old and reused by a rerun (delete them when
# OLD_TREE changes). Exit 1 on any difference. QUICK=1 runs the first three commands only.
set -euo pipefail
OLD=$(cd "$1" && pwd)
NEW=$(cd "$2" && pwd)
WORK=${3:-/tmp/imaginenav-compare}
IMAGINENAV=${IMAGINENAV:-$NEW/.venv/bin/imaginenav}
[ -x "$IMAGINENAV" ] || IMAGINENAV=/work/main/.venv/bin/imaginenav
PY=$(dirname "$IMAGINENAV")/python
mkdir -p "$WORK/old" "$WORK/new" "$WORK/out"

CD="collect-demos --no-progress --overwrite"
CASES=(
  "pointnav-noise|$CD --demonstrator shortest-path --task pointnav --noise 0.25 -n 12 --episodes-per-house 2 --size 128 -j 2"
  "human-like|$CD -n 6 --episodes-per-house 3 --size 64 -j 2"
  "episodes-val|sim episodes --split grid-val --overwrite"
  "pointnav-j1|$CD --demonstrator shortest-path --task pointnav --noise 0.25 -n 5 --episodes-per-house 2 --size 64 -j 1 --seeds 1500..1503"
  "insinav|$CD --demonstrator shortest-path --task insinav -n 6 --episodes-per-house 2 --size 64 -j 2 --seeds 30..40"
  "human-like-j1|$CD -n 4 --episodes-per-house 1 --size 64 -j 1 --seeds 1200..1203 --episode-seed 3 --seed 5"
  "episodes-pointnav|sim episodes --seeds 1000..1011 --task pointnav --per-scene 10 --episode-seed 11 --overwrite"
  "episodes-insinav|sim episodes --seeds 0..5 --task insinav --per-scene 5 --goal-images @DIR@/goals --overwrite"
  "episodes-file|$CD --episodes-file @OLD@/episodes-val/episodes.json.gz -n 4 --size 64 -j 2"
)
[ "${QUICK:-0}" = 1 ] && CASES=("${CASES[@]:0:3}")

run() {  # tree side name command: both sides write to the same path (the gzip header of an episode
         # file names the file), then the output moves to WORK/side/name
  local tree=$1 side=$2 name=$3 cmd=$4 dir=$WORK/$2/$3 tmp=$WORK/out/$3 out
  if [ "$side" = old ] && [ -e "$dir" ]; then return; fi
  rm -rf "$tmp" "$dir"
  if [[ $cmd == "sim episodes"* ]]; then mkdir -p "$tmp"; out=$tmp/episodes.json.gz; else out=$tmp; fi
  cmd=${cmd//@DIR@/$tmp}
  cmd=${cmd//@OLD@/$WORK/old}
  (cd "$tree" && PYTHONPATH="$tree" "$IMAGINENAV" $cmd --out "$out" > "$WORK/$side/$name.log" 2>&1) || {
    echo "FAILED: $side $name (see $WORK/$side/$name.log)"; return 1; }
  mv "$tmp" "$dir"
}

digest() {  # path -> one line per file: sha256 relative-path (card.json without its time)
  "$PY" - "$1" <<'EOF'
import gzip, hashlib, json, sys
from pathlib import Path
root = Path(sys.argv[1])
files = sorted(p for p in root.rglob("*") if p.is_file())
for p in files:
    data = p.read_bytes()
    if p.suffix == ".gz":  # the old code's gzip header named its temporary file (a random name)
        data = gzip.decompress(data)
    if p.name == "card.json":
        card = json.loads(data)
        card.pop("created_utc", None)
        data = json.dumps(card, sort_keys=True).encode()
    print(hashlib.sha256(data).hexdigest()[:16], p.relative_to(root))
EOF
}

status=0
for case in "${CASES[@]}"; do
  name=${case%%|*}
  cmd=${case#*|}
  run "$OLD" old "$name" "$cmd"
  t0=$(date +%s.%N)
  run "$NEW" new "$name" "$cmd"
  t1=$(date +%s.%N)
  a=$WORK/old/$name
  b=$WORK/new/$name
  if diff <(digest "$a") <(digest "$b") > "$WORK/$name.diff"; then
    printf 'same   %-18s %3d files  (new: %.0f s)  imaginenav %s\n' "$name" "$(digest "$b" | wc -l)" \
      "$(echo "$t1 - $t0" | bc)" "$cmd"
  else
    printf 'DIFFER %-18s  imaginenav %s\n' "$name" "$cmd"
    cat "$WORK/$name.diff"
    status=1
  fi
done
exit $status

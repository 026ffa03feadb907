"""Maintainers: re-record the episode checksums and counts of the evaluation splits.

Run after a deliberate change of the house or episode generator — and bump GENERATOR_VERSION in
imaginenav_eval/sim/__init__.py (GENERATOR_VERSIONS for the large preset, and the splits'
"generator_version") once results have been published with the old one, so old episode files are
refused instead of silently reinterpreted.

    .venv/bin/python scripts/update_split_checksums.py grid-val grid-test grid-val-large
"""

import json
import sys

from imaginenav_eval.evaluation.splits import episodes_checksum, load_split
from imaginenav_eval.sim import generator_version
from imaginenav_eval.sim.episodes import generate_split_episodes

for name in sys.argv[1:] or ["grid-val", "grid-test", "grid-val-large"]:
    sp = load_split(name)
    eps, houses, counts = generate_split_episodes(sp.seeds, sp.episodes_per_scene, sp.episode_seed, progress=False,
                                                  preset=sp.preset)
    d = json.loads(sp.path.read_text())
    d["generator_version"] = generator_version(sp.preset)
    d["checksums"] = {"episodes": episodes_checksum([e.to_json(houses[e.seed]) for e in eps])}
    d["episode_counts"] = counts
    sp.path.write_text(json.dumps(d, indent=2) + "\n")
    print(name, counts, d["checksums"]["episodes"][:12])

"""The pipeline numbers quoted in README.md and docs/data.md come from one generated place
(imaginenav_data/figures.py via scripts/make_readme_figures.py --text-only), so they cannot drift."""

from __future__ import annotations

import math

import numpy as np
import pytest
import test_data_helpers as h

from imaginenav_data import figures
from imaginenav_data.pair_rule import PairOptions
from imaginenav_data.pairs import BuildOptions, build_pair_dataset
from imaginenav_data.schema import MOVE_FORWARD, TURN_LEFT, TURN_RIGHT, Episode
from imaginenav_data.trajectories import open_trajectory_writer

DOCS = {"README.md": ["pipeline-pairs"], "docs/data.md": ["pipeline-look-around"]}


def _episode(eid, n, action):
    pose = np.zeros((n, 3))
    for t in range(1, n):
        x, y, yaw = pose[t - 1]
        if action == MOVE_FORWARD:
            pose[t] = (x + 0.25 * math.cos(yaw), y + 0.25 * math.sin(yaw), yaw)
        else:
            pose[t] = (x, y, yaw + math.radians(30 if action == TURN_LEFT else -30))
    rgb = np.full((n, 8, 8, 3), 100, np.uint8)
    return Episode.from_arrays(eid, "scene_0", rgb, np.full((n, 8, 8), 3.0), pose, np.full(n, action))


def test_figures_count_the_look_around_by_direction(tmp_path):
    with open_trajectory_writer(tmp_path / "traj") as w:
        w.write(_episode("left", 14, TURN_LEFT))  # 3 pairs: 330 deg on the spot -> -30
        w.write(_episode("right", 13, TURN_RIGHT))  # 2 pairs: +30
        w.write(_episode("fwd", 20, MOVE_FORWARD))  # 9 pairs, 2.75 m ahead
    build_pair_dataset(tmp_path / "traj", tmp_path / "pairs",
                       BuildOptions(pair=PairOptions(min_mean_depth=0.0), val_fraction=0.0, examples=0),
                       progress=False)
    f = figures.pipeline_figures(tmp_path / "pairs")
    assert (f["kept"], f["on_the_spot"], f["on_the_spot_minus"], f["on_the_spot_plus"]) == (14, 5, 3, 2)
    assert f["on_the_spot_dtheta_deg"] == [-30, 30] and f["between_1mm_and_one_step"] == 0
    text = figures.pipeline_paragraphs(f)
    assert "3 turned left (330°, which wraps to Δθ = −30°) and 2 turned right (Δθ = +30°)" in text["pipeline-pairs"]
    assert "drops **5 of 14 pairs (35.7 %)**" in text["pipeline-look-around"]
    assert "any threshold between 1 mm and 0.25 m" in text["pipeline-look-around"]


def test_blocks_are_replaced_between_markers_only():
    doc = "a\n<!-- figures:x (generated) -->\nold\nlines\n<!-- /figures:x -->\nb\n"
    new, found = figures.replace_blocks(doc, {"x": "new", "y": "unused"})
    assert found == ["x"] and new == "a\n<!-- figures:x (generated) -->\nnew\n<!-- /figures:x -->\nb\n"
    assert figures.read_blocks(new) == {"x": "new"}


@pytest.mark.parametrize("doc", sorted(DOCS))
def test_docs_quote_the_pipeline_output_on_disk(doc):
    text = (h.REPO_DIR / doc).read_text(encoding="utf-8")
    blocks = figures.read_blocks(text)
    assert set(DOCS[doc]) <= set(blocks), f"{doc} lost its generated figures markers"
    out = h.REPO_DIR / "out" / "where2imagine"
    if not (out / "card.json").is_file():
        pytest.skip("no pipeline output (run scripts/pipeline.sh) to compare the quoted figures with")
    want = figures.pipeline_paragraphs(figures.pipeline_figures(out))
    for name in DOCS[doc]:
        assert blocks[name] == want[name], (
            f"{doc}: the '{name}' figures disagree with {out}; run "
            f".venv/bin/python scripts/make_readme_figures.py out --text-only")

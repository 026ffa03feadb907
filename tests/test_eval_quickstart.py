"""``imaginenav quickstart --tiny`` end to end (every stage, the report, reuse on a rerun), as CI runs it.

About 80 s on 2 idle cores; ``IMAGINENAV_SKIP_QUICKSTART=1`` skips it during quick local iterations."""

import json
import os

import pytest
from typer.testing import CliRunner

from imaginenav_eval.cli import app

pytestmark = pytest.mark.skipif(os.environ.get("IMAGINENAV_SKIP_QUICKSTART") == "1",
                                reason="IMAGINENAV_SKIP_QUICKSTART=1")


def test_tiny_quickstart_runs_every_stage_and_reuses_them(tmp_path):
    out = tmp_path / "qs"
    res = CliRunner().invoke(app, ["quickstart", "--out", str(out), "--tiny"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    assert f"the report is {out / 'report.md'}" in res.output
    card = json.loads((out / "card.json").read_text())
    stages = {s["stage"]: s for s in card["stages"]}
    for name in ("demos", "where2imagine-pairs", "train-where2imagine", "pointnav-demos", "train-pointnav",
                 "imaginenav-oracle-nvs", "imaginenav-warp-nvs", "no-imagination", "random", "fbe"):
        assert stages[name]["status"] == "ran", name
    for row in ("imaginenav-oracle-nvs", "imaginenav-warp-nvs", "no-imagination"):
        s = json.loads((out / "eval" / row / "summary.json").read_text())
        assert s["complete"] and s["episodes"]["finished"] == 2
    md = (out / "report.md").read_text()
    assert "privileged:" in md and "imaginenav-warp-nvs" in md and "![chart](quickstart.png)" in md
    assert (out / "quickstart.png").exists()
    # a rerun reuses every finished stage
    res = CliRunner().invoke(app, ["quickstart", "--out", str(out), "--tiny"], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    card = json.loads((out / "card.json").read_text())
    assert {s["status"] for s in card["stages"]} == {"reused"}

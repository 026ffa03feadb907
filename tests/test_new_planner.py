"""Adding a planner is one class and one table entry: the agent factory, validation and the runner
take it from ``PLANNERS`` with no other edit."""

import json

import numpy as np
from typer.testing import CliRunner

from imaginenav_eval.agent.planners import PLANNERS, Planner
from imaginenav_eval.agent.types import Decision, Variant
from imaginenav_eval.cli.app import app
from imaginenav_eval.sim.episodes import generate_split_episodes, save_episodes


class FarthestPlanner(Planner):
    """The example: go to the waypoint farthest from the agent's recent keyframes."""

    name = "farthest"

    def _choose(self, options, keyframes, goal, *, step, embed):
        kf = np.array([k.pose[:2] for k in keyframes] or [[0.0, 0.0]])
        far = [float(np.min(np.hypot(*(kf - np.asarray(o.pose[:2])).T))) for o in options]
        return Decision(choice=int(options[int(np.argmax(far))].index), reason="farthest from the keyframes")


def test_a_planner_is_one_class_and_one_table_entry(tmp_path, monkeypatch):
    monkeypatch.setitem(PLANNERS, "farthest", Variant(FarthestPlanner, "the farthest waypoint from the keyframes"))
    eps, houses, _ = generate_split_episodes([3], {"objectnav": 1}, 0, progress=False)
    save_episodes(tmp_path / "eps.json.gz", eps, houses)
    out = tmp_path / "run"
    res = CliRunner().invoke(app, [str(a) for a in (
        "eval", "--episodes", tmp_path / "eps.json.gz", "--imagination", "uniform", "--nvs", "warp",
        "--memory", "global", "--memory-encoder", "stats", "--planner", "farthest", "--controller", "geometric",
        "--size", 64, "--max-steps", 40, "--no-progress", "--maps", 0, "--out", out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    rec = json.loads((out / "results.jsonl").read_text().splitlines()[0])
    assert rec["components"]["planner"] == "farthest" and rec["planning_cycles"] >= 1
    assert all(c["reason"] == "farthest from the keyframes" for c in rec["trace"]["cycles"] if c["choice"] is not None)
    # a name that is not in the table is still a one-line error
    bad = CliRunner().invoke(app, ["eval", "--episodes", str(tmp_path / "eps.json.gz"), "--planner", "nearest",
                                   "--out", str(tmp_path / "bad")])
    assert bad.exit_code == 2 and "--planner 'nearest': choose one of offline, vlm, random, farthest" in bad.output

"""``imaginenav bench eval``'s own logic (its speed is measured by the command, never asserted here): bad
options, the baseline checkout's answer, and the planning-cycle figures timed on the agent itself."""

import pytest
from clitools import one_line_error, run_cli

from imaginenav_data.errors import UserError


@pytest.mark.parametrize("args, needle", [
    (["--baseline", "/nonexistent/checkout"], "--baseline"),
    (["--repeats", "0"], "--repeats"),
    (["--cycles", "-1"], "--cycles"),
    (["--task", "pointnav"], "--task"),
    (["--perception-rule", "50,0.6"], "needs --perception"),
    (["--baseline-w2i", "/nonexistent/w2i"], "--baseline-w2i"),
])
def test_bad_options_are_one_line_errors(args, needle):
    one_line_error(run_cli("bench", "eval", *args), needle)


def _fake_checkout(root, printed: str):
    """A folder shaped like a checkout whose ``imaginenav`` prints ``printed`` and exits 0."""
    (root / "imaginenav_eval" / "evaluation").mkdir(parents=True)
    (root / "imaginenav_eval" / "cli").mkdir()
    for f in ("imaginenav_eval/__init__.py", "imaginenav_eval/cli/__init__.py", "imaginenav_eval/evaluation/bench.py"):
        (root / f).write_text("")
    (root / "imaginenav_eval" / "cli" / "app.py").write_text(f"def main():\n    print({printed!r})\n")
    return root


def test_baseline_row_is_read_from_the_baseline_codes_own_bench(tmp_path):
    from imaginenav_eval.evaluation.bench import _baseline_row

    good = _fake_checkout(tmp_path / "good", 'progress...\n{"rows": [{"config": "x", "skipped": "no"}, '
                                             '{"config": "y", "episodes_per_minute": 3.5}]}')
    row = _baseline_row(good, "geometric", episodes=2, workers=1, w2i=None, pointnav=None, size=64)
    assert row == {"config": "y", "episodes_per_minute": 3.5}  # the first row that ran
    bad = _fake_checkout(tmp_path / "bad", "no json here")
    with pytest.raises(UserError, match="printed no result row"):
        _baseline_row(bad, "geometric", episodes=2, workers=1, w2i=None, pointnav=None, size=64)
    with pytest.raises(UserError, match="not a checkout"):
        _baseline_row(tmp_path, "geometric", episodes=2, workers=1, w2i=None, pointnav=None, size=64)


def test_baseline_runs_its_own_w2i_checkpoint(monkeypatch, tmp_path):
    """--baseline-w2i: the baseline checkout gets that checkpoint (an older one cannot read int8), this code
    keeps --w2i, and the row names both; a missing checkpoint is a one-line error before anything runs."""
    from imaginenav_eval.evaluation import bench

    given = {}

    def base(baseline, ctrl, **kw):
        given["baseline"] = kw["w2i"]
        return {"episodes_per_minute": 2.0, "cpu_ms_per_step": 5.0}

    def row(eps, indices, source, ctrl, **kw):
        given["this"] = kw["w2i"]
        return {"config": ctrl, "episodes_per_minute": 3.0, "cpu_ms_per_step": 4.0}

    monkeypatch.setattr(bench, "_baseline_row", base)
    monkeypatch.setattr(bench, "_row", row)
    out = bench.bench_eval(episodes=2, controllers=("geometric",), cycles=0, w2i="int8-run", baseline="old",
                           baseline_w2i="float-run")
    assert given == {"baseline": "float-run", "this": "int8-run"}
    (r,) = out["rows"]
    assert r["baseline_w2i"] == "float-run" and r["speedup"] == 1.5
    bench.bench_eval(episodes=2, controllers=("geometric",), cycles=0, w2i="int8-run", baseline="old")
    assert given["baseline"] == "int8-run"  # by default the same checkpoint
    (tmp_path / "imaginenav_eval").mkdir()
    one_line_error(run_cli("bench", "eval", "--baseline", str(tmp_path), "--baseline-w2i", str(tmp_path / "none")),
                   "no such checkpoint")


def test_planning_cycle_is_the_agents_own_first_step(models):
    """The cycle figures come from the agent as eval builds it (feature cache on: the current frame is
    panorama view 0, so the memory's embedding of it is a cache hit) with every component timed."""
    from imaginenav_eval.agent.agent_bench import bench_cycle
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house

    pred, _ = models
    house = generate_house(31)
    env = NavEnv(width=64, height=64, max_steps=10)
    env.load_house(house)
    try:
        res = bench_cycle(pred, env, generate_episodes(house, 3, seed=1, task="objectnav"), 2, nvs_kinds=("oracle",),
                          offer_all=True)
    finally:
        env.close()
    for k in ("panorama", "where2imagine", "nvs_oracle", "memory_update", "planner", "controller", "cycle_oracle",
              "cycle_oracle_cpu"):
        assert res[f"{k}_ms"] >= 0.0, k
    assert res["cycles_timed"] == 2 and res["feature_cache_hits"] >= 3  # one per cycle timed, warm-up included


def test_task_picks_the_episodes_timed(monkeypatch):
    """--task chooses the grid-val episodes the rows time (the rows themselves are stubbed: their speed is the
    command's business)."""
    from imaginenav_eval.evaluation import bench

    seen = {}

    def row(eps, indices, source, ctrl, **kw):
        seen[ctrl] = [eps[i].task for i in indices]
        return {"config": ctrl, "episodes": len(indices)}

    monkeypatch.setattr(bench, "_row", row)
    for task, want in (("insinav", {"insinav"}), ("objectnav", {"objectnav"}), ("all", {"objectnav", "insinav"})):
        out = bench.bench_eval(episodes=12, task=task, controllers=("geometric",), cycles=0)
        assert out["task"] == task and out["episodes"] == 12
        assert len(seen["geometric"]) == 12 and set(seen["geometric"]) == want, task
        # the output says what the spread subset holds (its mix is not the split's)
        assert out["episodes_by_task"] == {t: seen["geometric"].count(t) for t in sorted(want)}


def test_perception_rows_run_the_learned_preset(monkeypatch, tmp_path):
    """--perception: each row's agent is the non-privileged one (learned detector and planner semantics from that
    segmenter, with the rule given); the row and the output say so. The evaluation itself is stubbed."""
    import types

    import torch

    from imaginenav_eval.evaluation import bench
    from imaginenav_eval.sim.objects import PERCEPTION_CLASSES
    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.perception import GOAL_CATEGORIES, RGB_MEAN, RGB_STD, build_segmenter

    torch.manual_seed(0)
    cfg = {"kind": "perception", "arch": "lraspp", "inputs": "rgb", "input_size": 32,
           "classes": list(PERCEPTION_CLASSES), "ignore_index": 255, "goal_categories": list(GOAL_CATEGORIES),
           "rgb_mean": list(RGB_MEAN), "rgb_std": list(RGB_STD)}
    ckpt = tmp_path / "seg"
    save_checkpoint(ckpt, "best", build_segmenter(cfg), cfg)
    specs = []

    def run_eval(out, run_cfg, eps, indices, **kw):
        specs.append(run_cfg.spec)
        return types.SimpleNamespace(wall_s=1.0, errors=0)

    monkeypatch.setattr(bench, "run_eval", run_eval)
    monkeypatch.setattr(bench, "read_results", lambda out: {0: {"planning_cycles": 2, "steps": 10, "cpu_s": 0.5,
                                                                  "success": True}})
    out = bench.bench_eval(episodes=2, controllers=("geometric",), cycles=0, perception=ckpt,
                           perception_rule="40,0.6")
    (spec,) = specs
    assert spec["detector"] == "learned" and spec["planner_semantics"] == "learned"
    assert spec["perception"] == str(ckpt) and spec["perception_rule"] == "40,0.6"
    assert out["perception"] == str(ckpt) and out["rows"][0]["config"].endswith("+ learned perception")
    specs.clear()
    plain = bench.bench_eval(episodes=2, controllers=("geometric",), cycles=0)
    assert specs[0]["detector"] == "auto" and specs[0].get("perception") is None
    assert plain["perception"] == "truth (privileged)"

"""Learned perception, part 2: the segmenter in the agent (``--detector learned``, ``--planner-semantics learned``,
``--perception-preset learned``). Untrained tiny segmenters (32 px input); nothing here depends on quality."""

import json

import numpy as np
import pytest
from clitools import one_line_error, result_lines, run_cli

from imaginenav_eval.agent.types import Goal, Intrinsics, Option
from imaginenav_eval.sim.objects import CATEGORIES, PERCEPTION_CLASSES

SIZE = 32


def _segmenter_config(**extra):
    from imaginenav_train.perception import GOAL_CATEGORIES, RGB_MEAN, RGB_STD

    return {"kind": "perception", "arch": "lraspp", "inputs": "rgb", "input_size": SIZE,
            "classes": list(PERCEPTION_CLASSES), "ignore_index": 255, "goal_categories": list(GOAL_CATEGORIES),
            "rgb_mean": list(RGB_MEAN), "rgb_std": list(RGB_STD), **extra}


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    """An untrained LR-ASPP segmenter saved as a perception checkpoint (a run folder with best.*)."""
    import torch

    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.perception import build_segmenter

    torch.manual_seed(0)
    cfg = _segmenter_config()
    run = tmp_path_factory.mktemp("perception") / "run"
    save_checkpoint(run, "best", build_segmenter(cfg), cfg)
    return run


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    from imaginenav_eval.sim.episodes import generate_split_episodes, save_episodes

    eps, houses, _ = generate_split_episodes([3], {"objectnav": 2, "insinav": 1}, 0, progress=False)
    assert {e.task for e in eps} == {"objectnav", "insinav"}
    path = tmp_path_factory.mktemp("eps") / "eps.json.gz"
    save_episodes(path, eps, houses)
    return path


class Counting:
    """A segmenter runner stand-in that records every forward pass (batch size) and predicts ``fill``."""

    uses_depth = False

    def __init__(self, fill=0, confidence=0.9, inner=None):
        self.classes = list(PERCEPTION_CLASSES)
        self.fill, self.confidence, self.inner = fill, confidence, inner
        self.batches: list[int] = []

    def predict(self, rgb, depth=None):
        rgb = np.asarray(rgb)
        self.batches.append(1 if rgb.ndim == 3 else len(rgb))
        if self.inner is not None:
            return self.inner.predict(rgb, depth)
        lab = np.full(rgb.shape[:-1], self.fill, np.int64)
        return lab, np.full(lab.shape, self.confidence, np.float32)


BASE = ["--agent", "imaginenav", "--imagination", "uniform", "--nvs", "warp", "--memory", "none", "--planner",
        "offline", "--controller", "geometric", "--size", SIZE, "--max-steps", 40, "--maps", 0, "--no-progress"]


def test_learned_preset_through_eval_is_unprivileged_end_to_end(tmp_path, ckpt, episodes):
    """The whole framework on learned perception through ``imaginenav eval``: runs, uses the segmenter once per
    step (detector) and once per planning cycle (planner), records the checkpoint's SHA-256, privileged: none."""
    out = tmp_path / "run"
    res = run_cli("eval", "--episodes", episodes, *BASE, "--task", "objectnav", "--perception-preset", "learned",
                  "--perception", ckpt, "--out", out)
    assert res.exit_code == 0, res.output
    assert "privileged: none" in res.output, res.output
    assert not (out / "errors.jsonl").read_text().strip()
    recs = result_lines(out)
    assert len(recs) == 2
    s = json.loads((out / "summary.json").read_text())
    assert s["privileged"] == []
    assert "privileged: none" in (out / "summary.md").read_text()
    for r in recs:
        assert r["privileged"] == [], r["task"]
        assert r["components"]["detector"] == "learned"
        p = r["info"]["perception"]
        assert p["step_calls"] == p["step_images"] == r["steps"]  # one frame per step, one pass each
        assert p["cycle_calls"] == r["planning_cycles"] >= 1  # one batch per planning cycle
        assert p["cycle_images"] >= p["cycle_calls"]
        assert "imagined-semantic(learned from imagined-rgb)" in r["info"]["planner"]["inputs"]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["config"]["spec"]["perception"] == str(ckpt)
    assert cfg["config"]["spec"]["detector"] == "learned" and cfg["config"]["spec"]["planner_semantics"] == "learned"
    entry = cfg["provenance"]["inputs"]["--perception"]
    assert entry["file"].endswith("best.safetensors") and len(entry["sha256"]) == 64

    # the same run with the privileged perception declares both privileges (the pair a user compares)
    out2 = tmp_path / "truth"
    res = run_cli("eval", "--episodes", episodes, *BASE, "--task", "objectnav", "--limit", 1, "--out", out2)
    assert res.exit_code == 0, res.output
    priv = json.loads((out2 / "summary.json").read_text())["privileged"]
    assert any("semantic-detector" in p for p in priv) and any("offline-planner" in p for p in priv)


def test_bad_perception_options_are_one_line_and_write_nothing(tmp_path, ckpt, episodes):
    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.models import build_where2imagine

    w2i = tmp_path / "w2i"
    save_checkpoint(w2i, "best", build_where2imagine({}), {"kind": "where2imagine"})
    cases = [
        (["--perception-preset", "learned", "--perception", w2i], "not a perception one"),
        (["--detector", "learned", "--perception", tmp_path / "nope"], "--perception"),
        (["--detector", "learned"], "--perception: --detector learned needs a perception checkpoint"),
        (["--planner-semantics", "learned"], "--planner-semantics learned needs"),
        (["--perception", ckpt], "this run has none"),
        (["--perception-preset", "learned", "--detector", "semantic", "--perception", ckpt], "--detector is semantic"),
        (["--perception-preset", "learnt"], "choose truth or learned"),
        (["--detector", "learned", "--perception", ckpt, "--perception-rule", "50"], "--perception-rule"),
        (["--detector", "learned", "--perception", ckpt, "--perception-rule", "0,0.5"], "at least 1"),
        (["--perception-rule", "50,0.5"], "--detector is auto"),
    ]
    for i, (extra, needle) in enumerate(cases):
        out = tmp_path / f"o{i}"
        one_line_error(run_cli("eval", "--episodes", episodes, *BASE, *extra, "--out", out), needle)
        assert not out.exists(), extra
    # planner semantics belong to the offline planner
    one_line_error(run_cli("eval", "--episodes", episodes, *BASE, "--planner", "random", "--planner-semantics",
                           "learned", "--perception", ckpt, "--out", tmp_path / "r"), "offline planner")
    # a checkpoint with another class list
    import torch

    from imaginenav_train.checkpoints import save_checkpoint as save
    from imaginenav_train.perception import build_segmenter

    torch.manual_seed(0)
    cfg = _segmenter_config(classes=["background", "chair", "bed", "plant", "toilet", "tv_monitor", "sofa"])
    other = tmp_path / "other"
    save(other, "best", build_segmenter(cfg), cfg)
    one_line_error(run_cli("eval", "--episodes", episodes, *BASE, "--perception-preset", "learned", "--perception",
                           other, "--out", tmp_path / "c"), "differ from the simulator's perception classes")
    assert not (tmp_path / "c").exists()


def test_the_imagined_views_go_through_the_segmenter_in_one_batch(ckpt):
    """Per planning cycle the offered views are ONE forward pass (six when all are offered), per step the
    current frame is one; the planner and the detector share the one loaded model."""
    from imaginenav_eval.agent.agent import build_imaginenav
    from imaginenav_eval.agent.types import AgentOptions
    from imaginenav_eval.evaluation.episode import run_episode
    from imaginenav_eval.sim.env import NavEnv
    from imaginenav_eval.sim.episodes import generate_episodes
    from imaginenav_eval.sim.house_generator import generate_house
    from imaginenav_train.perception import SegmenterRunner

    house = generate_house(31)
    ep = generate_episodes(house, 1, seed=2, task="objectnav")[0]
    env = NavEnv(width=SIZE, height=SIZE, max_steps=25)
    env.load_house(house)
    seg = Counting(inner=SegmenterRunner.from_checkpoint(ckpt))
    spec = AgentOptions(imagination="uniform", nvs="warp", memory="none", planner="offline", controller="geometric",
                        detector="learned", planner_semantics="learned", cycle_steps=4)
    agent = build_imaginenav(spec, segmenter=seg)
    agent.min_option_distance = 0.0  # every one of the six views is offered
    assert agent.planner.segmenter is agent.perception is agent._detector_for("objectnav").perception
    rec = run_episode(env, agent, ep, 0, spec_seed=0)
    env.close()
    assert rec["privileged"] == []
    cycles = rec["planning_cycles"]
    assert cycles >= 2
    assert seg.batches.count(6) == cycles  # one batch of the six imagined views per cycle
    assert seg.batches.count(1) == rec["steps"]  # one frame per step
    assert len(seg.batches) == cycles + rec["steps"]
    assert rec["info"]["perception"]["cycle_images"] == 6 * cycles


def test_learned_semantics_never_read_the_views_label_maps():
    """Options carrying a ground-truth map full of the target: the learned planner scores what the segmenter
    predicts (here: nothing but wall), the truth planner what the map says."""
    from imaginenav_eval.agent.planners import OfflinePlanner
    from imaginenav_eval.agent.types import PRIV_GOAL_CATEGORY, PRIV_OFFLINE_PLANNER

    chair = CATEGORIES.index("chair")
    wall = PERCEPTION_CLASSES.index("wall")
    opts = [Option(index=i, rel=np.zeros(3), pose=np.array([i, 0.0, 0.0]), rgb=np.zeros((8, 8, 3), np.uint8),
                   depth=np.full((8, 8), 2.0, np.float32), semantic=np.full((8, 8), chair if i == 2 else 0, np.int32))
            for i in range(6)]
    goal = Goal("objectnav", "chair", chair)
    truth = OfflinePlanner(w_novel=0, w_unexplored=0)
    assert truth.privileged == [PRIV_OFFLINE_PLANNER]
    assert truth.score(opts, [], goal)["terms"][2, 0] > 0
    seg = Counting(fill=wall)
    learned = OfflinePlanner(w_novel=0, w_unexplored=0, semantics="learned", segmenter=seg)
    # on InsINav the learned planner takes the category the agent's segmenter sees in the goal image: no
    # goal-category-text privilege there either (the truth planner declares it)
    assert learned.privileged == [] and learned.privileged_for("insinav") == []
    assert PRIV_GOAL_CATEGORY in truth.privileged_for("insinav")
    sc = learned.score(opts, [], goal)
    assert seg.batches == [6] and (sc["terms"][:, 0] == 0).all()
    # a segmenter that sees the chair in view 4 only: the learned planner's target term follows it
    seg4 = Counting(fill=0)
    seg4.predict = lambda rgb, depth=None: (np.stack([np.full((8, 8), PERCEPTION_CLASSES.index("chair") if i == 4
                                                              else wall) for i in range(len(rgb))]),
                                            np.ones((len(rgb), 8, 8), np.float32))
    sc = OfflinePlanner(w_novel=0, w_unexplored=0, semantics="learned", segmenter=seg4).score(opts, [], goal)
    assert np.flatnonzero(sc["terms"][:, 0] > 0).tolist() == [4]
    # warp holes (depth 0) are unknown, structure classes background
    from imaginenav_eval.agent.perception import Perception

    p = Perception(Counting(fill=wall))
    d = np.full((1, 8, 8), 2.0, np.float32)
    d[0, :2] = 0.0
    sem = p.category_maps(np.zeros((1, 8, 8, 3), np.uint8), d)
    assert (sem[0, :2] == -1).all() and (sem[0, 2:] == 0).all()
    with pytest.raises(ValueError, match="needs the perception segmenter"):
        OfflinePlanner(semantics="learned")


def test_learned_detector_size_and_confidence_rule():
    from imaginenav_eval.agent.detector import LearnedDetector, make_detector
    from imaginenav_eval.agent.perception import DEFAULT_RULE, parse_rule, rule_option

    intr = Intrinsics(width=64, height=64)
    chair = PERCEPTION_CLASSES.index("chair")
    goal = Goal("objectnav", "chair", CATEGORIES.index("chair"))

    class Blob(Counting):
        def __init__(self, n, conf):
            super().__init__()
            self.n, self.conf = n, conf

        def predict(self, rgb, depth=None):
            lab = np.zeros(rgb.shape[:2], np.int64)
            lab.reshape(-1)[: self.n] = chair
            return lab, np.full(lab.shape, self.conf, np.float32)

    obs = {"rgb": np.zeros((64, 64, 3), np.uint8), "depth": np.full((64, 64), 2.0, np.float32)}
    pose = [0.0, 0.0, np.pi / 2]
    # 50 px at 128x128 is 12.5 -> 12 at 64x64
    assert LearnedDetector(Blob(12, 0.9)).detect(obs, goal, pose, intr) is not None
    assert LearnedDetector(Blob(11, 0.9)).detect(obs, goal, pose, intr) is None
    assert LearnedDetector(Blob(40, 0.49)).detect(obs, goal, pose, intr) is None
    det = LearnedDetector(Blob(40, 0.6)).detect(obs, goal, pose, intr)
    assert det.pixels == 40 and abs(det.score - 0.6) < 1e-6 and 1.5 < det.distance < 3.5
    rule = make_detector("objectnav", "learned", perception=Blob(40, 0.6), rule=parse_rule("100,0.5"))
    assert rule.detect(obs, goal, pose, intr) is not None  # 100 px at 128x128 = 25 at 64x64: 40 pass ...
    rule = make_detector("objectnav", "learned", perception=Blob(40, 0.6), rule=parse_rule("200,0.5"))
    assert rule.detect(obs, goal, pose, intr) is None  # ... 200 = 50 at 64x64: 40 do not
    rule = make_detector("objectnav", "learned", perception=Blob(40, 0.6), rule=parse_rule(rule_option("50,0.7")))
    assert rule.detect(obs, goal, pose, intr) is None  # mean confidence 0.6 < 0.7
    assert make_detector("insinav", "learned").name == "sift"
    assert parse_rule(None) == DEFAULT_RULE
    with pytest.raises(ValueError, match="perception checkpoint"):
        make_detector("objectnav", "learned")


def test_learned_detector_confirmation_needs_consecutive_nearby_detections():
    """``confirm`` K: a detection counts only after K consecutive steps detect the goal, each within
    CONFIRM_RADIUS of the last; a gap or a jump restarts the count, and a new episode forgets the history."""
    from imaginenav_data.errors import UserError
    from imaginenav_eval.agent.detector import LearnedDetector, make_detector
    from imaginenav_eval.agent.perception import parse_rule, rule_option

    intr = Intrinsics(width=64, height=64)
    chair = PERCEPTION_CLASSES.index("chair")
    goal = Goal("objectnav", "chair", CATEGORIES.index("chair"))

    class Script(Counting):
        """Per call: the chair blob in the given column band (None: no chair)."""

        def __init__(self, bands):
            super().__init__()
            self.bands = list(bands)

        def predict(self, rgb, depth=None):
            lab = np.zeros(rgb.shape[:2], np.int64)
            band = self.bands.pop(0)
            if band is not None:
                lab[20:40, band:band + 6] = chair
            return lab, np.full(lab.shape, 0.9, np.float32)

    def obs(k):  # step k's frame: the script answers per call, so every step shows another frame
        return {"rgb": np.full((64, 64, 3), k, np.uint8), "depth": np.full((64, 64), 3.0, np.float32)}

    pose = [0.0, 0.0, np.pi / 2]
    # 30 = the chair ahead; 0 = the chair far to the left (~1.2 m from the first at 3 m depth); None = nothing
    seq = [30, None, 30, 30, 30, 0, 30, 30]
    det = make_detector("objectnav", "learned", perception=Script(seq), rule=parse_rule("20,0.5,2"))
    got = [det.detect(obs(k), goal, pose, intr) is not None for k in range(len(seq))]
    assert got == [False, False, False, True, True, False, False, True]
    one = LearnedDetector(Script(seq), min_pixels_128=20)  # confirm 1: every frame counts on its own
    assert [one.detect(obs(k), goal, pose, intr) is not None for k in range(len(seq))] == [b is not None for b in seq]
    det = make_detector("objectnav", "learned", perception=Script([30, 30]), rule=parse_rule("20,0.5,2"))
    det.detect(obs(0), goal, pose, intr)
    det.reset()  # the agent calls this at every episode start
    assert det.detect(obs(1), goal, pose, intr) is None
    assert parse_rule("100,0.5,3") == {"min_pixels_128": 100.0, "min_confidence": 0.5, "confirm": 3}
    assert parse_rule("100,0.5")["confirm"] == 1
    assert rule_option("100,0.5,2") == "100,0.5,2"
    for bad in ("100,0.5,0", "100,0.5,1.5", "100,0.5,2,1"):
        with pytest.raises(UserError, match="--perception-rule"):
            parse_rule(bad)


def test_rule_file_and_tuning(tmp_path):
    from imaginenav_eval.agent.perception import rule_option
    from imaginenav_eval.evaluation.perception import tune_rule

    rng = np.random.default_rng(0)
    truth = rng.random((400, 6)) < 0.3
    # detections: true ones large and confident, false ones small or unsure
    n = np.where(truth, rng.integers(20, 400, truth.shape), rng.integers(0, 60, truth.shape))
    conf = np.where(truth, rng.uniform(0.5, 1.0, truth.shape), rng.uniform(0.2, 0.7, truth.shape))
    for cap in (0.02, 0.005):
        t = tune_rule(truth, n, conf, 128, max_false_alarms=cap)
        assert t["chosen"]["false_alarm_rate"] <= cap
        allowed = [g for g in t["grid"] if g["false_alarm_rate"] <= cap]
        assert t["chosen"]["recall"] == max(g["recall"] for g in allowed)
    assert tune_rule(truth, n, conf, 128)["chosen"]["false_alarm_rate"] <= 0.005  # the default cap
    f = tmp_path / "rule.json"
    f.write_text(json.dumps({"min_pixels_128": t["min_pixels_128"], "min_confidence": t["min_confidence"]}))
    assert rule_option(str(f)) == f"{t['min_pixels_128']:.6g},{t['min_confidence']:.6g}"
    f.write_text(json.dumps({"min_pixels_128": t["min_pixels_128"], "min_confidence": t["min_confidence"],
                             "confirm": 2}))
    assert rule_option(str(f)) == f"{t['min_pixels_128']:.6g},{t['min_confidence']:.6g},2"
    from imaginenav_data.errors import UserError

    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(UserError, match="not a rule file"):
        rule_option(str(tmp_path / "bad.json"))


def test_eval_perception_tune_writes_a_rule_that_eval_reads(tmp_path, ckpt, episodes):
    """``eval perception --tune`` on grid-train frames writes rule.json; ``eval --perception-rule rule.json`` keeps
    its values in the run's options."""
    out = tmp_path / "tune"
    res = run_cli("eval", "perception", "--ckpt", ckpt, "--split", "grid-train", "--seeds", "1000..1001", "-n", 4,
                  "--frames-per-house", 2, "--size", SIZE, "--tune", "--out", out, "--no-progress")
    assert res.exit_code == 0, res.output
    rule = json.loads((out / "rule.json").read_text())
    card = json.loads((out / "summary.json").read_text())
    assert card["tuned_rule"]["min_pixels_128"] == rule["min_pixels_128"]
    assert card["config"]["min_confidence"] == rule["min_confidence"] and len(rule["grid"]) == 35
    assert rule["chosen_on"]["split"] == "grid-train"
    run = tmp_path / "run"
    res = run_cli("eval", "--episodes", episodes, *BASE, "--task", "objectnav", "--limit", 1, "--detector", "learned",
                  "--perception", ckpt, "--perception-rule", out / "rule.json", "--out", run)
    assert res.exit_code == 0, res.output
    spec = json.loads((run / "config.json").read_text())["config"]["spec"]
    assert spec["perception_rule"] == f"{rule['min_pixels_128']:.6g},{rule['min_confidence']:.6g}"
    # the detector alone is learned here: the planner's truth semantics stay privileged, and say so
    from imaginenav_eval.agent.types import PRIV_OFFLINE_PLANNER

    assert json.loads((run / "summary.json").read_text())["privileged"] == [PRIV_OFFLINE_PLANNER]
    one_line_error(run_cli("eval", "perception", "--ckpt", ckpt, "--tune", "--min-confidence", 0.7, "--out",
                           tmp_path / "t2"), "--tune chooses")


def test_bench_agent_reports_the_segmenter_cost(ckpt, tmp_path):
    res = run_cli("bench", "agent", "--json", "--size", SIZE, "--cycles", 2, "--episodes", 1, "--episode-steps", 15,
                  "--no-memory", "--no-nvs", "--perception", ckpt)
    assert res.exit_code == 0, res.output
    out = json.loads(res.output.strip().splitlines()[-1])
    assert out["perception_steps"] >= 1 and out["perception_cycles"] >= 1
    assert out["perception_step_cpu_ms"] > 0 and out["perception_cycle_cpu_ms"] > 0
    assert 1 <= out["perception_views_per_cycle"] <= 6
    assert 0 < out["perception_share_of_agent_cpu"] < 1
    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.models import build_where2imagine

    w2i = tmp_path / "w2i"
    save_checkpoint(w2i, "best", build_where2imagine({}), {"kind": "where2imagine"})
    one_line_error(run_cli("bench", "agent", "--perception", w2i), "not a perception one")


def test_ablation_rows_take_the_learned_preset(tmp_path, ckpt, episodes):
    out = tmp_path / "abl"
    res = run_cli("eval", "ablation", "--preset", "table2", "--row", "uniform-warp", "--episodes", episodes, "--task",
                  "objectnav", "--limit", 1, "--controller", "geometric", "--memory-encoder", "stats", "--size", SIZE,
                  "--max-steps", 20, "--perception-preset", "learned", "--perception", ckpt, "--no-progress",
                  "--out", out)
    assert res.exit_code == 0, res.output
    row = out / "rows" / "uniform-warp"
    assert json.loads((row / "summary.json").read_text())["privileged"] == []
    spec = json.loads((row / "config.json").read_text())["config"]["spec"]
    assert (spec["detector"], spec["planner_semantics"], spec["perception"]) == ("learned", "learned", str(ckpt))

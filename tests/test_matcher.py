"""The InsINav instance matcher (issue #19): crops, the crops dataset, training, the detector, eval matcher and
``imaginenav eval --detector matcher``. Tiny data and one-epoch / untrained models; nothing depends on quality."""

import json

import numpy as np
import pytest
from clitools import one_line_error, result_lines, run_cli

from imaginenav_data.instances import crop_instance
from imaginenav_eval.agent.types import Goal, Intrinsics
from imaginenav_eval.sim.objects import PERCEPTION_CLASSES

SIZE = 32


# ----------------------------------------------------------------------------- the crop


def test_crop_is_the_square_box_around_the_mask_zero_padded_outside_the_frame():
    rgb = np.zeros((40, 40, 3), np.uint8)
    rgb[10:20, 5:25] = (200, 10, 10)
    mask = np.zeros((40, 40), bool)
    mask[10:20, 5:25] = True
    img, m = crop_instance(rgb, mask, size=16, margin=0.0)
    assert img.shape == (16, 16, 3) and m.shape == (16, 16)
    # a 20x10 box in a 20x20 square: the middle half of the rows is the object, top and bottom quarters are not
    assert m[8].all() and not m[0].any() and not m[-1].any()
    assert (img[8] == (200, 10, 10)).all()
    # a mask at the frame's corner: the part of the box outside the frame is zero, the mask keeps its size
    corner = np.zeros((40, 40), bool)
    corner[:6, :6] = True
    img, m = crop_instance(np.full((40, 40, 3), 90, np.uint8), corner, size=12, margin=0.5)
    assert m.any() and (img[m == 0] == 0).any() and (img[m > 0] == 90).all()
    assert crop_instance(rgb, np.zeros((40, 40), bool)) is None


# ----------------------------------------------------------------------------- the crops dataset and training


@pytest.fixture(scope="module")
def crops(tmp_path_factory):
    out = tmp_path_factory.mktemp("inst") / "crops"
    res = run_cli("collect-instances", "--seeds", "1000..1003", "--houses", 4, "--views-per-instance", 2,
                  "--size", 64, "--crop-size", 32, "--no-progress", "--out", out)
    assert res.exit_code == 0, res.output
    return out


def test_collect_instances_is_byte_reproducible_and_holds_goal_and_view_crops(crops, tmp_path):
    from imaginenav_data.instances import load_crops

    again = tmp_path / "again"
    res = run_cli("collect-instances", "--seeds", "1000..1003", "--houses", 4, "--views-per-instance", 2, "--size", 64,
                  "--crop-size", 32, "--no-progress", "-j", 2, "--out", again)
    assert res.exit_code == 0, res.output
    assert (again / "crops.parquet").read_bytes() == (crops / "crops.parquet").read_bytes()  # any -j, same bytes
    d = load_crops(crops)
    card = json.loads((crops / "card.json").read_text())
    assert card["crops"] == len(d["scene_id"]) and card["houses"] == 4 and (crops / "examples.png").is_file()
    assert d["rgb"].shape[1:] == (32, 32, 3) and set(np.unique(d["mask"])) <= {0, 1}
    keys = {(s, o) for s, o in zip(d["scene_id"], d["object_id"])}
    goals = {(s, o) for s, o, src in zip(d["scene_id"], d["object_id"], d["source"]) if src == "goal"}
    assert goals and goals <= keys
    assert set(d["category"]) <= {"chair", "bed", "plant", "toilet", "tv_monitor", "sofa"}
    # one look per instance; instances of one house may share it (twins), never across categories
    look_of = {}
    for s, o, c, lk in zip(d["scene_id"], d["object_id"], d["category"], d["look"]):
        assert look_of.setdefault((s, o), (c, lk)) == (c, lk)
    # every crop shows its instance (partly occluded ones scatter: their share can be small, never zero); with the
    # default margin 0.5 the box is twice the instance's larger side, so a square object fills a quarter of it
    assert card["config"]["margin"] == 0.5
    share = d["mask"].reshape(len(d["mask"]), -1).mean(1)
    assert (share > 0).all() and 0.04 < np.median(share) <= 0.25


def test_collect_instances_bad_input_one_line_and_nothing_written(tmp_path, crops):
    one_line_error(run_cli("collect-instances", "--seeds", "1000", "--houses", 0, "--out", tmp_path / "a"),
                   "--houses 0")
    one_line_error(run_cli("collect-instances", "--seeds", "1000", "--houses", 3, "--out", tmp_path / "b"),
                   "only 1 houses")
    one_line_error(run_cli("collect-instances", "--seeds", "1000", "--houses", 1, "--out", crops), "already exists")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.fixture(scope="module")
def matcher_run(crops, tmp_path_factory):
    out = tmp_path_factory.mktemp("m") / "run"
    res = run_cli("train", "matcher", "--data", crops, "--out", out, "--epochs", 1, "--width", 8, "--input-size",
                  SIZE, "--batch-size", 16, "--val-fraction", 0.25, "--device", "cpu", "--threads", 1, "--no-progress")
    assert res.exit_code == 0, res.output
    return out


def test_train_matcher_writes_its_files_resumes_and_loads_by_kind(matcher_run, crops, tmp_path):
    from imaginenav_train.checkpoints import read_checkpoint_meta
    from imaginenav_train.matcher import MatcherRunner

    for f in ("config.json", "metrics.csv", "best.safetensors", "best.json", "loss_curves.png", "card.json"):
        assert (matcher_run / f).is_file(), f
    _, meta = read_checkpoint_meta(matcher_run, kind="matcher")
    assert meta["config"]["crop_size"] == 32 and meta["config"]["input_size"] == SIZE
    m = MatcherRunner.from_checkpoint(matcher_run)
    rgb = np.random.default_rng(0).integers(0, 255, (3, 32, 32, 3)).astype(np.uint8)
    z = m.embed(rgb, np.ones((3, 32, 32), np.uint8))
    assert z.shape == (3, 128) and np.allclose(np.linalg.norm(z, axis=1), 1.0, atol=1e-5)
    # resume: one more epoch from the stored state
    res = run_cli("train", "matcher", "--resume", matcher_run, "--epochs", 2, "--device", "cpu", "--no-progress")
    assert res.exit_code == 0, res.output
    assert len((matcher_run / "metrics.csv").read_text().strip().splitlines()) == 3  # header + 2 epochs
    # a frames or perception checkpoint is not a matcher
    empty = tmp_path / "empty"
    empty.mkdir()
    one_line_error(run_cli("train", "matcher", "--data", empty, "--out", tmp_path / "x"), "not an instance-crops")
    assert not (tmp_path / "x").exists()


def test_supcon_loss_and_verification_measure_what_they_say():
    import torch

    from imaginenav_train.matcher import CropData, supcon_loss, verification

    lab = torch.tensor([0, 0, 1, 1])
    good = torch.nn.functional.normalize(torch.tensor([[1.0, 0], [1, 0.1], [0, 1], [0.1, 1]]), dim=1)
    bad = torch.tensor([[1.0, 0], [0, 1], [0, 1], [1, 0]])  # each view looks like the other instance's goal
    assert float(supcon_loss(good, lab, 0.1)) < float(supcon_loss(bad, lab, 0.1))
    # identical twins (same look, different instances) are no negatives: embedding them alike costs nothing
    twins = torch.tensor([[1.0, 0], [1, 0], [1, 0], [1, 0]])
    assert float(supcon_loss(twins, lab, 0.1, looks=torch.tensor([7, 7, 7, 7]))) < 1e-6
    assert float(supcon_loss(twins, lab, 0.1)) > 0.5
    # two instances of one category in one house: goal crops 0 and 2, views 1 and 3
    data = CropData(np.zeros((4, 8, 8, 3), np.uint8), np.zeros((4, 8, 8), np.uint8), np.array([0, 0, 1, 1]),
                    np.zeros(4, np.int64), np.array([True, False, True, False]), ["h"] * 4, ["chair"] * 4, {})
    v = verification(good.numpy(), data)
    assert v["auc"] == 1.0 and v["top1"] == 1.0
    v = verification(bad.numpy(), data)
    assert v["auc"] == 0.0 and v["top1"] == 0.0


# ----------------------------------------------------------------------------- the detector


class FakeSegmenter:
    """Predicts ``cls`` wherever the image is not the grey (128) background."""

    uses_depth = False

    def __init__(self, cls="chair"):
        self.classes = list(PERCEPTION_CLASSES)
        self.cls = PERCEPTION_CLASSES.index(cls)

    def predict(self, rgb, depth=None):
        rgb = np.asarray(rgb)
        lab = np.where((rgb != 128).any(-1), self.cls, 0).astype(np.int64)
        return lab, np.full(lab.shape, 0.9, np.float32)


class ColourMatcher:
    """Embeds a crop by the mean colour of its masked pixels (a stand-in with a known answer)."""

    crop_size, crop_margin = 16, 0.15

    def embed(self, rgb, mask):
        rgb, mask = np.asarray(rgb, np.float64), np.asarray(mask) > 0
        if rgb.ndim == 3:
            rgb, mask = rgb[None], mask[None]
        z = np.stack([r[m].mean(0) if m.any() else np.ones(3) for r, m in zip(rgb, mask)]) + 1.0
        return (z / np.linalg.norm(z, axis=1, keepdims=True)).astype(np.float32)


def _frame(colours):
    """A 32x32 frame: a red object at columns 2-10 and a blue one at 20-28 (rows 10-20), depth 2 m."""
    rgb = np.full((32, 32, 3), 128, np.uint8)
    rgb[10:20, 2:10] = colours[0]
    rgb[10:20, 20:28] = colours[1]
    return {"rgb": rgb, "depth": np.full((32, 32), 2.0, np.float32), "pitch": 0.0}


def test_matcher_detector_finds_the_goal_instance_not_its_look_alike():
    from imaginenav_eval.agent.detector import MatcherDetector

    goal_img = np.full((32, 32, 3), 128, np.uint8)
    goal_img[8:24, 8:24] = (200, 20, 20)  # the red chair, centred
    seg = FakeSegmenter()
    det = MatcherDetector(seg, ColourMatcher(), min_pixels_128=10, min_similarity=0.99, confirm=1)
    intr = Intrinsics(width=32, height=32, hfov_deg=79.0, camera_height=0.88, depth_range=(0.1, 5.0))
    goal = Goal(task="insinav", category=None, category_index=None, image=goal_img)
    assert det.goal_for(goal_img)[0] == "chair"
    # red on the left, blue on the right: the detection is the left object (ahead and to the left)
    d = det.detect(_frame([(200, 20, 20), (20, 20, 200)]), goal, np.zeros(3), intr)
    assert d is not None and d.position[1] > 0 and det.last["candidates"] == 2
    # only look-alikes of another colour: nothing
    assert det.detect(_frame([(20, 200, 20), (20, 20, 200)]), goal, np.zeros(3), intr) is None
    assert det.last["similarity"] < 0.99


def test_planner_instance_target_prefers_the_matched_goal_over_a_bigger_look_alike():
    """--planner-target instance: the view with the goal instance beats a view with more pixels of a look-alike;
    with the category target the look-alike's view wins, and without a matcher the instance target is the category."""
    from imaginenav_eval.agent.detector import MatcherDetector
    from imaginenav_eval.agent.planners import make_planner
    from imaginenav_eval.agent.planners.offline import GOAL_IMAGE_MATCHED
    from imaginenav_eval.agent.types import Option
    from imaginenav_eval.sim.objects import CATEGORIES

    goal_img = np.full((32, 32, 3), 128, np.uint8)
    goal_img[8:24, 8:24] = (200, 20, 20)  # the red chair
    goal = Goal(task="insinav", category="chair", category_index=CATEGORIES.index("chair"), image=goal_img,
                category_source="goal-image")
    small_red = np.full((32, 32, 3), 128, np.uint8)
    small_red[12:18, 12:18] = (200, 20, 20)  # the goal, small
    big_blue = np.full((32, 32, 3), 128, np.uint8)
    big_blue[4:28, 4:28] = (20, 20, 200)  # a look-alike chair filling the view
    empty = np.full((32, 32, 3), 128, np.uint8)
    depth = np.full((32, 32), 3.0, np.float32)
    opts = [Option(index=i, rel=np.zeros(3), pose=np.array([float(i), 0.0, 0.0]), rgb=r, depth=depth)
            for i, r in enumerate((empty, big_blue, small_red))]
    seg = FakeSegmenter()
    det = MatcherDetector(seg, ColourMatcher(), min_pixels_128=10, min_similarity=0.99, confirm=1)
    inst = make_planner("offline", semantics="learned", segmenter=seg, target="instance", w_novel=0.0)
    inst.instance = det
    cat = make_planner("offline", semantics="learned", segmenter=seg, w_novel=0.0)
    a = inst.score(opts, [], goal)
    b = cat.score(opts, [], goal)
    assert int(np.argmax(a["total"])) == 2 and int(np.argmax(b["total"])) == 1
    assert a["info"][2]["instance_share"] == pytest.approx(36 / 1024) and a["info"][1]["instance_share"] == 0
    # the look-alike keeps a fraction of its category term, the empty view none
    assert a["terms"][1, 0] == pytest.approx(0.3 * b["terms"][1, 0]) and a["terms"][0, 0] == 0
    d = inst.choose(opts, [], goal, step=1)
    assert d.choice == 2 and "the goal instance matched" in d.reason
    assert GOAL_IMAGE_MATCHED in inst.inputs() and GOAL_IMAGE_MATCHED not in cat.inputs()
    inst.instance = None  # no matcher this episode (ObjectNav, another detector): the category target
    assert np.allclose(inst.score(opts, [], goal)["total"], b["total"])
    with pytest.raises(Exception, match="semantics learned"):
        make_planner("offline", target="instance")
    with pytest.raises(Exception, match="category or instance"):
        make_planner("offline", semantics="learned", segmenter=seg, target="goal")


def test_matcher_confirmation_needs_consecutive_nearby_detections():
    from imaginenav_eval.agent.detector import MatcherDetector
    from imaginenav_eval.agent.types import Detection

    det = MatcherDetector(FakeSegmenter(), ColourMatcher(), confirm=3)

    def at(x):
        return Detection(pixels=50, position=np.array([x, 0.0]), distance=1.0, score=0.9)

    seq = [at(1.0), at(1.1), None, at(1.0), at(1.2), at(1.3), at(3.0), at(3.1), at(3.2)]
    got = [det._confirmed(d) is not None for d in seq]
    assert got == [False, False, False, False, False, True, False, False, True]
    det.reset()
    assert det._confirmed(at(1.0)) is None


def test_goal_category_prefers_the_central_object():
    from imaginenav_eval.agent.matcher import goal_category
    from imaginenav_eval.agent.perception import Perception

    class TwoThings(FakeSegmenter):
        def predict(self, rgb, depth=None):
            lab = np.zeros(np.asarray(rgb).shape[:-1], np.int64)
            lab[12:20, 12:20] = PERCEPTION_CLASSES.index("plant")  # 64 px in the centre
            lab[0:10, 0:10] = PERCEPTION_CLASSES.index("sofa")  # 100 px in the corner
            return lab, np.ones(lab.shape, np.float32)

    cat, mask = goal_category(Perception(TwoThings()), np.zeros((32, 32, 3), np.uint8))
    assert cat == "plant" and mask[15, 15] and not mask[0, 0]


def test_match_rule_parsing_and_files(tmp_path):
    from imaginenav_data.errors import UserError
    from imaginenav_eval.agent.matcher import match_rule_option, parse_match_rule

    assert parse_match_rule("30,0.8") == {"min_pixels_128": 30.0, "min_similarity": 0.8, "confirm": 2}
    assert parse_match_rule("20,0.7,3")["confirm"] == 3
    for bad in ("30", "0,0.5", "30,1.5", "30,0.5,0", "a,b"):
        with pytest.raises(UserError):
            parse_match_rule(bad)
    f = tmp_path / "rule.json"
    f.write_text(json.dumps({"min_pixels_128": 20, "min_similarity": 0.85, "confirm": 2}))
    assert match_rule_option(str(f)) == "20,0.85,2"
    with pytest.raises(UserError):
        match_rule_option(str(tmp_path / "none.json"))


# ----------------------------------------------------------------------------- through eval


@pytest.fixture(scope="module")
def seg_ckpt(tmp_path_factory):
    import torch

    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.perception import build_segmenter

    torch.manual_seed(0)
    cfg = {"kind": "perception", "arch": "lraspp", "inputs": "rgb", "input_size": SIZE,
           "classes": list(PERCEPTION_CLASSES)}
    run = tmp_path_factory.mktemp("seg") / "run"
    save_checkpoint(run, "best", build_segmenter(cfg), cfg)
    return run


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    from imaginenav_eval.sim.episodes import generate_split_episodes, save_episodes

    eps, houses, _ = generate_split_episodes([3], {"objectnav": 1, "insinav": 2}, 0, progress=False)
    path = tmp_path_factory.mktemp("eps") / "eps.json.gz"
    save_episodes(path, eps, houses)
    return path


BASE = ["--agent", "imaginenav", "--imagination", "uniform", "--nvs", "warp", "--memory", "none", "--planner",
        "offline", "--controller", "geometric", "--size", 64, "--max-steps", 30, "--maps", 0, "--no-progress"]


def test_eval_with_the_matcher_is_unprivileged_on_insinav(tmp_path, seg_ckpt, matcher_run, episodes):
    out = tmp_path / "run"
    res = run_cli("eval", "--episodes", episodes, *BASE, "--task", "insinav", "--detector", "matcher",
                  "--planner-semantics", "learned", "--perception", seg_ckpt, "--matcher", matcher_run, "--out", out)
    assert res.exit_code == 0, res.output
    assert "privileged: none" in res.output
    recs = result_lines(out)
    assert len(recs) == 2 and not (out / "errors.jsonl").read_text().strip()
    for r in recs:
        assert r["privileged"] == [] and r["components"]["detector"] == "matcher"
        # the planner never saw the category as text; when the segmenter read one from the goal image, it says so
        ins = r["info"]["planner"]["inputs"]
        assert "goal-category-text" not in ins
        assert ("goal-category(segmented from goal-image)" in ins) == bool(r["info"].get("inferred_category"))
        # one pass on the goal image; then, once its category is known, one per step (none without a category)
        calls = r["info"]["perception"]["step_calls"]
        assert calls == (1 + r["steps"] if r["info"].get("inferred_category") else 1), (calls, r["steps"])
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["config"]["spec"]["matcher"] == str(matcher_run)
    assert "planner_target" not in cfg["config"]["spec"]  # the default, category: earlier runs keep their digest
    assert "planner_checked" not in cfg["config"]["spec"]  # the default, auto: earlier runs keep their digest
    assert all("checked-targets(own choices, insinav)" in r["info"]["planner"]["inputs"] for r in recs)
    # the planner's instance target: still nothing privileged, the goal image among the planner's inputs
    out1 = tmp_path / "instance"
    res = run_cli("eval", "--episodes", episodes, *BASE, "--task", "insinav", "--detector", "matcher",
                  "--planner-semantics", "learned", "--perception", seg_ckpt, "--matcher", matcher_run,
                  "--planner-target", "instance", "--planner-checked", "off", "--out", out1)
    assert res.exit_code == 0, res.output
    recs = result_lines(out1)
    assert len(recs) == 2 and all(r["privileged"] == [] for r in recs)
    assert all("goal-image(matched in imagined-rgb)" in r["info"]["planner"]["inputs"] for r in recs)
    spec1 = json.loads((out1 / "config.json").read_text())["config"]["spec"]
    assert spec1["planner_target"] == "instance" and spec1["planner_checked"] == "off"
    assert not any(i.startswith("checked-targets") for r in recs for i in r["info"]["planner"]["inputs"])
    assert len(cfg["provenance"]["inputs"]["--matcher"]["sha256"]) == 64
    # the learned preset on all tasks: the segmenter on ObjectNav, the matcher on InsINav, nothing privileged
    out2 = tmp_path / "all"
    res = run_cli("eval", "--episodes", episodes, *BASE, "--perception-preset", "learned", "--perception", seg_ckpt,
                  "--matcher", matcher_run, "--out", out2)
    assert res.exit_code == 0, res.output
    recs = result_lines(out2)
    assert {r["task"] for r in recs} == {"objectnav", "insinav"}
    assert all(r["privileged"] == [] for r in recs)
    assert {r["task"]: r["components"]["detector"] for r in recs} == {"objectnav": "learned", "insinav": "matcher"}


def test_bad_matcher_options_are_one_line_and_write_nothing(tmp_path, seg_ckpt, matcher_run, episodes):
    cases = [
        (["--task", "objectnav", "--detector", "matcher", "--perception", seg_ckpt, "--matcher", matcher_run],
         "not InsINav"),
        (["--task", "insinav", "--detector", "matcher", "--perception", seg_ckpt], "--matcher: --detector matcher"),
        (["--task", "insinav", "--detector", "matcher", "--matcher", matcher_run], "--perception"),
        (["--task", "insinav", "--detector", "matcher", "--perception", seg_ckpt, "--matcher", seg_ckpt],
         "not a matcher one"),
        (["--task", "insinav", "--detector", "sift", "--matcher", matcher_run], "--detector is sift"),
        (["--task", "insinav", "--detector", "matcher", "--perception", seg_ckpt, "--matcher", matcher_run, "--size",
          32], "trained on crops of 64x64 frames"),
        (["--task", "insinav", "--detector", "matcher", "--perception", seg_ckpt, "--matcher", matcher_run,
          "--matcher-rule", "30,2"], "MIN_SIMILARITY"),
        (["--task", "insinav", "--detector", "sift", "--planner-semantics", "learned", "--perception", seg_ckpt,
          "--planner-target", "instance"], "--planner-target instance"),
        (["--task", "insinav", "--detector", "matcher", "--perception", seg_ckpt, "--matcher", matcher_run,
          "--planner-target", "goal"], "choose category or instance"),
        (["--task", "insinav", "--planner-checked", "never"], "choose auto, on or off"),
        (["--task", "insinav", "--agent", "fbe", "--planner-checked", "on"], "an option of the offline planner"),
    ]
    for i, (extra, needle) in enumerate(cases):
        out = tmp_path / f"o{i}"
        one_line_error(run_cli("eval", "--episodes", episodes, *BASE, *extra, "--out", out), needle)
        assert not out.exists(), extra


def test_eval_matcher_scores_both_detectors_and_tunes_a_rule_eval_reads(tmp_path, seg_ckpt, matcher_run, episodes):
    out = tmp_path / "em"
    res = run_cli("eval", "matcher", "--matcher", matcher_run, "--perception", seg_ckpt, "--seeds", "3", "--views", 2,
                  "--limit", 2, "--tune", "--no-progress", "--out", out)
    assert res.exit_code == 0, res.output
    card = json.loads((out / "summary.json").read_text())
    assert card["episodes"] == 2 and card["frames"] == sum(card["frames_by_class"].values()) > 0
    for name in ("sift", "matcher"):
        assert set(card[name]) >= {"recall", "distractor_false_alarms", "without_false_alarms", "recall_ci95"}
    rule = json.loads((out / "rule.json").read_text())
    assert {"min_pixels_128", "min_similarity", "confirm", "grid"} <= set(rule)
    assert rule["chosen_on"]["seeds"] == "3" and "split" not in rule["chosen_on"]  # houses by seed, not grid-val
    assert (out / "summary.md").is_file()
    run = tmp_path / "run"
    res = run_cli("eval", "--episodes", episodes, *BASE, "--task", "insinav", "--limit", 1, "--detector", "matcher",
                  "--perception", seg_ckpt, "--matcher", matcher_run, "--matcher-rule", out / "rule.json", "--out", run)
    assert res.exit_code == 0, res.output
    spec = json.loads((run / "config.json").read_text())["config"]["spec"]
    assert spec["matcher_rule"] == f"{rule['min_pixels_128']:.6g},{rule['min_similarity']:.6g},{rule['confirm']}"
    # a where2imagine or perception checkpoint as --matcher: one line, nothing written
    one_line_error(run_cli("eval", "matcher", "--matcher", seg_ckpt, "--perception", seg_ckpt, "--seeds", "3",
                           "--out", tmp_path / "bad"), "not a matcher one")
    assert not (tmp_path / "bad").exists()

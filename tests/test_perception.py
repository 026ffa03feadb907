"""Learned perception, part 1: labelled frames (collect-frames), the segmenter (train perception) and its
evaluation (eval perception). Tiny data (32 px, a few frames); nothing here depends on training quality."""

import json
import math

import numpy as np
import pytest
from clitools import one_line_error, run_cli

SIZE = 32


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    """Two recordings of the same command (same seed) and one with another seed."""
    root = tmp_path_factory.mktemp("frames")
    args = ["collect-frames", "--seeds", "100..102", "-n", 9, "--frames-per-house", 3, "--size", SIZE,
            "--warp-fraction", 0.34, "--demo-fraction", 0.34, "--no-progress"]
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        res = run_cli(*args, "--out", root / name, "--seed", seed)
        assert res.exit_code == 0, res.output
    return root


def test_frames_are_byte_reproducible_and_labels_align_with_images(frames):
    from imaginenav_data.frames import (
        FRAMES_FILE,
        IGNORE_INDEX,
        INSTANCE_HOLE,
        decode_row,
        read_frame_table,
        read_frames_meta,
    )
    from imaginenav_eval.sim.house import seed_from_scene_id
    from imaginenav_eval.sim.house_generator import generate_house
    from imaginenav_eval.sim.objects import CATEGORIES, PERCEPTION_CLASSES
    from imaginenav_eval.sim.renderer import Renderer

    a, b, c = ((frames / n / FRAMES_FILE).read_bytes() for n in "abc")
    assert a == b  # same command and seed: the same bytes
    assert a != c  # another seed: other frames
    meta = read_frames_meta(frames / "a")
    assert meta["classes"] == list(PERCEPTION_CLASSES) and meta["num_frames"] == 9
    card = json.loads((frames / "a" / "card.json").read_text())
    assert card["artifact"] == "frames-dataset" and card["frames"] == 9 and card["houses"] == 3
    assert card["frames_by_source"] == {"random": 3, "demo": 3, "warp": 3}
    assert (frames / "a" / "examples.png").stat().st_size > 0
    t = read_frame_table(frames / "a")
    assert t.column("frame_index").to_pylist() == list(range(9))
    renderers = {}
    n_struct = len(CATEGORIES)
    for i in range(t.num_rows):
        r = decode_row(t, i)
        assert r["rgb"].shape == (SIZE, SIZE, 3) and r["semantic"].shape == r["instance"].shape == (SIZE, SIZE)
        assert r["depth"].shape == (SIZE, SIZE)
        house = generate_house(seed_from_scene_id(r["scene_id"]))
        lut = house.mesh.instance_to_category()
        sem, inst = r["semantic"], r["instance"]
        hole = sem == IGNORE_INDEX
        assert np.array_equal(hole, inst == INSTANCE_HOLE)  # holes agree between the two maps
        obj = (inst > 0) & ~hole
        assert np.array_equal(sem[obj], lut[inst[obj]])  # object pixels carry their instance's category
        assert np.isin(sem[(inst == 0) & ~hole], [0, n_struct, n_struct + 1, n_struct + 2]).all()
        if r["source"] == "warp":
            assert (r["rgb"][hole] == (255, 0, 255)).all() and (r["depth"][hole] == 0).all()
        else:
            assert not hole.any()
            # the stored maps are those of the stored pose: render it again
            rend = renderers.setdefault(house.seed, Renderer(house.mesh, width=SIZE, height=SIZE))
            v = rend.render(r["x"], r["y"], r["yaw"], pitch=r["pitch"], outputs=("rgb", "instance"))
            assert np.array_equal(v["rgb"], r["rgb"]) and np.array_equal(v["instance"], inst)
    # the structure split: level views of random / demo frames show floor below the horizon, walls or
    # ceiling above, never floor in the top row
    for i in range(t.num_rows):
        r = decode_row(t, i)
        if r["source"] != "warp" and abs(r["pitch"]) < 1e-6:
            assert not (r["semantic"][0] == n_struct).any()
            assert not (r["semantic"][-1] == n_struct + 2).any()
    for rend in renderers.values():
        rend.close()


def test_collect_frames_bad_input_one_line_and_nothing_written(tmp_path, frames):
    out = tmp_path / "f"
    base = ["collect-frames", "--out", out, "--size", SIZE, "--no-progress"]
    one_line_error(run_cli(*base, "-n", 0), "-n 0")
    one_line_error(run_cli(*base, "--split", "no-such-split"), "no-such-split")
    one_line_error(run_cli(*base, "--warp-fraction", 0.7, "--demo-fraction", 0.5), "--warp-fraction")
    one_line_error(run_cli(*base, "--seeds", "100", "-n", 5, "--frames-per-house", 2), "give only 2 frames")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    before = (frames / "a" / "frames.parquet").read_bytes()
    one_line_error(run_cli("collect-frames", "--out", frames / "a", "-n", 2, "--no-progress"), "already exists")
    assert (frames / "a" / "frames.parquet").read_bytes() == before


def test_train_perception_resumes_writes_its_files_and_loads_by_kind(tmp_path, frames):
    from imaginenav_data.errors import UserError
    from imaginenav_eval.sim.objects import PERCEPTION_CLASSES
    from imaginenav_train.checkpoints import load_checkpoint
    from imaginenav_train.perception import PerceptionTrainOptions, train_perception

    args = ["--input-size", SIZE, "--batch-size", 4, "--val-fraction", 0.34, "--threads", 1, "--device", "cpu",
            "--no-progress"]
    full = tmp_path / "full"
    res = run_cli("train", "perception", "--data", frames / "a", "--out", full, "--epochs", 2, *args)
    assert res.exit_code == 0, res.output
    for f in ("config.json", "metrics.csv", "best.safetensors", "best.json", "last.safetensors", "last.json",
              "loss_curves.png", "val_examples.png", "card.json", "state/state.pt"):
        assert (full / f).is_file(), f
    rows = (full / "metrics.csv").read_text().splitlines()
    assert len(rows) == 3 and "val_goal_miou" in rows[0] and "val_iou_chair" in rows[0]
    assert json.loads((full / "config.json").read_text())["status"] == "complete"
    model, cfg = load_checkpoint(full, kind="perception")
    assert cfg["classes"] == list(PERCEPTION_CLASSES) and cfg["arch"] == "lraspp"
    import torch

    with torch.no_grad():
        out = model(torch.zeros(2, 3, SIZE, SIZE, dtype=torch.uint8))
    assert out.shape == (2, len(PERCEPTION_CLASSES), SIZE, SIZE)

    # interrupted after epoch 1, resumed from the CLI: the same run as the uninterrupted one
    part = tmp_path / "part"
    cfg_opts = PerceptionTrainOptions(input_size=SIZE, batch_size=4, val_fraction=0.34, epochs=2)
    r = train_perception(str(frames / "a"), part, cfg_opts, device="cpu", progress=False, stop_after_epochs=1,
                         log=lambda m: None)
    assert r["interrupted_after_epoch"] == 1
    assert json.loads((part / "config.json").read_text())["status"] == "running"
    res = run_cli("train", "perception", "--resume", part, "--no-progress", "--threads", 1, "--device", "cpu")
    assert res.exit_code == 0, res.output
    assert (part / "last.safetensors").read_bytes() == (full / "last.safetensors").read_bytes()
    a = [line.split(",")[:5] for line in (part / "metrics.csv").read_text().splitlines()]
    b = [line.split(",")[:5] for line in (full / "metrics.csv").read_text().splitlines()]
    assert a == b
    with pytest.raises(UserError, match="is a perception checkpoint, not a pointnav one"):
        load_checkpoint(full, kind="pointnav")
    one_line_error(run_cli("train", "perception", "--data", frames / "a", "--out", full, *args), "already exists")
    (tmp_path / "empty").mkdir()
    one_line_error(run_cli("train", "perception", "--data", tmp_path / "empty", "--out", tmp_path / "x", *args),
                   "not a frames dataset")
    assert not (tmp_path / "x").exists()


def test_eval_perception_writes_its_summary_and_refuses_a_where2imagine_checkpoint(tmp_path, frames):
    from imaginenav_data.errors import UserError
    from imaginenav_eval.sim.objects import GOAL_CATEGORIES, PERCEPTION_CLASSES
    from imaginenav_train.checkpoints import load_checkpoint, save_checkpoint
    from imaginenav_train.models import build_where2imagine
    from imaginenav_train.perception import PerceptionTrainOptions, train_perception

    run = tmp_path / "run"
    r = train_perception(str(frames / "a"), run, PerceptionTrainOptions(input_size=SIZE, batch_size=4, epochs=1,
                                                                        val_fraction=0.34),
                         device="cpu", progress=False, log=lambda m: None)
    from imaginenav_train.perception import finish_run

    finish_run(r, log=lambda m: None)
    out = tmp_path / "eval"
    res = run_cli("eval", "perception", "--ckpt", run, "--seeds", "0..1", "-n", 4, "--frames-per-house", 2,
                  "--size", SIZE, "--out", out, "--no-progress")
    assert res.exit_code == 0, res.output
    for f in ("summary.json", "summary.md", "confusion.png", "examples.png"):
        assert (out / f).is_file(), f
    s = json.loads((out / "summary.json").read_text())
    assert s["split"] == "grid-val" and s["frames"] == 4 and s["houses"] == 2
    assert list(s["per_class"]) == list(PERCEPTION_CLASSES)
    d = s["detector"]
    assert d["tp"] + d["fp"] + d["fn"] + d["tn"] == 4 * len(GOAL_CATEGORIES)
    assert list(d["per_category"]) == list(GOAL_CATEGORIES)
    cm = np.asarray(s["confusion"])
    assert cm.shape == (len(PERCEPTION_CLASSES),) * 2 and cm.sum() > 0
    assert s["goal_miou"] is None or 0.0 <= s["goal_miou"] <= 1.0
    assert math.isclose(s["pixel_accuracy"], np.trace(cm) / cm.sum())
    assert "Mean IoU over the 6 goal categories" in (out / "summary.md").read_text()

    # a Where2Imagine checkpoint given as the perception one: refused in one line, nothing written
    w2i = tmp_path / "w2i"
    save_checkpoint(w2i, "best", build_where2imagine({}), {"kind": "where2imagine"})
    with pytest.raises(UserError, match="is a where2imagine checkpoint, not a perception one"):
        load_checkpoint(w2i, kind="perception")
    one_line_error(run_cli("eval", "perception", "--ckpt", w2i, "--out", tmp_path / "e2", "--seeds", "0",
                           "-n", 2, "--no-progress"), "not a perception one")
    assert not (tmp_path / "e2").exists()


@pytest.mark.parametrize("inputs", ["rgb", "rgbd"])
def test_segmenter_runner_frozen_graph_gives_the_eager_models_answers(inputs):
    """On the CPU the runner runs a frozen TorchScript copy of the network (batch norm folded): its labels and
    confidences are the eager model's, at every batch size, and the labels-only call gives the same labels."""
    import torch

    from imaginenav_eval.sim.objects import PERCEPTION_CLASSES
    from imaginenav_train.perception import SegmenterRunner, build_segmenter

    torch.manual_seed(0)
    config = {"arch": "lraspp", "classes": list(PERCEPTION_CLASSES), "inputs": inputs, "input_size": SIZE}
    model = build_segmenter(config)
    with torch.no_grad():  # non-trivial batch-norm statistics, so folding them is exercised
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
    runner = SegmenterRunner(model, config)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (3, 48, 48, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 5.0, (3, 48, 48)).astype(np.float32)
    d = depth if inputs == "rgbd" else None

    def eager(x, dd):
        from imaginenav_train.perception import preprocess

        r, dp = preprocess(x, dd, SIZE)
        with torch.inference_mode():
            rt = torch.from_numpy(np.ascontiguousarray(r)).permute(0, 3, 1, 2)
            dt = None if dp is None else torch.from_numpy(dp)[:, None]
            logits = torch.nn.functional.interpolate(model(rt, dt).float(), size=x.shape[1:3], mode="bilinear",
                                                     align_corners=False)
            return torch.softmax(logits, 1).numpy()

    p = eager(rgb, d)
    lab, conf = runner.predict(rgb, d)
    assert runner.graph == "frozen" and lab.shape == (3, 48, 48) and lab.dtype == np.int64
    assert (lab == p.argmax(1)).mean() > 0.999
    assert np.abs(conf - p.max(1)).max() < 1e-4
    one, one_conf = runner.predict(rgb[1], None if d is None else d[1])  # a single frame: no batch axis
    assert one.shape == (48, 48) and (one == lab[1]).mean() > 0.999 and np.abs(one_conf - conf[1]).max() < 1e-4
    only, none = runner.predict(rgb, d, confidence=False)
    assert none is None and (only == lab).mean() > 0.999
    assert np.allclose(runner.probabilities(rgb, d), p, atol=1e-4)
    if inputs == "rgbd":
        with pytest.raises(ValueError, match="takes depth"):
            runner.predict(rgb)


def test_segmenter_runner_labels_take_the_first_class_on_ties():
    """predict's labels (with and without the softmax) are the first of the tied top classes, as argmax's."""
    import torch

    from imaginenav_eval.sim.objects import PERCEPTION_CLASSES
    from imaginenav_train.perception import SegmenterRunner, build_segmenter

    config = {"arch": "lraspp", "classes": list(PERCEPTION_CLASSES), "input_size": SIZE}
    model = build_segmenter(config)
    cls = model.net.classifier
    with torch.no_grad():  # constant logits: classes 3 and 5 tie for the top everywhere
        for conv in (cls.low_classifier, cls.high_classifier):
            conv.weight.zero_()
            conv.bias.zero_()
        cls.low_classifier.bias[[3, 5]] = 2.0
    runner = SegmenterRunner(model, config)
    rgb = np.random.default_rng(1).integers(0, 256, (6, 48, 48, 3), dtype=np.uint8)
    with_conf, conf = runner.predict(rgb)
    without, _ = runner.predict(rgb, confidence=False)
    assert (with_conf == 3).all() and (without == 3).all()
    assert np.allclose(conf, np.exp(2.0) / (2 * np.exp(2.0) + len(PERCEPTION_CLASSES) - 2), atol=1e-5)


def test_train_perception_init_starts_from_a_checkpoint_at_another_input_size(tmp_path, frames):
    """--init: the weights of a float32 perception run (fine-tuning at another input size); the run records it;
    a checkpoint of another kind or architecture is one line and writes nothing."""
    import torch

    from imaginenav_train.checkpoints import load_checkpoint

    args = ["--batch-size", 4, "--val-fraction", 0.34, "--threads", 1, "--device", "cpu", "--no-progress"]
    src = tmp_path / "src"
    res = run_cli("train", "perception", "--data", frames / "a", "--out", src, "--epochs", 1, "--input-size", SIZE,
                  *args)
    assert res.exit_code == 0, res.output
    ft = tmp_path / "ft"
    res = run_cli("train", "perception", "--data", frames / "a", "--out", ft, "--epochs", 1, "--input-size", 48,
                  "--init", src, "--lr", 1e-9, *args)
    assert res.exit_code == 0, res.output
    cfg = json.loads((ft / "config.json").read_text())
    assert cfg["input_size"] == 48 and cfg["init"]["input_size"] == SIZE
    assert cfg["init"]["sha256"] == json.loads((src / "best.json").read_text())["weights"]["sha256"]
    a, _ = load_checkpoint(src, kind="perception")
    b, _ = load_checkpoint(ft, kind="perception")
    scratch = tmp_path / "scratch"  # the same run without --init: far from the source's weights
    res = run_cli("train", "perception", "--data", frames / "a", "--out", scratch, "--epochs", 1, "--input-size", 48,
                  "--lr", 1e-9, "--seed", 1, *args)
    assert res.exit_code == 0, res.output
    c, _ = load_checkpoint(scratch, kind="perception")
    conv = "net.backbone.0.0.weight"
    assert torch.allclose(a.state_dict()[conv], b.state_dict()[conv], atol=1e-6)
    assert not torch.allclose(a.state_dict()[conv], c.state_dict()[conv], atol=1e-3)

    one_line_error(run_cli("train", "perception", "--data", frames / "a", "--out", tmp_path / "x1", "--arch",
                           "unet-r18", "--init", src, "--input-size", SIZE, *args), "its arch")
    one_line_error(run_cli("train", "perception", "--data", frames / "a", "--out", tmp_path / "x2",
                           "--init", tmp_path / "nope", *args), "no such checkpoint")
    assert not (tmp_path / "x1").exists() and not (tmp_path / "x2").exists()

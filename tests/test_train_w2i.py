"""``imaginenav train where2imagine`` on tiny synthetic pair datasets: flip labels, learning, run folder,
parquet + LeRobot input, resume after kill -9, DDP with two gloo processes, bad input."""

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import test_data_helpers as h
import torch

from imaginenav_data.encoding import encode_png_rgb
from imaginenav_data.synthetic import synthetic_episode
from imaginenav_data.trajectories import open_trajectory_writer
from imaginenav_train import where2imagine as w2i

ROOT = Path(__file__).resolve().parents[1]
EXE = Path(sys.executable).parent
TINY = ["--epochs", "2", "--batch-size", "8", "--image-size", "32", "--workers", "0", "--threads", "1",
        "--examples", "2", "--device", "cpu", "--lr", "5e-4"]


@pytest.fixture(scope="module")
def trajectories(tmp_path_factory):
    out = tmp_path_factory.mktemp("w2i") / "demos"
    with open_trajectory_writer(out, format="parquet", meta={"demonstrator": "synthetic"}) as w:
        for i in range(6):
            w.write(synthetic_episode(i, n_frames=26, height=32, width=32, seed=3, scenes=4))
    return out


@pytest.fixture(scope="module")
def pairs(trajectories):
    out = trajectories.parent / "pairs"
    r = h.run_cli("build-dataset", trajectories, "--out", out, "--val-fraction", "0.25", "--examples", "1")
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="module")
def uninterrupted(pairs):
    run = pairs.parent / "run-plain"
    r = h.run_cli("train", "where2imagine", "--data", pairs, "--out", run, *TINY)
    assert r.exit_code == 0, r.output
    return run


def _metrics(run):
    import csv

    with open(run / "metrics.csv") as f:
        return list(csv.DictReader(f))


def test_flip_negates_dx_and_dtheta_on_a_hand_made_pair():
    img = np.zeros((24, 24, 3), np.uint8)
    img[8:16, 17:23] = 255  # a bright block on the right, where the waypoint is
    t = np.array([0.6, 1.2, 0.3])
    f_img, f_t = w2i.flip_pair(img, t)
    assert f_img[8:16, 1:7].min() == 255 and f_img[:, 12:].max() == 0
    assert np.allclose(f_t, [-0.6, 1.2, -0.3])
    flips = 0
    for s in range(40):  # the full augmentation: the label follows the block's side every time
        a_img, a_t = w2i.augment(img, t, 24, np.random.default_rng([0, 1, s]))
        right = a_img[:, 12:].astype(float).mean() > a_img[:, :12].astype(float).mean()
        assert a_t[1] == 1.2
        assert (a_t[0] > 0) == right and (a_t[2] > 0) == right and abs(a_t[0]) == 0.6 and abs(a_t[2]) == 0.3
        flips += not right
    assert 10 < flips < 30


def test_dataset_targets_are_standardised_with_the_card_stats(pairs):
    data = w2i.load_pair_data(pairs)
    card = json.loads((pairs / "card.json").read_text())
    assert np.allclose(data.target_mean, card["splits"]["train"]["target_stats"]["mean"])
    assert "card.json" in data.stats_source and data.card_digest
    ds = w2i.PairTorchDataset(data.val, 32, data.target_mean, data.target_std, augment=False)
    x, z = ds[3]
    assert x.dtype == torch.uint8 and tuple(x.shape) == (3, 32, 32)
    assert np.allclose(z.numpy(), (data.val.targets[3] - data.target_mean) / data.target_std, atol=1e-6)
    ds_aug = w2i.PairTorchDataset(data.train, 32, data.target_mean, data.target_std, augment=True, seed=1)
    ds_aug.epoch = 2
    a, b = ds_aug[5], ds_aug[5]
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])  # seeded by (seed, epoch, index)
    ds_aug.epoch = 3
    assert not torch.equal(ds_aug[5][0], a[0])


def test_a_few_steps_reduce_the_loss(pairs):
    from imaginenav_train.models import build_where2imagine

    torch.manual_seed(0)
    torch.set_num_threads(1)
    data = w2i.load_pair_data(pairs)
    ds = w2i.PairTorchDataset(data.train, 32, data.target_mean, data.target_std, augment=False)
    xs, zs = zip(*(ds[i] for i in range(16)))
    x, z = w2i._normalise(torch.stack(xs), False), torch.stack(zs)
    m = build_where2imagine({})
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    m.eval()
    with torch.no_grad():
        before = float(((m(x) - z) ** 2).mean())
    m.train()
    losses = []
    for _ in range(15):
        loss = ((m(x) - z) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    m.eval()
    with torch.no_grad():
        after = float(((m(x) - z) ** 2).mean())
    # train-mode loss (the running BatchNorm statistics lag behind after so few steps)
    assert losses[-1] < 0.5 * losses[0], (losses, before, after)


def test_run_folder(uninterrupted, pairs):
    run = uninterrupted
    for name in ("config.json", "metrics.csv", "card.json", "best.safetensors", "best.json", "last.safetensors",
                 "last.json", "loss_curves.png", "val_waypoints.png", "val_scatter.png", "state/state.pt"):
        assert (run / name).is_file(), name
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["status"] == "complete" and cfg["kind"] == "where2imagine" and cfg["input_size"] == 32
    assert cfg["data_card_sha256"] and cfg["target_mean"] == json.loads((pairs / "card.json").read_text())[
        "splits"]["train"]["target_stats"]["mean"]
    rows = _metrics(run)
    assert [int(r["epoch"]) for r in rows] == [1, 2]
    for k in ("val_mse", "baseline_val_mse", "val_mae_dx_m", "val_mae_dy_m", "val_mae_dtheta_deg",
              "baseline_mae_dtheta_deg", "gain_dx"):
        assert np.isfinite(float(rows[-1][k])), k
    # the baseline is the train mean predicted for every val pair
    data = w2i.load_pair_data(pairs)
    base = np.abs(data.val.targets - data.target_mean).mean(0)
    assert float(rows[0]["baseline_mae_dx_m"]) == pytest.approx(base[0], rel=1e-5)
    assert float(rows[0]["baseline_mae_dtheta_deg"]) == pytest.approx(np.degrees(base[2]), rel=1e-5)
    from imaginenav_train.inference import Where2ImaginePredictor

    pred = Where2ImaginePredictor.from_checkpoint(run)
    assert pred.input_size == 32 and np.allclose(pred.target_mean, data.target_mean)
    out = pred.predict(np.zeros((6, 64, 64, 3), np.uint8))
    assert out.shape == (6, 3) and np.isfinite(out).all()
    card = json.loads((run / "card.json").read_text())
    assert card["artifact"] == "where2imagine-run" and card["privileged"] is False


def test_lerobot_pairs_read_like_parquet(trajectories, pairs, tmp_path):
    lr = tmp_path / "lr"
    r = h.run_cli("build-dataset", trajectories, "--out", lr, "--val-fraction", "0.25", "--format", "lerobot",
                  "--examples", "1")
    assert r.exit_code == 0, r.output
    a, b = w2i.load_pair_data(pairs), w2i.load_pair_data(lr)
    assert b.format == "lerobot" and len(a.train) == len(b.train) and len(a.val) == len(b.val)
    assert np.allclose(a.train.targets, b.train.targets) and np.allclose(a.target_std, b.target_std)
    ds_a = w2i.PairTorchDataset(a.val, 32, a.target_mean, a.target_std, augment=False)
    ds_b = w2i.PairTorchDataset(b.val, 32, b.target_mean, b.target_std, augment=False)
    assert torch.equal(ds_a[0][0], ds_b[0][0])
    r = h.run_cli("train", "where2imagine", "--data", lr, "--out", tmp_path / "run", *TINY, "--examples", "0")
    assert r.exit_code == 0, r.output
    assert len(_metrics(tmp_path / "run")) == 2


def test_resume_after_kill9_equals_uninterrupted(uninterrupted, pairs, tmp_path):
    run = tmp_path / "run-killed"
    env = dict(os.environ, IMAGINENAV_TEST_KILL_AFTER_EPOCH="1", IMAGINENAV_TEST_KILL_ARMED="1")
    p = subprocess.run([str(EXE / "imaginenav"), "train", "where2imagine", "--data", str(pairs), "--out", str(run),
                        *TINY], env=env, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == -9, p.stderr[-2000:]
    assert (run / "state" / "state.pt").is_file() and not (run / "card.json").exists()
    assert json.loads((run / "config.json").read_text())["status"] == "running"
    # a bad resume (an option that defines the run) is refused and leaves the run resumable
    r = h.run_cli("train", "where2imagine", "--resume", run, "--epochs", "5")
    assert r.exit_code == 2 and "--epochs" in r.stderr and (run / "state" / "state.pt").is_file()
    r = h.run_cli("train", "where2imagine", "--resume", run, "--workers", "0", "--threads", "1", "--examples", "2",
                  "--device", "cpu")
    assert r.exit_code == 0, r.output
    assert (run / "last.safetensors").read_bytes() == (uninterrupted / "last.safetensors").read_bytes()
    assert (run / "best.safetensors").read_bytes() == (uninterrupted / "best.safetensors").read_bytes()
    drop = ("train_seconds", "train_samples_per_s")
    strip = lambda rows: [{k: v for k, v in r.items() if k not in drop} for r in rows]  # noqa: E731
    assert strip(_metrics(run)) == strip(_metrics(uninterrupted))
    r = h.run_cli("train", "where2imagine", "--resume", run)
    assert r.exit_code == 2 and "already complete" in r.stderr


def test_ddp_two_gloo_processes_match_one_process(uninterrupted, pairs, tmp_path):
    run = tmp_path / "run-ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    with socket.socket() as sock:  # a free port: parallel test workers or suites must not collide
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    p = subprocess.run([str(EXE / "torchrun"), "--nproc-per-node", "2", "--master-port", str(port),
                        str(EXE / "imaginenav"), "train", "where2imagine", "--data", str(pairs), "--out", str(run),
                        *TINY], env=env, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    assert json.loads((run / "config.json").read_text())["world_size"] == 2
    one, two = _metrics(uninterrupted), _metrics(run)
    assert [r["step"] for r in one] == [r["step"] for r in two]  # same global batches, same schedule
    for a, b in zip(one, two):
        # the same samples in every global batch; per-rank batch 4 instead of 8 changes BatchNorm's batch
        # statistics, which is the noise here (a few steps of batch 8: epoch losses vary by ~20 %)
        assert float(b["train_loss"]) == pytest.approx(float(a["train_loss"]), rel=0.35), (a, b)
        assert float(b["val_mse"]) == pytest.approx(float(a["val_mse"]), rel=0.35), (a, b)
        assert float(b["lr"]) == pytest.approx(float(a["lr"]))


# ----------------------------------------------------------------------------------------- bad input


def _copy(pairs, tmp_path):
    dst = tmp_path / "pairs"
    shutil.copytree(pairs, dst)
    return dst


def _rewrite(split_file, fn):
    t = pq.read_table(split_file)
    pq.write_table(fn(t), split_file)


def _fail(tmp_path, *args, needles=()):
    out = tmp_path / "run"
    (out).mkdir(exist_ok=True)
    (out / "marker").write_text("old run")
    r = h.run_cli("train", "where2imagine", "--out", out, "--overwrite", *TINY, *args)
    assert r.exit_code == 2, (r.exit_code, r.output)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("imaginenav: error: "), r.stderr
    for n in needles:
        assert str(n) in lines[0], (n, lines[0])
    assert (out / "marker").read_text() == "old run" and sorted(p.name for p in out.iterdir()) == ["marker"]
    return lines[0]


def test_bad_pair_datasets(pairs, trajectories, tmp_path):
    d = _copy(pairs, tmp_path)
    f = d / "train" / "pairs.parquet"
    orig = f.read_bytes()
    _rewrite(f, lambda t: t.drop(["dtheta"]))
    _fail(tmp_path, "--data", d, needles=[f, "missing column dtheta"])
    f.write_bytes(orig)
    _rewrite(f, lambda t: t.set_column(t.schema.get_field_index("dy"), "dy",
                                       pa.array([float("nan")] + t.column("dy").to_pylist()[1:], pa.float32())))
    _fail(tmp_path, "--data", d, needles=[f, "NaN"])
    f.write_bytes(orig)
    small = encode_png_rgb(np.zeros((20, 20, 3), np.uint8))
    _rewrite(f, lambda t: t.set_column(t.schema.get_field_index("rgb"), "rgb",
                                       pa.array(t.column("rgb").to_pylist()[:2] + [small]
                                                + t.column("rgb").to_pylist()[3:], pa.binary())))
    _fail(tmp_path, "--data", d, needles=[f, "row 2", "20x20"])
    f.write_bytes(orig)
    _rewrite(f, lambda t: t.slice(0, 0))
    _fail(tmp_path, "--data", d, needles=[f, "empty train split"])
    f.write_bytes(orig)
    f.write_bytes(orig[: len(orig) // 3])
    _fail(tmp_path, "--data", d, needles=[f, "corrupt or truncated"])
    f.write_bytes(orig)
    shutil.rmtree(d / "val")
    _fail(tmp_path, "--data", d, needles=[d, "empty val split"])
    _fail(tmp_path, "--data", trajectories, needles=[trajectories, "not a Where2Imagine pair dataset"])
    _fail(tmp_path, "--data", tmp_path / "nope", needles=["nope", "no such pair dataset"])


def test_bad_options_and_checkpoints(pairs, uninterrupted, tmp_path):
    from imaginenav_train.checkpoints import save_checkpoint
    from imaginenav_train.models import build_where2imagine

    _fail(tmp_path, "--data", pairs, "--device", "tpu", needles=["--device", "tpu"])
    _fail(tmp_path, "--data", pairs, "--epochs", "0", needles=["--epochs"])
    _fail(tmp_path, "--data", pairs, "--init", "https://example.com/r18.safetensors", needles=["--init", "local file"])
    other = tmp_path / "other"
    save_checkpoint(other, "best", build_where2imagine({}), {"kind": "pointnav"})
    _fail(tmp_path, "--data", pairs, "--init", other,
          needles=["best.safetensors", "pointnav checkpoint, not a where2imagine"])
    cut = tmp_path / "cut"
    shutil.copytree(uninterrupted, cut, ignore=shutil.ignore_patterns("state", "*.png"))
    w = cut / "best.safetensors"
    w.write_bytes(w.read_bytes()[:1000])
    _fail(tmp_path, "--data", pairs, "--init", cut, needles=[w, "truncated"])
    if not torch.cuda.is_available():
        _fail(tmp_path, "--data", pairs, "--device", "cuda", needles=["--device", "not available"])
    # an existing run is never replaced without --overwrite
    r = h.run_cli("train", "where2imagine", "--data", pairs, "--out", uninterrupted, *TINY)
    assert r.exit_code == 2 and "already exists" in r.stderr and (uninterrupted / "card.json").is_file()
    r = h.run_cli("train", "where2imagine", "--data", pairs, "--out", pairs / "run", *TINY)
    assert r.exit_code == 2 and "inside the input" in r.stderr


# ------------------------------------------------------------------------ dtheta classes, controls (issue #17)


def test_dtheta_classes_are_the_turns_and_none_when_continuous():
    t = np.zeros((7, 3), np.float32)
    t[:, 2] = np.radians([30, 30, 0, 0, 0, 30, 30]).astype(np.float32)
    assert np.degrees(w2i.dtheta_classes(t, symmetric=False)) == pytest.approx([0, 30])
    # the flip augmentation negates dtheta, so the mirrored turn is a class too
    assert np.degrees(w2i.dtheta_classes(t, symmetric=True)) == pytest.approx([-30, 0, 30])
    t[:, 2] = np.linspace(-0.5, 0.5, 7) * np.arange(1, 8) / 3
    t = np.concatenate([t, t * 0.77])
    assert w2i.dtheta_classes(t, symmetric=True) is None
    base = w2i.baseline_metrics(np.array([[0, 1, 0.5236]] * 3 + [[0, 1, 0]]), np.array([[0, 1, 0.5236], [0, 1, 0]]),
                                np.zeros(3), np.ones(3), classes=[-0.5236, 0.0, 0.5236])
    assert base["dtheta_acc"] == 0.5 and base["dtheta_majority_class_deg"] == pytest.approx(30, abs=0.01)


def test_default_run_records_dtheta_accuracy_and_predicted_distance(uninterrupted, pairs):
    rows = _metrics(uninterrupted)
    cfg = json.loads((uninterrupted / "best.json").read_text())["config"]
    assert cfg["dtheta_head"] == "mse" and np.degrees(cfg["dtheta_classes"]) == pytest.approx([-30, 0, 30])
    data = w2i.load_pair_data(pairs)
    labels = w2i.nearest_class(data.val.targets[:, 2], cfg["dtheta_classes"])
    major = np.bincount(w2i.nearest_class(data.train.targets[:, 2], cfg["dtheta_classes"])).argmax()
    assert float(rows[-1]["baseline_dtheta_acc"]) == pytest.approx((labels == major).mean())
    # the predicted distance is the mean |(dx, dy)| of the checkpoint's own predictions on val
    from imaginenav_train.inference import Where2ImaginePredictor

    pred = Where2ImaginePredictor.from_checkpoint(uninterrupted / "last.safetensors")
    out = pred.predict(np.stack([data.val.rgb(i) for i in range(len(data.val))]))
    assert float(rows[-1]["val_pred_distance_m"]) == pytest.approx(np.hypot(out[:, 0], out[:, 1]).mean(), rel=1e-4)
    hits = w2i.nearest_class(out[:, 2], cfg["dtheta_classes"]) == labels
    assert float(rows[-1]["val_dtheta_acc"]) == pytest.approx(hits.mean())
    assert cfg["val"]["val_pred_distance_m"] > 0


def test_classification_head_for_dtheta(pairs, tmp_path):
    run = tmp_path / "cls"
    r = h.run_cli("train", "where2imagine", "--data", pairs, "--out", run, "--dtheta-head", "classes", *TINY)
    assert r.exit_code == 0, r.output
    assert "dtheta class accuracy" in r.stderr
    cfg = json.loads((run / "best.json").read_text())["config"]
    assert cfg["dtheta_head"] == "classes" and len(cfg["dtheta_classes"]) == 3
    from imaginenav_train.inference import Where2ImaginePredictor

    pred = Where2ImaginePredictor.from_checkpoint(run)
    assert pred.model.fc.out_features == 2 + 3
    out = pred.predict(np.random.default_rng(0).integers(0, 256, (6, 32, 32, 3), dtype=np.uint8))
    assert out.shape == (6, 3) and np.isin(out[:, 2], cfg["dtheta_classes"]).all()  # one of the turns
    rows = _metrics(run)
    assert 0 <= float(rows[-1]["val_dtheta_acc"]) <= 1 and np.isfinite(float(rows[-1]["val_mae_dtheta_deg"]))
    # the head is fixed by the run: resume keeps it, and it is refused as an option there
    r = h.run_cli("train", "where2imagine", "--resume", run, "--dtheta-head", "mse")
    assert r.exit_code == 2 and "--dtheta-head" in r.stderr
    _fail(tmp_path, "--data", pairs, "--dtheta-head", "softmax", needles=["--dtheta-head", "softmax"])


# ------------------------------------------------------------------------ fast path (issue #16)


def _reference_augment(rgb, p, k, size):
    """Sample k of AugmentParams p, written out step by step as documented: mirror the image, crop, resize
    (INTER_AREA), brightness, contrast around the image mean, saturation around the grey, round and clip."""
    import cv2

    img = rgb[:, ::-1] if p.flip[k] else rgb
    img = np.ascontiguousarray(img[p.y0[k]:p.y0[k] + p.ch[k], p.x0[k]:p.x0[k] + p.cw[k]])
    if img.shape[:2] != (size, size):
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    b, c, s = p.jitter[k]
    x = img.astype(np.float64) * b
    x = (x - x.mean()) * c + x.mean()
    grey = x @ np.array([0.299, 0.587, 0.114])
    x = (x - grey[..., None]) * s + grey[..., None]
    return np.clip(np.floor(x + 0.5), 0, 255).astype(np.uint8)


def test_batch_augmentation_is_flip_crop_resize_jitter_per_sample(pairs):
    data = w2i.load_pair_data(pairs, cache_mb=64)
    ds = w2i.PairTorchDataset(data.train, 24, data.target_mean, data.target_std, augment=True, seed=4)
    ds.epoch = 3
    idx = np.arange(len(ds))
    x, z = ds.batch(idx)
    p = ds.params()
    assert x.dtype == torch.uint8 and tuple(x.shape) == (len(ds), 3, 24, 24)
    assert x.is_contiguous(memory_format=torch.channels_last)
    got = x.permute(0, 2, 3, 1).numpy()
    diff, exact = 0, 0
    for k in idx:
        ref = _reference_augment(data.train.rgb(int(k)), p, int(k), 24)
        d = np.abs(got[k].astype(int) - ref.astype(int))
        diff = max(diff, int(d.max()))
        exact += int((d == 0).sum())
    assert diff <= 1 and exact > 0.99 * got.size  # float rounding of the one-pass jitter, nothing more
    raw = z.numpy().astype(np.float64) * data.target_std + data.target_mean
    sign = np.where(p.flip, -1.0, 1.0)
    assert np.allclose(raw[:, 0], sign * data.train.targets[:, 0], atol=1e-5)
    assert np.allclose(raw[:, 1], data.train.targets[:, 1], atol=1e-5)
    assert np.allclose(raw[:, 2], sign * data.train.targets[:, 2], atol=1e-5)
    # a sample's augmentation depends on (seed, epoch, index) only, not on the batch it is in
    x2, z2 = ds.batch(idx[::-1].copy())
    assert torch.equal(x2.flip(0), x) and torch.equal(z2.flip(0), z)


def test_augmentation_distribution_is_the_previous_ones():
    """The parameters drawn per epoch have the documented law, and the augmented images have the same
    statistics as those of the previous per-sample code (frozen in bench.py) on the same image."""
    from imaginenav_data.encoding import encode_png_rgb
    from imaginenav_train.bench import _PreviousPairDataset

    n, h, w = 20000, 128, 96
    p = w2i.draw_augment(n, h, w, np.random.default_rng(0))
    assert abs(p.flip.mean() - 0.5) < 0.015
    assert w2i.CROP_MIN == 0.9 and w2i.JITTER == 0.2  # the documented law
    assert p.ch.min() == round(0.9 * h) and p.ch.max() == h
    assert np.abs(p.cw / w - p.ch / h).max() <= 1 / w  # one scale for both sides (up to rounding)
    assert (p.y0 >= 0).all() and (p.y0 + p.ch <= h).all() and (p.x0 + p.cw <= w).all()
    assert p.y0.min() == 0 and (p.y0 == h - p.ch).any() and (p.x0 == w - p.cw).any()
    assert p.jitter.min() >= 0.8 and p.jitter.max() <= 1.2 and p.jitter.max() > 1.199
    assert np.allclose(p.jitter.mean(0), 1.0, atol=0.005)
    assert np.allclose(np.quantile(p.jitter, [0.25, 0.75], axis=0).T, [0.9, 1.1], atol=0.01)  # uniform
    # images: one structured picture augmented 1500 times by both codes
    yy, xx = np.mgrid[0:48, 0:40]
    img = np.stack([xx * 6, yy * 5, (xx + yy) * 3], -1).clip(0, 255).astype(np.uint8)
    m = 1500
    split = w2i.PairSplit(Path("mem"), [encode_png_rgb(img)] * m, np.tile([[0.5, 1.0, 0.2]], (m, 1)).astype(np.float32),
                          (48, 40))
    cur = w2i.PairTorchDataset(split, 32, [0, 0, 0], [1, 1, 1], augment=True, seed=1)
    xc, zc = cur.batch(np.arange(m))
    prev = _PreviousPairDataset(split, 32, [0, 0, 0], [1, 1, 1], seed=1)
    xp, zp = map(torch.stack, zip(*(prev[i] for i in range(m))))
    a, b = xc.float(), xp.float()
    stats = (lambda t: t.mean(dim=(2, 3)),  # per-channel brightness: jitter
             lambda t: t.std(dim=(2, 3)),  # per-channel contrast: jitter and crop
             lambda t: t[:, :, :, :16].mean((1, 2, 3)))  # the left half: flip and crop position
    for stat in stats:
        sa, sb = stat(a), stat(b)
        se = torch.sqrt(sa.var(0) / m + sb.var(0) / m)
        assert ((sa.mean(0) - sb.mean(0)).abs() < 4 * se + 1e-3).all(), (sa.mean(0), sb.mean(0), se)
        assert ((sa.std(0) / sb.std(0)) - 1).abs().max() < 0.12
    assert abs(float((zc[:, 0] < 0).float().mean()) - float((zp[:, 0] < 0).float().mean())) < 0.06


def test_cache_holds_decoded_images_up_to_its_cap(pairs):
    from imaginenav_data.encoding import decode_png_rgb

    full, none = w2i.load_pair_data(pairs, cache_mb=64), w2i.load_pair_data(pairs)
    assert full.train.cached == len(full.train) and full.val.cached == len(full.val) and none.train.cached == 0
    per = 32 * 32 * 3
    part = w2i.load_pair_data(pairs, cache_mb=10.5 * per / 2**20)  # room for 10 images: train first
    assert part.train.cached == 10 and part.val.cached == 0
    for i in (0, 9, 10, len(part.train) - 1):
        assert np.array_equal(part.train.rgb(i), decode_png_rgb(part.train.images[i]))
    note = w2i.cache_note(part, 0.01)
    assert f"10/{len(part.train)} train" in note and "decoded from PNG each time" in note
    assert "decoded from PNG" not in w2i.cache_note(full, 64)
    out = []
    for d in (full, part, none):
        ds = w2i.PairTorchDataset(d.train, 32, d.target_mean, d.target_std, augment=True, seed=0)
        ds.epoch = 1
        out.append(ds.batch(np.arange(len(ds)))[0])
    assert torch.equal(out[0], out[1]) and torch.equal(out[0], out[2])


@pytest.mark.parametrize("hw", [(1, 1), (1, 2), (2, 2), (3, 3), (4, 4), (4, 3)])
def test_tap_conv_equals_conv2d(hw):
    import torch.nn.functional as F

    from imaginenav_train.models import _small_map_forward

    torch.manual_seed(0)
    conv = torch.nn.Conv2d(24, 20, 3, padding=1, bias=False)
    ref_w = conv.weight.detach().clone().requires_grad_(True)
    conv = conv.to(memory_format=torch.channels_last)
    x0 = torch.randn(5, 24, *hw)
    xa = x0.clone().requires_grad_(True)
    xb = x0.clone().contiguous(memory_format=torch.channels_last).requires_grad_(True)
    ya, yb = F.conv2d(xa, ref_w, padding=1), _small_map_forward(conv, xb)
    g = torch.randn_like(ya)
    ya.backward(g)
    yb.backward(g)
    assert torch.allclose(yb, ya, rtol=1e-5, atol=1e-5)
    assert torch.allclose(xb.grad, xa.grad, rtol=1e-5, atol=1e-5)
    assert torch.allclose(conv.weight.grad, ref_w.grad, rtol=1e-5, atol=1e-5)
    assert conv.weight.grad.is_contiguous(memory_format=torch.channels_last)


def test_cpu_training_layout_keeps_the_model():
    from imaginenav_train.models import build_where2imagine, cpu_training_layout

    torch.manual_seed(0)
    plain = build_where2imagine({}).eval()
    fast = build_where2imagine({})
    fast.load_state_dict(plain.state_dict())
    cpu_training_layout(fast).eval()
    assert list(fast.state_dict()) == list(plain.state_dict())
    for size in (32, 64, 128):  # layer 4 on 1x1, 2x2 and 4x4 maps (layer 3 on 2x2, 4x4, 8x8)
        x = torch.randn(3, 3, size, size)
        with torch.no_grad():
            assert torch.allclose(fast(x), plain(x), rtol=1e-4, atol=1e-5), size
    fast.train()
    x = torch.randn(4, 3, 64, 64)
    grads = []
    for _ in range(2):  # bitwise the same gradients on a rerun
        fast.zero_grad()
        fast(x).square().sum().backward()
        grads.append(torch.cat([p.grad.flatten() for p in fast.parameters()]))
    assert torch.equal(grads[0], grads[1])


def test_rerun_with_a_loader_worker_and_a_small_cache_gives_the_same_bytes(uninterrupted, pairs, tmp_path):
    run = tmp_path / "run-w1"
    r = h.run_cli("train", "where2imagine", "--data", pairs, "--out", run, *TINY, "--workers", "1",
                  "--cache-mb", "0.01")
    assert r.exit_code == 0, r.output
    assert "decoded from PNG each time they are used" in r.stderr
    assert json.loads((run / "config.json").read_text())["options"]["workers"] == 1
    assert (run / "last.safetensors").read_bytes() == (uninterrupted / "last.safetensors").read_bytes()
    drop = ("train_seconds", "train_samples_per_s")
    strip = lambda rows: [{k: v for k, v in r.items() if k not in drop} for r in rows]  # noqa: E731
    assert strip(_metrics(run)) == strip(_metrics(uninterrupted))

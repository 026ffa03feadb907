"""Training infrastructure shared by both trainers: checkpoints, run folders and state, devices, samplers."""

import json

import numpy as np
import pytest
import torch

from imaginenav_data.errors import UserError
from imaginenav_train import runs
from imaginenav_train.checkpoints import load_checkpoint, save_checkpoint
from imaginenav_train.inference import Where2ImaginePredictor
from imaginenav_train.models import build_where2imagine

CFG = {"kind": "where2imagine", "input_size": 32, "target_mean": [0.1, 1.5, -0.05], "target_std": [0.5, 0.6, 0.4]}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_where2imagine(CFG).eval()


def test_checkpoint_round_trip_and_predictor(model, tmp_path):
    w = save_checkpoint(tmp_path, "best", model, CFG)
    assert w.name == "best.safetensors" and (tmp_path / "best.json").is_file()
    meta = json.loads((tmp_path / "best.json").read_text())
    assert meta["kind"] == "where2imagine" and meta["config"] == CFG and len(meta["weights"]["sha256"]) == 64
    loaded, cfg = load_checkpoint(tmp_path, kind="where2imagine")  # a run folder resolves to best.*
    assert cfg == CFG and not loaded.training
    x = torch.randn(2, 3, 32, 32)
    with torch.no_grad():
        assert torch.equal(loaded(x), model(x))
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k

    rgb = np.random.default_rng(0).integers(0, 256, (6, 48, 40, 3), dtype=np.uint8)  # any size: resized to 32
    p1 = Where2ImaginePredictor(model, CFG).predict(rgb)
    p2 = Where2ImaginePredictor.from_checkpoint(w).predict(rgb)
    assert p1.shape == (6, 3) and p1.dtype == np.float64 and np.array_equal(p1, p2)
    e = Where2ImaginePredictor.from_checkpoint(tmp_path).embed(rgb)
    assert e.shape == (6, 512) and e.dtype == np.float32
    # one batch == one image at a time (eval-mode BN), and the output is de-standardised
    single = np.concatenate([Where2ImaginePredictor(model, CFG).predict(rgb[i:i + 1]) for i in range(6)])
    assert np.allclose(single, p1, atol=1e-4)
    zero = build_where2imagine(CFG).eval()
    torch.nn.init.zeros_(zero.fc.weight)
    torch.nn.init.zeros_(zero.fc.bias)
    assert np.allclose(Where2ImaginePredictor(zero, CFG).predict(rgb), CFG["target_mean"])
    with pytest.raises(ValueError):
        Where2ImaginePredictor(model, CFG).predict(rgb[0])  # (H, W, 3) is not a batch


def test_last_used_without_best(model, tmp_path):
    save_checkpoint(tmp_path, "last", model, dict(CFG, epoch=3))
    _, cfg = load_checkpoint(tmp_path)
    assert cfg["epoch"] == 3


def test_checkpoint_errors_name_the_file(model, tmp_path):
    w = save_checkpoint(tmp_path, "best", model, CFG)
    with pytest.raises(UserError, match="is a where2imagine checkpoint, not a pointnav one"):
        load_checkpoint(w, kind="pointnav")
    data = w.read_bytes()
    w.write_bytes(data[: len(data) // 2])
    with pytest.raises(UserError, match=r"best\.safetensors: truncated"):
        load_checkpoint(w)
    w.write_bytes(data[:-4] + b"\0\0\0\0")
    with pytest.raises(UserError, match="SHA-256"):
        load_checkpoint(w)
    w.unlink()
    with pytest.raises(UserError, match=r"best\.safetensors: missing"):
        load_checkpoint(tmp_path)
    (tmp_path / "best.json").write_text("{not json")
    with pytest.raises(UserError, match=r"best\.json: unreadable checkpoint config"):
        load_checkpoint(tmp_path)
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="no checkpoint in this folder"):
        load_checkpoint(tmp_path / "empty")
    with pytest.raises(UserError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "nope.safetensors")
    # a config the builder refuses
    save_checkpoint(tmp_path / "b", "best", model, dict(CFG, arch="vgg"))
    with pytest.raises(UserError, match="bad checkpoint config"):
        load_checkpoint(tmp_path / "b")
    with pytest.raises(ValueError):
        save_checkpoint(tmp_path, "c", model, {"input_size": 32})  # no kind


def test_state_round_trip_restores_rng_and_optimizer(model, tmp_path):
    m = build_where2imagine(CFG)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0 / (1 + s))
    m(torch.randn(2, 3, 32, 32)).sum().backward()
    opt.step()
    sched.step()
    rd = runs.RunDir(tmp_path / "run")
    rd.start({"kind": "where2imagine"})
    runs.seed_everything(5)
    rd.save_state(model=m, optimizer=opt, scheduler=sched, epoch=2, step=7,
                  extra={"best": {"val_mse": 0.5, "epoch": 2}})
    expect = (torch.rand(3), np.random.rand(), __import__("random").random())
    m2 = build_where2imagine(CFG)
    opt2 = torch.optim.AdamW(m2.parameters(), lr=1e-3)
    sched2 = torch.optim.lr_scheduler.LambdaLR(opt2, lambda s: 1.0 / (1 + s))
    st = runs.RunDir(tmp_path / "run", resume=True).load_state(model=m2, optimizer=opt2, scheduler=sched2)
    assert st == {"epoch": 2, "step": 7, "extra": {"best": {"val_mse": 0.5, "epoch": 2}}}
    got = (torch.rand(3), np.random.rand(), __import__("random").random())
    assert torch.equal(expect[0], got[0]) and expect[1:] == got[1:]
    assert sched2.last_epoch == 1 and opt2.state_dict()["state"].keys() == opt.state_dict()["state"].keys()
    for k, v in m.state_dict().items():
        assert torch.equal(m2.state_dict()[k], v)
    # a truncated state is one line naming the file
    f = tmp_path / "run" / "state" / "state.pt"
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(UserError, match="state.pt: unreadable training state"):
        runs.RunDir(tmp_path / "run", resume=True).load_state(model=m2, optimizer=opt2)


def test_run_dir_rules_and_metrics(tmp_path):
    out = tmp_path / "run"
    rd = runs.RunDir(out)
    assert not out.exists()  # nothing is created before start()
    rd.start({"a": 1})
    assert json.loads((out / "config.json").read_text())["status"] == "running"
    for e in (1, 2, 3):
        rd.append_metrics({"epoch": e, "loss": 1.0 / e})
    rd.truncate_metrics(2)
    assert [r["epoch"] for r in rd.read_metrics()] == [1, 2]
    rd.append_metrics({"epoch": 3, "loss": 0.25})
    assert [r["loss"] for r in rd.read_metrics()] == [1.0, 0.5, 0.25]
    # a run resumed by a release that records more (or other) columns keeps every row, under one header
    rd.append_metrics({"epoch": 4, "val_loss": 0.2, "loss": 0.2})
    rows = rd.read_metrics()
    assert [r["epoch"] for r in rows] == [1, 2, 3, 4] and [r["loss"] for r in rows] == [1.0, 0.5, 0.25, 0.2]
    assert [r["val_loss"] for r in rows] == ["", "", "", 0.2]
    assert (out / "metrics.csv").read_text().splitlines()[0] == "epoch,val_loss,loss"
    with pytest.raises(UserError, match="already exists"):
        runs.RunDir(out)
    with pytest.raises(UserError, match="nothing to resume"):
        runs.RunDir(out, resume=True)
    with pytest.raises(UserError, match="no such run folder"):
        runs.RunDir(tmp_path / "nope", resume=True)
    (tmp_path / "f").write_text("x")
    with pytest.raises(UserError, match="is a file"):
        runs.RunDir(tmp_path / "f", overwrite=True)
    rd2 = runs.RunDir(out, overwrite=True)
    assert (out / "metrics.csv").exists()  # replaced only at start()
    rd2.start({"b": 2})
    assert not (out / "metrics.csv").exists()
    rd2.finish({"b": 2}, {"artifact": "x"})
    assert json.loads((out / "config.json").read_text())["status"] == "complete"


def test_resolve_device():
    assert runs.resolve_device("cpu").type == "cpu"
    assert runs.resolve_device("auto").type in ("cpu", "cuda", "mps")
    with pytest.raises(UserError, match="--device: unknown device 'tpu'"):
        runs.resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(UserError, match="--device: cuda is not available"):
            runs.resolve_device("cuda")


def test_sampler_shards_make_the_single_process_global_batches(monkeypatch):
    n, batch, world = 37, 8, 2
    monkeypatch.delenv("RANK", raising=False)
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    s = runs.make_sampler(n, shuffle=True, seed=3, drop_last=True)
    s.set_epoch(4)
    single = list(s)
    shards = []
    for r in range(world):
        monkeypatch.setenv("RANK", str(r))
        monkeypatch.setenv("WORLD_SIZE", str(world))
        sr = runs.make_sampler(n, shuffle=True, seed=3, drop_last=True)
        sr.set_epoch(4)
        shards.append(list(sr))
    steps = len(single) // batch
    for k in range(steps):
        glob = sorted(single[k * batch:(k + 1) * batch])
        per = batch // world
        assert sorted(sum((sh[k * per:(k + 1) * per] for sh in shards), [])) == glob
    s.set_epoch(5)
    assert list(s) != single  # the order changes with the epoch ...
    s.set_epoch(4)
    assert list(s) == single  # ... and only with it
    monkeypatch.setenv("RANK", "1")
    assert list(runs.shard(10)) == [5, 6, 7, 8, 9]

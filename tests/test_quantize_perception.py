"""``imaginenav train quantize`` on a perception run: the int8 ResNet-18 U-Net (fbgemm). On a one-epoch tiny
segmenter: a run folder --perception takes, close to the float32 model and not the same computation, the same
labels in any batch, reproducible to the byte, named in the eval summary, and every bad input is one line."""

import json
import shutil

import numpy as np
import pytest
import torch
from clitools import one_line_error, run_cli
from test_perception import SIZE, frames  # noqa: F401 (module fixture: tiny labelled frames)
from test_quantize import calibration_is_checked_at_load

from imaginenav_data.errors import UserError
from imaginenav_train.int8 import CALIBRATION_FILE

pytestmark = pytest.mark.skipif("fbgemm" not in torch.backends.quantized.supported_engines,
                                reason="no fbgemm int8 kernels in this torch build")

QUICK = ["--calibration-images", "8", "--val-images", "3", "--no-progress"]


@pytest.fixture(scope="module")
def unet(frames, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("unet") / "run"
    res = run_cli("train", "perception", "--data", frames / "a", "--out", out, "--arch", "unet-r18", "--epochs", 1,
                  "--input-size", SIZE, "--batch-size", 3, "--val-fraction", 0.34, "--threads", 1, "--device", "cpu",
                  "--no-progress")
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture(scope="module")
def quantized(unet):
    out = unet.parent / "run-int8"
    res = run_cli("train", "quantize", unet, "--out", out, *QUICK)
    assert res.exit_code == 0, res.output
    assert "int8 vs float32 on 3 val frames" in res.output and "labels agree" in res.output
    return out


def _frames(n=7):
    rng = np.random.default_rng(3)
    base = rng.integers(0, 256, (1, 48, 48, 3))  # smooth-ish images: a shared background plus small noise
    return np.clip(base + rng.integers(-20, 21, (n, 48, 48, 3)), 0, 255).astype(np.uint8)


def test_int8_segmenter_is_a_run_folder_close_to_float32(quantized, unet):
    from imaginenav_train.perception import SegmenterRunner

    assert (quantized / "best.safetensors").read_bytes() == (unet / "best.safetensors").read_bytes()
    meta = json.loads((quantized / "best.json").read_text())
    q = meta["config"]["quantization"]
    assert meta["kind"] == "perception" and meta["config"]["precision"] == "int8" and q["engine"] == "fbgemm"
    assert q["calibration"]["images"] == 6  # the 6 training frames (the 3 val frames are another house's)
    card = json.loads((quantized / "card.json").read_text())
    assert card["artifact"] == "perception-int8" and card["compared_with_fp32"]["val_frames"] == 3
    assert card["privileged"] == []

    fp32, int8 = SegmenterRunner.from_checkpoint(unet), SegmenterRunner.from_checkpoint(quantized)
    assert any(".quantized." in type(m).__module__ for m in int8.model.modules())  # int8 conv modules
    assert not any(".quantized." in type(m).__module__ for m in fp32.model.modules())
    rgb = _frames()
    p32, p8 = fp32.probabilities(rgb), int8.probabilities(rgb)
    assert not np.array_equal(p32, p8)  # a different computation, not the float32 one renamed
    assert np.abs(p32 - p8).mean() < 0.05, np.abs(p32 - p8).mean()
    l32, _ = fp32.predict(rgb, confidence=False)
    l8, _ = int8.predict(rgb, confidence=False)
    assert (l32 == l8).mean() > 0.8, (l32 == l8).mean()
    # the agent batches 1 (each step) and 6 (each planning cycle): the same labels either way
    whole, conf = int8.predict(rgb)
    for lo, hi in ((0, 1), (1, 7), (2, 4)):
        part, c = int8.predict(rgb[lo:hi])
        assert np.array_equal(part, whole[lo:hi]) and np.allclose(c, conf[lo:hi], atol=1e-6)


def test_the_same_command_gives_the_same_bytes(quantized, unet, tmp_path):
    again = tmp_path / "again"
    res = run_cli("train", "quantize", unet, "--out", again, *QUICK)
    assert res.exit_code == 0, res.output
    for name in ("best.safetensors", "best.json", CALIBRATION_FILE):
        assert (again / name).read_bytes() == (quantized / name).read_bytes(), name


def test_eval_names_an_int8_segmenter(quantized, tmp_path):
    out = tmp_path / "eval"
    res = run_cli("eval", "--agent", "imaginenav", "--imagination", "uniform", "--nvs", "warp", "--controller",
                  "geometric", "--split", "grid-val", "--task", "objectnav", "--limit", 1, "--size", 64,
                  "--max-steps", 15, "--memory", "none", "--perception-preset", "learned", "--perception", quantized,
                  "--maps", 0, "--no-progress", "--out", out)
    assert res.exit_code == 0, res.output
    s = json.loads((out / "summary.json").read_text())
    assert s["perception_precision"] == "int8" and s["privileged"] == []
    assert "perception segmenter: int8" in (out / "summary.md").read_text()


def test_bad_input_is_one_line(quantized, unet, frames, tmp_path):  # noqa: F811
    def fails(*args, needle):
        one_line_error(run_cli("train", "quantize", *QUICK, *args), needle)

    fails(quantized, "--out", tmp_path / "o1", needle="already int8")
    fails(unet, "--out", quantized, needle="already exists")
    assert (quantized / "best.json").is_file()  # untouched

    lraspp = tmp_path / "lraspp"  # an LR-ASPP run: refused by its config before anything is loaded
    shutil.copytree(unet, lraspp)
    meta = json.loads((lraspp / "best.json").read_text())
    meta["config"]["arch"] = "lraspp"
    (lraspp / "best.json").write_text(json.dumps(meta))
    fails(lraspp, "--out", tmp_path / "o2", needle="no int8 path")
    assert not (tmp_path / "o2").exists()

    moved = tmp_path / "moved"  # the run's frames are gone: name it, ask for --data
    shutil.copytree(unet, moved)
    meta = json.loads((moved / "best.json").read_text())
    meta["config"]["data"]["path"] = str(tmp_path / "gone-frames")
    (moved / "best.json").write_text(json.dumps(meta))
    fails(moved, "--out", tmp_path / "o3", needle="training frames are gone")
    res = run_cli("train", "quantize", moved, "--out", tmp_path / "o3", "--data", frames / "a", *QUICK)
    assert res.exit_code == 0, res.output

    from imaginenav_train.perception import SegmenterRunner

    calibration_is_checked_at_load(quantized, tmp_path, SegmenterRunner.from_checkpoint)


@pytest.mark.parametrize("inputs", ["rgb", "rgbd"])
def test_int8_unet_tracks_the_float32_network(inputs):
    """The int8 U-Net (with depth as a fourth channel too) computes what the float32 one does, to int8 precision,
    with its encoder's weights taken over from the U-Net's; LR-ASPP is refused."""
    from imaginenav_eval.sim.objects import PERCEPTION_CLASSES
    from imaginenav_train.int8 import observer_state
    from imaginenav_train.perception import build_segmenter, int8_segmenter, prepared_segmenter

    torch.manual_seed(0)
    cfg = {"arch": "unet-r18", "classes": list(PERCEPTION_CLASSES), "inputs": inputs, "input_size": 32}
    seg = build_segmenter(cfg).eval()
    g = torch.Generator().manual_seed(1)
    rgb = torch.randint(0, 256, (8, 3, 32, 32), dtype=torch.uint8, generator=g)
    depth = torch.randint(0, 256, (8, 1, 32, 32), dtype=torch.uint8, generator=g) if inputs == "rgbd" else None
    prepared = prepared_segmenter(seg)
    with torch.inference_mode():
        prepared(rgb, depth)
        q = int8_segmenter(seg, observer_state(prepared))
        a, b = seg(rgb, depth), q(rgb, depth)
    assert a.shape == b.shape == (8, len(PERCEPTION_CLASSES), 32, 32)
    assert np.corrcoef(a.flatten().numpy(), b.flatten().numpy())[0, 1] > 0.99
    assert not torch.equal(a, b)
    with pytest.raises(UserError, match="only the ResNet-18 U-Net"):
        prepared_segmenter(build_segmenter({**cfg, "arch": "lraspp"}))

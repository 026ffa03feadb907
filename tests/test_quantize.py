"""``imaginenav train quantize``: an int8 Where2Imagine run (fbgemm) from a float32 one, on a tiny trained model:
it is a run folder --w2i takes, close to the float32 model and not the same computation, batch-size invariant (the
agent's feature cache relies on it), reproducible to the byte, and every bad input is one line."""

import json
import shutil

import numpy as np
import pytest
import test_data_helpers as h
import torch
from test_train_w2i import pairs, trajectories, uninterrupted  # noqa: F401 (module fixtures: a tiny trained run)

from imaginenav_data.errors import UserError
from imaginenav_train.inference import Where2ImaginePredictor
from imaginenav_train.int8 import CALIBRATION_FILE
from imaginenav_train.where2imagine import load_pair_data

pytestmark = pytest.mark.skipif("fbgemm" not in torch.backends.quantized.supported_engines,
                                reason="no fbgemm int8 kernels in this torch build")

QUICK = ["--calibration-images", "16", "--val-images", "8", "--no-progress"]


@pytest.fixture(scope="module")
def quantized(uninterrupted):  # noqa: F811
    out = uninterrupted.parent / "run-int8"
    r = h.run_cli("train", "quantize", uninterrupted, "--out", out, *QUICK)
    assert r.exit_code == 0, r.output
    assert "int8 vs float32 on 8 val images" in r.output
    return out


def _val_images(pairs, n=14):  # noqa: F811
    data = load_pair_data(pairs)
    return np.stack([data.val.rgb(i % len(data.val)) for i in range(n)])


def test_int8_run_is_a_run_folder_close_to_float32(quantized, uninterrupted, pairs):  # noqa: F811
    assert (quantized / "best.safetensors").read_bytes() == (uninterrupted / "best.safetensors").read_bytes()
    meta = json.loads((quantized / "best.json").read_text())
    q = meta["config"]["quantization"]
    assert meta["config"]["precision"] == "int8" and q["engine"] == "fbgemm" and q["calibration"]["images"] == 16
    card = json.loads((quantized / "card.json").read_text())
    assert card["artifact"] == "where2imagine-int8" and card["compared_with_fp32"]["val_images"] == 8
    assert card["privileged"] == []

    fp32 = Where2ImaginePredictor.from_checkpoint(uninterrupted)
    int8 = Where2ImaginePredictor.from_checkpoint(quantized)
    assert int8.precision == "int8" and fp32.precision == "fp32"
    assert any(".quantized." in type(m).__module__ for m in int8._int8.modules())  # int8 conv modules
    rgb = _val_images(pairs)
    f32, f8 = fp32.embed(rgb), int8.embed(rgb)
    cos = (f32 * f8).sum(1) / (np.linalg.norm(f32, axis=1) * np.linalg.norm(f8, axis=1))
    assert cos.min() > 0.98, cos
    assert not np.array_equal(f32, f8)  # a different computation, not the float32 one renamed
    p32, p8 = fp32.predict(rgb), int8.predict(rgb)
    std = np.asarray(fp32.target_std)
    assert (np.abs(p8 - p32).mean(0) < 0.1 * std).all(), (np.abs(p8 - p32).mean(0), std)


def test_int8_features_do_not_depend_on_the_batch(quantized, pairs):  # noqa: F811
    """The feature cache takes an image's features from any batch of two or more: int8 must agree to the bit."""
    int8 = Where2ImaginePredictor.from_checkpoint(quantized)
    rgb = _val_images(pairs)
    whole = int8.embed(rgb)
    for lo, hi in ((0, 1), (0, 2), (3, 9), (5, 14)):
        assert np.array_equal(int8.embed(rgb[lo:hi]), whole[lo:hi])
    int8.enable_cache()
    assert int8.prefetch(rgb[:8]) == 8
    assert np.array_equal(int8.embed(rgb[2:8]), whole[2:8])


def test_the_same_command_gives_the_same_bytes(quantized, uninterrupted, tmp_path):  # noqa: F811
    again = tmp_path / "again"
    r = h.run_cli("train", "quantize", uninterrupted, "--out", again, *QUICK)
    assert r.exit_code == 0, r.output
    for name in ("best.safetensors", "best.json", CALIBRATION_FILE):
        assert (again / name).read_bytes() == (quantized / name).read_bytes(), name


def test_eval_takes_an_int8_run(quantized, tmp_path):
    out = tmp_path / "eval"
    r = h.run_cli("eval", "--agent", "imaginenav", "--imagination", "where2imagine", "--w2i", quantized,
                  "--nvs", "oracle", "--controller", "oracle", "--split", "grid-val", "--limit", "1", "--size", "64",
                  "--max-steps", "20", "--maps", "0", "--no-progress", "--out", out)
    assert r.exit_code == 0, r.output
    cfg = json.loads((out / "config.json").read_text())
    assert str(quantized) in json.dumps(cfg)
    assert json.loads((out / "summary.json").read_text())["w2i_precision"] == "int8"
    assert "Where2Imagine: int8" in (out / "summary.md").read_text()


def test_bad_input_is_one_line(quantized, uninterrupted, pairs, tmp_path):  # noqa: F811
    def fails(*args, needle):
        r = h.run_cli("train", "quantize", *QUICK, *args)
        assert r.exit_code != 0 and needle in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1, r.output

    fails(tmp_path / "nope", "--out", tmp_path / "o1", needle="not a checkpoint")
    fails(quantized, "--out", tmp_path / "o2", needle="already int8")
    fails(uninterrupted, "--out", quantized, needle="already exists")
    assert (quantized / "best.json").is_file()  # untouched
    fails(uninterrupted, "--out", tmp_path / "o3", "--calibration-images", "4", needle="at least 8")
    assert not (tmp_path / "o3").exists()

    # the run's training data is gone: name it, ask for --data
    moved = tmp_path / "run-copy"
    shutil.copytree(uninterrupted, moved)
    meta = json.loads((moved / "best.json").read_text())
    meta["config"]["data"] = meta["config"]["data_abs"] = str(tmp_path / "gone-pairs")
    (moved / "best.json").write_text(json.dumps(meta))
    fails(moved, "--out", tmp_path / "o4", needle="training pairs are gone")
    r = h.run_cli("train", "quantize", moved, "--out", tmp_path / "o4", "--data", pairs, *QUICK)
    assert r.exit_code == 0, r.output

    calibration_is_checked_at_load(quantized, tmp_path, Where2ImaginePredictor.from_checkpoint)


def calibration_is_checked_at_load(quantized, tmp_path, load):
    """An int8 run whose calibration file is altered or missing is refused by name by ``load(folder, device=...)``,
    and so is a device other than the CPU (shared by both int8 models' tests)."""
    broken = tmp_path / "broken"
    shutil.copytree(quantized, broken)
    cal = broken / CALIBRATION_FILE
    data = bytearray(cal.read_bytes())
    data[-1] ^= 1
    cal.write_bytes(bytes(data))
    with pytest.raises(UserError, match="altered or replaced"):
        load(broken)
    cal.unlink()
    with pytest.raises(UserError, match="missing"):
        load(broken)
    with pytest.raises(UserError, match="CPU only"):
        load(quantized, device="cuda")

"""``imaginenav train quantize``: post-training int8 quantization of a Where2Imagine run for the CPU.

The agent's planning cycle on a CPU is mostly ResNet-18 convolutions (the six panorama views, the
imagined views the planner compares with its memory, the memory's frames). Static int8 quantization
(PyTorch's eager mode on torchvision's quantizable ResNet-18 layout, built by :mod:`imaginenav_train.resnet`,
the ``fbgemm`` x86 kernels: per-channel int8 weights, int8 activations whose ranges are calibrated on the
run's own training images) runs that
backbone about twice as fast on one core; the head (``fc``) stays float32.

A quantized run is a run folder like any other (``--w2i`` takes it everywhere): the float32 weights
unchanged (``best.safetensors``, the same bytes as the source run's), ``best.json`` whose config says
``"precision": "int8"`` and names the calibration file with its SHA-256, ``int8_calibration.safetensors``
(the activation observers' statistics: the quantized model is rebuilt from weights + statistics at
load, so loading is deterministic and nothing is unpickled) and ``card.json`` (how it was made and how
far its outputs are from the float32 model's on the validation split).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError
from imaginenav_train.int8 import (
    CALIBRATION_FILE,
    ENGINE,
    check_engine,
    convert,
    observer_state,
    prepared_backbone,
    sha256_file,
)


def _check_counts(images: int, val_images: int) -> None:
    if images < 8:
        raise UserError(f"--calibration-images {images}: at least 8 (256 is the default)")
    if val_images < 0:
        raise UserError(f"--val-images {val_images}: must be 0 or more")


def _calibration_images(data, n: int, seed: int) -> tuple[np.ndarray, list[int]]:
    rng = np.random.default_rng(seed)
    n = min(int(n), len(data.train))
    idx = sorted(int(i) for i in rng.choice(len(data.train), size=n, replace=False))
    return np.stack([data.train.rgb(i) for i in idx]), idx


def _compare(fp32, int8_model, val: np.ndarray, targets: np.ndarray, batch: int = 6) -> dict:
    """How far the int8 outputs are from float32 ones on the validation images (the agent's batch of 6)."""
    import torch

    from imaginenav_train.inference import resize_batch, to_tensor

    feats32, feats8 = [], []
    t32 = t8 = 0.0
    with torch.inference_mode():
        for i in range(0, len(val), batch):
            small = resize_batch(val[i:i + batch], fp32.input_size)
            t0 = time.perf_counter()
            feats32.append(fp32._encode(small).cpu())
            t1 = time.perf_counter()
            feats8.append(int8_model(to_tensor(small, fp32.image_mean, fp32.image_std)).float())
            t8 += time.perf_counter() - t1
            t32 += t1 - t0
        f32, f8 = torch.cat(feats32), torch.cat(feats8)
        o32 = fp32.decode_head(fp32.model.fc(f32).numpy())
        o8 = fp32.decode_head(fp32.model.fc(f8).numpy())
    cos = torch.nn.functional.cosine_similarity(f32, f8).numpy().astype(np.float64)
    d = np.abs(o8 - o32)
    names = ("dx", "dy", "dtheta")
    mae32, mae8 = np.abs(o32 - targets).mean(0), np.abs(o8 - targets).mean(0)
    batches = -(-len(val) // batch)
    return {
        "val_images": int(len(val)),
        "feature_cosine_min": float(cos.min()), "feature_cosine_median": float(np.median(cos)),
        "abs_diff_mean": dict(zip(names, map(float, d.mean(0)))),
        "abs_diff_max": dict(zip(names, map(float, d.max(0)))),
        "val_mae_fp32": dict(zip(names, map(float, mae32))),
        "val_mae_int8": dict(zip(names, map(float, mae8))),
        "units": {"dx": "m", "dy": "m", "dtheta": "rad"},
        "backbone_ms_per_6_views": {"fp32": 1e3 * t32 / batches, "int8": 1e3 * t8 / batches,
                                    "note": "measured once while quantizing, threads as set; "
                                            "`imaginenav bench agent --w2i RUN` times the agent's cycle"},
    }


def quantize_where2imagine(run, out, *, data=None, images: int = 256, seed: int = 0, val_images: int = 512,
                           overwrite: bool = False, progress: bool = True) -> dict:
    """Quantize the Where2Imagine run ``run`` into the run folder ``out`` (see the module doc); the card."""
    import torch
    from tqdm import tqdm

    from imaginenav_train.checkpoints import load_checkpoint, read_checkpoint_meta
    from imaginenav_train.inference import Where2ImaginePredictor, resize_batch, to_tensor
    from imaginenav_train.where2imagine import load_pair_data

    _check_counts(images, val_images)
    weights, meta = read_checkpoint_meta(run, kind="where2imagine")
    config = dict(meta["config"])
    if config.get("precision", "fp32") != "fp32":
        raise UserError(f"{weights.with_suffix('.json')}: already {config['precision']} (quantize the float32 run)")
    check_engine(ENGINE)
    model, _ = load_checkpoint(run, kind="where2imagine")
    if data is None:
        data = config.get("data_abs") or config.get("data")
        if not data:
            raise UserError(f"{weights.with_suffix('.json')}: names no training data; give --data PAIRS")
        if not Path(data).exists():
            raise UserError(f"{data}: the run's training pairs are gone; give --data PAIRS (images like its own)")
    pairs = load_pair_data(data)
    fp32 = Where2ImaginePredictor(model, config)
    size = fp32.input_size
    cal, idx = _calibration_images(pairs, images, seed)
    threads = torch.get_num_threads()
    prepared = prepared_backbone(model)
    with torch.inference_mode():
        bar = tqdm(total=len(cal), desc="int8 calibration", unit="img", disable=not progress, dynamic_ncols=True)
        for i in range(0, len(cal), 32):  # fixed batches in a fixed order: the statistics are reproducible
            prepared(to_tensor(resize_batch(cal[i:i + 32], size), fp32.image_mean, fp32.image_std))
            bar.update(len(cal[i:i + 32]))
        bar.close()
    state = observer_state(prepared)
    int8_model = convert(prepared)
    nval = min(int(val_images), len(pairs.val))
    val = np.stack([pairs.val.rgb(i) for i in range(nval)]) if nval else None
    cmp = _compare(fp32, int8_model, val, pairs.val.targets[:nval].astype(np.float64)) if nval else None

    scheme = ("torch.ao eager-mode static quantization of torchvision's quantizable ResNet-18 (conv+BN+ReLU fused), "
              "the engine's default qconfig (per-channel int8 weights, histogram-calibrated int8 activations); "
              "fc stays float32")
    return _write_int8_run(out, overwrite, run, weights, meta, config, state, scheme=scheme, kind="where2imagine",
                           calibration={"images": len(idx), "seed": int(seed), "split": "train",
                                        "data": str(pairs.path), "data_card_sha256": pairs.card_digest},
                           inputs=[weights.parent, pairs.path], threads=threads, compared=cmp,
                           check=Where2ImaginePredictor.from_checkpoint)


def _write_int8_run(out, overwrite, run, weights, meta, config, state, *, scheme: str, kind: str, calibration: dict,
                    inputs, threads: int, compared, check) -> dict:
    """The int8 run folder (atomically): the observers' statistics, the float32 weights as they were (same bytes:
    the int8 model is rebuilt from them + the statistics), best.json saying precision int8 with the calibration's
    SHA-256, card.json; ``check(folder)`` must load it, or nothing is written. Returns the card."""
    import torch
    from safetensors.torch import save_file

    from imaginenav_data.cards import atomic_output_dir, make_card, write_json
    from imaginenav_train.checkpoints import CKPT_FORMAT

    with atomic_output_dir(out, overwrite=overwrite, inputs=inputs) as tmp:
        cal_path = tmp / CALIBRATION_FILE
        save_file(state, str(cal_path), metadata={"imaginenav": json.dumps(
            {"format": CKPT_FORMAT, "kind": f"{kind}-int8-calibration"}, sort_keys=True)})
        qconf = {"engine": ENGINE, "scheme": scheme, "torch": torch.__version__,
                 "calibration": {"file": CALIBRATION_FILE, "sha256": sha256_file(cal_path),
                                 "bytes": cal_path.stat().st_size, **calibration},
                 "source": {"run": str(Path(run)), "weights": str(weights), "sha256": meta["weights"]["sha256"]}}
        config = {**config, "precision": "int8", "quantization": qconf}
        dst = tmp / "best.safetensors"
        dst.write_bytes(weights.read_bytes())
        write_json(tmp / "best.json", {"format": CKPT_FORMAT, "kind": kind,
                                       "weights": {"file": dst.name, "sha256": meta["weights"]["sha256"],
                                                   "bytes": meta["weights"]["bytes"]}, "config": config})
        card = make_card(f"{kind}-int8", config, source_run=str(Path(run)), threads=threads,
                         compared_with_fp32=compared, privileged=[])
        write_json(tmp / "card.json", card)
        check(tmp)
    return card


def _compare_segmenters(fp32, int8, data, classes, batch: int = 6) -> dict:
    """int8 against float32 on the validation frames (at the network's input size): where their labels agree,
    the goal categories' mean IoU of each, and the network's time for the agent's batch of 6 (one pass each)."""
    import torch

    from imaginenav_data.frames import IGNORE_INDEX
    from imaginenav_train.perception import _batch, confusion, iou_from_confusion, mean_goal_iou

    k = len(classes)
    cm32 = np.zeros((k, k), np.int64)
    cm8 = np.zeros((k, k), np.int64)
    agree = total = 0
    t32 = t8 = 0.0
    n = len(data)
    with torch.inference_mode():
        for i in range(0, n, batch):
            rt, dt, _ = _batch(data, np.arange(i, min(i + batch, n)), "cpu")
            h, w = rt.shape[-2:]
            t0 = time.perf_counter()
            a = fp32._logits(rt, dt, h, w).max(1).indices.numpy()
            t1 = time.perf_counter()
            b = int8._logits(rt, dt, h, w).max(1).indices.numpy()
            t8 += time.perf_counter() - t1
            t32 += t1 - t0
            lab = data.label[i:i + batch]
            cm32 += confusion(a, lab, k, IGNORE_INDEX)
            cm8 += confusion(b, lab, k, IGNORE_INDEX)
            agree += int((a == b).sum())
            total += a.size
    batches = -(-n // batch)
    return {
        "val_frames": int(n), "label_agreement": agree / max(total, 1),
        "val_goal_miou_fp32": mean_goal_iou(iou_from_confusion(cm32), classes),
        "val_goal_miou_int8": mean_goal_iou(iou_from_confusion(cm8), classes),
        "network_ms_per_6_frames": {"fp32": 1e3 * t32 / batches, "int8": 1e3 * t8 / batches,
                                    "note": "measured once while quantizing (threads as set), the first call's "
                                            "graph build included; `imaginenav bench agent` times the agent"},
    }


def quantize_perception(run, out, *, data=None, images: int = 256, seed: int = 0, val_images: int = 512,
                        overwrite: bool = False, progress: bool = True) -> dict:
    """Quantize the perception run ``run`` (a ResNet-18 U-Net) into the run folder ``out``; the card. The same
    scheme as :func:`quantize_where2imagine`: the float32 weights unchanged plus the activation observers'
    statistics, calibrated on a seeded sample of the run's own training frames (its houses, not its val ones)."""
    import torch
    from tqdm import tqdm

    from imaginenav_train.checkpoints import load_checkpoint, read_checkpoint_meta
    from imaginenav_train.perception import (
        SegmenterRunner,
        _batch,
        house_split,
        int8_segmenter,
        load_frames,
        prepared_segmenter,
    )

    _check_counts(images, val_images)
    weights, meta = read_checkpoint_meta(run, kind="perception")
    config = dict(meta["config"])
    where = weights.with_suffix(".json")
    if config.get("precision", "fp32") != "fp32":
        raise UserError(f"{where}: already {config['precision']} (quantize the float32 run)")
    if config.get("arch") != "unet-r18":
        raise UserError(f"{where}: arch {config.get('arch')!r} has no int8 path (LR-ASPP's hard-swish and "
                        "squeeze-excitation blocks); quantize an --arch unet-r18 run")
    check_engine(ENGINE)
    model, _ = load_checkpoint(run, kind="perception")
    if data is None:
        data = (config.get("data") or {}).get("path")
        if not data:
            raise UserError(f"{where}: names no training frames; give --data FRAMES")
        if not Path(data).exists():
            raise UserError(f"{data}: the run's training frames are gone; give --data FRAMES (frames like its own)")
    frames = load_frames(data, int(config["input_size"]), config.get("inputs") == "rgbd", progress=progress)
    if list(frames.classes) != list(config["classes"]):
        raise UserError(f"{data}: its class list differs from the run's ({where.name})")
    tr = config.get("train") or {}
    tr_idx, va_idx, _ = house_split(frames.scene_ids, float(tr.get("val_fraction", 0.1)), int(tr.get("seed", 0)))
    rng = np.random.default_rng(seed)
    idx = np.sort(rng.choice(tr_idx, size=min(int(images), len(tr_idx)), replace=False))
    threads = torch.get_num_threads()
    prepared = prepared_segmenter(model)
    with torch.inference_mode():
        bar = tqdm(total=len(idx), desc="int8 calibration", unit="frame", disable=not progress, dynamic_ncols=True)
        for i in range(0, len(idx), 32):  # fixed batches in a fixed order: the statistics are reproducible
            b = idx[i:i + 32]
            prepared(*_batch(frames, b, "cpu")[:2])
            bar.update(len(b))
        bar.close()
    state = observer_state(prepared)
    int8_model = int8_segmenter(model, state)  # the float32 model stays as it is (the encoder is a copy)
    nval = min(int(val_images), len(va_idx))
    cmp = (_compare_segmenters(SegmenterRunner(model, config), SegmenterRunner(int8_model, config),
                               frames.subset(va_idx[:nval]), list(config["classes"])) if nval else None)

    scheme = ("torch.ao eager-mode static quantization of the ResNet-18 U-Net (torchvision's quantizable ResNet-18 "
              "encoder; conv+BN+ReLU fused in encoder and decoder; one FloatFunctional per skip concatenation; "
              "bilinear upsampling on int8), the engine's default qconfig (per-channel int8 weights, "
              "histogram-calibrated int8 activations); input normalisation and the last upsampling float32")
    return _write_int8_run(out, overwrite, run, weights, meta, config, state, scheme=scheme, kind="perception",
                           calibration={"images": int(len(idx)), "seed": int(seed), "split": "train",
                                        "data": str(data), "data_card_sha256": frames.source.get("card_sha256")},
                           inputs=[weights.parent, Path(data)], threads=threads, compared=cmp,
                           check=SegmenterRunner.from_checkpoint)

"""The perception segmenter: RGB (optionally + depth) -> per-pixel class, trained from scratch on simulator frames.

Data: a labelled frames dataset (``imaginenav collect-frames``, :mod:`imaginenav_data.frames`); the
class list travels in the dataset's footer and into the checkpoint, so the agent side can check
it against its categories. Frames are split by house (:func:`imaginenav_data.pairs.split_scenes`).

Networks (``arch``), both from scratch (``weights=None``, no download ever):

* ``lraspp`` (default) — torchvision's LR-ASPP MobileNetV3-Large (3.2 M parameters);
* ``unet-r18`` — a U-Net on a ResNet-18 encoder (12.3 M parameters), decoder at every scale
  down to 1/2 resolution.

Measured on one busy CPU core (torch 2.11, batch 16, 64x64, see docs/perception.md): LR-ASPP trains at
~39 samples/s and infers ~173 images/s, the U-Net ~21 and ~69 — LR-ASPP is the default because the
agent runs it every step and on six imagined views per planning cycle.

Inputs: RGB scaled to [0, 1] then standardised with fixed per-channel statistics, optionally
depth (z-depth clipped to 0.5-5 m, scaled to [0, 1]; 0 at warp holes) as a fourth channel; images
are area-resized to ``input_size``. Output: logits over the classes at the input size
(:class:`SegmenterRunner` resizes them back to the frame's size). Loss: cross-entropy with
``IGNORE_INDEX`` pixels ignored and (default) class weights ``(f_c / f_median) ** -0.5`` clipped
to [0.2, 10] from the training pixels' class frequencies. Augmentation: horizontal flips and
brightness / contrast jitter. AdamW, linear warm-up then cosine decay per step, seeded data order,
resumable after an interruption (:class:`imaginenav_train.runs.RunDir`).

This module imports ``imaginenav_data`` and the shared training plumbing, never the simulator.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import time
from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError, first_line

KIND = "perception"
ARCHS = ("lraspp", "unet-r18")
INPUTS = ("rgb", "rgbd")
DEPTH_MIN, DEPTH_MAX = 0.5, 5.0
RGB_MEAN = (0.5, 0.5, 0.5)
RGB_STD = (0.25, 0.25, 0.25)
GOAL_CATEGORIES = ("chair", "bed", "plant", "toilet", "tv_monitor", "sofa")  # the ObjectNav targets (checked
# against the dataset's class list; the simulator's own tuple lives in imaginenav_eval.sim.objects)


# ------------------------------------------------------------------ model


def build_segmenter(config: dict):
    """The segmentation network for a config (the checkpoint loader's builder for kind ``perception``)."""
    import torch
    from torch import nn
    from torch.nn import functional as F

    arch = config.get("arch", "lraspp")
    classes = config.get("classes")
    if not (isinstance(classes, list) and len(classes) >= 2):
        raise UserError("'classes' must list at least 2 class names")
    k = len(classes)
    inputs = config.get("inputs", "rgb")
    if inputs not in INPUTS:
        raise UserError(f"inputs {inputs!r}: choose {' or '.join(INPUTS)}")
    in_ch = 4 if inputs == "rgbd" else 3
    size = int(config.get("input_size", 64))
    if not 16 <= size <= 512:
        raise UserError(f"input_size {size}: choose 16..512 pixels")

    if arch == "lraspp":
        from torchvision.models.segmentation import lraspp_mobilenet_v3_large

        net = lraspp_mobilenet_v3_large(weights=None, weights_backbone=None, num_classes=k)
        # torchvision's MobileNetV3 keeps batch-norm running statistics with momentum 0.01, made for
        # ImageNet-length runs; in a CPU-sized run of a few hundred steps they lag the weights so far
        # that the eval-mode model predicted one class for the first epochs (measured: val pixel accuracy
        # stuck at the wall share for 5 of 8 epochs while the train loss fell). PyTorch's default, 0.1:
        for m in net.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.momentum = 0.1
        if in_ch != 3:
            old = net.backbone["0"][0]
            net.backbone["0"][0] = nn.Conv2d(in_ch, old.out_channels, old.kernel_size, old.stride, old.padding,
                                             bias=False)
    elif arch == "unet-r18":
        from imaginenav_train.resnet import resnet18  # torchvision's ResNet-18, without importing torchvision

        r = resnet18()
        if in_ch != 3:
            r.conv1 = nn.Conv2d(in_ch, 64, 7, 2, 3, bias=False)

        def block(i, o):
            return nn.Sequential(nn.Conv2d(i, o, 3, padding=1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True))

        class UNetR18(nn.Module):
            def __init__(self):
                super().__init__()
                self.stem = nn.Sequential(r.conv1, r.bn1, r.relu)
                self.pool = r.maxpool
                self.l1, self.l2, self.l3, self.l4 = r.layer1, r.layer2, r.layer3, r.layer4
                self.d4, self.d3 = block(512 + 256, 128), block(128 + 128, 64)
                self.d2, self.d1 = block(64 + 64, 64), block(64 + 64, 32)
                self.head = nn.Conv2d(32, k, 1)

            def forward(self, x):
                x0 = self.stem(x)
                x1 = self.l1(self.pool(x0))
                x2 = self.l2(x1)
                x3 = self.l3(x2)
                x4 = self.l4(x3)

                def up(a, b):
                    return torch.cat([F.interpolate(a, size=b.shape[-2:], mode="bilinear", align_corners=False), b], 1)

                y = self.d1(up(self.d2(up(self.d3(up(self.d4(up(x4, x3)), x2)), x1)), x0))
                return {"out": F.interpolate(self.head(y), size=x.shape[-2:], mode="bilinear", align_corners=False)}

        net = UNetR18()
    else:
        raise UserError(f"arch {arch!r}: choose {' or '.join(ARCHS)}")

    class Segmenter(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net
            self.register_buffer("mean", torch.tensor(RGB_MEAN).view(1, 3, 1, 1), persistent=False)
            self.register_buffer("std", torch.tensor(RGB_STD).view(1, 3, 1, 1), persistent=False)
            self.in_channels, self.num_classes, self.input_size = in_ch, k, size

        def forward(self, rgb, depth=None):
            """rgb (B, 3, S, S) uint8 or float in [0, 1]; depth (B, 1, S, S) uint8 (0-255 = 0.5-5 m) or float in
            [0, 1] when the model takes depth. Returns logits (B, K, S, S)."""
            return self.net(network_input(rgb, depth, self.mean, self.std, self.in_channels))["out"]

    return Segmenter()


def network_input(rgb, depth, mean, std, in_channels: int):
    """The segmenter's input tensor: RGB scaled to [0, 1] and standardised, depth appended as a fourth channel
    when the model takes it (the float32 and the int8 segmenter share it)."""
    import torch

    x = rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()
    x = (x - mean) / std
    if in_channels == 4:
        if depth is None:
            raise ValueError("this segmenter takes depth as well as RGB")
        d = depth.float() / 255.0 if depth.dtype == torch.uint8 else depth.float()
        x = torch.cat([x, d], 1)
    return x


# ------------------------------------------------------------------ inputs


def preprocess(rgb, depth, size: int):
    """Frames -> network inputs at ``size``: rgb (N, H, W, 3) uint8 -> (N, S, S, 3) uint8 (area resize); depth
    (N, H, W) metres or None -> (N, S, S) uint8, 0.5-5 m as 0-255 (0 where unknown: warp holes)."""
    import cv2

    rgb = np.asarray(rgb)
    single = rgb.ndim == 3
    if single:
        rgb = rgb[None]
        depth = None if depth is None else np.asarray(depth)[None]
    n, h, w = rgb.shape[:3]
    r_out = np.empty((n, size, size, 3), np.uint8)
    d_out = None if depth is None else np.empty((n, size, size), np.uint8)
    for i in range(n):
        r_out[i] = rgb[i] if (h, w) == (size, size) else cv2.resize(rgb[i], (size, size), interpolation=cv2.INTER_AREA)
        if depth is not None:
            d = np.nan_to_num(np.asarray(depth[i], np.float32), nan=0.0, posinf=DEPTH_MAX, neginf=0.0)
            q = np.where(d > 0, (np.clip(d, DEPTH_MIN, DEPTH_MAX) - DEPTH_MIN) / (DEPTH_MAX - DEPTH_MIN), 0.0)
            q = q.astype(np.float32)
            if (h, w) != (size, size):
                q = cv2.resize(q, (size, size), interpolation=cv2.INTER_AREA)
            d_out[i] = np.rint(q * 255.0).clip(0, 255).astype(np.uint8)
    if single:
        return r_out[0], (None if d_out is None else d_out[0])
    return r_out, d_out


def resize_labels(label, size: int) -> np.ndarray:
    """(N, H, W) uint8 label maps -> (N, S, S) by nearest neighbour."""
    import cv2

    lab = np.asarray(label, np.uint8)
    if lab.shape[1:] == (size, size):
        return lab
    return np.stack([cv2.resize(x, (size, size), interpolation=cv2.INTER_NEAREST) for x in lab])


# ------------------------------------------------------------------ data


@dataclasses.dataclass
class FrameData:
    rgb: np.ndarray  # (N, S, S, 3) uint8
    depth: np.ndarray | None  # (N, S, S) uint8 or None
    label: np.ndarray  # (N, S, S) uint8, IGNORE_INDEX = no label
    scene_ids: list
    sources: list
    classes: list
    source: dict  # where it came from (for the config)

    def subset(self, idx) -> "FrameData":
        idx = np.asarray(idx, np.int64)
        return FrameData(self.rgb[idx], None if self.depth is None else self.depth[idx], self.label[idx],
                         [self.scene_ids[i] for i in idx], [self.sources[i] for i in idx], self.classes, self.source)

    def __len__(self) -> int:
        return len(self.label)


def load_frames(path, size: int, with_depth: bool, progress: bool = False) -> FrameData:
    """A frames dataset, decoded and resized to ``size`` into memory."""
    from tqdm import tqdm

    from imaginenav_data import encoding
    from imaginenav_data.frames import decode_grey_png, read_frame_table, read_frames_meta

    meta = read_frames_meta(path)
    f = meta["file"]
    if meta["num_frames"] == 0:
        raise UserError(f"{f}: the dataset holds no frames")
    cols = ["scene_id", "source", "height", "width", "rgb", "semantic"] + (["depth"] if with_depth else [])
    t = read_frame_table(f, columns=cols)
    n = t.num_rows
    rgb = np.empty((n, size, size, 3), np.uint8)
    depth = np.empty((n, size, size), np.uint8) if with_depth else None
    label = np.empty((n, size, size), np.uint8)
    hs, ws = t.column("height").to_numpy(), t.column("width").to_numpy()
    rgb_c, sem_c = t.column("rgb"), t.column("semantic")
    dep_c = t.column("depth") if with_depth else None
    for i in tqdm(range(n), desc="load frames", unit="frame", disable=not progress):
        try:
            im = encoding.decode_png_rgb(rgb_c[i].as_py())
            lab = decode_grey_png(sem_c[i].as_py(), np.uint8)
            d = encoding.decode_depth(dep_c[i].as_py(), int(hs[i]), int(ws[i])) if with_depth else None
        except encoding.DecodeError as exc:
            raise UserError(f"{f}: frame {i}: {exc}") from None
        if im.shape[:2] != lab.shape or im.shape[:2] != (hs[i], ws[i]):
            raise UserError(f"{f}: frame {i}: image {im.shape[1]}x{im.shape[0]} and label map "
                            f"{lab.shape[1]}x{lab.shape[0]} differ")
        r, dd = preprocess(im, d, size)
        rgb[i] = r
        if with_depth:
            depth[i] = dd
        label[i] = resize_labels(lab[None], size)[0]
    card = Path(f).parent / "card.json"
    digest = hashlib.sha256(card.read_bytes()).hexdigest() if card.is_file() else None
    src = {"path": str(path), "frames": n, "card_sha256": digest, "format": meta["meta"].get("source")}
    return FrameData(rgb, depth, label, t.column("scene_id").to_pylist(), t.column("source").to_pylist(),
                     list(meta["classes"]), src)


def class_weights(label: np.ndarray, k: int, ignore: int) -> np.ndarray:
    """``(f_c / median f) ** -0.5`` over the classes present, clipped to [0.2, 10]; 0 for absent classes."""
    counts = np.bincount(label[label != ignore].ravel(), minlength=k)[:k].astype(np.float64)
    present = counts > 0
    w = np.zeros(k)
    if present.any():
        f = counts / counts.sum()
        med = np.median(f[present])
        w[present] = np.clip((f[present] / med) ** -0.5, 0.2, 10.0)
    return w.astype(np.float32)


# ------------------------------------------------------------------ metrics


def confusion(pred: np.ndarray, label: np.ndarray, k: int, ignore: int) -> np.ndarray:
    """(K, K) int64 counts, rows = truth, columns = prediction, over non-ignored pixels."""
    m = label != ignore
    t = label[m].astype(np.int64)
    p = pred[m].astype(np.int64)
    return np.bincount(t * k + p, minlength=k * k).reshape(k, k)


def iou_from_confusion(cm: np.ndarray) -> np.ndarray:
    """Per-class IoU (NaN where the class is neither in the truth nor predicted)."""
    tp = np.diag(cm).astype(np.float64)
    union = cm.sum(0) + cm.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / union, np.nan)


def goal_indices(classes) -> list[int]:
    missing = [c for c in GOAL_CATEGORIES if c not in classes]
    if missing:
        raise UserError(f"the class list lacks the ObjectNav categories {', '.join(missing)}")
    return [list(classes).index(c) for c in GOAL_CATEGORIES]


def mean_goal_iou(iou: np.ndarray, classes) -> float:
    vals = iou[goal_indices(classes)]
    return float(np.nanmean(vals)) if np.isfinite(vals).any() else math.nan


# ------------------------------------------------------------------ the runner the agent / eval use


class SegmenterRunner:
    """A trained segmenter for frames of any size.

        seg = SegmenterRunner.from_checkpoint("runs/perception")
        probs = seg.probabilities(rgb, depth)   # (B, K, H, W) float32 softmax at the frames' size
        labels, confidence = seg.predict(rgb, depth)   # (B, H, W) int64 argmax and its probability

    ``rgb`` (H, W, 3) or (B, H, W, 3) uint8; ``depth`` (H, W) / (B, H, W) metres (only read when the model takes
    depth). One forward pass per call (batch the six imagined views together)."""

    def __init__(self, model, config: dict, device="cpu"):
        import torch

        self.torch = torch
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.config = dict(config)
        self.classes = list(config["classes"])
        self.input_size = int(config["input_size"])
        self.uses_depth = config.get("inputs") == "rgbd"
        self._frozen = None  # the CPU inference graph (:meth:`_net`), built at the first call
        self.graph = "eager"  # what ran the last call: "frozen" (TorchScript, batch norm folded) or "eager"

    def _net(self, rt, dt):
        """The network for an inference call, called as ``net(rgb, depth)``. On the CPU: the model traced and
        frozen once (TorchScript: batch norm folded into the convolutions, no per-module Python), ~1.6-1.9x faster
        for the agent's batches of 1 and 6 at 64 px; the logits agree with the eager model's to ~1e-5. Elsewhere,
        or where tracing fails, the eager model."""
        if self.device.type != "cpu" or self._frozen is False:
            return self.model
        if self._frozen is None:
            import warnings

            torch = self.torch
            model = self.model

            class _Rgb(torch.nn.Module):  # a tensor-only signature for tracing an RGB model
                def __init__(self):
                    super().__init__()
                    self.m = model

                def forward(self, rgb):
                    return self.m(rgb)

            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    if self.uses_depth:
                        traced = torch.jit.trace(model.eval(), (rt, dt), check_trace=False)
                    else:
                        traced = torch.jit.trace(_Rgb().eval(), (rt,), check_trace=False)
                    frozen = torch.jit.freeze(traced)
            except Exception:  # pragma: no cover - an architecture TorchScript cannot trace: stay eager
                self._frozen = False
                return self.model
            self._frozen = frozen if self.uses_depth else (lambda r, d: frozen(r))
        return self._frozen

    @classmethod
    def from_checkpoint(cls, path, device="cpu") -> "SegmenterRunner":
        from imaginenav_train.checkpoints import load_checkpoint, read_checkpoint_meta

        weights, meta = read_checkpoint_meta(path, kind=KIND)
        if meta["config"].get("precision", "fp32") == "int8":  # `train quantize`'s run: weights + statistics
            from imaginenav_train.int8 import load_calibration

            if str(device) != "cpu":
                raise UserError(f"{path}: an int8 perception run is CPU only; use the float32 run on {device}")
            model, config = load_checkpoint(path, kind=KIND)
            state, cal = load_calibration(weights, config)
            return cls(int8_segmenter(model, state, where=str(cal)), config)
        model, config = load_checkpoint(path, kind=KIND, device=device)
        return cls(model, config, device=device)

    def probabilities(self, rgb, depth=None):
        rt, dt, h, w, single = self._inputs(rgb, depth)
        with self.torch.inference_mode():
            p = self._softmax(rt, dt, h, w)
        p = p.cpu().numpy()
        return p[0] if single else p

    def _inputs(self, rgb, depth):
        rgb = np.asarray(rgb)
        single = rgb.ndim == 3
        if single:
            rgb = rgb[None]
            depth = None if depth is None else np.asarray(depth)[None]
        if self.uses_depth and depth is None:
            raise ValueError("this segmenter takes depth as well as RGB")
        r, d = preprocess(rgb, depth if self.uses_depth else None, self.input_size)
        rt = self.torch.from_numpy(np.ascontiguousarray(r)).to(self.device).permute(0, 3, 1, 2)
        dt = None if d is None else self.torch.from_numpy(d).to(self.device)[:, None]
        return rt, dt, rgb.shape[1], rgb.shape[2], single

    def _logits(self, rt, dt, h, w):
        """(B, K, h, w) logits at the frames' size (bilinear from the network's)."""
        net = self._net(rt, dt)
        self.graph = "eager" if net is self.model else "frozen"
        logits = net(rt, dt).float()
        if logits.shape[-2:] != (h, w):
            logits = self.torch.nn.functional.interpolate(logits, size=(h, w), mode="bilinear", align_corners=False)
        return logits

    def _softmax(self, rt, dt, h, w):
        return self.torch.softmax(self._logits(rt, dt, h, w), 1)

    def predict(self, rgb, depth=None, confidence: bool = True):
        """(labels, confidence): the per-pixel argmax class (int64; the first on ties) and its probability,
        reduced in torch (a numpy argmax over the class axis cost as much as the network at 128 px).
        ``confidence=False``: (labels, None), the argmax of the logits without the softmax (the same classes
        but for exact ties; the planner's category maps need no probabilities, and the softmax over 18
        classes at 128 px took as long as the network)."""
        rt, dt, h, w, single = self._inputs(rgb, depth)
        with self.torch.inference_mode():
            if confidence:
                conf, lab = self._softmax(rt, dt, h, w).max(1)
                conf = conf.cpu().numpy()
            else:
                # max(1).indices: argmax(1)'s labels (the first on ties) 3-4x faster
                lab, conf = self._logits(rt, dt, h, w).max(1).indices, None
            lab = lab.cpu().numpy()
        if single:
            return lab[0], None if conf is None else conf[0]
        return lab, conf


# ------------------------------------------------------------------ int8 (train quantize, --arch unet-r18)


def _segmenter_class():
    import torch
    from torch.nn import functional as F

    class QuantUNetR18(torch.nn.Module):
        """The ResNet-18 U-Net of :func:`imaginenav_train.perception.build_segmenter` for eager-mode int8: the
        encoder is the quantizable ResNet-18 (its weights the U-Net's), the decoder blocks are fused conv + BN +
        ReLU, the skip concatenations go through a ``FloatFunctional`` each (one output scale per join), the
        bilinear upsampling runs on int8 tensors, and the head's logits are dequantized before the last
        upsampling to the input size. The input normalisation (and the depth channel) stay float, as in the
        float32 segmenter, so ``forward(rgb, depth)`` takes what the float32 model takes."""

        def __init__(self, seg, enc):
            super().__init__()
            import copy

            net = seg.net
            self.enc = enc
            self.d4, self.d3, self.d2, self.d1 = (copy.deepcopy(b) for b in (net.d4, net.d3, net.d2, net.d1))
            self.head = copy.deepcopy(net.head)
            self.cats = torch.nn.ModuleList(torch.nn.quantized.FloatFunctional() for _ in range(4))
            self.quant = torch.ao.quantization.QuantStub()
            self.dequant = torch.ao.quantization.DeQuantStub()
            self.register_buffer("mean", seg.mean.clone(), persistent=False)
            self.register_buffer("std", seg.std.clone(), persistent=False)
            self.in_channels, self.num_classes, self.input_size = seg.in_channels, seg.num_classes, seg.input_size

        def fuse_model(self) -> None:
            self.enc.fuse_model(is_qat=False)
            for b in (self.d4, self.d3, self.d2, self.d1):
                torch.ao.quantization.fuse_modules(b, ["0", "1", "2"], inplace=True)

        def forward(self, rgb, depth=None):
            x = network_input(rgb, depth, self.mean, self.std, self.in_channels)
            e = self.enc
            size = x.shape[-2:]
            x0 = e.relu(e.bn1(e.conv1(self.quant(x))))
            x1 = e.layer1(e.maxpool(x0))
            x2 = e.layer2(x1)
            x3 = e.layer3(x2)
            x4 = e.layer4(x3)

            def up(i, a, b):
                a = F.interpolate(a, size=b.shape[-2:], mode="bilinear", align_corners=False)
                return self.cats[i].cat([a, b], 1)

            y = self.d1(up(3, self.d2(up(2, self.d3(up(1, self.d4(up(0, x4, x3)), x2)), x1)), x0))
            out = self.dequant(self.head(y))
            return F.interpolate(out, size=size, mode="bilinear", align_corners=False)

    return QuantUNetR18


def prepared_segmenter(seg, engine: str | None = None):
    """A float32 ResNet-18 U-Net segmenter with observers in (fused, the engine's default qconfig), not calibrated.
    LR-ASPP (MobileNetV3's hard-swish and squeeze-excitation blocks) has no int8 path here."""
    import warnings

    import torch

    from imaginenav_train.int8 import ENGINE, _eager, check_engine

    engine = engine or ENGINE
    check_engine(engine)
    tq, quantizable_resnet18 = _eager()
    net = getattr(seg, "net", None)
    if not all(hasattr(net, a) for a in ("stem", "l1", "l4", "d1", "head")):
        raise UserError("int8 perception: only the ResNet-18 U-Net (--arch unet-r18) can be quantized")
    enc = quantizable_resnet18()
    conv = net.stem[0]
    if conv.in_channels != 3:  # rgbd: the U-Net's own 4-channel first convolution
        enc.conv1 = torch.nn.Conv2d(conv.in_channels, 64, 7, 2, 3, bias=False)
    pairs = ((enc.conv1, net.stem[0]), (enc.bn1, net.stem[1]), (enc.layer1, net.l1), (enc.layer2, net.l2),
             (enc.layer3, net.l3), (enc.layer4, net.l4))
    try:  # the U-Net's encoder modules are ResNet-18's, module for module
        for dst, src in pairs:
            dst.load_state_dict(src.state_dict())
    except RuntimeError as exc:
        raise UserError(f"int8 perception: the encoder is not a ResNet-18 ({first_line(exc)})") from None
    q = _segmenter_class()(seg.cpu().eval(), enc).eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        q.fuse_model()
        q.qconfig = tq.get_default_qconfig(engine)
        q.enc.fc.qconfig = q.enc.quant.qconfig = None  # the encoder's own head and stub are not used
        tq.prepare(q, inplace=True)
    return q


def int8_segmenter(seg, state: dict, engine: str | None = None, where: str = "int8 calibration"):
    """The quantized segmenter (the float32 model's ``forward(rgb, depth) -> logits``) from its calibration."""
    from imaginenav_train.int8 import calibrated

    return calibrated(prepared_segmenter(seg, engine), state, where)


# ------------------------------------------------------------------ training


@dataclasses.dataclass
class PerceptionTrainOptions:
    arch: str = "lraspp"
    inputs: str = "rgb"
    input_size: int = 64
    epochs: int = 10
    batch_size: int = 16
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_epochs: float = 0.5
    val_fraction: float = 0.1
    seed: int = 0
    class_weighting: str = "sqrt"  # sqrt | none
    augment: bool = True
    init: str | None = None  # start from this perception checkpoint's weights (fine-tuning, another input size)

    def validate(self) -> None:
        if self.arch not in ARCHS:
            raise UserError(f"--arch {self.arch!r}: choose {' or '.join(ARCHS)}")
        if self.inputs not in INPUTS:
            raise UserError(f"--inputs {self.inputs!r}: choose {' or '.join(INPUTS)}")
        if not 16 <= self.input_size <= 512:
            raise UserError(f"--input-size {self.input_size}: choose 16..512 pixels")
        if self.epochs < 1:
            raise UserError(f"--epochs {self.epochs}: must be at least 1")
        if self.batch_size < 2:
            raise UserError(f"--batch-size {self.batch_size}: must be at least 2 (batch norm)")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise UserError(f"--lr {self.lr}: must be a positive number")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise UserError(f"--weight-decay {self.weight_decay}: must be >= 0")
        if not 0.0 <= self.val_fraction < 1.0:
            raise UserError(f"--val-fraction {self.val_fraction}: must be in [0, 1)")
        if self.seed < 0:
            raise UserError(f"--seed {self.seed}: seeds are non-negative integers")
        if self.class_weighting not in ("sqrt", "none"):
            raise UserError(f"--class-weights {self.class_weighting!r}: choose sqrt or none")
        if self.init is not None and not Path(self.init).exists():
            raise UserError(f"--init {self.init}: no such checkpoint")
        if not (math.isfinite(self.warmup_epochs) and self.warmup_epochs >= 0):
            raise UserError(f"--warmup {self.warmup_epochs}: must be >= 0")


def _lr_at(cfg: PerceptionTrainOptions, step: int, total: int, per_epoch: int) -> float:
    warm = int(cfg.warmup_epochs * per_epoch)
    if step < warm:
        return cfg.lr * (0.1 + 0.9 * step / max(warm, 1))
    t = (step - warm) / max(total - warm, 1)
    return cfg.lr * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0))))


def house_split(scene_ids, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray, list]:
    """(train frame indices, val frame indices, val houses): frames split by house
    (:func:`imaginenav_data.pairs.split_scenes`), as training does and as quantization repeats it."""
    from imaginenav_data.pairs import split_scenes

    _, val_scenes = split_scenes(scene_ids, val_fraction, seed)
    vset = set(val_scenes)
    tr_idx = np.array([i for i, s in enumerate(scene_ids) if s not in vset], np.int64)
    va_idx = np.array([i for i, s in enumerate(scene_ids) if s in vset], np.int64)
    return tr_idx, va_idx, val_scenes


def _batch(data: FrameData, idx, device, rng=None, augment=False):
    import torch

    rgb = data.rgb[idx]
    depth = None if data.depth is None else data.depth[idx]
    lab = data.label[idx]
    if augment and rng is not None:
        flip = rng.random(len(idx)) < 0.5
        rgb = np.where(flip[:, None, None, None], rgb[:, :, ::-1], rgb)
        lab = np.where(flip[:, None, None], lab[:, :, ::-1], lab)
        if depth is not None:
            depth = np.where(flip[:, None, None], depth[:, :, ::-1], depth)
    rt = torch.from_numpy(np.ascontiguousarray(rgb)).to(device).permute(0, 3, 1, 2).float() / 255.0
    if augment and rng is not None:
        b = len(idx)
        gain = torch.from_numpy(rng.uniform(0.75, 1.25, (b, 1, 1, 1)).astype(np.float32)).to(device)
        bias = torch.from_numpy(rng.uniform(-0.08, 0.08, (b, 1, 1, 1)).astype(np.float32)).to(device)
        mean = rt.mean(dim=(1, 2, 3), keepdim=True)
        rt = ((rt - mean) * gain + mean + bias).clamp(0, 1)
    dt = None if depth is None else torch.from_numpy(np.ascontiguousarray(depth)).to(device)[:, None]
    lt = torch.from_numpy(np.ascontiguousarray(lab)).to(device).long()
    return rt, dt, lt


def evaluate(model, data: FrameData, weights, device, ignore: int, batch: int = 64) -> dict:
    """Loss, confusion matrix, per-class IoU and the goal categories' mean IoU on ``data``."""
    import torch
    import torch.nn.functional as F

    k = len(data.classes)
    cm = np.zeros((k, k), np.int64)
    loss_sum = w_sum = 0.0
    model.eval()
    with torch.no_grad():
        for b0 in range(0, len(data), batch):
            idx = np.arange(b0, min(b0 + batch, len(data)))
            rt, dt, lt = _batch(data, idx, device)
            logits = model(rt, dt)
            loss = F.cross_entropy(logits, lt, weight=weights, ignore_index=ignore, reduction="sum")
            valid = lt != ignore
            loss_sum += float(loss)
            w_sum += float(weights[lt[valid]].sum()) if weights is not None else float(valid.sum())
            cm += confusion(logits.max(1).indices.cpu().numpy(), lt.cpu().numpy(), k, ignore)
    model.train()
    iou = iou_from_confusion(cm)
    return {"loss": loss_sum / max(w_sum, 1e-12), "confusion": cm, "iou": iou,
            "goal_miou": mean_goal_iou(iou, data.classes),
            "pixel_accuracy": float(np.trace(cm) / max(cm.sum(), 1))}


def train_perception(data_path, out, cfg: PerceptionTrainOptions, *, device: str = "auto", resume: bool = False,
                     overwrite: bool = False, progress: bool = True, command: dict | None = None,
                     epochs_override: int | None = None, stop_after_epochs: int | None = None, log=print) -> dict:
    """Train the segmenter into the run folder ``out``; returns a summary (``run_dir``, ``history``, ...).

    With ``resume`` the run continues from its last finished epoch with its stored options
    (``epochs_override`` may raise the epoch count). ``stop_after_epochs`` (tests): stop as if interrupted."""
    import torch
    import torch.nn.functional as F

    from imaginenav_data.frames import IGNORE_INDEX
    from imaginenav_train import runs
    from imaginenav_train.checkpoints import save_checkpoint

    run = runs.RunDir(out, overwrite=overwrite, resume=resume)
    if resume:
        stored = run.read_config()
        if stored.get("kind") != KIND:
            raise UserError(f"{out}: is a {stored.get('kind')!r} run, not a {KIND} one")
        try:
            cfg = PerceptionTrainOptions(**{**(stored.get("train") or {}),
                                            **({"epochs": epochs_override} if epochs_override else {})})
        except TypeError as exc:
            raise UserError(f"{Path(out) / 'config.json'}: bad training options ({exc})") from None
        data_path = data_path or (stored.get("data") or {}).get("path")
    cfg.validate()
    if not data_path:
        raise UserError("--data: give the labelled frames dataset (imaginenav collect-frames)")
    dev = runs.resolve_device(device)
    runs.seed_everything(cfg.seed)
    data = load_frames(data_path, cfg.input_size, cfg.inputs == "rgbd", progress=progress)
    classes = data.classes
    goal_indices(classes)  # a class list without the ObjectNav categories is refused here
    k = len(classes)
    tr_idx, va_idx, val_scenes = house_split(data.scene_ids, cfg.val_fraction, cfg.seed)
    if len(tr_idx) < 2:
        raise UserError(f"{data_path}: fewer than 2 training frames after the validation split")
    train, val = data.subset(tr_idx), (data.subset(va_idx) if len(va_idx) else None)
    weights_np = (class_weights(train.label, k, IGNORE_INDEX) if cfg.class_weighting == "sqrt"
                  else np.ones(k, np.float32))
    weights = torch.from_numpy(weights_np).to(dev)

    model_cfg = {"kind": KIND, "arch": cfg.arch, "inputs": cfg.inputs, "input_size": cfg.input_size,
                 "classes": classes, "ignore_index": IGNORE_INDEX, "goal_categories": list(GOAL_CATEGORIES),
                 "rgb_mean": list(RGB_MEAN), "rgb_std": list(RGB_STD),
                 "depth_encoding": ("z-depth clipped to 0.5-5 m as 0-255 (0 = unknown)" if cfg.inputs == "rgbd"
                                    else None)}
    model = build_segmenter(model_cfg).to(dev)
    init = (stored.get("init") if resume else
            _load_init(model, cfg.init, model_cfg) if cfg.init else None)  # what the weights started from
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    src_counts = {s: data.sources.count(s) for s in sorted(set(data.sources))}
    config = {**model_cfg, "train": dataclasses.asdict(cfg), "data": data.source,
              "data_summary": {"frames": len(data), "scenes": len(set(data.scene_ids)), "by_source": src_counts},
              "class_weights": [round(float(w), 5) for w in weights_np],
              "split": {"train_frames": len(tr_idx), "val_frames": len(va_idx), "val_scenes": val_scenes[:50]},
              "device": str(dev), **(command or {})}
    if init is not None:
        config["init"] = init
    start_epoch, step, best = 0, 0, -math.inf
    if resume:
        st = run.load_state(model=model, optimizer=optimizer)
        start_epoch, step = int(st["epoch"]), int(st["step"])
        best = float(st["extra"].get("best", -math.inf))
        run.truncate_metrics(start_epoch)
    run.start(config)
    history = run.read_metrics() if resume else []
    per_epoch = len(tr_idx) // cfg.batch_size or 1
    total = per_epoch * cfg.epochs
    t_run = time.perf_counter()
    model.train()
    for epoch in range(start_epoch, cfg.epochs):
        rng = np.random.default_rng([cfg.seed, epoch, 0x5E6])
        order = rng.permutation(len(tr_idx))
        batches = [order[i * cfg.batch_size:(i + 1) * cfg.batch_size] for i in range(per_epoch)]
        if len(tr_idx) < cfg.batch_size:
            batches = [order]
        bar = runs.progress_bar(sum(len(b) for b in batches), f"perception {epoch + 1}/{cfg.epochs}",
                                enabled=bool(progress))
        tl = tw = 0.0
        seen = 0
        t0 = time.perf_counter()
        for b in batches:
            lr = _lr_at(cfg, step, total, per_epoch)
            for g in optimizer.param_groups:
                g["lr"] = lr
            rt, dt, lt = _batch(train, b, dev, rng, cfg.augment)
            logits = model(rt, dt)
            loss = F.cross_entropy(logits, lt, weight=weights, ignore_index=IGNORE_INDEX)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            step += 1
            seen += len(b)
            tl += float(loss.detach()) * len(b)
            tw += len(b)
            bar.update(len(b))
            bar.set_postfix(loss=f"{tl / tw:.3f}")
        bar.close()
        secs = time.perf_counter() - t0
        row = {"epoch": epoch + 1, "lr": lr, "train_loss": tl / max(tw, 1), "val_loss": math.nan,
               "val_goal_miou": math.nan, "val_pixel_accuracy": math.nan,
               **{f"val_iou_{c}": math.nan for c in classes},
               "samples_per_s": seen / max(secs, 1e-9), "seconds": secs}
        if val is not None:
            v = evaluate(model, val, weights, dev, IGNORE_INDEX)
            row.update(val_loss=v["loss"], val_goal_miou=v["goal_miou"], val_pixel_accuracy=v["pixel_accuracy"],
                       **{f"val_iou_{c}": float(x) for c, x in zip(classes, v["iou"])})
        history.append(row)
        score = row["val_goal_miou"] if val is not None and math.isfinite(row["val_goal_miou"]) else -row["train_loss"]
        run.append_metrics(row)
        save_checkpoint(run.path, "last", model, config)
        if score > best:
            best = score
            save_checkpoint(run.path, "best", model, config)
        run.save_state(model=model, optimizer=optimizer, epoch=epoch + 1, step=step, extra={"best": best})
        log(f"epoch {epoch + 1}/{cfg.epochs}: loss {row['train_loss']:.4f}"
            + (f", val loss {row['val_loss']:.4f}, val goal mIoU {row['val_goal_miou']:.3f}, "
               f"pixel acc {row['val_pixel_accuracy']:.3f}" if val is not None else "")
            + f", {row['samples_per_s']:.1f} samples/s")
        if stop_after_epochs is not None and epoch + 1 - start_epoch >= stop_after_epochs and epoch + 1 < cfg.epochs:
            run.close()
            return {"interrupted_after_epoch": epoch + 1, "run": str(run.path), "config": config}
    return {"epochs": cfg.epochs, "seconds": round(time.perf_counter() - t_run, 2), "best_score": best,
            "history": history, "run": str(run.path), "config": config, "run_dir": run, "val": val,
            "model": model, "device": dev}


def _load_init(model, path: str, model_cfg: dict) -> dict:
    """Load a float32 perception checkpoint's weights into ``model`` (the same architecture, inputs and classes;
    the input size may differ: the network is fully convolutional); what was loaded, for the run's config."""
    from imaginenav_train.checkpoints import load_checkpoint, read_checkpoint_meta

    weights, meta = read_checkpoint_meta(path, kind=KIND)
    src = meta["config"]
    where = weights.with_suffix(".json")
    if src.get("precision", "fp32") != "fp32":
        raise UserError(f"--init {path}: an {src['precision']} run; start from the float32 one")
    for key in ("arch", "inputs", "classes"):
        if src.get(key, "rgb" if key == "inputs" else None) != model_cfg[key]:
            raise UserError(f"--init {path}: its {key} ({src.get(key)!r}) differs from this run's "
                            f"({model_cfg[key]!r}; {where.name})")
    src_model, _ = load_checkpoint(path, kind=KIND)
    model.load_state_dict(src_model.state_dict())
    return {"path": str(path), "weights": str(weights), "sha256": meta["weights"]["sha256"],
            "input_size": int(src.get("input_size", 0))}


def plot_curves(path, history: list[dict]) -> None:
    """Loss curves (train and held-out houses) and the held-out goal categories' mean IoU."""
    from imaginenav_train.plots import plot_class_curves

    plot_class_curves(history, path, held_out="held-out houses",
                      right=[("val_goal_miou", "mean IoU, 6 goal categories"),
                             ("val_pixel_accuracy", "pixel accuracy")],
                      title="perception segmenter (held-out houses of the frames dataset)",
                      metadata={"Software": None})


def example_panel(path, rgb, truth, pred, n_classes: int, titles=None) -> None:
    """Rows of image | truth | prediction (label maps coloured with the frames palette)."""
    import cv2

    from imaginenav_data.frames import colour_labels

    rows = []
    for i in range(len(rgb)):
        rows.append(np.concatenate([rgb[i], colour_labels(truth[i], n_classes),
                                    colour_labels(pred[i], n_classes)], axis=1))
    if rows:
        cv2.imwrite(str(path), np.concatenate(rows, axis=0)[..., ::-1])


def finish_run(res: dict, log=print) -> dict:
    """After the last epoch: curves, validation examples, the card; marks the run complete."""
    import torch

    from imaginenav_data.cards import make_card

    run, config, history = res["run_dir"], res["config"], res["history"]
    files = ["config.json", "metrics.csv", "best.safetensors", "best.json", "last.safetensors", "last.json"]
    plot_curves(run.path / "loss_curves.png", history)
    files.append("loss_curves.png")
    val = res.get("val")
    if val is not None and len(val):
        pick = np.linspace(0, len(val) - 1, min(6, len(val))).round().astype(int)
        model = res["model"]
        model.eval()
        with torch.no_grad():
            rt, dt, _ = _batch(val, pick, res["device"])
            pred = model(rt, dt).max(1).indices.cpu().numpy()
        example_panel(run.path / "val_examples.png", val.rgb[pick], val.label[pick], pred, len(val.classes))
        files.append("val_examples.png")
    final = history[-1]
    card = make_card("perception-run", config=config.get("train", {}), data=config.get("data"),
                     data_summary=config.get("data_summary"), classes=config["classes"],
                     class_weights=config.get("class_weights"), split=config.get("split"), final_epoch=final,
                     best_val_goal_miou=res["best_score"] if res["best_score"] > -math.inf else None,
                     seconds_this_process=res["seconds"], files=files + ["card.json"])
    run.finish(config, card)
    line = f"perception: {len(history)} epochs, train loss {final['train_loss']:.4f}"
    if math.isfinite(final["val_loss"]):
        line += f", val loss {final['val_loss']:.4f}, val goal mIoU {final['val_goal_miou']:.3f}"
    log(f"{line} -> {run.path}")
    return card

"""The int8 Where2Imagine backbone at run time: rebuild it from float32 weights + calibration statistics.

Written by ``imaginenav train quantize`` (:mod:`imaginenav_train.quantize`, which explains the scheme); read
by :class:`imaginenav_train.inference.Where2ImaginePredictor` for a run whose config says ``"precision": "int8"``.
"""

from __future__ import annotations

import warnings
from pathlib import Path

from imaginenav_data.errors import UserError, first_line
from imaginenav_train.checkpoints import _sha256 as sha256_file  # the checkpoints' own digest

ENGINE = "fbgemm"  # x86 int8 kernels (AVX2 / AVX-512); batch-size invariant, unlike "x86" which switches
CALIBRATION_FILE = "int8_calibration.safetensors"
PRECISIONS = ("fp32", "int8")


def _eager():
    """PyTorch's eager-mode quantization (deprecated in favour of torchao, still shipped) and the quantizable
    ResNet-18 (torchvision's quantizable variant, built by :mod:`imaginenav_train.resnet` without importing
    torchvision): one clear error where a torch without them is installed. Eager mode, not FX: FX's prepare
    imports torch._dynamo (~5 s at every process start, which every eval worker would pay)."""
    from functools import partial

    from imaginenav_train.resnet import resnet18

    try:
        import torch.ao.quantization as tq
    except ImportError as exc:  # pragma: no cover - depends on the installed torch
        raise UserError(f"int8 Where2Imagine: this torch has no eager-mode quantization ({first_line(exc)})") from None
    return tq, partial(resnet18, quantizable=True)


def check_engine(engine: str = ENGINE) -> None:
    import torch

    if engine not in torch.backends.quantized.supported_engines:
        raise UserError(f"int8 Where2Imagine: quantized engine {engine!r} is not available in this torch build "
                        f"(available: {', '.join(torch.backends.quantized.supported_engines)}); use the float32 run")
    torch.backends.quantized.engine = engine


def _backbone_class():
    import torch

    class QuantBackbone(torch.nn.Module):
        """The quantizable ResNet-18 up to the pooled features (its fc is not used: the predictor's
        float32 head is)."""

        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, x):
            m = self.m
            x = m.quant(x)
            x = m.maxpool(m.relu(m.bn1(m.conv1(x))))
            x = m.layer4(m.layer3(m.layer2(m.layer1(x))))
            return m.dequant(torch.flatten(m.avgpool(x), 1))

    return QuantBackbone


def prepared_backbone(model, engine: str = ENGINE):
    """The backbone with observers in (conv + BN + ReLU fused, the engine's default qconfig), not calibrated
    (eager mode needs no example input, so no input size)."""
    check_engine(engine)
    tq, quantizable_resnet18 = _eager()
    q = quantizable_resnet18(num_classes=model.fc.out_features)
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    try:
        q.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise UserError(f"int8 Where2Imagine: the model is not a torchvision ResNet-18 ({first_line(exc)})") from None
    q.eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        q.fuse_model(is_qat=False)
        q.qconfig = tq.get_default_qconfig(engine)
        q.fc.qconfig = None
        tq.prepare(q, inplace=True)
    return _backbone_class()(q).eval()


def observer_state(prepared) -> dict:
    """The calibration: every activation observer's buffers (histogram, min, max, eps)."""
    return {k: v.detach().cpu().contiguous().clone() for k, v in prepared.state_dict().items()
            if "activation_post_process" in k}


def convert(prepared):
    """The calibrated backbone with int8 modules, converted in place (take :func:`observer_state` first if it
    is wanted: ``prepared`` is consumed)."""
    tq, _ = _eager()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return tq.convert(prepared, inplace=True).eval()


def int8_backbone(model, state: dict, engine: str = ENGINE, where: str = "int8 calibration"):
    """The quantized backbone: (N, 3, S, S) normalised float -> (N, 512) float features."""
    return _calibrated(prepared_backbone(model, engine), state, where)


def _calibrated(prepared, state: dict, where: str):
    """``prepared`` with the observer statistics ``state`` loaded (exactly its observers' entries), converted."""
    expected = {k for k in prepared.state_dict() if "activation_post_process" in k}
    if set(state) != expected:
        raise UserError(f"{where}: does not fit this model's observers ({len(set(state) ^ expected)} "
                        "entries differ)")
    try:
        prepared.load_state_dict(state, strict=False)
    except RuntimeError as exc:
        raise UserError(f"{where}: does not fit this model's observers ({first_line(exc)})") from None
    return convert(prepared)


def load_calibration(weights: Path, config: dict) -> tuple[dict, Path]:
    """(the observer statistics a quantized run's config names, checked against its SHA-256 and size; their file)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    q = config.get("quantization")
    where = weights.with_suffix(".json")
    if not isinstance(q, dict) or not isinstance(q.get("calibration"), dict):
        raise UserError(f"{where}: precision int8 but no 'quantization.calibration' entry")
    cal = q["calibration"]
    path = weights.parent / str(cal.get("file", CALIBRATION_FILE))
    if not path.is_file():
        raise UserError(f"{path}: missing (the int8 run's calibration, named by {where.name})")
    if path.stat().st_size != cal.get("bytes") or sha256_file(path) != cal.get("sha256"):
        raise UserError(f"{path}: altered or replaced (size or SHA-256 differs from {where.name})")
    try:
        return load_file(str(path), device="cpu"), path
    except (SafetensorError, OSError, ValueError) as exc:
        raise UserError(f"{path}: unreadable safetensors file ({first_line(exc)})") from None


# ------------------------------------------------------------------ the segmenter (perception, --arch unet-r18)


def _segmenter_class():
    import torch
    from torch.nn import functional as F

    from imaginenav_train.perception import network_input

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


def prepared_segmenter(seg, engine: str = ENGINE):
    """A float32 ResNet-18 U-Net segmenter with observers in (fused, the engine's default qconfig), not calibrated.
    LR-ASPP (MobileNetV3's hard-swish and squeeze-excitation blocks) has no int8 path here."""
    import torch

    check_engine(engine)
    tq, quantizable_resnet18 = _eager()
    net = getattr(seg, "net", None)
    if not all(hasattr(net, a) for a in ("stem", "l1", "l4", "d1", "head")):
        raise UserError("int8 perception: only the ResNet-18 U-Net (--arch unet-r18) can be quantized")
    enc = quantizable_resnet18()
    conv = net.stem[0]
    if conv.in_channels != 3:  # rgbd: the U-Net's own 4-channel first convolution
        enc.conv1 = torch.nn.Conv2d(conv.in_channels, 64, 7, 2, 3, bias=False)
    names = {"stem.0": "conv1", "stem.1": "bn1", "l1": "layer1", "l2": "layer2", "l3": "layer3", "l4": "layer4"}
    state = {}
    for k, v in net.state_dict().items():
        head, _, rest = k.partition(".")
        key = f"{head}.{rest.split('.', 1)[0]}" if head == "stem" else head
        if key in names:
            tail = rest.split(".", 1)[1] if head == "stem" else rest
            state[f"{names[key]}.{tail}"] = v.detach().cpu()
    missing, _ = enc.load_state_dict(state, strict=False)
    if [k for k in missing if not k.startswith("fc.")]:
        raise UserError(f"int8 perception: the encoder is not a ResNet-18 ({len(missing)} weights missing)")
    q = _segmenter_class()(seg.cpu().eval(), enc).eval()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        q.fuse_model()
        q.qconfig = tq.get_default_qconfig(engine)
        q.enc.fc.qconfig = q.enc.quant.qconfig = None  # the encoder's own head and stub are not used
        tq.prepare(q, inplace=True)
    return q


def int8_segmenter(seg, state: dict, engine: str = ENGINE, where: str = "int8 calibration"):
    """The quantized segmenter (the float32 model's ``forward(rgb, depth) -> logits``) from its calibration."""
    return _calibrated(prepared_segmenter(seg, engine), state, where)

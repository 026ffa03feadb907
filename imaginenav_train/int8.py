"""The int8 Where2Imagine backbone at run time: rebuild it from float32 weights + calibration statistics.

Written by ``imaginenav train quantize`` (:mod:`imaginenav_train.quantize`, which explains the scheme); read
by :class:`imaginenav_train.inference.Where2ImaginePredictor` for a run whose config says ``"precision": "int8"``.
The engine check, the eager-mode modules and :func:`calibrated` also serve the int8 U-Net segmenter
(:func:`imaginenav_train.perception.int8_segmenter`).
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
    return calibrated(prepared_backbone(model, engine), state, where)


def calibrated(prepared, state: dict, where: str):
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

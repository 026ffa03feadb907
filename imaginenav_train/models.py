"""The Where2Imagine model: ResNet-18 in torchvision's layout and initialisation (``weights=None``; built by
:mod:`imaginenav_train.resnet`, which does not import torchvision; trained from scratch, the
paper's best backbone in Table 4) with the 1000-class classifier replaced by a linear head: 3 values for
the standardised target (dx, dy, dtheta) with the paper's MSE head (``dtheta_head: "mse"``, the default), or
2 + K values with ``dtheta_head: "classes"`` (standardised dx, dy, then one logit per value in
``dtheta_classes``: our dtheta takes a few values, the 30-degree turns, so a regressor predicts their
conditional mean while a classifier picks one)."""

from __future__ import annotations

from imaginenav_data.errors import UserError

ARCHS = ("resnet18",)
EMBED_DIM = 512  # pooled ResNet-18 features (the input of the head)


def build_where2imagine(config: dict):
    """``nn.Module`` for a Where2Imagine config (``arch`` defaults to resnet18; no download, ever)."""
    import torch.nn as nn

    from imaginenav_train.resnet import resnet18

    arch = config.get("arch", "resnet18")
    if arch not in ARCHS:
        raise UserError(f"arch: unknown Where2Imagine backbone {arch!r} (known: {', '.join(ARCHS)})")
    model = resnet18()
    model.fc = nn.Linear(model.fc.in_features, head_outputs(config))
    return model


DTHETA_HEADS = ("mse", "classes")


def head_outputs(config: dict) -> int:
    """Width of the head for a config: 3 (MSE), or 2 + len(dtheta_classes) (classification of dtheta)."""
    head = config.get("dtheta_head", "mse")
    if head not in DTHETA_HEADS:
        raise UserError(f"dtheta_head: unknown {head!r} (known: {', '.join(DTHETA_HEADS)})")
    if head == "mse":
        return 3
    classes = config.get("dtheta_classes") or []
    if len(classes) < 2:
        raise UserError("dtheta_classes: a classification head needs at least 2 dtheta values in its config")
    return 2 + len(classes)


def backbone_features(model, x):
    """(N, 512) pooled features of a torchvision ResNet (everything before ``fc``)."""
    import torch

    x = model.conv1(x)
    x = model.bn1(x)
    x = model.relu(x)
    x = model.maxpool(x)
    x = model.layer1(x)
    x = model.layer2(x)
    x = model.layer3(x)
    x = model.layer4(x)
    x = model.avgpool(x)
    return torch.flatten(x, 1)


# ------------------------------------------------------------------------------ CPU training layout

SMALL_MAP = 4  # 3x3 convolutions on maps up to SMALL_MAP x SMALL_MAP run tap by tap on CPU (see _tap_conv)


def _tap_windows(h: int, w: int) -> list:
    """For a 3x3, stride-1, pad-1 convolution on an (h, w) map: per kernel tap (ky, kx) that meets the input,
    the output window (y0, y1, x0, x1) and the input window it reads (the same window shifted by the tap)."""
    out = []
    for ky in range(3):
        for kx in range(3):
            dy, dx = ky - 1, kx - 1
            y0, y1, x0, x1 = max(0, -dy), min(h, h - dy), max(0, -dx), min(w, w - dx)
            if y1 > y0 and x1 > x0:
                out.append((ky, kx, (y0, y1, x0, x1), (y0 + dy, y1 + dy, x0 + dx, x1 + dx)))
    return out


_TAP_CONV = None


def _tap_conv():
    """autograd Function (x (B, I, h, w), weight (O, I, 3, 3)) -> (B, O, h, w) channels-last: a 3x3, stride-1,
    pad-1 convolution without bias as one GEMM per kernel tap over the window where that tap meets the input
    (so no product with the zero padding is computed), and the same per tap for both gradients. Tap order is
    fixed: deterministic."""
    global _TAP_CONV
    if _TAP_CONV is not None:
        return _TAP_CONV
    import torch

    class TapConv(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x, weight):
            b, i, h, w = x.shape
            o = weight.shape[0]
            xh = x.permute(0, 2, 3, 1)  # (B, h, w, I): a view when x is channels-last
            y = x.new_zeros((b, h, w, o))
            for ky, kx, (a0, a1, c0, c1), (e0, e1, f0, f1) in _tap_windows(h, w):
                xs = xh[:, e0:e1, f0:f1].reshape(-1, i)
                y[:, a0:a1, c0:c1] += (xs @ weight[:, :, ky, kx].t()).view(b, a1 - a0, c1 - c0, o)
            ctx.save_for_backward(x, weight)
            return y.permute(0, 3, 1, 2)

        @staticmethod
        def backward(ctx, gy):
            x, weight = ctx.saved_tensors
            b, i, h, w = x.shape
            o = weight.shape[0]
            xh, gyh = x.permute(0, 2, 3, 1), gy.permute(0, 2, 3, 1)
            gx = x.new_zeros((b, h, w, i)) if ctx.needs_input_grad[0] else None
            gw = weight.new_zeros((o, 3, 3, i)) if ctx.needs_input_grad[1] else None
            for ky, kx, (a0, a1, c0, c1), (e0, e1, f0, f1) in _tap_windows(h, w):
                g = gyh[:, a0:a1, c0:c1].reshape(-1, o)
                if gx is not None:
                    gx[:, e0:e1, f0:f1] += (g @ weight[:, :, ky, kx]).view(b, e1 - e0, f1 - f0, i)
                if gw is not None:
                    gw[:, ky, kx] = g.t() @ xh[:, e0:e1, f0:f1].reshape(-1, i)
            return (None if gx is None else gx.permute(0, 3, 1, 2),
                    None if gw is None else gw.permute(0, 3, 1, 2))  # channels-last, like the weight

    _TAP_CONV = TapConv
    return TapConv


def _small_map_forward(conv, x):
    """``conv.forward`` for :func:`cpu_training_layout`: maps up to SMALL_MAP x SMALL_MAP on CPU through
    :func:`_tap_conv`, anything else through the normal convolution."""
    if x.shape[-2] > SMALL_MAP or x.shape[-1] > SMALL_MAP or x.device.type != "cpu":
        return conv._conv_forward(x, conv.weight, conv.bias)
    return _tap_conv().apply(x, conv.weight)


def cpu_training_layout(model):
    """Speed up CPU training of a torchvision ResNet in place; parameters and state dict keys stay the same.

    Channels-last memory (oneDNN's NHWC kernels; BatchNorm and max-pool are much faster there), and the 3x3
    stride-1 convolutions of layers 3 and 4 through :func:`_tap_conv` whenever their map is at most
    SMALL_MAP x SMALL_MAP (layers 3-4 at 64 px input, layer 4 at 128 px): on such maps oneDNN's direct
    kernels are slow and many of the convolution's products fall on the zero padding (5/9 at 2x2, 5/16 at
    4x4), which the tap-wise form skips. Measured here (forward + backward of one convolution, batch 64, one
    thread, shared CPU): 512 channels on 2x2 maps 165 ms with oneDNN in NCHW, 390 ms channels-last, 70 ms tap
    by tap; 256 channels on 4x4 maps 129 ms (oneDNN, channels-last) vs 107 ms; on 8x8 and larger oneDNN wins.
    A whole 64 px training step: ~1.4x faster than the plain NCHW model. Outputs equal the plain model's up
    to float rounding (relative ~1e-6)."""
    import types

    import torch

    model.to(memory_format=torch.channels_last)
    for layer in (model.layer3, model.layer4):
        for block in layer:
            for conv in (block.conv1, block.conv2):
                if conv.kernel_size == (3, 3) and conv.stride == (1, 1) and conv.padding == (1, 1) \
                        and conv.dilation == (1, 1) and conv.groups == 1 and conv.bias is None:
                    conv.forward = types.MethodType(_small_map_forward, conv)
    return model

"""The Where2Imagine model: torchvision ResNet-18 (``weights=None``, trained from scratch, the
paper's best backbone in Table 4) with the 1000-class classifier replaced by a 3-value head for
the standardised target (dx, dy, dtheta)."""

from __future__ import annotations

from imaginenav_data.errors import UserError

ARCHS = ("resnet18",)
EMBED_DIM = 512  # pooled ResNet-18 features (the input of the head)


def build_where2imagine(config: dict):
    """``nn.Module`` for a Where2Imagine config (``arch`` defaults to resnet18; no download, ever)."""
    import torch.nn as nn
    from torchvision.models import resnet18

    arch = config.get("arch", "resnet18")
    if arch not in ARCHS:
        raise UserError(f"arch: unknown Where2Imagine backbone {arch!r} (known: {', '.join(ARCHS)})")
    model = resnet18(weights=None)
    model.fc = nn.Linear(model.fc.in_features, 3)
    return model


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

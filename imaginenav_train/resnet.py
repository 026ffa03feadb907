"""ResNet-18 (He et al. 2016) built exactly as ``torchvision.models.resnet18(weights=None)`` builds it, without
importing torchvision.

Why our own: ``import torchvision`` costs ~1.8 s of CPU at every process start (its ``ops`` package imports
``torch._dynamo``), and every evaluation worker that runs Where2Imagine paid it for a module of 60 lines.
What stays the same, and is tested against torchvision (``tests/test_resnet.py``) whenever it is installed:

* the module tree and the state-dict keys and shapes (checkpoints move between the two both ways);
* the initialisation, random draw for random draw (modules are created in torchvision's order, Kaiming
  normal ``fan_out`` for convolutions, BatchNorm weight 1 / bias 0), so a seeded training run gives the same
  weights as before;
* the forward computation (the same operations in the same order, so the same floats);
* ``quantizable=True``: torchvision's quantizable variant (``QuantStub`` / ``DeQuantStub``, the residual add
  through a ``FloatFunctional.add_relu`` named ``add_relu``, non-inplace ReLUs, ``fuse_model``), so eager-mode
  int8 calibration statistics fit both and give the same int8 model.
"""

from __future__ import annotations

BLOCKS = (2, 2, 2, 2)  # ResNet-18: two basic blocks per stage
WIDTHS = (64, 128, 256, 512)

_CLASSES: dict = {}


def _classes():
    """The module classes, made on first use (so importing this module does not import torch)."""
    if _CLASSES:
        return _CLASSES
    import torch
    from torch import nn

    def conv3x3(i: int, o: int, stride: int = 1):
        return nn.Conv2d(i, o, 3, stride=stride, padding=1, bias=False)

    class BasicBlock(nn.Module):
        """conv3x3-BN-ReLU-conv3x3-BN, plus the identity (or a 1x1 conv + BN when the shape changes), ReLU."""

        def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample=None, quantizable: bool = False):
            super().__init__()
            self.conv1 = conv3x3(inplanes, planes, stride)
            self.bn1 = nn.BatchNorm2d(planes)
            self.relu = nn.ReLU(inplace=not quantizable)
            self.conv2 = conv3x3(planes, planes)
            self.bn2 = nn.BatchNorm2d(planes)
            self.downsample = downsample
            self.stride = stride
            self.quantizable = quantizable
            if quantizable:
                self.add_relu = torch.nn.quantized.FloatFunctional()

        def forward(self, x):
            identity = x
            out = self.relu(self.bn1(self.conv1(x)))
            out = self.bn2(self.conv2(out))
            if self.downsample is not None:
                identity = self.downsample(x)
            if self.quantizable:
                return self.add_relu.add_relu(out, identity)
            out += identity
            return self.relu(out)

        def fuse_model(self, is_qat: bool | None = None) -> None:
            _fuse(self, [["conv1", "bn1", "relu"], ["conv2", "bn2"]], is_qat)
            if self.downsample is not None:
                _fuse(self.downsample, ["0", "1"], is_qat)

    class ResNet18(nn.Module):
        def __init__(self, num_classes: int = 1000, quantizable: bool = False):
            super().__init__()
            self.inplanes = 64
            self.quantizable = quantizable
            self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
            self.bn1 = nn.BatchNorm2d(64)
            self.relu = nn.ReLU(inplace=not quantizable)
            self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
            for k, (width, n) in enumerate(zip(WIDTHS, BLOCKS)):
                setattr(self, f"layer{k + 1}", self._make_layer(width, n, 1 if k == 0 else 2))
            self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
            self.fc = nn.Linear(512, num_classes)
            for m in self.modules():
                if isinstance(m, nn.Conv2d):
                    nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                elif isinstance(m, nn.BatchNorm2d):
                    nn.init.constant_(m.weight, 1)
                    nn.init.constant_(m.bias, 0)
            if quantizable:
                self.quant = torch.ao.quantization.QuantStub()
                self.dequant = torch.ao.quantization.DeQuantStub()

        def _make_layer(self, planes: int, blocks: int, stride: int):
            downsample = None
            if stride != 1 or self.inplanes != planes:  # created before the block, as torchvision does
                downsample = nn.Sequential(nn.Conv2d(self.inplanes, planes, 1, stride=stride, bias=False),
                                           nn.BatchNorm2d(planes))
            layers = [BasicBlock(self.inplanes, planes, stride, downsample, self.quantizable)]
            self.inplanes = planes
            layers += [BasicBlock(planes, planes, quantizable=self.quantizable) for _ in range(1, blocks)]
            return nn.Sequential(*layers)

        def forward(self, x):
            if self.quantizable:
                x = self.quant(x)
            x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
            x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
            x = self.fc(torch.flatten(self.avgpool(x), 1))
            return self.dequant(x) if self.quantizable else x

        def fuse_model(self, is_qat: bool | None = None) -> None:
            """Conv + BN (+ ReLU) fused in place for eager-mode quantization (numerics unchanged)."""
            if not self.quantizable:
                raise ValueError("fuse_model: build the network with quantizable=True")
            _fuse(self, ["conv1", "bn1", "relu"], is_qat)
            for m in self.modules():
                if isinstance(m, BasicBlock):
                    m.fuse_model(is_qat)

    def _fuse(module, names, is_qat):
        qat = module.training if is_qat is None else is_qat
        fuse = torch.ao.quantization.fuse_modules_qat if qat else torch.ao.quantization.fuse_modules
        fuse(module, names, inplace=True)

    _CLASSES.update(BasicBlock=BasicBlock, ResNet18=ResNet18)
    return _CLASSES


def resnet18(num_classes: int = 1000, quantizable: bool = False):
    """A randomly initialised ResNet-18 (no weights are ever downloaded), torchvision's layout and init."""
    return _classes()["ResNet18"](num_classes=num_classes, quantizable=quantizable)

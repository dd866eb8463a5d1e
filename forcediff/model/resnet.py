"""ResNet-18 (He, Zhang, Ren, Sun, "Deep Residual Learning for Image Recognition", 2016) in plain
PyTorch, laid out exactly like torchvision's ``resnet18``.

Same modules, names, parameter shapes, forward arithmetic and initialisation (the same random
draws in the same order), so torchvision's ImageNet state dicts load unchanged and a seeded
encoder has the weights ``torchvision.models.resnet18(weights=None)`` would give it
(``tests/test_model_resnet.py`` checks both against torchvision). Why not torchvision itself:
importing it pulls in ``torch._dynamo`` (about 2 s), paid by every process that builds an
encoder — each evaluation worker among them — and nothing else of it is used.
"""

from __future__ import annotations

import torch
from torch import nn

STAGES = ((64, 1), (128, 2), (256, 2), (512, 2))
"""(channels, stride) of ResNet-18's four stages, two basic blocks each."""
BLOCKS_PER_STAGE = 2


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with BatchNorm and a residual: (N, c_in, H, W) -> (N, c_out, H/s, W/s)."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.downsample = downsample
        self.stride = stride

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        out += x if self.downsample is None else self.downsample(x)
        return self.relu(out)


class ResNet18(nn.Module):
    """ResNet-18 classifier: (N, 3, H, W) -> (N, num_classes). Children in torchvision's order:
    conv1, bn1, relu, maxpool, layer1 ... layer4, avgpool, fc."""

    def __init__(self, num_classes: int = 1000):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        c_in = 64
        for i, (c_out, stride) in enumerate(STAGES, start=1):
            setattr(self, f"layer{i}", self._stage(c_in, c_out, stride))
            c_in = c_out
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Linear(512, num_classes)
        for m in self.modules():   # torchvision's initialisation, in module order
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, (nn.BatchNorm2d, nn.GroupNorm)):
                nn.init.constant_(m.weight, 1)
                nn.init.constant_(m.bias, 0)

    @staticmethod
    def _stage(c_in: int, c_out: int, stride: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or c_in != c_out:   # built before the blocks, as torchvision does
            downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False),
                                       nn.BatchNorm2d(c_out))
        blocks = [BasicBlock(c_in, c_out, stride, downsample)]
        blocks += [BasicBlock(c_out, c_out) for _ in range(BLOCKS_PER_STAGE - 1)]
        return nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))


def resnet18(num_classes: int = 1000) -> ResNet18:
    """A randomly initialised ResNet-18 (torchvision's ``resnet18(weights=None)``)."""
    return ResNet18(num_classes)

"""ResNet-50 in torch itself (torchvision cannot be installed beside this torch).

The module tree and parameter names are torchvision's `resnet50()` (`conv1`, `bn1`,
`layer1.0.conv1`, ..., `layer4.2.bn3`, `layer{i}.0.downsample.{0,1}`), so a torchvision state dict
(or R3M's `module.convnet.*` with the prefix stripped) loads with `strict=True`. As in R3M the
classifier is dropped (`fc = Identity`): the output is the 2048-d pooled feature.

`width` is the channels of the first stage (64 in ResNet-50); a smaller width keeps every layer
and name (3, 4, 6, 3 bottleneck blocks) with narrower tensors, which is how the tests build a
tiny random R3M. The loader reads the width back from `conv1.weight`.
"""

from __future__ import annotations

import torch
from torch import nn

DEPTHS = (3, 4, 6, 3)
EXPANSION = 4


class Bottleneck(nn.Module):
    """torchvision's Bottleneck (v1.5: the stride sits on the 3x3 convolution)."""

    def __init__(self, inplanes: int, planes: int, stride: int = 1, downsample: nn.Module | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * EXPANSION, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * EXPANSION)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet50(nn.Module):
    """ResNet-50 without its classifier: images [N, 3, H, W] (normalised) -> features [N, 32*width] (2048)."""

    def __init__(self, width: int = 64):
        super().__init__()
        self.width = width
        self.conv1 = nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        inplanes, stages = width, []
        for i, blocks in enumerate(DEPTHS):
            planes = width * 2**i
            stride = 1 if i == 0 else 2
            downsample = nn.Sequential(
                nn.Conv2d(inplanes, planes * EXPANSION, 1, stride=stride, bias=False),
                nn.BatchNorm2d(planes * EXPANSION),
            )
            layer = [Bottleneck(inplanes, planes, stride, downsample)]
            inplanes = planes * EXPANSION
            layer += [Bottleneck(inplanes, planes) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*layer))
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.fc = nn.Identity()  # R3M: convnet.fc = Identity()
        self.out_dim = inplanes
        for m in self.modules():  # torchvision's initialisation (what a random ResNet-50 there would be)
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.fc(torch.flatten(self.avgpool(x), 1))

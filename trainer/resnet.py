"""ResNet-18 in plain torch, loading torchvision's state dicts: the paper's frozen frame encoder.

Appendix A.2 of the paper: each 224x224 RGB observation goes through a frozen ImageNet ResNet-18,
giving a 512x7x7 feature map (the output of `layer4`, before the pooling and the classifier).
torchvision cannot be installed beside this machine's torch, so the network is written here with
torchvision's module names, so that `load_state_dict` takes torchvision's files unchanged
(`conv1.weight`, `bn1.*`, `layer1.0.conv1.weight`, ..., `layer2.0.downsample.0.weight`, `fc.*`).

`FrozenResNet18` is the encoder the trainer uses: the weights come from a file the user gives
(never downloaded), batch norm is folded into the convolutions once loaded (inference only: the
same function, fewer passes over memory), and `encode(frames)` maps uint8 [N, H, W, 3] frames to
float [N, 512, 7, 7] in batches.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
FRAME_SIDE = 224  # the paper's observation resolution
FEATURE_SHAPE = (512, 7, 7)


class BasicBlock(nn.Module):
    """torchvision's BasicBlock: two 3x3 convolutions and a shortcut (1x1 conv + BN when it downsamples)."""

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """torchvision.models.resnet18's layout (same parameter and buffer names)."""

    def __init__(self, num_classes: int = 1000):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(64, 64), BasicBlock(64, 64))
        self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128))
        self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256))
        self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512))
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Linear(512, num_classes)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """[N, 3, 224, 224] normalised images -> [N, 512, 7, 7] (layer4's output)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc(torch.flatten(self.avgpool(self.features(x)), 1))


def load_torchvision_state(path: str | Path) -> dict[str, torch.Tensor]:
    """A torchvision ResNet-18 state dict from `path` (torch.load with weights_only=True)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"encoder_weights: {p} is not a file (a torchvision ResNet-18 state dict, .pth)")
    state = torch.load(p, map_location="cpu", weights_only=True)
    if not isinstance(state, dict):
        raise ValueError(f"encoder_weights: {p} holds a {type(state).__name__}, not a state dict")  # noqa: TRY004 - the CLI reports ValueErrors
    expected = set(ResNet18().state_dict())
    missing, unexpected = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or unexpected:
        raise ValueError(
            f"encoder_weights: {p} is not a torchvision ResNet-18 state dict "
            f"(missing {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected {unexpected[:5]}{'...' if len(unexpected) > 5 else ''})"
        )
    return state


def _fold(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """conv followed by eval-mode BN as one conv with a bias: w' = w·γ/σ, b' = β − μ·γ/σ."""
    assert bn.running_mean is not None and bn.running_var is not None  # BatchNorm2d tracks them by default
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    # torch's stubs type kernel_size/stride/padding as tuple[int, ...] (padding also str); a Conv2d's are 2-tuples
    kernel, stride, padding = cast("tuple[tuple[int, int], ...]", (conv.kernel_size, conv.stride, conv.padding))
    fused = nn.Conv2d(conv.in_channels, conv.out_channels, kernel, stride, padding, bias=True)
    assert fused.bias is not None  # bias=True
    fused.weight.data = conv.weight.data * scale[:, None, None, None]
    fused.bias.data = bn.bias.data - bn.running_mean * scale
    return fused


class _FoldedBlock(nn.Module):
    def __init__(self, b: BasicBlock):
        super().__init__()
        self.conv1, self.conv2 = _fold(b.conv1, b.bn1), _fold(b.conv2, b.bn2)
        # indexing an nn.Sequential is typed Module: BasicBlock's downsample is (Conv2d, BatchNorm2d)
        self.downsample = (
            _fold(cast(nn.Conv2d, b.downsample[0]), cast(nn.BatchNorm2d, b.downsample[1]))
            if b.downsample is not None
            else None
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        return F.relu(self.conv2(F.relu(self.conv1(x))) + identity)


class FrozenResNet18(nn.Module):
    """The frozen feature extractor: uint8 frames in, 512x7x7 features out (no gradients).

    Frames of another size are resized to 224x224 (bilinear) first; pixels are scaled to [0, 1]
    and normalised with ImageNet's mean and std, as torchvision's weights expect.
    """

    mean: torch.Tensor  # buffers (register_buffer), declared for the type checker
    std: torch.Tensor

    def __init__(self, state: dict[str, torch.Tensor], batch_size: int = 64):
        super().__init__()
        net = ResNet18()
        net.load_state_dict(state, strict=True)
        net.eval()
        with torch.no_grad():
            self.stem = _fold(net.conv1, net.bn1)
            self.blocks = nn.Sequential(
                *[
                    _FoldedBlock(cast(BasicBlock, b))
                    for layer in (net.layer1, net.layer2, net.layer3, net.layer4)
                    for b in layer
                ]
            )
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.batch_size = batch_size
        self.weights_sha256: str | None = None
        self.requires_grad_(False).eval()
        # ~10% faster convolutions on CPU; Module.to accepts memory_format, torch's stubs omit it
        self.to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    @classmethod
    def from_file(cls, path: str | Path, batch_size: int = 64) -> FrozenResNet18:
        enc = cls(load_torchvision_state(path), batch_size)
        enc.weights_sha256 = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        return enc

    def train(self, mode: bool = True) -> FrozenResNet18:
        return super().train(False)  # frozen: always inference

    @torch.inference_mode()
    def _forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.permute(0, 3, 1, 2).float().div_(255.0)
        if x.shape[-2:] != (FRAME_SIDE, FRAME_SIDE):
            x = F.interpolate(x, size=(FRAME_SIDE, FRAME_SIDE), mode="bilinear", align_corners=False)
        x = ((x - self.mean) / self.std).contiguous(memory_format=torch.channels_last)
        x = F.max_pool2d(F.relu(self.stem(x)), 3, 2, 1)
        return self.blocks(x).contiguous()

    def encode(self, frames: np.ndarray | list[np.ndarray]) -> np.ndarray:
        """uint8 [N, H, W, 3] frames -> float16 [N, 512, 7, 7] features, `batch_size` frames at a time."""
        arr = np.ascontiguousarray(np.stack(frames) if isinstance(frames, list) else frames, dtype=np.uint8)
        out = np.empty((len(arr), *FEATURE_SHAPE), np.float16)
        for i in range(0, len(arr), self.batch_size):
            out[i : i + self.batch_size] = self._forward(torch.from_numpy(arr[i : i + self.batch_size])).numpy()
        return out

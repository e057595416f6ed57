"""Backbones in plain PyTorch (no pretrained download): ResNet-50 truncated after layer3 (stride 16) or
layer2 (stride 8), and a small BasicBlock ResNet for the lite preset. Each ends with the projection to C
(the paper's "cascaded linear projection": a 1x1 conv, i.e. a per-pixel linear map, then LayerNorm)."""
from __future__ import annotations

import torch
from torch import nn

from needle.perception.model.config import ModelConfig


def _shortcut(in_ch: int, out_ch: int, stride: int) -> nn.Module | None:
    """ResNet's projection shortcut where a block changes resolution or width (None: identity)."""
    if stride == 1 and in_ch == out_ch:
        return None
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, in_ch: int, width: int, stride: int = 1):
        super().__init__()
        out_ch = width * self.expansion
        self.conv1 = nn.Conv2d(in_ch, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_ch, out_ch, stride)

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class BasicBlock(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = _shortcut(in_ch, out_ch, stride)

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


def _resnet50_trunk(in_channels: int, stride: int) -> tuple[nn.Sequential, int]:
    layers = [nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False), nn.BatchNorm2d(64),
              nn.ReLU(inplace=True), nn.MaxPool2d(3, stride=2, padding=1)]
    in_ch = 64
    stages = [(64, 3, 1), (128, 4, 2), (256, 6, 2)]        # layer1..layer3 of ResNet-50
    if stride == 8:
        stages = stages[:2]
    for width, blocks, first_stride in stages:
        for index in range(blocks):
            layers.append(Bottleneck(in_ch, width, first_stride if index == 0 else 1))
            in_ch = width * Bottleneck.expansion
    return nn.Sequential(*layers), in_ch


def _lite_trunk(in_channels: int, widths: tuple[int, int, int]) -> tuple[nn.Sequential, int]:
    stem, mid, out = widths
    layers = [nn.Conv2d(in_channels, stem, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(stem),
              nn.ReLU(inplace=True),
              BasicBlock(stem, mid, 2), BasicBlock(mid, out, 2), BasicBlock(out, out, 1)]
    return nn.Sequential(*layers), out


class Backbone(nn.Module):
    """Image (B, in_channels, S, S), values in [0, 1] -> features (B, C, S / stride, S / stride)."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        if config.backbone == "resnet50":
            self.trunk, features = _resnet50_trunk(config.in_channels, config.backbone_stride)
        else:
            if config.backbone_stride != 8:
                raise ValueError("the lite backbone has stride 8")
            self.trunk, features = _lite_trunk(config.in_channels, config.lite_widths)
        self.project = nn.Conv2d(features, config.dim, 1)
        self.norm = nn.LayerNorm(config.dim)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        # Centre the [0, 1] B-mode intensities (speckle mean ~0.5 is not assumed exactly; BN follows).
        feats = self.project(self.trunk((image - 0.5) * 4.0))
        return self.norm(feats.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)

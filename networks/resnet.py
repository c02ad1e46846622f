"""ResNet backbones in plain PyTorch (He et al. 2016): resnet50 as in the paper, smaller ones.

``ResNet.forward`` returns the feature maps at strides 4, 8, 16 and 32, the skip connections
of the U-shaped network. ``resnet_tiny`` is a narrow basic-block net for CPU training.
"""
from __future__ import annotations

from typing import List

import torch
from torch import nn

from scenecode_graph.errors import ModelError


def conv_bn(cin, cout, k=3, stride=1, relu=True):
    layers = [nn.Conv2d(cin, cout, k, stride, k // 2, bias=False), nn.BatchNorm2d(cout)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin, width, stride=1):
        super().__init__()
        cout = width * self.expansion
        self.body = nn.Sequential(conv_bn(cin, width, 3, stride), conv_bn(width, cout, 3, 1, False))
        self.short = (nn.Identity() if stride == 1 and cin == cout
                      else conv_bn(cin, cout, 1, stride, False))

    def forward(self, x):
        return torch.relu(self.body(x) + self.short(x))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin, width, stride=1):
        super().__init__()
        cout = width * self.expansion
        self.body = nn.Sequential(conv_bn(cin, width, 1), conv_bn(width, width, 3, stride),
                                  conv_bn(width, cout, 1, 1, False))
        self.short = (nn.Identity() if stride == 1 and cin == cout
                      else conv_bn(cin, cout, 1, stride, False))

    def forward(self, x):
        return torch.relu(self.body(x) + self.short(x))


# name: (block, blocks per stage, stage widths, stem width)
SPECS = {
    "resnet50": (Bottleneck, (3, 4, 6, 3), (64, 128, 256, 512), 64),
    "resnet34": (BasicBlock, (3, 4, 6, 3), (64, 128, 256, 512), 64),
    "resnet18": (BasicBlock, (2, 2, 2, 2), (64, 128, 256, 512), 64),
    "resnet_tiny": (BasicBlock, (1, 1, 1, 1), (16, 32, 64, 128), 16),
}


class ResNet(nn.Module):
    def __init__(self, name: str):
        super().__init__()
        if name not in SPECS:
            raise ModelError(f"backbone {name!r} unknown; choose one of {tuple(SPECS)}")
        block, depths, widths, stem = SPECS[name]
        self.stem = nn.Sequential(conv_bn(3, stem, 7, 2), nn.MaxPool2d(3, 2, 1))
        stages, cin = [], stem
        for i, (n, w) in enumerate(zip(depths, widths)):
            blocks = []
            for j in range(n):
                blocks.append(block(cin, w, 2 if (j == 0 and i > 0) else 1))
                cin = w * block.expansion
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.ModuleList(stages)
        self.channels = [w * block.expansion for w in widths]

    def forward(self, x) -> List[torch.Tensor]:
        x = self.stem(x)
        out = []
        for stage in self.stages:
            x = stage(x)
            out.append(x)
        return out  # strides 4, 8, 16, 32

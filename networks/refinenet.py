"""RefineNet units (Lin et al. 2017) with batch normalisation after every convolution (paper 3).

A unit takes a coarse path and a finer skip feature, adapts each with residual conv units,
fuses them at the finer resolution (multi-resolution fusion), applies chained residual pooling
and one output residual conv unit.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def conv_bn(cin, cout, k=3):
    return nn.Sequential(nn.Conv2d(cin, cout, k, 1, k // 2, bias=False), nn.BatchNorm2d(cout))


class ResidualConvUnit(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.body = nn.Sequential(nn.ReLU(), conv_bn(c, c), nn.ReLU(), conv_bn(c, c))

    def forward(self, x):
        return x + self.body(x)


class ChainedResidualPooling(nn.Module):
    def __init__(self, c, stages=2):
        super().__init__()
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.MaxPool2d(5, 1, 2), conv_bn(c, c)) for _ in range(stages))

    def forward(self, x):
        x = torch.relu(x)
        out, path = x, x
        for block in self.blocks:
            path = block(path)
            out = out + path
        return out


class RefineNetUnit(nn.Module):
    """Fuse ``coarse`` (channels ``c``, or None for the top unit) with ``skip`` (``cin``)."""

    def __init__(self, cin: int, c: int, has_coarse: bool = True):
        super().__init__()
        self.adapt = nn.Sequential(conv_bn(cin, c), ResidualConvUnit(c))
        self.has_coarse = has_coarse
        if has_coarse:
            self.coarse_rcu = ResidualConvUnit(c)
            self.fuse_skip = conv_bn(c, c)
            self.fuse_coarse = conv_bn(c, c)
        self.crp = ChainedResidualPooling(c)
        self.out = ResidualConvUnit(c)

    def forward(self, skip, coarse=None):
        x = self.adapt(skip)
        if self.has_coarse:
            up = F.interpolate(self.fuse_coarse(self.coarse_rcu(coarse)), size=x.shape[-2:],
                               mode="bilinear", align_corners=False)
            x = self.fuse_skip(x) + up
        return self.out(self.crp(x))


class RefineNetDecoder(nn.Module):
    """Four units from stride 32 to stride 4; returns the last unit's features (stride 4)."""

    def __init__(self, in_channels, c):
        super().__init__()
        self.units = nn.ModuleList(
            RefineNetUnit(cin, c, has_coarse=(i > 0))
            for i, cin in enumerate(reversed(list(in_channels))))

    def forward(self, feats):
        x = None
        for unit, skip in zip(self.units, reversed(feats)):
            x = unit(skip, x)
        return x

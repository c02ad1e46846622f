"""The paper's linear decoder (section 3): prediction affine in the code, nonlinear in the image.

    f(c)  = W c + w0                      (code broadcast spatially, 1x1 conv to width F)
    m(c)  = [f(c), R, f(c) * R]           (three-fold concatenation with the RefineNet features R)
    y(c)  = up(conv(m(c)))                (convolution without nonlinearity, bilinear upsampling)

f is affine in c and R does not depend on c, so y(c) = y(0) + J c exactly. ``affine`` returns
y(0) and J in one batched pass by reading the linear part off the layers.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class LinearDecoder(nn.Module):
    def __init__(self, feat_channels: int, code_size: int, out_channels: int, kernel: int = 3):
        super().__init__()
        self.code_size = code_size
        self.out_channels = out_channels
        if code_size > 0:
            self.code_proj = nn.Linear(code_size, feat_channels)  # = 1x1 conv of the broadcast
            cin = 3 * feat_channels
        else:
            cin = feat_channels  # discriminative baseline: no code
        self.conv = nn.Conv2d(cin, out_channels, kernel, 1, kernel // 2)

    def _up(self, y, size):
        return F.interpolate(y, size=size, mode="bilinear", align_corners=False)

    def forward(self, feats: torch.Tensor, code: torch.Tensor, size) -> torch.Tensor:
        """feats BxFxhxw, code BxK -> BxOxHxW at ``size`` = (H, W)."""
        if self.code_size == 0:
            return self._up(self.conv(feats), size)
        f = self.code_proj(code)[:, :, None, None].expand_as(feats)
        return self._up(self.conv(torch.cat([f, feats, f * feats], 1)), size)

    def affine(self, feats: torch.Tensor, size):
        """(y0 BxOxHxW, J BxOxHxWxK) with y(c) = y0 + J c."""
        b = feats.shape[0]
        k = self.code_size
        y0 = self.forward(feats, feats.new_zeros(b, k), size)
        if k == 0:
            return y0, y0.new_zeros(*y0.shape, 0)
        # the part linear in c is conv([W c, 0, (W c) * R]) without bias. Per input channel f
        # the code enters as a scalar (W c)_f, so J[o, k] = sum_f (A_of * 1 + C_of * R_f) W_fk:
        # one depthwise conv per (f, o) pair, then a matmul with W (cheaper than K full convs)
        fch = feats.shape[1]
        wa, wc = self.conv.weight[:, :fch], self.conv.weight[:, 2 * fch:]  # O x F x k x k
        dw = lambda x, w: F.conv2d(x, w.transpose(0, 1).reshape(-1, 1, *w.shape[-2:]),  # noqa
                                   None, 1, self.conv.padding, groups=fch)
        g = dw(torch.ones_like(feats), wa) + dw(feats, wc)  # B x (F O) x h x w
        g = g.view(b, fch, self.out_channels, *feats.shape[-2:])
        j = torch.einsum("bfohw,fk->bokhw", g, self.code_proj.weight)
        j = self._up(j.flatten(1, 2), size).view(b, self.out_channels, k, *size)
        return y0, j.permute(0, 1, 3, 4, 2)

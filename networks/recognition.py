"""VGG-like fully convolutional recognition models: target image -> code mean and log-variance.

The depth encoder reads proximity (1 channel), the semantic one the one-hot labels (C
channels); both only exist during training (paper Fig. 2, dashed boxes).
"""
from __future__ import annotations

from torch import nn


class RecognitionEncoder(nn.Module):
    def __init__(self, in_channels: int, code_size: int, width: int = 16, stages: int = 5):
        super().__init__()
        layers, cin = [], in_channels
        for i in range(stages):
            cout = width * 2 ** min(i, 3)
            # VGG pattern: two 3x3 convs, the second one strided
            layers += [nn.Conv2d(cin, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout),
                       nn.ReLU(inplace=True),
                       nn.Conv2d(cout, cout, 3, 2, 1, bias=False), nn.BatchNorm2d(cout),
                       nn.ReLU(inplace=True)]
            cin = cout
        self.features = nn.Sequential(*layers)
        self.head = nn.Conv2d(cin, 2 * code_size, 1)  # fully convolutional, then averaged
        self.code_size = code_size

    def forward(self, x):
        h = self.head(self.features(x)).mean(dim=(2, 3))
        mu, logvar = h[:, :self.code_size], h[:, self.code_size:]
        return mu, logvar.clamp(-20.0, 10.0)  # keeps exp(logvar) finite in the KL

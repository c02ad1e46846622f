"""Worked example of the extension API (docs/adding_a_factor.md): a measured depth image tied to
a keyframe's depth code, r = D_A(c)[u] - d_meas[u] on D(a) (turns the system into an RGB-D one).

Pixels with d_meas <= 0 (no measurement) or an invalid decoded proximity are dropped.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from .base import DenseFactor, DenseResidual, ResidualConfig, Rows
from .warp import strided_pixels


class DepthMeasurementResidual(DenseResidual):
    kind = "depth"

    def __init__(self, kf_a, key_depth_a: int, measured_depth: np.ndarray,
                 config: Optional[ResidualConfig] = None):
        config = self.begin([key_depth_a], config)
        cd = self.decoder_size(kf_a, "keyframe", "prox_jacobian")
        index, _ = strided_pixels(kf_a.camera, config.stride)
        super().__init__([key_depth_a], [cd], len(index), 1, config)
        self.decoder = self.depth_decoder(kf_a, "keyframe", index)
        measured = self.check_array("measured depth", measured_depth, kf_a.camera.shape)
        self.measured = measured.reshape(-1)[index]

    def prepare(self, variables, jacobians):
        depth, ok, ddp = self.decoder.at(variables[0], jacobians)
        return depth, ddp, ok & (self.measured > 0)

    def rows(self, state, sl, jacobians):
        depth, ddp, ok = state
        r = (depth[sl] - self.measured[sl])[:, None]
        blocks = [(ddp[sl], self.decoder.jp[sl])] if jacobians else None  # dd/dp * Jp
        return Rows(r, blocks, ok[sl].astype(float))


class DepthMeasurementFactor(DenseFactor):
    """gtsam.CustomFactor on D(a): the decoded depth should match a measured depth image."""

    def __init__(self, kf_a, key_depth_a: int, measured_depth: np.ndarray,
                 config: Optional[ResidualConfig] = None):
        super().__init__(DepthMeasurementResidual(kf_a, key_depth_a, measured_depth, config))

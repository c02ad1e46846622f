"""Zero-code prior (paper section 4): r = c / sigma on one code, the CVAE's N(0, I) prior.

Equivalent to ``gtsam.PriorFactorVector(key, zeros, Isotropic.Sigma(dim, sigma))``; built on
the same base as the dense factors (no robust loss, uncompressed: it is already small).
"""
from __future__ import annotations

import numpy as np

from scenecode_graph.errors import FactorError
from scenecode_graph.keys import describe

from .base import DenseFactor, DenseResidual, ResidualConfig, Rows


class CodePriorResidual(DenseResidual):
    kind = "code_prior"

    def __init__(self, key: int, dim: int, sigma: float):
        if int(dim) != dim or dim < 1:
            raise FactorError(f"code_prior factor ({describe(key)}): dim must be a positive "
                              f"integer, got {dim}")
        config = ResidualConfig(sigma=float(sigma), huber=None, compress=False)
        super().__init__([key], [int(dim)], int(dim), 1, config)
        self._eye = np.eye(int(dim))

    def prepare(self, variables, jacobians):
        return variables[0]

    def rows(self, state, sl, jacobians):
        r = state[sl, None]
        weight = np.ones(len(r))
        return Rows(r, [self._eye[sl]] if jacobians else None, weight)


class CodePriorFactor(DenseFactor):
    """gtsam.CustomFactor on one code key: the zero-code prior with standard deviation sigma."""

    def __init__(self, key: int, dim: int, sigma: float = 1.0):
        super().__init__(CodePriorResidual(key, dim, sigma))

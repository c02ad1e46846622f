"""Zero-code prior (paper section 4): r = c / sigma on one code, the CVAE's N(0, I) prior.

Equivalent to ``gtsam.PriorFactorVector(key, zeros, Isotropic.Sigma(dim, sigma))``; built on
the same base as the dense factors (no robust loss, uncompressed: it is already small).
"""
from __future__ import annotations

import numpy as np

from scenecode_graph.errors import FactorError

from .base import DenseFactor, DenseResidual, ResidualConfig, Rows


class CodePriorResidual(DenseResidual):
    kind = "code_prior"

    def __init__(self, key: int, dim: int, sigma: float):
        self.name = self.factor_name([key])
        if int(dim) != dim or dim < 1:
            raise self.fail(f"dim must be a positive integer, got {dim}")
        try:
            config = ResidualConfig(sigma=sigma, huber=None, compress=False)
        except FactorError as e:  # name the factor and its key, not only the config
            raise self.fail(str(e).replace("ResidualConfig: ", "", 1)) from None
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

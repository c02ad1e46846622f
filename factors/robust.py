"""Per-residual robust losses, applied inside a dense factor (one weight per pixel, not per factor).

For a whitened residual block r_i (one pixel: 1 value, or C values for semantics) with norm s_i,
the cost is rho(s_i) and the IRLS weight w_i = rho'(s_i) / s_i. Weighted rows sqrt(w_i) r_i give
the exact gradient sum_i rho'(s_i) ds_i/dx of the robust cost, and the Gauss-Newton Hessian
approximation sum_i w_i J_i^T J_i.
"""
from __future__ import annotations

from typing import Optional, Tuple

import numpy as np


def huber(norm: np.ndarray, k: Optional[float]) -> Tuple[np.ndarray, np.ndarray]:
    """(rho(s), w(s)) of the Huber loss with threshold ``k`` (whitened units); k=None: quadratic.

    rho(s) = s^2/2 for s <= k, k s - k^2/2 beyond; w = min(1, k/s). Note 2 rho(s) >= w s^2,
    with equality inside the threshold: the difference is what the remainder row carries.
    """
    sq = 0.5 * norm * norm
    if k is None:
        return sq, np.ones_like(norm)
    outer = norm > k
    rho = np.where(outer, k * norm - 0.5 * k * k, sq)
    with np.errstate(divide="ignore"):
        w = np.where(outer, k / np.where(outer, norm, 1.0), 1.0)
    return rho, w

"""Linear decoders with a known true code, built from ground truth: estimators tested on truth.

``oracle_decoding(frame, rng, true_depth_code, true_semantic_code)`` gives LinearDecodings whose
decoders reproduce the frame's true proximity and (smoothed one-hot) semantic logits exactly at
the given true codes, and deviate from them at the zero code along smooth random Jacobians.
An optimiser that works recovers the true codes (and poses) from zero; the trained network is
not needed. Used by the backend's tests and as a network-independent check in benchmarks.
"""
from __future__ import annotations

from typing import List, Optional

import numpy as np

from factors.scene import smooth_fields

from .classes import NUM_CLASSES
from .data.frame import Frame
from .errors import DataError
from .linear_decoding import LinearDecoding, depth_to_proximity


def oracle_decoding(frame: Frame, rng: np.random.Generator, depth_code: np.ndarray,
                    semantic_code: Optional[np.ndarray] = None, prox_scale: float = 0.02,
                    logit_scale: float = 1.0, confidence: float = 4.0,
                    levels: int = 3) -> List[LinearDecoding]:
    """Pyramid of LinearDecodings that equal the truth at (depth_code, semantic_code)."""
    h, w = frame.camera.shape
    cd = len(depth_code)
    jp = prox_scale * smooth_fields(rng, h, w, cd, 3, 2.0)
    p_true = depth_to_proximity(frame.depth.astype(np.float64))
    prox0 = p_true - jp @ depth_code
    l0 = js = None
    if semantic_code is not None and frame.labels is not None:
        cs = len(semantic_code)
        onehot = np.eye(NUM_CLASSES + 1)[frame.labels][..., 1:]  # unknown -> all zero
        true_logits = confidence * onehot
        js = logit_scale * smooth_fields(rng, h, w, NUM_CLASSES * cs, 3, 2.0).reshape(
            h, w, NUM_CLASSES, cs)
        l0 = true_logits - js @ semantic_code
    base = LinearDecoding(frame.camera, frame.gray, prox0, jp, l0, js, None)
    return base.pyramid(levels)


class OracleDecoder:
    """A SLAM "decoder" (frame -> pyramid of LinearDecodings) built from the frame's ground truth.

    Each keyframe gets random true codes (``code_std`` x standard normal, seeded by the frame
    index), so its zero-code depth and labels are wrong and the optimiser has something to find.
    """

    def __init__(self, depth_code: int = 8, semantic_code: int = 8, levels: int = 4,
                 code_std: float = 0.5, seed: int = 0):
        self.depth_code, self.semantic_code = depth_code, semantic_code
        self.levels, self.code_std, self.seed = levels, code_std, seed

    def __call__(self, frame: Frame) -> List[LinearDecoding]:
        if frame.depth is None or frame.labels is None:
            raise DataError("the oracle decoder needs ground-truth depth and labels", frame.source)
        rng = np.random.default_rng([self.seed, frame.index])
        c_d = self.code_std * rng.normal(size=self.depth_code)
        c_s = self.code_std * rng.normal(size=self.semantic_code)
        return oracle_decoding(frame, rng, c_d, c_s, levels=self.levels)

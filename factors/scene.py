"""Small synthetic two-view scenes with random smooth linear decoders, no network needed.

Used by the factor tests, the speed benchmark and the worked example: smooth, textured images
(sums of random sinusoids) and smooth proximity / logit fields with smooth Jacobians, so that
every residual is differentiable away from bilinear cell borders.
"""
from __future__ import annotations

from typing import Tuple

import gtsam
import numpy as np

from scenecode_graph.geometry import PinholeCamera
from scenecode_graph.linear_decoding import LinearDecoding, depth_to_proximity


def smooth_fields(rng: np.random.Generator, h: int, w: int, channels: int, waves: int = 4,
                  max_freq: float = 3.0) -> np.ndarray:
    """H x W x channels sums of random low-frequency sinusoids, amplitude ~1."""
    v, u = np.mgrid[0:h, 0:w]
    x, y = u / w, v / h
    out = np.zeros((h, w, channels))
    for _ in range(waves):
        fx, fy = rng.uniform(-max_freq, max_freq, (2, channels))
        ph = rng.uniform(0, 2 * np.pi, channels)
        amp = rng.normal(size=channels) / np.sqrt(waves)
        out += amp * np.sin(2 * np.pi * (x[..., None] * fx + y[..., None] * fy) + ph)
    return out


def decoding(rng: np.random.Generator, camera: PinholeCamera, depth_code: int = 8,
             semantic_code: int = 0, classes: int = 13, depth_range=(1.5, 3.0),
             jacobian_scale: float = 0.01) -> LinearDecoding:
    """A keyframe's LinearDecoding with random smooth P0, Jp (and S0, Js)."""
    h, w = camera.shape
    lo, hi = depth_range
    depth = lo + (hi - lo) * (0.5 + 0.5 * np.tanh(smooth_fields(rng, h, w, 1, 3, 1.5)[..., 0]))
    intensity = 0.5 + 0.2 * smooth_fields(rng, h, w, 1, 6, 6.0)[..., 0]
    jp = jacobian_scale * smooth_fields(rng, h, w, depth_code, 3, 2.0)
    l0 = js = None
    if semantic_code:
        l0 = 2.0 * smooth_fields(rng, h, w, classes, 3, 2.0)
        js = 0.1 * smooth_fields(rng, h, w, classes * semantic_code, 2, 2.0).reshape(
            h, w, classes, semantic_code)
    return LinearDecoding(camera, np.clip(intensity, 0, 1), depth_to_proximity(depth), jp,
                          l0, js, None)


def two_views(seed: int = 0, width: int = 32, height: int = 24, depth_code: int = 8,
              semantic_code: int = 0, classes: int = 13
              ) -> Tuple[LinearDecoding, LinearDecoding, gtsam.Pose3, gtsam.Pose3]:
    """(kf_a, kf_b, T_wA, T_wB): two keyframes with a small random relative motion."""
    rng = np.random.default_rng(seed)
    cam = PinholeCamera.from_fov(width, height, 60.0)
    kf_a = decoding(rng, cam, depth_code, semantic_code, classes)
    kf_b = decoding(rng, cam, depth_code, semantic_code, classes)
    T_a = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(scale=0.3, size=3)), rng.normal(size=3))
    rel = gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(scale=0.03, size=3)),
                      rng.normal(scale=0.08, size=3))
    return kf_a, kf_b, T_a, T_a.compose(rel)

"""A tiny procedural dataset for tests and smoke runs (``--data toy``): no rendering, just
images whose colour, depth and labels are consistent enough to learn from.

Each frame: a floor (lower part) and a wall (upper part) at random depths, and a few
axis-aligned boxes of random classes in front; the colour is a per-class tint plus noise.
"""
from __future__ import annotations

import numpy as np

from scenecode_graph.classes import CLASS_COLOURS, CLASS_ID, NUM_CLASSES
from scenecode_graph.data.frame import Frame
from scenecode_graph.geometry import PinholeCamera


def toy_frames(n: int, width: int, height: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    cam = PinholeCamera.from_fov(width, height, 60.0)
    v, u = np.mgrid[0:height, 0:width]
    frames = []
    for i in range(n):
        horizon = rng.uniform(0.3, 0.6) * height
        wall_d = rng.uniform(2.0, 5.0)
        depth = np.where(v < horizon, wall_d,
                         wall_d * (horizon / np.maximum(v, horizon + 1)) * 1.5).astype(np.float32)
        labels = np.where(v < horizon, CLASS_ID["wall"], CLASS_ID["floor"]).astype(np.uint8)
        for _ in range(rng.integers(1, 4)):
            x0, y0 = rng.integers(0, width - 4), rng.integers(0, height - 4)
            x1 = min(width, x0 + rng.integers(4, width // 2))
            y1 = min(height, y0 + rng.integers(4, height // 2))
            box = (u >= x0) & (u < x1) & (v >= y0) & (v < y1)
            depth[box] = rng.uniform(0.8, 0.9) * depth[box].min()
            labels[box] = rng.integers(1, NUM_CLASSES + 1)
        labels[rng.random((height, width)) < 0.02] = 0  # some unknown pixels
        rgb = CLASS_COLOURS[labels].astype(np.float32) / 255.0
        rgb = rgb * (0.6 + 0.4 / depth[..., None]) + 0.05 * rng.standard_normal(rgb.shape)
        frames.append(Frame(np.clip(rgb, 0, 1).astype(np.float32), cam, depth, labels,
                            timestamp=float(i), index=i, source=f"toy[{seed}]/{i}"))
    return frames

"""``SyntheticSequence``: a FrameSource of rendered views along a camera walk in one room."""
from __future__ import annotations

import numpy as np

from ...errors import DataError
from ...geometry import PinholeCamera
from ..frame import Frame, FrameSource
from .render import render_frame
from .scene import make_room
from .trajectory import make_trajectory

HOLD_OUT_SEED = 1_000_000   # seeds >= this are the held-out test scenes
DEFAULT_HFOV_DEG = 60.0     # SceneNet RGB-D's horizontal field of view


def held_out_seed(i: int) -> int:
    """Seed of the i-th held-out test scene (i >= 0)."""
    if not 0 <= int(i) < HOLD_OUT_SEED:
        raise DataError(f"held-out scene index must be in 0..{HOLD_OUT_SEED - 1}, got {i}")
    return HOLD_OUT_SEED + int(i)


class SyntheticSequence(FrameSource):
    """``num_frames`` views of the room of ``seed`` (rendered lazily, deterministic per seed).

    ``hold_out=True`` maps a seed s < HOLD_OUT_SEED to the held-out test scene
    s + HOLD_OUT_SEED; seeds >= HOLD_OUT_SEED are held-out scenes in either case.
    """

    name = "synthetic"

    def __init__(self, seed: int = 0, num_frames: int = 50, width: int = 256, height: int = 192,
                 baseline: str = "default", hold_out: bool = False,
                 hfov_deg: float = DEFAULT_HFOV_DEG):
        seed = int(seed)
        if seed < 0:
            raise DataError(f"synthetic seed must be >= 0, got {seed}")
        if hold_out and seed < HOLD_OUT_SEED:
            seed += HOLD_OUT_SEED
        self.seed = seed
        self.held_out = seed >= HOLD_OUT_SEED
        self.baseline = baseline
        self.camera = PinholeCamera.from_fov(int(width), int(height), hfov_deg)
        self.room = make_room(seed)
        rng = np.random.default_rng([seed, 0x7A1])
        self.poses = make_trajectory(self.room, int(num_frames), rng, baseline)
        self.name = f"synthetic(seed={seed})"

    def __len__(self) -> int:
        return len(self.poses)

    def _load(self, i: int) -> Frame:
        return render_frame(self.room, self.poses[i], self.camera, index=i,
                            source=f"{self.name}[{i}]")

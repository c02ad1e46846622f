"""The keyframe map: per keyframe its image, the network outputs precomputed once, and its keys.

Each keyframe ``i`` owns up to three GTSAM variables (scenecode_graph.keys): ``X(i)`` its pose
T_world_cam (Pose3), ``D(i)`` its depth code and ``S(i)`` its semantic code (vectors; ``S(i)``
only where the decoding has a semantic code). The
current estimate of all of them lives in one ``gtsam.Values`` (``KeyframeMap.values``), which
the optimiser updates; everything a keyframe shows (depth, labels, entropy) is decoded from it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Iterator, List, Optional

import gtsam
import numpy as np

from .data.frame import Frame
from .errors import SceneCodeError
from .keys import D, S, X, value_at
from .linear_decoding import LinearDecoding, softmax


@dataclass
class Keyframe:
    """One keyframe: its frame, its network outputs per pyramid level, and its keys."""

    index: int
    frame: Frame
    levels: List[LinearDecoding]  # levels[l] = outputs at pyramid level l
    depth_std: Optional[np.ndarray] = None  # per-pixel depth std (m) from code marginals
    semantic_entropy: Optional[np.ndarray] = None

    @property
    def pose_key(self) -> int:
        return X(self.index)

    @property
    def depth_key(self) -> int:
        return D(self.index)

    @property
    def semantic_key(self) -> int:
        return S(self.index)

    @property
    def depth_code_size(self) -> int:
        return self.levels[0].depth_code_size

    @property
    def semantic_code_size(self) -> int:
        return self.levels[0].semantic_code_size

    def level(self, level: int) -> LinearDecoding:
        if not 0 <= level < len(self.levels):
            raise SceneCodeError(f"keyframe {self.index} has pyramid levels "
                                 f"0..{len(self.levels) - 1}, level {level} was asked for")
        return self.levels[level]


@dataclass
class KeyframeMap:
    """All keyframes and the current estimate of their variables."""

    keyframes: Dict[int, Keyframe] = field(default_factory=dict)
    values: gtsam.Values = field(default_factory=gtsam.Values)

    def add(self, frame: Frame, levels: List[LinearDecoding], pose: gtsam.Pose3,
            index: Optional[int] = None) -> Keyframe:
        """Add a keyframe with zero codes (the most likely code, paper sec. 4) at ``pose``."""
        if index is None:
            index = 0 if not self.keyframes else max(self.keyframes) + 1
        if index in self.keyframes:
            raise SceneCodeError(f"keyframe {index} already exists")
        kf = Keyframe(index, frame, levels)
        if kf.depth_code_size == 0:
            raise SceneCodeError(f"keyframe {index}: its decoding has no depth code (a "
                                 f"code-size-0, discriminative model?); the backend optimises "
                                 f"codes, so it needs a model with code size > 0")
        self.keyframes[index] = kf
        self.values.insert(kf.pose_key, pose)
        self.values.insert(kf.depth_key, np.zeros(kf.depth_code_size))
        if kf.semantic_code_size:
            self.values.insert(kf.semantic_key, np.zeros(kf.semantic_code_size))
        return kf

    def remove(self, i: int) -> None:
        """Remove keyframe ``i`` and its variables from the map (the others are unchanged)."""
        kf = self.keyframes.pop(i)
        for key in (kf.pose_key, kf.depth_key, kf.semantic_key):
            if self.values.exists(key):
                self.values.erase(key)

    def __len__(self) -> int:
        return len(self.keyframes)

    def __iter__(self) -> Iterator[Keyframe]:
        return iter(self.keyframes[i] for i in sorted(self.keyframes))

    def __getitem__(self, i: int) -> Keyframe:
        return self.keyframes[i]

    @property
    def indices(self) -> List[int]:
        return sorted(self.keyframes)

    # -- current estimate ---------------------------------------------------------------
    def pose(self, i: int) -> gtsam.Pose3:
        return self.values.atPose3(X(i))

    def depth_code(self, i: int) -> np.ndarray:
        return self.values.atVector(D(i))

    def semantic_code(self, i: int) -> np.ndarray:
        return self.values.atVector(S(i))

    def update(self, values: gtsam.Values) -> None:
        """Take the optimiser's estimate for every variable of the map that it contains."""
        for key in list(self.values.keys()):
            if values.exists(key):
                self.values.erase(key)
                self.values.insert(key, value_at(values, key))

    def depth(self, i: int, level: int = 0, zero_code: bool = False) -> np.ndarray:
        kf = self.keyframes[i]
        code = np.zeros(kf.depth_code_size) if zero_code else self.depth_code(i)
        return kf.level(level).depth(code)

    def logits(self, i: int, level: int = 0, zero_code: bool = False) -> np.ndarray:
        kf = self.keyframes[i]
        if kf.level(level).num_classes == 0:
            raise SceneCodeError(f"keyframe {i}: its decoding has no semantic output")
        # a semantic code of size 0 has no variable: the labels are the network's S0
        code = (np.zeros(kf.semantic_code_size) if zero_code or not kf.semantic_code_size
                else self.semantic_code(i))
        return kf.level(level).logits(code)

    def probabilities(self, i: int, level: int = 0, zero_code: bool = False) -> np.ndarray:
        return softmax(self.logits(i, level, zero_code))

    def labels(self, i: int, level: int = 0, zero_code: bool = False) -> np.ndarray:
        """HxW NYU13 ids (argmax channel + 1)."""
        return (self.logits(i, level, zero_code).argmax(-1) + 1).astype(np.uint8)

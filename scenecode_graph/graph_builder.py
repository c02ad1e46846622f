"""Builds the factor graph of a keyframe map for each stage of the paper's mapping schedule.

Section 5: "we first jointly optimise the geometry and poses, then optimise the semantic residual,
and lastly jointly optimise both geometry and semantics". The stages here:

* ``geometry``  photometric + geometric factors between overlapping pairs, zero-code priors on the
  depth codes, a gauge prior on the first (oldest) pose of each group of linked keyframes
  that holds no fixed keyframe;
* ``semantics`` semantic factors with the data association fixed by the current depths and poses
  (FixedAssociationSemanticFactor), zero-code priors on the semantic codes: only semantic codes
  move;
* ``joint``     everything: photometric, geometric and full semantic factors, all priors.

Pairs are linked, in both directions, when enough of each view lands in the other (both
overlaps reach ``min_overlap``). Keyframes listed
in ``fixed`` (old keyframes of a sliding window) are held by tight priors at their estimate.
The graph is a plain ``gtsam.NonlinearFactorGraph``: users may add their own factors to it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

import gtsam
import numpy as np

from factors import (CodePriorFactor, DepthMeasurementFactor, FixedAssociationSemanticFactor,
                     GeometricFactor, LabelPriorFactor, PhotometricFactor, ResidualConfig,
                     SemanticFactor)

from .errors import check_config
from .geometry import correspondences, downsample_depth, relative_pose
from .keyframes import KeyframeMap
from .keys import prior_at

STAGES = ("geometry", "semantics", "joint")


@dataclass
class GraphConfig:
    level: int = 1  # pyramid level the dense factors work on
    photometric: Optional[ResidualConfig] = field(
        default_factory=lambda: ResidualConfig.default("photometric"))
    geometric: Optional[ResidualConfig] = field(
        default_factory=lambda: ResidualConfig.default("geometric"))
    semantic: Optional[ResidualConfig] = field(
        default_factory=lambda: ResidualConfig.default("semantic"))
    # zero-code prior sigmas, chosen on training-range scenes (seeds 500100+, two-view and SLAM):
    # many dense pixels outweigh a unit prior and pull codes to locally consistent but wrong
    # solutions (depth got worse with sigma 1; 0.1 improves pose and depth). The semantic
    # residual is anchored to no measurement and its data association comes from estimated
    # depth and poses: mono SLAM on 4 training rooms, fused minus zero-code mIoU (points):
    # sigma 0.5: mean -3.0 (one room -11); 0.1: +0.05 (-7.3 .. +5.2); 0.05: +0.4 (-1.7 .. +1.8)
    depth_prior_sigma: float = 0.1
    semantic_prior_sigma: float = 0.05
    gauge_sigma: float = 1e-6
    fixed_sigma: float = 1e-6
    min_overlap: float = 0.25  # fraction of pixels of A that land in B
    depth_measurement: Optional[ResidualConfig] = None  # RGB-D mode: ties codes to measured depth
    # optional label-space prior (LabelPriorFactor) on each keyframe's semantic code in the
    # stages with semantics: keeps its labels near its own zero-code prediction
    label_prior: Optional[ResidualConfig] = None

    def __post_init__(self):
        # checked here, where the setting is made, not at the first factor a solve builds
        check_config("GraphConfig", "level", self.level,
                     isinstance(self.level, (int, np.integer)) and self.level >= 0,
                     "an integer >= 0")
        for name in ("depth_prior_sigma", "semantic_prior_sigma", "gauge_sigma", "fixed_sigma"):
            value = getattr(self, name)
            check_config("GraphConfig", name, value,
                         isinstance(value, (int, float, np.number)) and bool(
                             np.isfinite(value) and value > 0), "finite and positive")
        check_config("GraphConfig", "min_overlap", self.min_overlap,
                     isinstance(self.min_overlap, (int, float, np.number))
                     and bool(0 <= self.min_overlap <= 1), "in [0, 1]")


class KeyframeGraph(gtsam.NonlinearFactorGraph):
    """A NonlinearFactorGraph that remembers each factor's type (``kinds[i]`` of factor i).

    GTSAM hands back a CustomFactor as the bare C++ type, so the builder records the type names
    ('photometric', 'geometric', 'semantic', 'semantic_fixed', 'code_prior', 'prior_pose', ...)
    for logging and for rerun's factor-graph view. ``held`` lists the keyframes that the graph
    holds fixed (its 'fixed' priors): they are in the graph but not estimated by it.
    """

    def __init__(self):
        super().__init__()
        self.kinds: List[str] = []
        self.held: List[int] = []

    def add(self, factor, kind: Optional[str] = None):
        super().add(factor)
        # factors put in by GTSAM's own methods (push_back, addPriorPose3, ...) are not seen
        # here: pad their slots, so that kinds[i] stays factor i's
        self.kinds += [None] * (self.size() - 1 - len(self.kinds))
        self.kinds.append(kind or getattr(factor, "kind", type(factor).__name__))

    def kind(self, i: int) -> str:
        """Factor i's type: as recorded by ``add``, else its class name."""
        recorded = self.kinds[i] if i < len(self.kinds) else None
        return recorded or type(self.at(i)).__name__


def errors_by_kind(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> Dict[str, float]:
    """The graph's error split by factor type ({'photometric': ..., 'code_prior': ...}); the
    parts sum to ``graph.error(values)``. Right after the solver's own error evaluation this
    costs little: each dense factor caches its evaluation at the values it last saw."""
    out: Dict[str, float] = {}
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:  # removed factors leave a null slot
            continue
        kind = graph.kind(i) if isinstance(graph, KeyframeGraph) else type(f).__name__
        out[kind] = out.get(kind, 0.0) + float(f.error(values))
    return out


def overlap(kmap: KeyframeMap, a: int, b: int, level: Optional[int] = None) -> float:
    """Fraction of keyframe a's pixels that land inside b's image in front of it (current depth),
    at pyramid ``level`` (default 2, or the coarsest both keyframes have: enough to judge)."""
    if level is None:
        level = min(2, len(kmap[a].levels) - 1, len(kmap[b].levels) - 1)
    cam_a = kmap[a].level(level).camera
    cam_b = kmap[b].level(level).camera
    _, _, valid = correspondences(cam_a, kmap.depth(a, level),
                                  relative_pose(kmap.pose(a), kmap.pose(b)), cam_b)
    return float(valid.mean())


def overlapping_pairs(kmap: KeyframeMap, indices: Optional[Iterable[int]] = None,
                      min_overlap: float = 0.25, new: Optional[Iterable[int]] = None
                      ) -> List[Tuple[int, int]]:
    """Ordered pairs (a, b), both directions, whose overlap reaches ``min_overlap``.

    With ``new``, only pairs involving one of those keyframes are considered.
    """
    idx = sorted(kmap.indices if indices is None else indices)
    new = None if new is None else set(new)
    pairs = []
    for i, a in enumerate(idx):
        for b in idx[i + 1:]:
            if new is not None and a not in new and b not in new:
                continue
            if overlap(kmap, a, b) >= min_overlap and overlap(kmap, b, a) >= min_overlap:
                pairs += [(a, b), (b, a)]
    return pairs


def build_graph(kmap: KeyframeMap, pairs: Sequence[Tuple[int, int]], stage: str,
                config: GraphConfig = GraphConfig(), fixed: Iterable[int] = (),
                gauge: Optional[int] = None) -> KeyframeGraph:
    """The factor graph of one stage over the keyframes that ``pairs`` (or ``gauge``) touch."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; stages are {STAGES}")
    fixed = set(fixed)
    involved = sorted({k for p in pairs for k in p} | ({gauge} if gauge is not None else set()))
    graph = KeyframeGraph()
    geometry = stage in ("geometry", "joint")
    semantics = stage in ("semantics", "joint")
    semantic = {"semantics": "fixed", "joint": "full"}.get(stage)
    add_pair_factors(graph, kmap, pairs, config, geometry=geometry, semantic=semantic)
    for i in involved:
        add_keyframe_priors(graph, kmap, i, config, geometry=geometry, semantics=semantics)
        if i in fixed:
            _hold(graph, kmap, i, geometry, semantics and kmap[i].semantic_code_size > 0,
                  config.fixed_sigma)
            graph.held.append(i)
    if geometry:
        # one gauge per group of linked keyframes that holds no fixed keyframe: ``gauge`` in
        # its own group, the oldest keyframe in the others (a window whose links split into
        # two groups would otherwise leave one of them free to move as a whole)
        groups = [{k for p in g for k in p} for g in linked_groups(pairs)]
        if gauge is not None and not any(gauge in g for g in groups):
            groups.append({gauge})
        for group in groups:
            if not group & fixed:
                anchor = gauge if gauge in group else min(group)
                add_pose_anchor(graph, kmap, anchor, config.gauge_sigma, "gauge")
    return graph


def linked_groups(pairs: Sequence[Tuple[int, int]]) -> List[list]:
    """``pairs`` split into the groups whose keyframes are connected by links, oldest first."""
    parent: dict = {}

    def root(k):
        while parent.setdefault(k, k) != k:
            k = parent[k]
        return k

    for a, b in pairs:
        parent[root(a)] = root(b)
    groups: dict = {}
    for p in pairs:
        groups.setdefault(root(p[0]), []).append(p)
    return sorted(groups.values(), key=lambda g: min(k for p in g for k in p))


def _occluder(kmap: KeyframeMap, b: int, level: int, config: ResidualConfig):
    """B's depth, frozen at the build, for the occlusion down-weighting (paper sec. 5) of a factor
    with no variable for it (photometric, full semantic); None when the test is off."""
    return kmap.depth(b, level) if config.occlusion_threshold is not None else None


def add_pair_factors(graph: KeyframeGraph, kmap: KeyframeMap, pairs: Sequence[Tuple[int, int]],
                     config: GraphConfig, geometry: bool, semantic: Optional[str]) -> None:
    """The dense factors of ``pairs``: photometric and geometric ones when ``geometry``; the
    semantic one when ``semantic`` is "full" (SemanticFactor: codes, poses and A's depth move)
    or "fixed" (FixedAssociationSemanticFactor: the association frozen at the current
    estimate, only the semantic codes move)."""
    if semantic not in (None, "full", "fixed"):
        raise ValueError(f"add_pair_factors: semantic must be None, 'full' or 'fixed', "
                         f"not {semantic!r}")
    L = config.level
    for a, b in pairs:
        ka, kb = kmap[a], kmap[b]
        A, B = ka.level(L), kb.level(L)
        if geometry and config.photometric is not None:
            graph.add(PhotometricFactor(A, B, ka.pose_key, kb.pose_key, ka.depth_key,
                                        config=config.photometric,
                                        depth_b=_occluder(kmap, b, L, config.photometric)))
        if geometry and config.geometric is not None:
            graph.add(GeometricFactor(A, B, ka.pose_key, kb.pose_key, ka.depth_key, kb.depth_key,
                                      config=config.geometric))
        # a keyframe decoded without semantics (semantic code size 0) has no semantic residual
        labelled = bool(ka.semantic_code_size and kb.semantic_code_size)
        if semantic is None or config.semantic is None or not labelled:
            continue
        if semantic == "full":
            graph.add(SemanticFactor(A, B, ka.pose_key, kb.pose_key, ka.depth_key, ka.semantic_key,
                                     kb.semantic_key, config=config.semantic,
                                     depth_b=_occluder(kmap, b, L, config.semantic)))
        else:
            graph.add(FixedAssociationSemanticFactor(
                A, B, ka.semantic_key, kb.semantic_key, kmap.depth(a, L), kmap.pose(a),
                kmap.pose(b), depth_b=kmap.depth(b, L), config=config.semantic))


def add_keyframe_priors(graph: KeyframeGraph, kmap: KeyframeMap, i: int, config: GraphConfig,
                        geometry: bool, semantics: bool) -> None:
    """Keyframe i's own factors: the zero-code prior on its depth code (and, in RGB-D mode, its
    depth measurement) when ``geometry``; the prior on its semantic code (and the optional
    label prior) when ``semantics`` and it has one."""
    kf = kmap[i]
    L = config.level
    if geometry:
        graph.add(CodePriorFactor(kf.depth_key, kf.depth_code_size, config.depth_prior_sigma))
        if config.depth_measurement is not None and kf.frame.depth is not None:
            graph.add(DepthMeasurementFactor(kf.level(L), kf.depth_key,
                                             downsample_depth(kf.frame.depth, L),
                                             config=config.depth_measurement))
    if semantics and kf.semantic_code_size:
        graph.add(CodePriorFactor(kf.semantic_key, kf.semantic_code_size,
                                  config.semantic_prior_sigma))
        if config.label_prior is not None:
            graph.add(LabelPriorFactor(kf.level(L), kf.semantic_key, config.label_prior))


def add_pose_anchor(graph: KeyframeGraph, kmap: KeyframeMap, i: int, sigma: float,
                    kind: str) -> None:
    """A prior holding keyframe i's pose at its current estimate (the gauge: ``kind`` "gauge")."""
    graph.add(prior_at(kmap.values, kmap[i].pose_key, sigma), kind)


def _hold(graph, kmap, i, geometry, semantics, sigma):
    kf = kmap[i]
    if geometry:
        add_pose_anchor(graph, kmap, i, sigma, "fixed")
        graph.add(prior_at(kmap.values, kf.depth_key, sigma), "fixed")
    if semantics:
        graph.add(prior_at(kmap.values, kf.semantic_key, sigma), "fixed")

"""Multi-view semantic label fusion (paper section 4.2, Table 2).

Given views with known poses and depths (e.g. from an RGB-D SLAM system, or ground truth), fuse
their semantic predictions into the reference view (view 0):

* ``code``: optimise only the semantic codes of all views, with semantic factors whose data
  association is fixed by the given depths and poses (FixedAssociationSemanticFactor), linking
  every later view to the first in both directions, and a zero-code prior on each code; the
  reference view's labels are decoded from its optimised code. ``code_no_prior`` drops the prior.
* ``multiplication``: element-wise recursive Bayesian update (SemanticFusion): the product of the
  reference probabilities and the other views' probabilities warped into the reference, renormalised.
* ``average``: the mean of the same probabilities.

Occluded pixels (depth test) and pixels outside the other view are masked, as in the paper.
All methods start from the zero-code (monocular) predictions.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Sequence

import gtsam
import numpy as np

from factors import CodePriorFactor, FixedAssociationSemanticFactor, ResidualConfig

from .geometry import bilinear, correspondences, downsample_depth, relative_pose
from .keys import S
from .linear_decoding import LinearDecoding, softmax
from .solver import SolverConfig, solve

METHODS = ("single", "multiplication", "average", "code", "code_no_prior")


@dataclass
class FusionConfig:
    level: int = 2  # pyramid level the semantic factors work on (codes are smooth: coarse is enough)
    prior_sigma: float = 0.5  # tuned on training-range scenes (seeds 500000+), 2 views
    semantic: ResidualConfig = field(default_factory=lambda: ResidualConfig.default("semantic"))
    occlusion_tolerance: float = 0.05
    solver: SolverConfig = field(default_factory=lambda: SolverConfig(max_iterations=6))


@dataclass
class FusionView:
    """One view: its network outputs per pyramid level, its true depth (level 0) and pose."""

    levels: List[LinearDecoding]
    depth: np.ndarray
    pose: gtsam.Pose3


def warped_probabilities(views: Sequence[FusionView], probs: Sequence[np.ndarray],
                         tol: float) -> List[tuple]:
    """For each later view k: (its probabilities looked up at the reference's correspondences,
    validity mask), both in the reference view's pixels at level 0."""
    ref = views[0]
    cam0 = ref.levels[0].camera
    out = []
    for view, p in zip(views[1:], probs[1:]):
        cam = view.levels[0].camera
        uv, _, valid = correspondences(cam0, ref.depth, relative_pose(ref.pose, view.pose), cam,
                                       depth_b=view.depth, occlusion_tolerance=tol)
        warped = np.zeros_like(probs[0])
        idx = valid.ravel()
        flat = warped.reshape(-1, p.shape[-1])
        flat[idx] = bilinear(p, uv.reshape(-1, 2)[idx])[0]
        out.append((warped, valid))
    return out


def elementwise_fusion(views: Sequence[FusionView], method: str, tol: float = 0.05) -> np.ndarray:
    """Reference-view probabilities (HxWxC) fused element-wise from zero-code predictions."""
    probs = [softmax(v.levels[0].logits0) for v in views]
    fused = probs[0].copy()
    count = np.ones(fused.shape[:2])
    for warped, valid in warped_probabilities(views, probs, tol):
        if method == "multiplication":
            prod = fused * warped
            prod /= np.clip(prod.sum(-1, keepdims=True), 1e-300, None)
            fused = np.where(valid[..., None], prod, fused)
        elif method == "average":
            fused = np.where(valid[..., None], fused + warped, fused)
            count += valid
        else:
            raise ValueError(f"unknown element-wise method {method!r}")
    if method == "average":
        fused = fused / count[..., None]
    return fused


def code_fusion(views: Sequence[FusionView], config: FusionConfig = FusionConfig(),
                use_prior: bool = True):
    """Optimise the semantic codes of all views; returns (reference logits HxWxC at level 0,
    list of optimised codes, solver result)."""
    L = config.level
    depths = [downsample_depth(v.depth, L) for v in views]
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for i, v in enumerate(views):
        values.insert(S(i), np.zeros(v.levels[0].semantic_code_size))
        if use_prior:
            graph.add(CodePriorFactor(S(i), v.levels[0].semantic_code_size, config.prior_sigma))
    for k in range(1, len(views)):
        for a, b in ((0, k), (k, 0)):
            graph.add(FixedAssociationSemanticFactor(
                views[a].levels[L], views[b].levels[L], S(a), S(b), depths[a], views[a].pose,
                views[b].pose, depth_b=depths[b], config=config.semantic))
    result = solve(graph, values, config.solver)
    codes = [result.values.atVector(S(i)) for i in range(len(views))]
    return views[0].levels[0].logits(codes[0]), codes, result


def fuse_all(views: Sequence[FusionView], config: FusionConfig = FusionConfig(),
             methods: Sequence[str] = METHODS) -> Dict[str, np.ndarray]:
    """Reference-view probabilities for ``methods`` of Table 2 (``single`` is the zero code)."""
    out = {"single": softmax(views[0].levels[0].logits0)}
    if len(views) == 1:
        return out
    tol = config.occlusion_tolerance
    if "multiplication" in methods:
        out["multiplication"] = elementwise_fusion(views, "multiplication", tol)
    if "average" in methods:
        out["average"] = elementwise_fusion(views, "average", tol)
    if "code" in methods:
        out["code"] = softmax(code_fusion(views, config, use_prior=True)[0])
    if "code_no_prior" in methods:
        out["code_no_prior"] = softmax(code_fusion(views, config, use_prior=False)[0])
    return out

"""Multi-view semantic label fusion (paper section 4.2, Table 2).

Given views with known poses and depths (e.g. from an RGB-D SLAM system, or ground truth), fuse
their semantic predictions into the reference view (view 0):

* ``code``: optimise only the semantic codes of all views, with semantic factors whose data
  association is fixed by the given depths and poses (FixedAssociationSemanticFactor), linking
  the views that ``FusionConfig.pairing`` names in both directions (by default the paper's:
  every later view to the first), and a zero-code prior on each code; the reference view's
  labels are decoded from its optimised code. ``code_no_prior`` drops the prior.
  ``code_label_prior`` (not in the paper) adds a label-space prior to each view
  (LabelPriorFactor: its labels stay near its own zero-code prediction), so that a code moved to
  agree with another view does not also rewrite the pixels no other view sees.
  ``code_all_pairs`` (not in the paper) is ``code`` with ``pairing="all"``: every pair of views
  linked; with two views it is ``code``. (``code_no_prior`` and ``code_label_prior`` follow
  ``config.pairing``, like ``code``.)
* ``multiplication``: element-wise recursive Bayesian update (SemanticFusion): the product of the
  reference probabilities and the other views' probabilities warped into the reference,
  renormalised.
* ``average``: the mean of the same probabilities.

Occluded pixels (depth test) and pixels outside the other view are masked, as in the paper.
All methods start from the zero-code (monocular) predictions.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Dict, List, Optional, Sequence, Tuple

import gtsam
import numpy as np

from factors import (CodePriorFactor, FixedAssociationSemanticFactor, LabelPriorFactor,
                     ResidualConfig)
from factors.semantic import softmax_jvp

from .errors import check_config
from .geometry import (bilinear, correspondences, downsample_depth, median_downsample_depth,
                       relative_pose)
from .graph_builder import KeyframeGraph
from .keys import S
from .linear_decoding import LinearDecoding, softmax
from .solver import SolverConfig, solve

METHODS = ("single", "multiplication", "average", "code", "code_no_prior", "code_label_prior",
           "code_all_pairs")
# the depth of code fusion's data association at its level: "block_mean" (downsample_depth: 2x2
# means level by level, no depth where a block straddles an edge) or "block_median" (the median
# of each block's depths, median_downsample_depth: no hole at edges; worse on training-range
# set D, session 15: code fusion -0.07 / -0.13 / -0.19 at 2 / 3 / 4 views, so not the default)
ASSOCIATION_DEPTHS = ("block_mean", "block_median")
# which views the semantic factors link: "reference" (the paper's: every later view to the first)
# or "all" (every pair of views; not in the paper), each pair in both directions
PAIRINGS = ("reference", "all")


@dataclass
class FusionConfig:
    # pyramid level the semantic factors work on (codes are smooth: coarse is enough)
    level: int = 2
    # zero-code prior: tuned for the shipped model on training-range references (seeds
    # 500400+ and 500030+, 2 views; session 6): 0.05 / 0.1 / 0.15 / 0.2 / 0.3 / 0.5 gave
    # mean mIoU gains +0.40 / +0.67 / +0.65 / +0.59 / +0.20 / -0.74 (0.5 had been tuned
    # for an earlier model in session 2); on training-range set D (2000 references, 2-4 views,
    # session 16) 0.15 trailed 0.1 by 0.15 / 0.08 / 0.13 mIoU
    prior_sigma: float = 0.1
    # the semantic factors' weights: the shared defaults (Huber at 2 sigma). Huber 1 looked
    # better on the tuning sets (500400+ / 500030+, mean gain over 2-4 views +0.805 against
    # +0.687) but not on fresh training-range sets (500600+ / 500700+: -0.05 / -0.10 / -0.20 at
    # 2 / 3 / 4 views; session 7), so the default stayed
    semantic: ResidualConfig = field(default_factory=lambda: ResidualConfig.default("semantic"))
    # the element-wise methods' occlusion test, at level 0: a reference pixel counts in view k
    # where its depth there is within this relative tolerance of the depth k sees. Code fusion's
    # semantic factors use their own, at their level: ``semantic.occlusion_threshold`` (None:
    # 0.1), masking a point that lies more than that far behind k's depth, or whose nearest
    # pixel in it is a hole, as here (``factors.warp.occluder_depth``)
    occlusion_tolerance: float = 0.05
    # sigma of the label-space prior of ``code_label_prior`` (probability units, with the
    # semantic factor's Huber threshold); chosen on training-range references, 2 views, with the
    # zero-code prior at 0.5: among 0.1 / 0.2 / 0.4 on seeds 500400+, 0.1 / 0.2 on 500030+
    label_prior_sigma: float = 0.2
    # 6 LM iterations: converged (>= 99.9 % of 30 iterations' decrease in 90 % of references);
    # 30 gave code fusion -0.26 / -0.01 / -0.12 mIoU at 2 / 3 / 4 views (D, 300 refs, session 17)
    solver: SolverConfig = field(default_factory=lambda: SolverConfig(max_iterations=6))
    pairing: str = "reference"
    association_depth: str = "block_mean"

    def with_semantic_huber(self, huber: Optional[float]) -> "FusionConfig":
        """This config with the semantic factors' Huber threshold (sigmas; 0 or None:
        quadratic), which the label-space prior shares. A bad value raises FactorError."""
        return replace(self, semantic=self.semantic.with_(huber=huber or None))

    def __post_init__(self):
        for name in ("prior_sigma", "label_prior_sigma"):
            value = getattr(self, name)
            check_config("FusionConfig", name, value, bool(np.isfinite(value) and value > 0),
                         "positive and finite")
        check_config("FusionConfig", "pairing", self.pairing, self.pairing in PAIRINGS,
                     f"one of {PAIRINGS}")
        check_config("FusionConfig", "association_depth", self.association_depth,
                     self.association_depth in ASSOCIATION_DEPTHS, f"one of {ASSOCIATION_DEPTHS}")

    def level_depth(self, depth: np.ndarray) -> np.ndarray:
        """A view's true depth (level 0) at the semantic factors' level, as
        ``association_depth`` says."""
        if self.association_depth == "block_median":
            return median_downsample_depth(depth, self.level)
        return downsample_depth(depth, self.level)

    def pairs(self, n_views: int) -> List[tuple]:
        """The (a, b) view pairs that get a semantic factor a -> b (each pair both ways)."""
        firsts = range(n_views) if self.pairing == "all" else (0,)
        linked = [(a, b) for a in firsts for b in range(a + 1, n_views)]
        return [pair for a, b in linked for pair in ((a, b), (b, a))]


@dataclass
class FusionView:
    """One view: its network outputs per pyramid level, its true depth (level 0) and pose."""

    levels: List[LinearDecoding]
    depth: np.ndarray
    pose: gtsam.Pose3


def keyframe_views(kmap, indices: Sequence[int], measured_depth: bool = False
                   ) -> List[FusionView]:
    """Views of a keyframe map's keyframes ``indices`` (the first is the reference) at its
    current estimate: their network outputs, their poses, and their depths: the map's own
    (decoded from its depth codes, in the map's scale), or with ``measured_depth`` each
    keyframe's measured depth image (RGB-D)."""
    def depth(i):
        return (kmap[i].frame.depth if measured_depth else kmap.depth(i)).astype(np.float64)
    return [FusionView(kmap[i].levels, depth(i), kmap.pose(i)) for i in indices]


def reference_correspondences(views: Sequence[FusionView], tol: float) -> List[tuple]:
    """For each later view k: (where the reference's pixels land in it, HxWx2, and which of
    them it sees, not occluded, HxW), at level 0 from the given depths and poses."""
    ref = views[0]
    cam0 = ref.levels[0].camera
    out = []
    for view in views[1:]:
        uv, _, valid = correspondences(cam0, ref.depth, relative_pose(ref.pose, view.pose),
                                       view.levels[0].camera, depth_b=view.depth,
                                       occlusion_tolerance=tol)
        out.append((uv, valid))
    return out


def warped_probabilities(views: Sequence[FusionView], probs: Sequence[np.ndarray],
                         tol: float) -> List[tuple]:
    """For each later view k: (its probabilities looked up at the reference's correspondences,
    validity mask), both in the reference view's pixels at level 0."""
    out = []
    for (uv, valid), p in zip(reference_correspondences(views, tol), probs[1:]):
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


def code_fusion_graph(views: Sequence[FusionView], config: FusionConfig = FusionConfig(),
                      use_prior: bool = True, label_prior: bool = False
                      ) -> Tuple[KeyframeGraph, gtsam.Values]:
    """Code fusion's graph on the views' semantic codes S(0), S(1), ... and its start (every
    code zero): semantic factors with the association fixed by the views' depths and poses
    (``config.pairs``), the zero-code prior on every code unless ``use_prior`` is False, and
    with ``label_prior`` a LabelPriorFactor (``config.label_prior_sigma``) on every view."""
    L = config.level
    depths = [config.level_depth(v.depth) for v in views]
    graph = KeyframeGraph()  # it records each factor's type, for inspection and rerun
    values = gtsam.Values()
    for i, v in enumerate(views):
        values.insert(S(i), np.zeros(v.levels[0].semantic_code_size))
        if use_prior:
            graph.add(CodePriorFactor(S(i), v.levels[0].semantic_code_size, config.prior_sigma))
        if label_prior:
            graph.add(LabelPriorFactor(v.levels[L], S(i),
                                       config.semantic.with_(sigma=config.label_prior_sigma)))
    for a, b in config.pairs(len(views)):
        graph.add(FixedAssociationSemanticFactor(
            views[a].levels[L], views[b].levels[L], S(a), S(b), depths[a], views[a].pose,
            views[b].pose, depth_b=depths[b], config=config.semantic))
    return graph, values


def code_fusion(views: Sequence[FusionView], config: FusionConfig = FusionConfig(),
                use_prior: bool = True, label_prior: bool = False):
    """Optimise the semantic codes of all views; returns (reference logits HxWxC at level 0,
    list of optimised codes, solver result). The graph is ``code_fusion_graph``'s."""
    graph, values = code_fusion_graph(views, config, use_prior, label_prior)
    # with a zero-code prior on every code no direction can be undetermined: the check (one
    # more linearisation and elimination, 8 % of the benchmark's time) could not find one
    solver = config.solver if not use_prior else replace(config.solver, check_determinacy=False)
    result = solve(graph, values, solver)
    codes = [result.values.atVector(S(i)) for i in range(len(views))]
    return views[0].levels[0].logits(codes[0]), codes, result


def fit_code(decoding: LinearDecoding, target: np.ndarray, mask: Optional[np.ndarray] = None,
             prior_sigma: float = FusionConfig.prior_sigma, sigma: float = 0.2,
             iterations: int = 10) -> np.ndarray:
    """The semantic code whose softmax best matches ``target`` probabilities (HxWxC at the
    decoding's resolution) in least squares, with the zero-code prior, over ``mask`` pixels.

    A diagnostic bound for code-based fusion: fitted to the one-hot ground truth it measures
    what the code can represent; fitted to an element-wise fusion result, whether the code can
    represent that. Gauss-Newton on the same residual and weights as the semantic factor.
    """
    if decoding.logits0 is None or decoding.logits_jacobian is None:
        raise ValueError(f"fit_code: the level-{decoding.level} decoding has no semantic outputs")
    c_n = decoding.logits0.shape[-1]
    l0 = decoding.logits0.reshape(-1, c_n)
    js = decoding.logits_jacobian.reshape(l0.shape[0], c_n, -1)
    t = np.asarray(target, dtype=float).reshape(-1, c_n)
    if t.shape[0] != l0.shape[0]:
        raise ValueError(f"target has {t.shape[0]} pixels, the decoding {l0.shape[0]}")
    if mask is not None:
        keep = np.asarray(mask, bool).reshape(-1)
        l0, js, t = l0[keep], js[keep], t[keep]
    code = np.zeros(js.shape[-1])

    def cost(c):
        return float(np.sum((softmax(l0 + js @ c) - t) ** 2) / sigma ** 2
                     + np.sum(c ** 2) / prior_sigma ** 2)

    current = cost(code)
    for _ in range(iterations):
        p = softmax(l0 + js @ code)
        jr = softmax_jvp(p, js).reshape(-1, code.size) / sigma
        r = (p - t).reshape(-1) / sigma
        H = jr.T @ jr + np.eye(code.size) / prior_sigma ** 2
        step = -np.linalg.solve(H, jr.T @ r + code / prior_sigma ** 2)
        while True:  # Gauss-Newton with step halving: the cost never goes up
            candidate = cost(code + step)
            if candidate < current or np.linalg.norm(step) < 1e-9:
                break
            step = step / 2
        if candidate >= current:
            break
        code, current = code + step, candidate
    return code


class FusedLabels(dict):
    """method -> reference-view probabilities (H x W x C), as ``fuse_all`` returns them, and
    for each code-fusion method: ``faults`` (the faults its solve reported; methods without
    any are left out), e.g. an undetermined code direction without the prior, ``codes`` (every
    view's optimised semantic code) and ``errors`` (the graph's error before and after each LM
    iteration)."""

    def __init__(self):
        super().__init__()
        self.faults: Dict[str, List[str]] = {}
        self.codes: Dict[str, List[np.ndarray]] = {}
        self.errors: Dict[str, List[float]] = {}


def fuse_all(views: Sequence[FusionView], config: FusionConfig = FusionConfig(),
             methods: Sequence[str] = METHODS) -> FusedLabels:
    """Reference-view probabilities for ``methods`` of Table 2 (``single`` is the zero code)."""
    out = FusedLabels()
    out["single"] = softmax(views[0].levels[0].logits0)
    if len(views) == 1:
        return out
    tol = config.occlusion_tolerance
    if "multiplication" in methods:
        out["multiplication"] = elementwise_fusion(views, "multiplication", tol)
    if "average" in methods:
        out["average"] = elementwise_fusion(views, "average", tol)

    def by_code(method, cfg=config, **kw):
        logits, codes, result = code_fusion(views, cfg, **kw)
        out[method] = softmax(logits)
        out.codes[method], out.errors[method] = codes, list(result.errors)
        if result.faults:
            out.faults[method] = list(result.faults)
    if "code" in methods:
        by_code("code", use_prior=True)
    if "code_no_prior" in methods:
        by_code("code_no_prior", use_prior=False)
    if "code_label_prior" in methods:
        by_code("code_label_prior", label_prior=True)
    if "code_all_pairs" in methods:
        all_pairs = replace(config, pairing="all")
        if "code" in out and all_pairs.pairs(len(views)) == config.pairs(len(views)):
            out["code_all_pairs"] = out["code"]
            out.codes["code_all_pairs"] = out.codes["code"]
            out.errors["code_all_pairs"] = out.errors["code"]
            if "code" in out.faults:
                out.faults["code_all_pairs"] = out.faults["code"]
        else:
            by_code("code_all_pairs", cfg=all_pairs)
    return out

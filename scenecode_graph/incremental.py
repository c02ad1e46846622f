"""Incremental mapping: one gtsam.ISAM2 over the whole keyframe map (issue 5: "iSAM2
(incremental)"; SLAM's ``backend="isam2"``).

The window backend (``slam.SemanticSlam``, the default) solves the last few keyframes afresh for
every new keyframe and holds older ones fixed. Here no keyframe is ever held: each new keyframe
adds its variables and the factors of its links to one iSAM2, and every update relinearises only
the variables whose step exceeds ``relinearize_threshold`` (and the factors on them) and
re-eliminates only the part of the Bayes tree they reach, so keyframes that have settled cost
nothing. Its uncertainty comes from the same iSAM2 (``StageReport.marginals``): the marginals
of the whole map, not of a window.

The paper's schedule (section 5), per new keyframe:

1. ``geometry``: its pose and depth code join, with the photometric and geometric factors of its
   links and its zero-code depth prior (RGB-D: its depth measurement); then up to
   ``max_iterations`` iSAM2 updates;
2. ``joint``: its semantic code joins, with the full semantic factors of its links and its
   zero-code semantic prior; then up to ``max_iterations`` updates of everything.

The batch schedule's middle stage (only semantic codes move, the association frozen at the
current estimate) has no counterpart: iSAM2 keeps its factors, and a frozen association would go
stale as poses and depths move. The first keyframe's pose is the gauge; a later keyframe that
overlaps none of its predecessors gets a weak prior at its tracked pose
(``fallback_prior_sigma``), so that it is determined and later links can still move it.

The error recorded per iteration is that of the factors on the keyframes the new links join (the
part of the map the update is about; the whole map's error would evaluate every dense factor on
every iteration). Faults, as in ``solver``, reported in the stage's faults with a warning, never
a crash: an indeterminate system is retried with weak priors on the new keyframe's variables,
then without its links; an update that diverges (error not finite or above
``divergence_factor`` x its start, a pose off SO(3), a factor refusing the trial point) keeps
the last good estimate, and iSAM2 is rebuilt there from all its factors.
"""
from __future__ import annotations

import math
import warnings
from typing import Dict, List, Optional, Sequence, Set, Tuple

import gtsam

from .errors import FactorError, check_config
from .graph_builder import KeyframeGraph, add_keyframe_priors, add_pair_factors, add_pose_anchor
from .keyframes import KeyframeMap
from .keys import value_at
from .mapping import MappingConfig, StageCallback, StageReport
from .solver import all_valid, is_indeterminate, offending_symbol


class IncrementalMap:
    """Grows one iSAM2 with the keyframes of ``kmap`` as ``add`` is called for each of them
    (oldest first); the estimate is written back into ``kmap`` after every update.

    ``config.graph`` gives the factors; ``config.solver`` the iterations per step, the
    tolerance, the divergence factor and the fallback prior (its ``method`` and
    ``isam2_dogleg`` are not used). ``relinearize_threshold``: a variable is relinearised when
    its step from its linearisation point exceeds this (rad, m or code units).
    ``relinearize_window``: only the last so many keyframes are relinearised, older ones keep
    their linearisation point (None: all may be). ``dogleg``: Powell's dogleg steps instead of
    Gauss-Newton; on two training rooms it gave the same estimates at 1.6x the time (iSAM2's
    dogleg evaluates the whole graph's error on every update), and the divergence test here
    catches what an undamped step would break.
    """

    def __init__(self, kmap: KeyframeMap, config: MappingConfig = MappingConfig(),
                 relinearize_threshold: float = 1e-3, relinearize_window: Optional[int] = None,
                 dogleg: bool = False):
        check_config("IncrementalMap", "relinearize_threshold", relinearize_threshold,
                     bool(math.isfinite(relinearize_threshold) and relinearize_threshold >= 0),
                     "finite and >= 0")
        check_config("IncrementalMap", "relinearize_window", relinearize_window,
                     relinearize_window is None or relinearize_window >= 1,
                     "None or an integer >= 1")
        self.kmap, self.config = kmap, config
        self.relinearize_threshold = relinearize_threshold
        self.relinearize_window = relinearize_window
        self.dogleg = dogleg
        self.factors = KeyframeGraph()  # every factor iSAM2 holds, in the order it got them
        self._on: Dict[int, List[int]] = {}  # keyframe -> positions in self.factors touching it
        self.keyframes: List[int] = []  # keyframes in the system, in the order they were added
        # the map's estimate was changed from outside (e.g. SemanticSlam.refine): rebuild iSAM2
        # at it before the next keyframe
        self.stale = False
        self._links_dropped = False  # set by the fault path for the keyframe being added
        self.isam = self._new_isam()

    # -- the two steps per keyframe -------------------------------------------------------
    def add(self, k: int, pairs: Sequence[Tuple[int, int]],
            callback: Optional[StageCallback] = None) -> List[StageReport]:
        """Add keyframe ``k`` with its links ``pairs`` (ordered pairs involving ``k`` and
        keyframes already added) and update; one report per step."""
        kmap, graph_config = self.kmap, self.config.graph
        if k in self._on:
            raise ValueError(f"IncrementalMap: keyframe {k} was already added")
        others = {j for p in pairs for j in p} - {k}
        missing = sorted(j for j in others if j not in self._on)
        if missing or any(k not in p for p in pairs):
            raise ValueError(f"IncrementalMap: keyframe {k}'s links {list(pairs)} must each "
                             f"involve {k} and a keyframe already added (missing: {missing})")
        if self.stale:
            self._rebuild(gtsam.NonlinearFactorGraph())
        kf = kmap[k]
        linked = others | {k}
        geometry = KeyframeGraph()
        add_pair_factors(geometry, kmap, pairs, graph_config, geometry=True, semantic=None)
        add_keyframe_priors(geometry, kmap, k, graph_config, geometry=True, semantics=False)
        if not self.keyframes:
            add_pose_anchor(geometry, kmap, k, graph_config.gauge_sigma, "gauge")
        elif not pairs:
            add_pose_anchor(geometry, kmap, k, self.config.solver.fallback_prior_sigma,
                            "prior_pose")
        self.keyframes.append(k)
        self._on[k] = []
        self._links_dropped = False
        reports = [self._step("geometry", geometry, [kf.pose_key, kf.depth_key], k, linked,
                              callback)]
        if self._links_dropped:  # the fault path gave up on this keyframe's links
            pairs = []
        if kf.semantic_code_size:
            semantic = KeyframeGraph()
            add_pair_factors(semantic, kmap, pairs, graph_config, geometry=False,
                             semantic="full")
            add_keyframe_priors(semantic, kmap, k, graph_config, geometry=False, semantics=True)
            reports.append(self._step("joint", semantic, [kf.semantic_key], k, linked,
                                      callback))
        return reports

    def _step(self, stage: str, new: KeyframeGraph, new_keys: List[int], k: int,
              linked: Set[int], callback) -> StageReport:
        cfg = self.config.solver
        faults: List[str] = []
        new_values = gtsam.Values()
        for key in new_keys:
            new_values.insert(key, value_at(self.kmap.values, key))
        try:
            self._update(new, new_values)
        except RuntimeError as exc:
            if not is_indeterminate(exc):
                raise
            new = self._recover(new, new_keys, k, str(exc), faults)
        self._append(new)
        local = self._local_graph(linked)
        good = gtsam.Values(self.kmap.values)  # the last good estimate: the map's, to start
        errors = [self._error(local, good)]
        for it in range(1, cfg.max_iterations + 1):
            try:
                if it > 1:
                    self._update()
                current = self.isam.calculateEstimate()
                e = self._error(local, current)
            except FactorError as exc:  # a trial point the factors refuse as not finite
                current, e = None, math.inf
                warnings.warn(f"scenecode_graph.incremental: {exc}")
            if not math.isfinite(e) or e > cfg.divergence_factor * max(errors[0], 1e-12) or \
                    not all_valid(current):
                fault = (f"keyframe {k}, {stage}: diverged at iteration {it} (error {e:.4g}, "
                         f"start {errors[0]:.4g}); kept the last good estimate and rebuilt "
                         f"iSAM2 there")
                warnings.warn(f"scenecode_graph.incremental: {fault}")
                faults.append(fault)
                self.kmap.update(good)
                self._rebuild(gtsam.NonlinearFactorGraph())
                break
            errors.append(e)
            good = current
            if callback is not None:
                callback(stage, it, current, e, local)
            if abs(errors[-2] - e) <= cfg.relative_tolerance * max(errors[-2], 1e-12):
                break
        self.kmap.update(good)
        return StageReport(stage, errors, faults, local, marginals=self.isam)

    # -- faults -----------------------------------------------------------------------------
    def _recover(self, new: KeyframeGraph, new_keys: List[int], k: int, message: str,
                 faults: List[str]) -> KeyframeGraph:
        """An indeterminate update: iSAM2 is rebuilt from its factors, first with the new ones
        and weak priors on the new variables, then with the new keyframe's own factors only."""
        sigma = self.config.solver.fallback_prior_sigma
        name = offending_symbol(message)
        anchored = _copy(new)
        for key in new_keys:
            _add_anchor(anchored, self.kmap.values, key, sigma)
        own = KeyframeGraph()
        for i in range(new.size()):
            if set(new.at(i).keys()) <= set(new_keys):
                own.add(new.at(i), new.kinds[i])
        for key in new_keys:
            _add_anchor(own, self.kmap.values, key, sigma)
        for attempt, (graph, what) in enumerate(
                ((anchored, f"retried with weak priors on keyframe {k}'s new variables "
                             f"(sigma {sigma})"),
                 (own, f"dropped keyframe {k}'s links"))):
            fault = f"keyframe {k}: indeterminate system near {name}: {what}"
            warnings.warn(f"scenecode_graph.incremental: {fault}")
            faults.append(fault)
            try:
                self._rebuild(graph)
                self._links_dropped = attempt == 1
                return graph
            except RuntimeError as exc:
                if not is_indeterminate(exc):
                    raise
                name = offending_symbol(str(exc))
        raise RuntimeError(f"IncrementalMap: keyframe {k} leaves the system indeterminate "
                           f"near {name} even without its links")

    def _rebuild(self, extra: gtsam.NonlinearFactorGraph) -> None:
        """A fresh iSAM2 from all the factors so far and ``extra``, linearised at the map's
        estimate (one batch elimination)."""
        graph = gtsam.NonlinearFactorGraph(self.factors)
        graph.push_back(extra)
        values = gtsam.Values()
        used = set(graph.keyVector())
        for key in self.kmap.values.keys():
            if key in used:
                values.insert(key, value_at(self.kmap.values, key))
        isam = self._new_isam()
        isam.update(graph, values)
        self.isam, self.stale = isam, False

    # -- bookkeeping ------------------------------------------------------------------------
    def _update(self, new: Optional[gtsam.NonlinearFactorGraph] = None,
                values: Optional[gtsam.Values] = None) -> gtsam.ISAM2Result:
        """One iSAM2 update; keyframes older than the last ``relinearize_window`` keep their
        linearisation point (they still move, through the linear system), so what is
        relinearised stays bounded as the map grows. (iSAM2 still relinearises every factor
        when an update reaches most of the variables, as in a small map: it then solves in
        batch.)"""
        params = gtsam.ISAM2UpdateParams()
        if self.relinearize_window is not None:
            frozen = gtsam.KeyList()
            for j in self.keyframes[:-self.relinearize_window]:
                kf = self.kmap[j]
                for key in (kf.pose_key, kf.depth_key, kf.semantic_key):
                    if self.isam.valueExists(key):
                        frozen.push_back(key)
            params.noRelinKeys = frozen
        return self.isam.update(new if new is not None else gtsam.NonlinearFactorGraph(),
                                values if values is not None else gtsam.Values(), params)

    def _new_isam(self) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.relinearize_threshold)
        params.relinearizeSkip = 1
        if self.dogleg:
            params.setOptimizationParams(gtsam.ISAM2DoglegParams())
        return gtsam.ISAM2(params)

    def _append(self, new: KeyframeGraph) -> None:
        for i in range(new.size()):
            position = self.factors.size()
            self.factors.add(new.at(i), new.kinds[i])
            for j in {gtsam.Symbol(key).index() for key in new.at(i).keys()}:
                self._on[j].append(position)

    def _local_graph(self, linked: Set[int]) -> KeyframeGraph:
        """The factors on any keyframe of ``linked``, in the order iSAM2 got them."""
        local = KeyframeGraph()
        for position in sorted({p for j in linked for p in self._on[j]}):
            local.add(self.factors.at(position), self.factors.kinds[position])
        return local

    @staticmethod
    def _error(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> float:
        return float(graph.error(values))


def _copy(graph: KeyframeGraph) -> KeyframeGraph:
    out = KeyframeGraph()
    for i in range(graph.size()):
        out.add(graph.at(i), graph.kinds[i])
    return out


def _add_anchor(graph: KeyframeGraph, values: gtsam.Values, key: int, sigma: float) -> None:
    value = value_at(values, key)
    if isinstance(value, gtsam.Pose3):
        graph.add(gtsam.PriorFactorPose3(key, value, gtsam.noiseModel.Isotropic.Sigma(6, sigma)),
                  "fallback_prior")
    else:
        graph.add(gtsam.PriorFactorVector(key, value,
                                          gtsam.noiseModel.Isotropic.Sigma(len(value), sigma)),
                  "fallback_prior")

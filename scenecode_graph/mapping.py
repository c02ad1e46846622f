"""The paper's staged mapping schedule over a keyframe map (section 5).

``optimise_map`` runs, in order, the stages of ``MappingConfig.stages`` (default: geometry and
poses, then semantics, then both jointly); each stage builds its graph from the current estimate
(graph_builder), solves it (solver) and writes the estimate back into the map. The error of every
stage per iteration is returned, so callers (benchmarks, rerun) can show what each stage did.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterable, List, Optional, Sequence, Tuple

import gtsam

from .graph_builder import STAGES, GraphConfig, build_graph, overlapping_pairs
from .keyframes import KeyframeMap
from .solver import ErrorHistory, SolveResult, SolverConfig, solve


@dataclass
class MappingConfig:
    stages: Tuple[str, ...] = STAGES
    graph: GraphConfig = field(default_factory=GraphConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)


@dataclass
class StageReport(ErrorHistory):
    stage: str
    errors: List[float]
    faults: List[str]
    graph: gtsam.NonlinearFactorGraph
    # marginals of the estimate, where the solver keeps them (the incremental backend's iSAM2:
    # anything with ``marginalCovariance(key)``); None: computed from ``graph`` when needed
    marginals: Optional[object] = None
    # the iteration whose estimate the stage kept (SolveResult.best_iteration); None: the last
    best_iteration: Optional[int] = None

    @property
    def improved(self) -> bool:
        return self.final_error <= self.errors[0]


StageCallback = Callable[[str, int, gtsam.Values, float, gtsam.NonlinearFactorGraph], None]


def optimise_map(kmap: KeyframeMap, pairs: Optional[Sequence[Tuple[int, int]]] = None,
                 config: MappingConfig = MappingConfig(), fixed: Iterable[int] = (),
                 gauge: Optional[int] = None,
                 callback: Optional[StageCallback] = None) -> List[StageReport]:
    """Run the staged schedule on ``pairs`` (default: all overlapping pairs of the map)."""
    if pairs is None:
        pairs = overlapping_pairs(kmap, min_overlap=config.graph.min_overlap)
    fixed = list(fixed)
    reports = []
    for stage in config.stages:
        graph = build_graph(kmap, pairs, stage, config.graph, fixed=fixed, gauge=gauge)
        if graph.size() == 0:
            continue
        cb = None
        if callback is not None:
            cb = lambda it, values, err, _s=stage, _g=graph: callback(_s, it, values, err, _g)  # noqa: E731
        result: SolveResult = solve(graph, kmap.values, config.solver, cb)
        kmap.update(result.values)
        reports.append(StageReport(stage, result.errors, result.faults, graph,
                                   best_iteration=result.best_iteration))
    return reports

"""Solvers for the keyframe graph: Levenberg-Marquardt (batch) or iSAM2 (incremental).

``solve(graph, values, config)`` runs one optimisation and records the graph error before the
first and after every iteration. Faults are handled here, in one place, never as a crash:

* an indeterminate system (gtsam raises RuntimeError "Indeterminate linear system ... Symbol: d3")
  is retried once with every variable softly anchored at its starting value (a weak prior per
  variable, ``fallback_prior_sigma``); if that fails too, the factors touching the named variable
  are dropped and the rest solved again, up to ``MAX_DROPS`` variables; each step is reported
  in ``SolveResult.faults``, with a warning. A dropped variable keeps its starting value in the
  result. The variable GTSAM names is where elimination broke down, which need not be the one
  the data leave free (hence "near"). ``SolveResult.errors`` are those of the graph as given,
  without the anchor priors (so that they compare with ``graph.error``) and, once factors are
  dropped, without those; the fallback's own objective decides the steps. That is iSAM2's path.
  GTSAM's Levenberg-Marquardt never raises it: its damping (diag(H), at least 1e-6) keeps
  every damped system solvable, so an undetermined direction simply gets no step and keeps its
  starting value. To report that too, LM's solution is
  checked once at the end (``check_determinacy``: one more linearisation and elimination) and
  a fault and a warning name the variable. An iSAM2 update after the first that finds the
  system indeterminate (the linearisation at a new iterate lost rank) ends the run like a
  divergence, keeping what the earlier iterations reached;
* divergence (error not finite, above ``divergence_factor`` x the initial error, a pose whose
  rotation is no longer orthonormal, or a factor refusing the optimiser's trial point as not
  finite) returns the best estimate so far with a warning;
* the estimate returned is the best one seen (lowest error; ``SolveResult.best_iteration``),
  never a NaN one. LM never accepts a worse step, so its best is its last; iSAM2 (dogleg by
  default, Gauss-Newton with ``isam2_dogleg=False``) can take one, so it stops when its error
  rises twice in a row, and ``errors`` then ends with iterates after the one returned
  (``SolveResult.final_error`` is the returned estimate's).

A starting estimate that is not finite is bad input, not a fault: ``solve`` raises DataError
naming the variable; a start that a factor refuses raises that factor's FactorError.
"""
from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass, field
from typing import Callable, List, Optional

import gtsam
import numpy as np

from .errors import DataError, FactorError, check_config
from .keys import describe, prior_at, subset, value_at, values_used_by


MAX_DROPS = 3  # variables whose factors the fallback may drop in one solve


@dataclass
class SolverConfig:
    method: str = "lm"  # "lm" | "isam2"
    max_iterations: int = 15
    relative_tolerance: float = 1e-4
    absolute_tolerance: float = 1e-9
    lambda_initial: float = 1e-2
    divergence_factor: float = 10.0
    fallback_prior_sigma: float = 1.0
    isam2_dogleg: bool = True  # iSAM2 steps by Powell's dogleg (trust region); False: Gauss-Newton
    check_determinacy: bool = True  # LM: report a direction the data leave undetermined

    def __post_init__(self):
        check_config("SolverConfig", "method", self.method, self.method in ("lm", "isam2"),
                     "'lm' or 'isam2'")
        check_config("SolverConfig", "max_iterations", self.max_iterations,
                     isinstance(self.max_iterations, (int, np.integer))
                     and self.max_iterations >= 1, "an integer >= 1")
        for name in ("relative_tolerance", "absolute_tolerance"):
            value = getattr(self, name)
            check_config("SolverConfig", name, value, bool(np.isfinite(value) and value >= 0),
                         "finite and >= 0")
        # GTSAM's LM raises lambda by multiplying it: from 0 it would never rise, and LM would
        # retry a rejected step for ever
        check_config("SolverConfig", "lambda_initial", self.lambda_initial,
                     bool(np.isfinite(self.lambda_initial) and self.lambda_initial > 0),
                     "finite and > 0")
        check_config("SolverConfig", "divergence_factor", self.divergence_factor,
                     bool(self.divergence_factor > 0), "positive")  # inf: no divergence test
        check_config("SolverConfig", "fallback_prior_sigma", self.fallback_prior_sigma,
                     bool(np.isfinite(self.fallback_prior_sigma)
                          and self.fallback_prior_sigma > 0), "positive and finite")


class ErrorHistory:
    """What a solve's error record says, for anything with ``errors`` (errors[0] before,
    errors[k] after iteration k) and ``best_iteration`` (the iteration whose estimate was
    kept; None: the last): SolveResult and mapping's StageReport."""

    @property
    def iterations(self) -> int:
        return len(self.errors) - 1

    @property
    def final_error(self) -> float:
        """The error of the kept estimate (not always ``errors[-1]``: see the module
        docstring)."""
        return self.errors[-1 if self.best_iteration is None else self.best_iteration]


@dataclass
class SolveResult(ErrorHistory):
    values: gtsam.Values
    errors: List[float]  # errors[0] before, errors[k] after iteration k
    faults: List[str] = field(default_factory=list)
    # the iteration whose estimate ``values`` is (0: the start); None: the last
    best_iteration: Optional[int] = None


IterationCallback = Callable[[int, gtsam.Values, float], None]


def solve(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
          config: SolverConfig = SolverConfig(),
          callback: Optional[IterationCallback] = None) -> SolveResult:
    """Optimise ``graph`` from ``values`` (only the keys the graph uses are optimised).

    ``callback(iteration, values, error)`` gets a copy of each iteration's estimate, which it
    may keep."""
    # what the recorded errors are of: the graph as given, less any factors the fallback drops
    # (never its anchor priors, which only steer the steps)
    measured = graph
    values = values_used_by(values, graph)
    start = values
    bad = [k for k in values.keys() if not valid_at(values, k)]
    if bad:
        raise DataError(f"solve: the starting value of {describe(bad[0])} is not finite (or "
                        f"its rotation is not orthonormal)")
    faults: List[str] = []
    attempts = 2 + MAX_DROPS  # as given, with anchor priors, then one drop per attempt
    for attempt in range(attempts):
        try:
            result = _run(graph, values, config, callback, measured=measured)
            result.faults = faults + result.faults
            # a dropped variable keeps its starting value
            result.values.insert(subset(start, [k for k in start.keys()
                                                if not result.values.exists(k)]))
            return result
        except RuntimeError as exc:
            if not is_indeterminate(exc):
                raise
            name = offending_symbol(str(exc))
            if attempt == attempts - 1:
                break
            if attempt == 0:
                fault = (f"indeterminate system near {name}: retried with weak priors on "
                         f"every variable (sigma {config.fallback_prior_sigma})")
                graph = _with_anchor_priors(graph, values, config.fallback_prior_sigma)
            else:
                key = _symbol_key(name)
                if key is None or key not in graph.keyVector():  # unknown, or dropped already
                    break
                fault = f"indeterminate system near {name}: dropped its factors"
                graph = _without_key(graph, key)
                measured = _without_key(measured, key)
                values = values_used_by(values, graph)
            warnings.warn(f"scenecode_graph.solver: {fault}")
            faults.append(fault)
    warnings.warn("scenecode_graph.solver: optimisation failed; returning the initial estimate")
    faults.append("optimisation failed; initial estimate returned")
    return SolveResult(gtsam.Values(start), [_error(measured, start)], faults)


def _run(graph, values, config, callback, measured=None) -> SolveResult:
    """One optimisation of ``graph``; the errors recorded are ``measured``'s (the graph as
    given to ``solve``, which a fallback may have changed into ``graph``)."""
    measured = graph if measured is None else measured
    e0 = _error(graph, values)
    objective = [e0]  # what the steps are judged by
    errors = [_error(measured, values)]
    faults: List[str] = []
    best, best_error, best_it = values, e0, 0
    if config.method == "lm":
        params = gtsam.LevenbergMarquardtParams()
        params.setlambdaInitial(config.lambda_initial)
        params.setMaxIterations(config.max_iterations)
        # damping proportional to diag(H): pose, depth-code and semantic-code directions have
        # curvatures 1e2..1e7 apart, so lambda * I cannot shrink the stiff pose steps enough
        # before lambda hits its bound, and LM would stall on the piecewise-smooth dense cost
        params.setDiagonalDamping(True)
        params.setlambdaUpperBound(1e10)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
        # a copy: opt.values() refers into the optimiser's state, which the next iterate()
        # frees (a kept reference then reads freed memory and can crash the interpreter)
        step = lambda: (opt.iterate(), gtsam.Values(opt.values()))[1]  # noqa: E731
    else:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.0)  # dense factors: relinearise every update
        params.relinearizeSkip = 1
        if config.isam2_dogleg:
            params.setOptimizationParams(gtsam.ISAM2DoglegParams())
        isam = gtsam.ISAM2(params)
        isam.update(graph, values)
        first = [True]

        def step():
            if not first[0]:
                isam.update()
            first[0] = False
            return isam.calculateEstimate()

    for it in range(1, config.max_iterations + 1):
        try:
            current = step()
            e = _error(graph, current)
        except FactorError as exc:  # a trial point the factors refuse as not finite
            current, e = None, math.inf
            warnings.warn(f"scenecode_graph.solver: {exc}")
        except RuntimeError as exc:
            if it == 1 or not is_indeterminate(exc):
                raise  # from the start: solve's fallback
            fault = (f"indeterminate system near {offending_symbol(str(exc))} at iteration "
                     f"{it}; returning the best estimate so far")
            warnings.warn(f"scenecode_graph.solver: {fault}")
            faults.append(fault)
            break
        if not math.isfinite(e) or e > config.divergence_factor * max(e0, 1e-12) or \
                not all_valid(current):
            warnings.warn(f"scenecode_graph.solver: diverged at iteration {it} (error {e:.4g}, "
                          f"initial {e0:.4g}); returning the best estimate so far")
            faults.append(f"diverged at iteration {it}")
            break
        objective.append(e)
        errors.append(e if measured is graph else _error(measured, current))
        if e <= best_error:
            best, best_error, best_it = current, e, it
        if callback is not None:
            callback(it, current, errors[-1])
        prev = objective[-2]
        if abs(prev - e) <= config.relative_tolerance * max(prev, 1e-12) or \
                e <= config.absolute_tolerance:
            break
        if config.method == "isam2" and e > prev and len(objective) > 2 and \
                objective[-2] > objective[-3]:
            break  # iSAM2's steps are undamped: two rises in a row mean it oscillates
    if config.method == "lm" and config.check_determinacy:
        faults.extend(_undetermined(graph, best))
    return SolveResult(gtsam.Values(best), errors, faults, best_iteration=best_it)


def _undetermined(graph, values) -> List[str]:
    """LM's solution checked for a direction the data leave undetermined (see the module
    docstring): one linearisation and elimination; a fault and a warning that name it."""
    try:
        graph.linearize(values).eliminateMultifrontal()
        return []
    except FactorError as exc:  # its cost was finite there, but not its linearisation
        fault = f"the determinacy check could not linearise the solution ({exc})"
    except RuntimeError as exc:
        if not is_indeterminate(exc):
            raise
        fault = (f"indeterminate system near {offending_symbol(str(exc))}: "
                 f"Levenberg-Marquardt's damping gave it no step in the undetermined "
                 f"direction, which kept its starting value")
    warnings.warn(f"scenecode_graph.solver: {fault}")
    return [fault]


def is_indeterminate(exc: RuntimeError) -> bool:
    msg = str(exc)
    return "Indeterminate" in msg or "indeterminant" in msg.lower()


def _error(graph, values) -> float:
    return float(graph.error(values))


def all_valid(values: gtsam.Values) -> bool:
    """Every value finite and every rotation still orthonormal (to 1e-6): a pose that has
    drifted off SO(3) is a fault, not an estimate (see ``slam._orthonormal``)."""
    return all(valid_at(values, key) for key in values.keys())


def valid_at(values: gtsam.Values, key: int) -> bool:
    """The value at ``key`` finite and, for a pose, its rotation orthonormal (to 1e-6)."""
    value = value_at(values, key)
    m = value.matrix() if hasattr(value, "matrix") else np.asarray(value, dtype=float)
    if not np.all(np.isfinite(m)):
        return False
    if isinstance(value, (gtsam.Pose3, gtsam.Rot3)):  # Pose2/Rot2 keep theta, not a matrix
        R = m[:3, :3]
        return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-6))
    return True


def _with_anchor_priors(graph, values, sigma) -> gtsam.NonlinearFactorGraph:
    g = gtsam.NonlinearFactorGraph(graph)
    for key in values.keys():
        g.add(prior_at(values, key, sigma))
    return g


def _without_key(graph, key) -> gtsam.NonlinearFactorGraph:
    g = gtsam.NonlinearFactorGraph()
    for i in range(graph.size()):
        f = graph.at(i)
        if f is not None and key not in f.keys():
            g.add(f)
    return g


def offending_symbol(message: str) -> str:
    m = re.search(r"Symbol:\s*([A-Za-z])(\d+)", message)
    return f"{m.group(1)}{m.group(2)}" if m else "an unknown variable"


def _symbol_key(name: str) -> Optional[int]:
    m = re.fullmatch(r"([A-Za-z])(\d+)", name)
    return gtsam.symbol(m.group(1), int(m.group(2))) if m else None

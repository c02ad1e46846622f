"""Evaluation of a SLAM run against ground truth: the numbers of ``metrics.json``.

ATE RMSE of the tracked frames, with the poses where the map finally places them
(``SemanticSlam.trajectory``; rigid and similarity alignment, TUM protocol), depth abs-rel of
each keyframe's zero-code and optimised depth, semantic mIoU of zero-code and fused labels (all
at the model's resolution, unknown pixels masked), and frames per second. A metric whose ground
truth (or, for keyframes decoded without a semantic output, whose estimate) is missing, or that
is undefined on what the run gave (the Sim3 ATE of a run whose estimated positions all coincide:
a camera that never moved), is None (null in metrics.json); ``evaluate_run_explained`` also says
why for each.
"""
from __future__ import annotations

import math
from typing import Dict, Optional, Tuple


from .errors import DataError
from .keyframes import KeyframeMap
from .metrics import DepthAccumulator, SemanticAccumulator, ate_rmse


def evaluate_run(kmap: KeyframeMap, trajectory, frames_by_index: Dict[int, object],
                 seconds: float, frames: int) -> Dict[str, Optional[float]]:
    """The metrics of ``evaluate_run_explained``, without the reasons."""
    return evaluate_run_explained(kmap, trajectory, frames_by_index, seconds, frames)[0]


def evaluate_run_explained(kmap: KeyframeMap, trajectory, frames_by_index: Dict[int, object],
                           seconds: float, frames: int
                           ) -> Tuple[Dict[str, Optional[float]], Dict[str, str]]:
    """(metrics, reasons): every metric, None where it cannot be had, and for each None metric
    why (metric name -> reason). Never raises for a metric that is undefined on this run: the
    run's work is not lost for one number."""
    gt = [(pose, frames_by_index[i].pose) for i, _, pose in trajectory
          if frames_by_index[i].pose is not None]
    out: Dict[str, Optional[float]] = {k: None for k in (
        "ate_rmse_m", "ate_rmse_sim3_m", "depth_abs_rel_zero_code", "depth_abs_rel_optimised",
        "miou_zero_code", "miou_fused")}
    reasons: Dict[str, str] = {}
    if len(gt) >= 2:
        est, ref = [p for p, _ in gt], [g for _, g in gt]
        for key, sim3 in (("ate_rmse_m", False), ("ate_rmse_sim3_m", True)):
            try:
                out[key] = ate_rmse(est, ref, sim3=sim3)
            except DataError as exc:  # e.g. Sim3 of positions that all coincide: no scale
                reasons[key] = str(exc)
    else:
        for key in ("ate_rmse_m", "ate_rmse_sim3_m"):
            reasons[key] = (f"{len(gt)} tracked frame(s) with a ground-truth pose; the ATE "
                            f"needs at least 2")
    zero, opt = DepthAccumulator(), DepthAccumulator()
    sem_zero, sem_fused = SemanticAccumulator(), SemanticAccumulator()
    have_depth = have_labels = False
    for kf in kmap:
        f = kf.frame
        if f.depth is not None:
            valid = f.depth > 0
            zero.update(kmap.depth(kf.index, zero_code=True), f.depth, valid)
            opt.update(kmap.depth(kf.index), f.depth, valid)
            have_depth = True
        if f.labels is not None and kf.level(0).num_classes:  # a depth-only decoding: none
            sem_zero.update(f.labels, kmap.labels(kf.index, zero_code=True))
            sem_fused.update(f.labels, kmap.labels(kf.index))
            have_labels = True
    # (keys, accumulators, score, whether any ground truth, why None with it, why without)
    for keys, accumulators, score, have, empty, absent in (
            (("depth_abs_rel_zero_code", "depth_abs_rel_optimised"), (zero, opt), "abs_rel",
             have_depth, "no keyframe has a valid ground-truth depth pixel",
             "no keyframe has ground-truth depth"),
            (("miou_zero_code", "miou_fused"), (sem_zero, sem_fused), "miou", have_labels,
             "no keyframe has a labelled ground-truth pixel",
             "no keyframe has ground-truth labels and a semantic decoding")):
        for key, acc in zip(keys, accumulators):
            out[key] = _finite(acc.scores()[score]) if have else None
            if out[key] is None:
                reasons[key] = empty if have else absent
    out["frames_per_second"] = frames / seconds if seconds > 0 else None
    if out["frames_per_second"] is None:
        reasons["frames_per_second"] = f"no time measured ({seconds} s)"
    return out, reasons


def _finite(value: float) -> Optional[float]:
    """``value``, or None for NaN (a score over no pixel)."""
    return float(value) if math.isfinite(value) else None

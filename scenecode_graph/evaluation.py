"""Evaluation of a SLAM run against ground truth: the numbers of ``metrics.json``.

ATE RMSE of the tracked frames, with the poses where the map finally places them
(``SemanticSlam.trajectory``; rigid and similarity alignment, TUM protocol), depth abs-rel of
each keyframe's zero-code and optimised depth, semantic mIoU of zero-code and fused labels (all
at the model's resolution, unknown pixels masked), and frames per second. A metric whose ground
truth (or, for keyframes decoded without a semantic output, whose estimate) is missing is None
(null in metrics.json).
"""
from __future__ import annotations

from typing import Dict, Optional


from .keyframes import KeyframeMap
from .metrics import DepthAccumulator, SemanticAccumulator, ate_rmse


def evaluate_run(kmap: KeyframeMap, trajectory, frames_by_index: Dict[int, object],
                 seconds: float, frames: int) -> Dict[str, Optional[float]]:
    gt = [(pose, frames_by_index[i].pose) for i, _, pose in trajectory
          if frames_by_index[i].pose is not None]
    out: Dict[str, Optional[float]] = {k: None for k in (
        "ate_rmse_m", "ate_rmse_sim3_m", "depth_abs_rel_zero_code", "depth_abs_rel_optimised",
        "miou_zero_code", "miou_fused")}
    if len(gt) >= 2:
        est, ref = [p for p, _ in gt], [g for _, g in gt]
        out["ate_rmse_m"] = ate_rmse(est, ref)
        out["ate_rmse_sim3_m"] = ate_rmse(est, ref, sim3=True)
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
    if have_depth:
        out["depth_abs_rel_zero_code"] = zero.scores()["abs_rel"]
        out["depth_abs_rel_optimised"] = opt.scores()["abs_rel"]
    if have_labels:
        out["miou_zero_code"] = sem_zero.scores()["miou"]
        out["miou_fused"] = sem_fused.scores()["miou"]
    out["frames_per_second"] = frames / seconds if seconds > 0 else None
    return out

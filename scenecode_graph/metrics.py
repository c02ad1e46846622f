"""Evaluation metrics: semantic segmentation, depth, trajectories, motion statistics, entropy.

Semantic (the standard protocol, as in SemanticFusion / the paper's Table 2):
  * one confusion matrix, id-indexed (NUM_CLASSES + 1) x (NUM_CLASSES + 1), rows = ground
    truth, columns = prediction; pixels whose ground truth is unknown (id 0) are not counted,
    so row 0 is always zero. A prediction of 0 (no label, e.g. a pixel the network could not
    decode) counts as wrong for its ground-truth class: it lands in column 0, which is part of
    the row sums but never a class of its own.
  * over many images the matrices are summed first (``SemanticAccumulator``), then
    pixel accuracy = correct / counted pixels,
    class accuracy = mean over classes present in ground truth of correct_c / gt_c,
    IoU_c = TP_c / (gt_c + pred_c - TP_c), mIoU = mean IoU over classes present in ground
    truth or prediction (a class nobody saw or predicted is left out, not counted as 0 or 1).
  All scores are fractions in [0, 1]; multiply by 100 for the paper's percentages.

Depth, over valid pixels (ground truth finite and > 0, prediction finite and >= 0: a predicted
depth of 0, where a decoder's proximity reaches 1, is an error of 100 %, not a pixel left out,
so that two predictions of the same image are scored on the same pixels):
  abs_rel = mean |d - d*| / d*, rmse = sqrt(mean (d - d*)^2) metres,
  proximity_l1 = mean |p(d) - p(d*)|, p(d) = a / (a + d), a = PROXIMITY_A (the L1 of eq. 3).
  Over many images: the mean of the per-image values (``DepthAccumulator``).

Trajectory (the TUM RGB-D benchmark's ATE): positions associated by frame index (the loaders
give each frame its ground-truth pose; ``associate`` pairs two timestamp lists), aligned by
least squares (Umeyama 1991) with a rigid SE(3) or a similarity Sim(3) transform,
ATE RMSE = sqrt(mean ||s R p_est + t - p_gt||^2).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import gtsam
import numpy as np

from .classes import CLASS_NAMES, NUM_CLASSES, UNKNOWN
from .errors import DataError
from .geometry import rotation_angle_deg
from .linear_decoding import PROXIMITY_A, depth_to_proximity

N_IDS = NUM_CLASSES + 1  # ids 0..13


# ---------------------------------------------------------------------------------------
# semantic segmentation
# ---------------------------------------------------------------------------------------
def confusion_matrix(gt: np.ndarray, pred: np.ndarray, valid: Optional[np.ndarray] = None,
                     num_classes: int = NUM_CLASSES) -> np.ndarray:
    """(num_classes + 1)-square int64 id-indexed confusion matrix (rows gt, columns
    prediction; (14, 14) for this project's classes), unknown gt masked."""
    gt = np.asarray(gt)
    pred = np.asarray(pred)
    if gt.shape != pred.shape:
        raise DataError(f"labels {gt.shape} and prediction {pred.shape} differ in shape")
    for name, a in (("ground-truth labels", gt), ("predicted labels", pred)):
        if a.size and (a.min() < 0 or a.max() > num_classes):
            raise DataError(f"{name} must be ids 0..{num_classes}, got range "
                            f"[{a.min()}, {a.max()}]")
    keep = gt != UNKNOWN
    if valid is not None:
        keep &= np.asarray(valid, bool)
    n = num_classes + 1
    idx = gt[keep].astype(np.int64) * n + pred[keep].astype(np.int64)
    return np.bincount(idx, minlength=n * n).reshape(n, n)


def _check_cm(cm: np.ndarray) -> np.ndarray:
    """A square id-indexed matrix (id 0 the unknown class, then at least two classes); the
    scores below take any class count (the network's ``num_classes``), 13 by default."""
    cm = np.asarray(cm, dtype=np.float64)
    if cm.ndim != 2 or cm.shape[0] != cm.shape[1] or cm.shape[0] < 3:
        raise DataError(f"confusion matrix must be square and id-indexed (unknown id 0 and at "
                        f"least 2 classes; {N_IDS}x{N_IDS} for this project's classes), got "
                        f"{cm.shape}")
    return cm


def pixel_accuracy(cm: np.ndarray) -> float:
    cm = _check_cm(cm)
    total = cm.sum()
    return float(np.trace(cm[1:, 1:]) / total) if total > 0 else float("nan")


def class_accuracies(cm: np.ndarray) -> np.ndarray:
    """Per-class recall for ids 1.. (NaN for a class absent from the ground truth)."""
    cm = _check_cm(cm)
    gt = cm[1:].sum(1)
    tp = np.diag(cm)[1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(gt > 0, tp / gt, np.nan)


def class_accuracy(cm: np.ndarray) -> float:
    acc = class_accuracies(cm)
    return float(np.nanmean(acc)) if np.isfinite(acc).any() else float("nan")


def _iou(cm: np.ndarray) -> np.ndarray:
    """IoU of ids 1..13 for one (14, 14) matrix or a stack (..., 14, 14), NaN where a class is
    neither in ground truth nor predicted."""
    tp = np.diagonal(cm, axis1=-2, axis2=-1)[..., 1:]
    gt = cm[..., 1:, :].sum(-1)  # includes predictions of 0 (misses)
    pr = cm[..., :, 1:].sum(-2)  # row 0 is empty: unknown gt never counted
    union = gt + pr - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / union, np.nan)


def iou_per_class(cm: np.ndarray) -> np.ndarray:
    """IoU for ids 1.. (NaN for a class neither in ground truth nor predicted)."""
    return _iou(_check_cm(cm))


def mean_iou(cm: np.ndarray) -> float:
    iou = iou_per_class(cm)
    return float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")


def paired_bootstrap_miou(cms_a, cms_b, groups=None, resamples: int = 2000,
                          seed: int = 0) -> Dict[str, float]:
    """How sure is a difference of dataset mIoU between two methods on the same images?

    ``cms_a`` and ``cms_b`` (n x 14 x 14) are the per-image confusion matrices of methods A
    and B; ``groups`` (n ids, default: each image its own) are resampled whole, so images of
    one scene, whose errors are correlated, count as one draw. Each resample sums the drawn
    matrices and takes mIoU as ``mean_iou`` does. Returns (fractions): ``difference`` (B - A
    on all images), ``low`` / ``high`` (2.5 / 97.5 % of the resampled differences) and
    ``fraction_positive`` (share of resamples where B is ahead by more than 1e-12; ties, and
    floating-point noise, are not). Groups without a
    labelled pixel are refused: a resample of only those would have no mIoU.
    """
    return paired_bootstrap_contrast([cms_a, cms_b], [-1.0, 1.0], groups, resamples, seed)


def paired_bootstrap_contrast(stacks, weights, groups=None, resamples: int = 2000,
                              seed: int = 0) -> Dict[str, float]:
    """The paired bootstrap of ``paired_bootstrap_miou`` for any weighted sum of dataset mIoUs,
    sum_k weights[k] * mIoU(stacks[k]), the stacks being per-image confusion matrices of the
    same images (n x 14 x 14 each). With weights (-1, 1) on (A, B) it is B - A; with
    (1, -1, -1, 1) on (B code, B multiplication, A code, A multiplication) it is a difference of
    differences: how much more model B's code fusion gains over multiplication than model A's.
    Every resample draws
    the same groups for every stack, so what the images share cancels. Returns ``difference``
    (the statistic on all images), ``low`` / ``high`` (2.5 / 97.5 %) and ``fraction_positive``.
    """
    stacks = [np.asarray(s, np.float64) for s in stacks]
    weights = np.asarray(weights, np.float64)
    if len(stacks) < 1 or weights.shape != (len(stacks),) or not np.all(np.isfinite(weights)):
        raise DataError(f"paired_bootstrap_contrast needs one finite weight per stack, got "
                        f"{weights.shape} weights for {len(stacks)} stacks")
    first = stacks[0]
    if (first.ndim != 3 or first.shape[1:] != (N_IDS, N_IDS) or len(first) == 0
            or any(s.shape != first.shape for s in stacks)):
        raise DataError(f"the paired bootstrap needs equal stacks of {N_IDS}x{N_IDS} "
                        f"confusion matrices, got {[s.shape for s in stacks]} "
                        f"(two equal stacks for a difference)")
    groups = np.arange(len(first)) if groups is None else np.asarray(groups)
    if groups.shape != (len(first),):
        raise DataError(f"groups must hold one id per image ({len(first)}), got {groups.shape}")
    if int(resamples) != resamples or resamples < 1:
        raise DataError(f"resamples must be an integer >= 1, got {resamples}")
    ids, inverse = np.unique(groups, return_inverse=True)
    per_group = [np.zeros((len(ids), N_IDS * N_IDS)) for _ in stacks]
    for acc, cms in zip(per_group, stacks):
        np.add.at(acc, inverse, cms.reshape(len(cms), -1))
    empty = ids[np.min([acc.sum(1) for acc in per_group], axis=0) == 0]
    if len(empty):
        raise DataError(f"paired bootstrap: group(s) {empty[:3].tolist()} have no labelled "
                        f"pixel; leave them out")
    resamples = int(resamples)
    draws = np.random.default_rng(seed).integers(0, len(ids), (resamples, len(ids)))
    counts = np.zeros((resamples, len(ids)))
    np.add.at(counts, (np.arange(resamples)[:, None], draws), 1.0)

    def miou(stack):  # mean over the classes present, as mean_iou
        return np.nanmean(_iou(stack.reshape(-1, N_IDS, N_IDS)), axis=-1)

    stat = sum(w * miou(counts @ acc) for w, acc in zip(weights, per_group))
    whole = sum(w * mean_iou(s.sum(0)) for w, s in zip(weights, stacks))
    return {"difference": float(whole),
            "low": float(np.percentile(stat, 2.5)), "high": float(np.percentile(stat, 97.5)),
            # a difference within 1e-12 is floating-point noise (two methods that agree on
            # every pixel): a tie, not a lead
            "fraction_positive": float(np.mean(stat > 1e-12))}


def semantic_scores(cm: np.ndarray) -> Dict[str, object]:
    """pixel_acc, class_acc, miou (fractions) and iou per class name (per id, "1", "2", ...,
    for a matrix of another class count)."""
    iou = iou_per_class(cm)
    names = CLASS_NAMES[1:] if len(iou) == NUM_CLASSES else [str(i + 1) for i in range(len(iou))]
    return {
        "pixel_acc": pixel_accuracy(cm),
        "class_acc": class_accuracy(cm),
        "miou": mean_iou(cm),
        "iou": {name: (None if np.isnan(v) else float(v)) for name, v in zip(names, iou)},
    }


@dataclass
class SemanticAccumulator:
    """Sums confusion matrices over many images; scores come from the sum."""

    matrix: np.ndarray = field(default_factory=lambda: np.zeros((N_IDS, N_IDS), np.int64))

    def update(self, gt: np.ndarray, pred: np.ndarray, valid: Optional[np.ndarray] = None
               ) -> "SemanticAccumulator":
        self.matrix += confusion_matrix(gt, pred, valid)
        return self

    def scores(self) -> Dict[str, object]:
        return semantic_scores(self.matrix)


# ---------------------------------------------------------------------------------------
# depth
# ---------------------------------------------------------------------------------------
def _valid_depth(pred: np.ndarray, gt: np.ndarray, valid: Optional[np.ndarray]) -> np.ndarray:
    """Pixels where the ground truth is finite and positive and the prediction finite and not
    negative (and ``valid``, if given)."""
    keep = np.isfinite(gt) & (gt > 0) & np.isfinite(pred) & (pred >= 0)
    if valid is not None:
        keep &= np.asarray(valid, bool)
    return keep


def depth_metrics(pred: np.ndarray, gt: np.ndarray, valid: Optional[np.ndarray] = None,
                  a: float = PROXIMITY_A) -> Dict[str, float]:
    """abs_rel, rmse (m), proximity_l1 and the number of valid pixels of one depth map."""
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise DataError(f"depth prediction {pred.shape} and ground truth {gt.shape} "
                        "differ in shape")
    keep = _valid_depth(pred, gt, valid)
    n = int(keep.sum())
    if n == 0:
        return {"abs_rel": float("nan"), "rmse": float("nan"), "proximity_l1": float("nan"),
                "valid_pixels": 0}
    d, g = pred[keep], gt[keep]
    return {
        "abs_rel": float(np.mean(np.abs(d - g) / g)),
        "rmse": float(np.sqrt(np.mean((d - g) ** 2))),
        "proximity_l1": float(np.mean(np.abs(depth_to_proximity(d, a) - depth_to_proximity(g, a)))),
        "valid_pixels": n,
    }


def median_scaled(pred: np.ndarray, gt: np.ndarray, valid: Optional[np.ndarray] = None
                  ) -> np.ndarray:
    """``pred`` scaled so that its median matches the ground truth's over the valid pixels (the
    usual monocular protocol: it separates the shape of a depth map from its scale)."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    keep = _valid_depth(pred, gt, valid) & (pred > 0)
    if not keep.any():
        return pred
    return pred * (np.median(gt[keep]) / np.median(pred[keep]))


@dataclass
class DepthAccumulator:
    """Mean of per-image depth metrics (images without a valid pixel are left out)."""

    per_image: List[Dict[str, float]] = field(default_factory=list)

    def update(self, pred: np.ndarray, gt: np.ndarray, valid: Optional[np.ndarray] = None
               ) -> Dict[str, float]:
        m = depth_metrics(pred, gt, valid)
        if m["valid_pixels"] > 0:
            self.per_image.append(m)
        return m

    def scores(self) -> Dict[str, float]:
        keys = ("abs_rel", "rmse", "proximity_l1")
        if not self.per_image:
            return {k: float("nan") for k in keys} | {"images": 0}
        return {k: float(np.mean([m[k] for m in self.per_image])) for k in keys} | {
            "images": len(self.per_image)}


# ---------------------------------------------------------------------------------------
# trajectories
# ---------------------------------------------------------------------------------------
def positions(traj) -> np.ndarray:
    """Nx3 positions of a sequence of gtsam.Pose3 (T_world_cam) or an Nx3 / Nx7 (TUM) array."""
    if len(traj) and isinstance(traj[0], gtsam.Pose3):
        return np.array([p.translation() for p in traj], dtype=np.float64)
    a = np.asarray(traj, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] not in (3, 7):
        raise DataError(f"a trajectory must be poses, Nx3 positions or Nx7 TUM rows, got {a.shape}")
    return a[:, :3]


def associate(t_est: Sequence[float], t_gt: Sequence[float], max_diff: float = 0.02
              ) -> List[Tuple[int, int]]:
    """TUM-style association: greedy closest-timestamp pairs within ``max_diff`` seconds."""
    t_est = np.asarray(t_est, np.float64)
    t_gt = np.asarray(t_gt, np.float64)
    diff = np.abs(t_est[:, None] - t_gt[None, :])
    cand = np.argwhere(diff <= max_diff)
    cand = cand[np.argsort(diff[cand[:, 0], cand[:, 1]], kind="stable")]
    used_e, used_g, pairs = set(), set(), []
    for i, j in cand:
        if i not in used_e and j not in used_g:
            used_e.add(i)
            used_g.add(j)
            pairs.append((int(i), int(j)))
    return sorted(pairs)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool
            ) -> Tuple[np.ndarray, np.ndarray, float]:
    """R, t, s minimising sum ||s R src_i + t - dst_i||^2 (Umeyama 1991); s = 1 unless
    with_scale."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = np.mean(np.sum(xs ** 2, 1))
    U, D, Vt = np.linalg.svd(xd.T @ xs / len(src))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1  # a reflection is not a rotation
    R = U @ S @ Vt
    if with_scale:
        if var_s <= 1e-18:
            raise DataError("similarity alignment needs at least two distinct estimated positions")
        s = float(np.trace(np.diag(D) @ S) / var_s)
    else:
        s = 1.0
    return R, mu_d - s * R @ mu_s, s


def ate(est, gt, sim3: bool = False) -> Dict[str, object]:
    """Absolute trajectory error after SE(3) (or Sim(3) with ``sim3``) alignment of est onto gt.

    ``est`` and ``gt`` are associated index by index (use ``associate`` for timestamps).
    Returns rmse, mean, median, max (metres, in the ground truth's frame), and the alignment
    (rotation, translation, scale).
    """
    pe, pg = positions(est), positions(gt)
    if len(pe) != len(pg):
        raise DataError(f"trajectories differ in length: {len(pe)} estimated, "
                        f"{len(pg)} ground truth")
    if len(pe) == 0:
        raise DataError("empty trajectory: nothing to evaluate")
    if not (np.isfinite(pe).all() and np.isfinite(pg).all()):
        raise DataError("trajectory contains NaN or infinite positions")
    R, t, s = umeyama(pe, pg, with_scale=sim3)
    err = np.linalg.norm((s * pe @ R.T + t) - pg, axis=1)
    return {"rmse": float(np.sqrt(np.mean(err ** 2))), "mean": float(err.mean()),
            "median": float(np.median(err)), "max": float(err.max()),
            "rotation": R, "translation": t, "scale": s, "errors": err}


def ate_rmse(est, gt, sim3: bool = False) -> float:
    return ate(est, gt, sim3)["rmse"]


def trajectory_length(traj) -> float:
    """Path length in metres (sum of distances between consecutive positions)."""
    p = positions(traj)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1))) if len(p) > 1 else 0.0


# ---------------------------------------------------------------------------------------
# relative motion statistics (paper Table 1)
# ---------------------------------------------------------------------------------------
def relative_motions(poses: Sequence[gtsam.Pose3],
                     pairs: Optional[Sequence[Tuple[int, int]]] = None
                     ) -> Tuple[np.ndarray, np.ndarray]:
    """Rotation angles (degrees) and translation norms (m) of T_a^-1 T_b for each pair.

    ``pairs`` defaults to consecutive poses (i, i + 1).
    """
    if pairs is None:
        pairs = [(i, i + 1) for i in range(len(poses) - 1)]
    rot, trans = [], []
    for a, b in pairs:
        rel = poses[a].between(poses[b])
        rot.append(rotation_angle_deg(rel.rotation()))
        trans.append(np.linalg.norm(rel.translation()))
    return np.asarray(rot, np.float64), np.asarray(trans, np.float64)


def summarise(values: np.ndarray) -> Dict[str, float]:
    """mean, std (population), max, min of a 1-D array; NaN for none."""
    v = np.asarray(values, np.float64).ravel()
    if v.size == 0:
        return {k: float("nan") for k in ("mean", "std", "max", "min")}
    return {"mean": float(v.mean()), "std": float(v.std()), "max": float(v.max()),
            "min": float(v.min())}


def motion_statistics(poses: Sequence[gtsam.Pose3],
                      pairs: Optional[Sequence[Tuple[int, int]]] = None
                      ) -> Dict[str, Dict[str, float]]:
    """{'rotation_deg': {mean, std, max, min}, 'translation_m': {...}} as the paper's Table 1."""
    rot, trans = relative_motions(poses, pairs)
    return {"rotation_deg": summarise(rot), "translation_m": summarise(trans)}


# ---------------------------------------------------------------------------------------
# entropy
# ---------------------------------------------------------------------------------------
def entropy(probs: np.ndarray, axis: int = -1, normalise: bool = False) -> np.ndarray:
    """Shannon entropy (nats) of probabilities along ``axis``; / log C with ``normalise``."""
    p = np.asarray(probs, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -np.sum(np.where(p > 0, p * np.log(p), 0.0), axis=axis)
    return h / np.log(p.shape[axis]) if normalise else h


def entropy_from_logits(logits: np.ndarray, axis: int = -1, normalise: bool = False) -> np.ndarray:
    """Entropy of softmax(logits), computed stably from log-softmax."""
    z = np.asarray(logits, np.float64)
    z = z - z.max(axis=axis, keepdims=True)
    logp = z - np.log(np.sum(np.exp(z), axis=axis, keepdims=True))
    h = -np.sum(np.exp(logp) * logp, axis=axis)
    return h / np.log(z.shape[axis]) if normalise else h

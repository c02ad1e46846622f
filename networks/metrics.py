"""Evaluation metrics of the paper's Figure 4, on a set of frames with ground truth.

Modes: 'discriminative' (a code-size-0 model), 'zero_code' (c = 0, the prior mean) and
'encoded' (c = the recognition models' mean for the ground truth: the code's capacity).
Depth: mean |p - p_gt| (proximity) and abs-rel |d - d_gt| / d_gt over valid pixels; semantics:
pixel accuracy and mean IoU over the classes present (union > 0), unknown pixels ignored,
scored by scenecode_graph.metrics from one confusion matrix of the whole set (the same
definitions as label fusion's). Every metric pools all pixels of the set
(scenecode_graph.metrics.DepthAccumulator, used by the SLAM evaluation, averages per-image
abs-rel instead). A metric with no pixel to score (no valid depth, no known label) is NaN,
written as null in JSON, not 0.
"""
from __future__ import annotations

from typing import Dict, Optional, Sequence

import torch

from scenecode_graph.errors import ModelError
from scenecode_graph.linear_decoding import MIN_PROXIMITY
from scenecode_graph.metrics import mean_iou, pixel_accuracy

from .data import TensorData


def default_modes(model):
    return ("discriminative",) if model.config.code_size == 0 else ("zero_code", "encoded")


@torch.no_grad()
def predict(module, rgb, prox, labels, modes: Sequence[str]) -> Dict[str, tuple]:
    """{mode: (proximity BxHxW, logits BxCxHxW)} of one batch, in eval mode (batch norm's
    running statistics): the image features once, then the zero code (``zero_code``,
    ``discriminative``) or the recognition models' code for the ground truth ``prox`` /
    ``labels`` (``encoded``)."""
    was_training = module.training
    module.eval()
    try:
        fd, fs, _ = module.features(rgb)
        out = {}
        for m in modes:
            cd = cs = rgb.new_zeros(rgb.shape[0], module.config.code_size)
            if m == "encoded":
                cd, _, cs, _ = module.encode(prox, labels)
            out[m] = module.decode(fd, fs, cd, cs, rgb.shape[-2:])
        return out
    finally:
        module.train(was_training)


@torch.no_grad()
def evaluate(model, data, modes: Optional[Sequence[str]] = None,
             batch_size: int = 8) -> Dict[str, Dict[str, float]]:
    """{mode: {proximity_l1, depth_abs_rel, pixel_acc, miou}} on ``data`` (a list of Frames
    with depth and labels, or a TensorData)."""
    module = getattr(model, "module", model)
    cfg = module.config
    if not isinstance(data, TensorData):
        data = TensorData.from_frames(list(data), cfg.width, cfg.height, cfg.proximity_a)
    modes = tuple(modes or default_modes(module))
    for m in modes:
        if m not in ("discriminative", "zero_code", "encoded"):
            raise ModelError(f"unknown evaluation mode {m!r}")
        if (m == "discriminative") != (cfg.code_size == 0):
            raise ModelError(f"mode {m!r} does not apply to a model of code size {cfg.code_size}")
    device = next(module.parameters()).device
    c = cfg.num_classes
    acc = {m: dict(l1=0.0, absrel=0.0, nd=0,
                   confusion=torch.zeros((c + 1) * (c + 1), dtype=torch.int64)) for m in modes}
    for i in range(0, len(data), batch_size):
        rgb, prox, valid, labels = (t.to(device) for t in data.batch(
            torch.arange(i, min(i + batch_size, len(data)))))
        for m, (p, logits) in predict(module, rgb, prox, labels, modes).items():
            _accumulate(acc[m], p, logits, prox, valid, labels, cfg.proximity_a, c)
    out = {}
    for m, a in acc.items():
        cm = a["confusion"].reshape(c + 1, c + 1).numpy()  # id-indexed: channel k is id k + 1
        nd = a["nd"] or float("nan")
        out[m] = {"proximity_l1": a["l1"] / nd, "depth_abs_rel": a["absrel"] / nd,
                  "pixel_acc": pixel_accuracy(cm), "miou": mean_iou(cm)}
    return out


def _accumulate(a, p, logits, prox, valid, labels, prox_a, c):
    pv, gv = p[valid].double(), prox[valid].double()
    a["l1"] += float((pv - gv).abs().sum())
    pc = pv.clamp(MIN_PROXIMITY, 1.0)
    d, dg = prox_a * (1 - pc) / pc, prox_a * (1 - gv) / gv
    a["absrel"] += float(((d - dg).abs() / dg).sum())
    a["nd"] += int(valid.sum())
    known = labels >= 0
    ids_gt, ids_pred = labels[known] + 1, logits.argmax(1)[known] + 1
    a["confusion"] += torch.bincount(ids_gt * (c + 1) + ids_pred,
                                     minlength=(c + 1) * (c + 1)).cpu()

"""Training-curve plot (matplotlib, Agg backend), written atomically."""
from __future__ import annotations

from scenecode_graph.outputs import atomic_open


def _number(value) -> float:
    """A metric of the history as a float: missing, or null in a reloaded history.json (a
    metric with nothing to score), is NaN, a gap in the line."""
    return float("nan") if value is None else float(value)


def _save(fig, path) -> None:
    """Lay out, write atomically as PNG and close ``fig`` (closed even if the write fails)."""
    import matplotlib.pyplot as plt
    try:
        fig.tight_layout()
        with atomic_open(path, "wb") as f:
            fig.savefig(f, format="png", dpi=90)
    finally:
        plt.close(fig)


def plot_history(history, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    ep = [h["epoch"] for h in history]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for key in ("loss", "depth", "semantic", "kl"):
        if key in history[0]["train"]:
            axes[0].plot(ep, [h["train"][key] for h in history], marker="o", label=key)
    axes[0].set_title("training losses")
    for mode in history[-1].get("val", {}):
        vals = [h.get("val", {}).get(mode, {}) for h in history]
        axes[1].plot(ep, [_number(v.get("proximity_l1")) for v in vals], marker="o",
                     label=mode)
        axes[2].plot(ep, [_number(v.get("miou")) for v in vals], marker="o", label=mode)
    axes[1].set_title("val proximity L1")
    axes[2].set_title("val mIoU")
    for ax in axes:
        ax.set_xlabel("epoch")
        if ax.get_legend_handles_labels()[0]:  # a run without validation has no val lines
            ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    _save(fig, path)


def plot_predictions(model, frames, path, count: int = 4) -> None:
    """Paper Fig. 5 style: for ``count`` frames spread over ``frames`` (Frames with depth and
    labels), one row each: the image, then depth and labels as ground truth, encoded (the
    recognition models' code for the ground truth) and zero-code predictions. Written
    atomically as PNG; a code-size-0 model shows its discriminative prediction instead."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import torch

    from scenecode_graph.classes import channels_to_ids, colourise

    from .data import TensorData
    from .metrics import default_modes, predict

    module = getattr(model, "module", model)
    cfg = module.config
    picked = [frames[i] for i in np.linspace(0, len(frames) - 1, min(count, len(frames)),
                                             dtype=int)]
    data = TensorData.from_frames(picked, cfg.width, cfg.height, cfg.proximity_a)
    rgb, prox, valid, labels = data.batch(torch.arange(len(picked)))
    predictions = [(mode.replace("_", " "), p.numpy(), logits.argmax(1).numpy())
                   for mode, (p, logits) in predict(module, rgb, prox, labels,
                                                    default_modes(module)[::-1]).items()]
    truth_labels = labels.numpy() + 1  # unknown (-1) -> id 0
    cols = 1 + 2 * (1 + len(predictions))
    fig, axes = plt.subplots(len(picked), cols, squeeze=False,
                             figsize=(2.0 * cols, 1.6 * len(picked)))
    for i, line in enumerate(axes):
        truth = np.where(valid[i].numpy(), prox[i].numpy(), np.nan)
        # one colour scale per row, the truth's range: the rows' rooms differ in depth
        low, high = (np.nanpercentile(truth, (1, 99)) if np.isfinite(truth).any()
                     else (0.0, 1.0))
        scale = {"vmin": low, "vmax": max(high, low + 1e-3)}
        cells = [("input", rgb[i].numpy().transpose(1, 2, 0), {}),
                 ("proximity, truth", truth, scale)]
        cells += [(f"proximity, {n}", p[i], scale) for n, p, _ in predictions]
        cells.append(("labels, truth", colourise(truth_labels[i]), {}))
        cells += [(f"labels, {n}", colourise(channels_to_ids(s[i])), {})
                  for n, _, s in predictions]
        for ax, (title, img, kw) in zip(line, cells):
            ax.imshow(img, **kw)
            ax.set_title(title, fontsize=7)
            ax.axis("off")
    fig.suptitle("ground truth, encoded and zero-code predictions (proximity a/(a+d), each "
                 "row scaled to its truth's range)", fontsize=8)
    _save(fig, path)

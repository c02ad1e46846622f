"""Training-curve plot (matplotlib, Agg backend), written atomically."""
from __future__ import annotations

from scenecode_graph.outputs import atomic_open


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
        axes[1].plot(ep, [v.get("proximity_l1", float("nan")) for v in vals], marker="o",
                     label=mode)
        axes[2].plot(ep, [v.get("miou", float("nan")) for v in vals], marker="o", label=mode)
    axes[1].set_title("val proximity L1")
    axes[2].set_title("val mIoU")
    for ax in axes:
        ax.set_xlabel("epoch")
        if ax.get_legend_handles_labels()[0]:  # a run without validation has no val lines
            ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    try:
        with atomic_open(path, "wb") as f:
            fig.savefig(f, format="png", dpi=90)
    finally:
        plt.close(fig)

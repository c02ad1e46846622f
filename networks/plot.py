"""Training-curve plot (matplotlib, Agg backend), written atomically."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path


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
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=90)
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)

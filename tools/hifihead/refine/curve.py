"""The training loss curve as a PNG (matplotlib, headless)."""

from __future__ import annotations

import io

import numpy as np


def loss_curve_png(history: list[dict]) -> np.ndarray:
    """(H, W, 3) uint8 plot of the L1 losses (x100 weighted terms are what the networks
    minimise), the detail-statistics and GAN terms (weighted) against training time."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    from .. import artefacts

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4), dpi=100)
    t = [h["seconds"] / 60 for h in history]
    for net, ax in zip(("albedo", "normal"), axes):
        ax.plot(t, [h[f"{net}_l1"] for h in history], label="L1 (face)")
        ax.set_xlabel("minutes")
        ax.set_title(f"{net} network")
        ax.set_yscale("log")
        ax2 = ax.twinx()
        for key, colour, label in (("detail", "tab:red", "detail (weighted)"), ("gan", "tab:orange", "GAN (G)"),
                                   ("d", "tab:green", "D")):
            if f"{net}_{key}" in history[0]:
                ax2.plot(t, [h[f"{net}_{key}"] for h in history], color=colour, alpha=0.6, label=label)
        ax.legend(loc="upper left", fontsize=7)
        if ax2.lines:                   # a history without GAN or detail terms has none
            ax2.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return artefacts.decode_image(buf.getvalue(), "loss curve")[..., :3]

"""A corner plot of posterior samples (matplotlib, `jaxcal[plot]`)."""

from __future__ import annotations


import numpy as np

from .samples import SAMPLE_KEYS


def corner_plot(samples, path, *, keys=SAMPLE_KEYS, truths=None, bins: int = 30, title: str | None = None):
    """A corner plot of `samples` (S, k) (histograms on the diagonal, 2-D histograms below)
    written to `path`. Columns with no spread (a fixed noise sd) are left out. Needs
    matplotlib (`jaxcal[plot]`)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.ticker import MaxNLocator
    except ImportError:
        raise ImportError("the corner plot needs matplotlib: pip install 'jaxcal[plot]'") from None
    s = np.asarray(samples, dtype=float)
    use = [i for i in range(s.shape[1]) if np.ptp(s[:, i]) > 0]
    k = len(use)
    fig, axs = plt.subplots(k, k, figsize=(1.6 * k + 1, 1.6 * k + 1), squeeze=False)
    for r, i in enumerate(use):
        for c, j in enumerate(use):
            ax = axs[r, c]
            if c > r:
                ax.set_visible(False)
                continue
            if r == c:
                ax.hist(s[:, i], bins=bins, histtype="step", color="k")
                ax.set_yticks([])
                if truths is not None and i < len(truths) and truths[i] is not None:
                    ax.axvline(truths[i], color="tab:blue")
            else:
                ax.hist2d(s[:, j], s[:, i], bins=bins, cmap="Greys")
                if truths is not None and max(i, j) < len(truths) and None not in (truths[i], truths[j]):
                    ax.plot(truths[j], truths[i], "s", color="tab:blue", ms=3)
            if r == k - 1:
                ax.set_xlabel(keys[j], fontsize=7)
            else:
                ax.set_xticklabels([])
            if c == 0 and r > 0:
                ax.set_ylabel(keys[i], fontsize=7)
            elif c != r:
                ax.set_yticklabels([])
            ax.tick_params(labelsize=5)
            ax.xaxis.set_major_locator(MaxNLocator(3))
            if c != r:
                ax.yaxis.set_major_locator(MaxNLocator(3))
            for lab in ax.get_xticklabels():
                lab.set_rotation(45)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

"""Figures 4/5 of the paper: normalised score vs missing ratio η, one line per method, shaded
standard error, one panel per scenario (dynamic missing, factor reduction).

  sweep_figure(curves, path, env, title=None) -> path
      curves: {method: {"ratios": [E], "scenarios": [S], "score_mean": [S][E], "score_se": [S][E]}}
      (the per-method entries of eval.py's JSON, or SweepResult.to_dict()).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from order_jax import atomic

_TITLES = {"dynamic": "dynamic missing", "reduction": "factor reduction"}


def sweep_figure(curves: dict, path, env: str, title: str | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not curves:
        raise ValueError("sweep_figure: no curves to draw")
    scenarios = list(next(iter(curves.values()))["scenarios"])
    fig, axes = plt.subplots(1, len(scenarios), figsize=(5.2 * len(scenarios), 4.0), squeeze=False)
    for j, scen in enumerate(scenarios):
        ax = axes[0, j]
        for method, c in curves.items():
            if scen not in c["scenarios"]:
                continue
            i = list(c["scenarios"]).index(scen)
            x = np.asarray(c["ratios"], float)
            m = np.asarray(c["score_mean"], float)[i]
            se = np.asarray(c["score_se"], float)[i]
            line, = ax.plot(x, m, marker="o", ms=3, label=method)
            ax.fill_between(x, m - se, m + se, color=line.get_color(), alpha=0.2, lw=0)
        ax.set_title(f"{env}: {_TITLES.get(scen, scen)}")
        ax.set_xlabel("missing ratio η")
        ax.set_ylabel("normalised score")
        ax.grid(alpha=0.3)
    axes[0, -1].legend(loc="best", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


def save_figure(fig, path, dpi: int = 120) -> Path:
    """Writes `fig` as PNG atomically and closes it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    try:
        with atomic.replacing(path, suffix=".tmp.png") as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    return path

"""Figures 4/5 of the paper: normalised score vs missing ratio η, one line per method, shaded
standard error, one panel per scenario (dynamic missing, factor reduction; a corruption
scenario's panel has its strength s on the x axis).

  method_label(method) -> str   the name a reader knows ("IQL_FA (last value)", "ORDER", ...)
  sweep_figure(curves, path, env, title=None) -> path
      curves: {label: {"ratios": [E], "scenarios": [S], "score_mean": [S][E], "score_se": [S][E],
               "full_state": bool (optional)}} (eval.py's per-method entries / SweepResult.to_dict()).

A full-state curve (an oracle, measured at η = 0 only) is drawn once per panel as a
horizontal dotted line with its band, not as a curve over η. A curve equal to one drawn
before it in the same panel (e.g. IQL_FA = IQL_FZ under factor reduction, where a missing
factor is never observed and "last value" is 0 too) is drawn dashed, with hollow markers,
shifted a little along η, so both stay visible.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from order_jax import atomic, corruptions

_TITLES = {"dynamic": "dynamic missing", "reduction": "factor reduction", "noise": "noisy readings",
           "bias": "biased readings", "stale": "stale readings", "delay": "delayed observation",
           "stuck": "stuck readings"}
METHOD_LABELS = {
    "order": "ORDER",
    "oracle": "oracle (full state)",
    "iql_fz": "IQL_FZ (zero)",
    "iql_fa": "IQL_FA (last value)",
    "iql_oracle": "IQL oracle (full state)",
    "iql_r": "IQL_R (recurrent)",
    "iql_r_norew": "IQL_R without r_{t-1}",
    "iql_r_fixed": "IQL_R-fixed (trained on the fixed function)",
    "continuous": "continuous proxy (ablation)",
    "raw_proxy": "raw-state proxy (ablation)",
    "order_noise_aware": "ORDER, noise-aware proxy",
}
_MARKERS = "osD^vP*X"


def method_label(method: str) -> str:
    return METHOD_LABELS.get(method, method)


def sweep_figure(curves: dict, path, env: str, title: str | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not curves:
        raise ValueError("sweep_figure: no curves to draw")
    partial = [c for c in curves.values() if not c.get("full_state")]
    scenarios = list((partial or list(curves.values()))[0]["scenarios"])
    fig, axes = plt.subplots(1, len(scenarios), figsize=(5.2 * len(scenarios), 4.0), squeeze=False)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, scen in enumerate(scenarios):
        ax = axes[0, j]
        drawn = []                       # (mean array) of the curves drawn in this panel
        for k, (label, c) in enumerate(curves.items()):
            color = colors[k % len(colors)]
            x = np.asarray(c["ratios"], float)
            if c.get("full_state"):
                m0, se0 = float(np.asarray(c["score_mean"])[0][0]), float(np.asarray(c["score_se"])[0][0])
                ax.axhline(m0, color=color, ls=":", lw=1.5, label=f"{label}, η = 0")
                ax.axhspan(m0 - se0, m0 + se0, color=color, alpha=0.12, lw=0)
                continue
            if scen not in c["scenarios"]:
                continue
            i = list(c["scenarios"]).index(scen)
            m = np.asarray(c["score_mean"], float)[i]
            se = np.asarray(c["score_se"], float)[i]
            same = sum(1 for d in drawn if d.shape == m.shape and np.allclose(d, m, rtol=0, atol=1e-9))
            drawn.append(m)
            dx = 0.008 * same * (x.max() - x.min() if x.size > 1 else 1.0)
            style = dict(ls="--", mfc="none", ms=5) if same else dict(ls="-", ms=3)
            ax.plot(x + dx, m, marker=_MARKERS[k % len(_MARKERS)], color=color,
                    label=label + (" (same as a curve above)" if same else ""), **style)
            ax.fill_between(x + dx, m - se, m + se, color=color, alpha=0.15 if same else 0.2, lw=0)
        ax.set_title(f"{env}: {_TITLES.get(scen, scen)}")
        ax.set_xlabel("corruption strength s" if scen in corruptions.NAMES else "missing ratio η")
        ax.set_ylabel("normalised score")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7)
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

"""Figure 6a: how close the proxy's representation of masked factors is to the true one, for
the discrete (ORDER), continuous (VAE) and raw-state variants, at missing ratios 0.1–0.9.

On dataset windows (dataset.sample_windows, all from one key) with masks drawn by
masks.sample_masks, each variant's proxy predicts the masked factors' representations, and
the measure is taken on masked factors at valid steps only:

  discrete    code accuracy: share of masked (step, factor) pairs whose predicted code index
              equals Φ's code of the full state (chance ≈ 1/K)
  continuous  normalised MSE: mean over masked pairs of |μ̃ − μ|² / (D · var), var = the
              variance of that factor's true posterior means over the windows' valid steps
              (1 = predicting the mean)
  raw         normalised MSE of the standardised factor value (var of a standardised factor = 1)

and, for all three, "nmse": the normalised MSE in each variant's own representation space (for
the discrete one between predicted and true code vectors), a common scale for Figure 6a. A
multi-seed run is measured per training seed (RUN_DIR/seed-<s>) and averaged, ± s.e. over
seeds. The t-SNE panels use the first seed's policies (RUN_DIR/policies).

The t-SNE panels (scikit-learn's `TSNE`) embed, per variant and ratio, the flattened true and
proxy representations of the same steps together; scikit-learn is the optional `figures`
extra (pip install -e '.[figures]'), so `tsne_figure` imports it only when asked.

  alignment(run_dir, ratios, scenario, windows, window, key) -> {variant: {"ratios", "measure", "name"}}
  tsne_figure(run_dir, path, ratios, scenario, windows, window, points, key) -> path
  python -m order_jax.experiments.alignment RUN_DIR [--ratios ...] [--scenario dynamic]
      [--windows 64] [--window 32] [--out DIR] [--tsne] [--points 400]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from order_jax import masks as masks_lib
from order_jax import policy_io, proxy, vq
from order_jax.baselines import continuous as C
from order_jax.baselines import raw_proxy as RP
from order_jax.data import dataset as ds

VARIANTS = {"discrete": "order", "continuous": "continuous", "raw": "raw_proxy"}
MEASURES = {"discrete": "code accuracy", "continuous": "normalised MSE", "raw": "normalised MSE"}
DEFAULT_RATIOS = tuple(round(0.1 * i, 1) for i in range(1, 10))


def _cfg(spec, name, cls):
    return policy_io._config(cls, spec["configs"][name], f"spec configs.{name}")


def _data(run_dir: Path):
    """(dataset, {train_seed: folder holding that seed's policies})."""
    from order_jax import pipeline

    path = run_dir / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: not a pipeline run directory (no config.json)")
    cfg, _ = pipeline.read_run_config(run_dir)
    data, *_ = pipeline.load_data(cfg)
    return data, pipeline.seed_run_dirs(run_dir, cfg.seeds)


def _predictions(variant: str, policy_spec, params, w, mask):
    """(true [B, T, M, D], proxy [B, T, M, D]) representations for one variant; for the
    discrete variant also the code indices (true, predicted) [B, T, M]."""
    obs, prev, starts = w.observations, w.prev_actions, w.starts
    clean = masks_lib.fill_zeros(obs, mask)
    if variant == "discrete":
        vq_cfg, pc = _cfg(policy_spec, "vq", vq.VQConfig), _cfg(policy_spec, "proxy", proxy.ProxyConfig)
        true_idx = vq.encode_indices(params["vq"], vq_cfg, obs)
        lg = proxy.logits(params["proxy"], pc, params["vq"], vq_cfg, clean, mask, prev, starts)
        pred_idx = proxy.predict_indices(lg, true_idx, mask)
        return (vq.lookup(params["vq"], true_idx), vq.lookup(params["vq"], pred_idx), true_idx, pred_idx)
    if variant == "continuous":
        vc, pc = _cfg(policy_spec, "vae", C.VAEConfig), _cfg(policy_spec, "proxy", proxy.ProxyConfig)
        true = C.encode_mean(params["vae"], vc, obs)
        return true, C.proxy_predict(params["proxy"], pc, params["vae"], vc, clean, mask, prev, starts), None, None
    pc = _cfg(policy_spec, "proxy", proxy.ProxyConfig)
    true = RP.represent(params["enc"], obs)
    pred = RP.represent(params["enc"], RP.proxy_predict(params["proxy"], pc, params["enc"], clean, mask, prev, starts))
    return true, pred, None, None


def _loaded(run_dir: Path):
    out = {}
    for variant, method in VARIANTS.items():
        if (run_dir / "policies" / method / "spec.json").exists():
            _, params, spec = policy_io.load_policy(run_dir, method)
            out[variant] = (spec, params)
    if not out:
        raise FileNotFoundError(f"{run_dir}/policies: none of {list(VARIANTS.values())} saved")
    return out


def _windows(data, windows: int, window: int, key):
    episodes = ds.make_episodes(data, min_len=window)
    return ds.sample_windows(key, episodes, windows, window)


def _one_seed(run_dir: Path, w, ratios, scenario: str, k_mask) -> dict:
    """{variant: ([measure per η], [normalised MSE per η])} for the policies in run_dir."""
    valid = w.valid[..., None]                                     # [B, T, 1]
    B, T, M = w.observations.shape
    out = {}
    for variant, (spec, params) in _loaded(run_dir).items():
        vals, nmse = [], []
        # variance of the true representation per (factor, dim) over the windows' valid steps
        true_all = _predictions(variant, spec, params, w, jnp.ones((B, T, M)))[0]
        flat, wv = true_all.reshape(-1, *true_all.shape[-2:]), w.valid.reshape(-1, 1, 1)
        mu = (flat * wv).sum(0) / jnp.maximum(wv.sum(), 1.0)
        var = ((flat - mu) ** 2 * wv).sum(0) / jnp.maximum(wv.sum(), 1.0) + 1e-8     # [M, D]
        for eta in ratios:
            mask = masks_lib.sample_masks(k_mask, scenario, float(eta), B, T, M)
            true, pred, ti, pi = _predictions(variant, spec, params, w, mask)
            wgt = (1.0 - mask) * valid                       # masked pairs at valid steps
            n = float(jnp.maximum(wgt.sum(), 1.0))
            err = jnp.mean((pred - true) ** 2 / var, axis=-1)     # [B, T, M]
            nmse.append(float((err * wgt).sum() / n))
            vals.append(float(((ti == pi) * wgt).sum() / n) if variant == "discrete" else nmse[-1])
        out[variant] = (vals, nmse)
    return out


def alignment(run_dir, ratios=DEFAULT_RATIOS, scenario: str = "dynamic", windows: int = 64,
              window: int = 32, key=None) -> dict:
    """{variant: {"method", "name", "ratios", "measure", "measure_se", "nmse", "nmse_se",
    "per_seed"}} over `ratios`: mean over the run's training seeds (± s.e. over them; 0 for one
    seed). "nmse" is the normalised MSE for every variant (for the discrete one, between the
    predicted and the true code vectors), so the three can be compared on one scale. Every
    seed, variant and ratio sees the same windows; masks at different η come from the same key
    (nested)."""
    run_dir = Path(run_dir)
    key = jax.random.PRNGKey(0) if key is None else key
    k_win, k_mask = jax.random.split(key)
    data, seed_dirs = _data(run_dir)
    w = _windows(data, windows, window, k_win)
    per_seed = {seed: _one_seed(d, w, ratios, scenario, k_mask) for seed, d in seed_dirs.items()}
    out = {}
    for variant in next(iter(per_seed.values())):
        vals = np.array([per_seed[s][variant][0] for s in per_seed])         # [S, E]
        nmse = np.array([per_seed[s][variant][1] for s in per_seed])
        se = (lambda a: (a.std(0, ddof=1) / np.sqrt(len(a))).tolist() if len(a) > 1
              else [0.0] * a.shape[1])
        out[variant] = {"method": VARIANTS[variant], "name": MEASURES[variant],
                        "ratios": [float(r) for r in ratios], "measure": vals.mean(0).tolist(),
                        "measure_se": se(vals), "nmse": nmse.mean(0).tolist(), "nmse_se": se(nmse),
                        "per_seed": {str(s): per_seed[s][variant][0] for s in per_seed}}
    return out


def measure_figure(result: dict, path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for variant, r in result.items():
        if variant == "discrete":
            axes[0].errorbar(r["ratios"], r["measure"], yerr=r.get("measure_se"), marker="o",
                             capsize=2, label=variant)
        axes[1].errorbar(r["ratios"], r.get("nmse", r["measure"]), yerr=r.get("nmse_se"), marker="o",
                         capsize=2, label=variant)
    axes[0].set_ylabel("code accuracy (masked factors)")
    axes[1].set_ylabel("normalised MSE (masked factors)")
    for ax in axes:
        ax.set_xlabel("missing ratio η")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, Path(path))


def _save(fig, path: Path) -> Path:
    from order_jax.plots import save_figure

    return save_figure(fig, path, dpi=110)


def tsne_figure(run_dir, path, ratios=(0.1, 0.5, 0.9), scenario: str = "dynamic", windows: int = 64,
                window: int = 32, points: int = 400, key=None) -> Path:
    """Rows = variants, columns = ratios: t-SNE of the flattened true and proxy representations
    of `points` valid steps that have at least one masked factor."""
    try:
        from sklearn.manifold import TSNE
    except ImportError:
        raise ImportError("the t-SNE panels need scikit-learn, the project's optional 'figures' "
                          "extra: pip install -e '.[figures]' (see docs/REPRODUCE.md), or run "
                          "without --tsne for the numeric measure") from None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    key = jax.random.PRNGKey(0) if key is None else key
    k_win, k_mask = jax.random.split(key)
    w = _windows(_data(run_dir)[0], windows, window, k_win)
    B, T, M = w.observations.shape
    loaded = _loaded(run_dir)
    fig, axes = plt.subplots(len(loaded), len(ratios), figsize=(3.2 * len(ratios), 3.0 * len(loaded)),
                             squeeze=False)
    for i, (variant, (spec, params)) in enumerate(loaded.items()):
        for j, eta in enumerate(ratios):
            mask = masks_lib.sample_masks(k_mask, scenario, float(eta), B, T, M)
            true, pred, *_ = _predictions(variant, spec, params, w, mask)
            keep = np.asarray((w.valid > 0) & (mask.min(-1) < 1)).reshape(-1)
            t = np.asarray(true).reshape(B * T, -1)[keep][:points]
            p = np.asarray(pred).reshape(B * T, -1)[keep][:points]
            emb = TSNE(n_components=2, perplexity=min(30.0, max(2.0, (len(t) - 1) / 3)),
                       init="pca", random_state=0).fit_transform(np.concatenate([t, p]))
            ax = axes[i, j]
            ax.scatter(*emb[:len(t)].T, s=4, alpha=0.6, label="true")
            ax.scatter(*emb[len(t):].T, s=4, alpha=0.6, label="proxy")
            ax.set_title(f"{variant}, η={eta:g}", fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0, 0].legend(fontsize=7, markerscale=3)
    fig.suptitle(f"t-SNE of true vs proxy representations ({scenario} missing)")
    fig.tight_layout()
    return _save(fig, Path(path))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m order_jax.experiments.alignment",
                                description="Figure 6a: proxy vs true representations (numeric measure; t-SNE with --tsne).")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder holding policies order / continuous / raw_proxy")
    p.add_argument("--ratios", default=",".join(map(str, DEFAULT_RATIOS)), help="comma list of η (default 0.1,...,0.9)")
    p.add_argument("--scenario", default="dynamic", help="dynamic (default) or reduction")
    p.add_argument("--windows", type=int, default=64, help="dataset windows (default 64)")
    p.add_argument("--window", type=int, default=32, help="steps per window (default 32)")
    p.add_argument("--out", default=None, help="output folder (default RUN_DIR/alignment)")
    p.add_argument("--tsne", action="store_true", help="also draw the t-SNE panels (needs scikit-learn)")
    p.add_argument("--tsne-ratios", default="0.1,0.5,0.9", help="η of the t-SNE columns (default 0.1,0.5,0.9)")
    p.add_argument("--points", type=int, default=400, help="steps per t-SNE panel (default 400)")
    a = p.parse_args(argv)
    try:
        ratios = [float(x) for x in a.ratios.split(",") if x.strip()]
        tsne_ratios = [float(x) for x in a.tsne_ratios.split(",") if x.strip()]
    except ValueError:
        p.error("--ratios / --tsne-ratios: expected comma lists of numbers")
    if not ratios or any(not 0 <= r <= 1 for r in ratios + tsne_ratios):
        p.error(f"--ratios: expected missing ratios in [0, 1], got {a.ratios}")
    if a.scenario not in masks_lib.SCENARIOS:
        p.error(f"--scenario: expected one of {masks_lib.SCENARIOS}, got {a.scenario!r}")
    if a.windows < 1 or a.window < 1 or a.points < 2:
        p.error("--windows and --window must be >= 1, --points >= 2")
    if not Path(a.run_dir).is_dir():
        p.error(f"RUN_DIR: {a.run_dir} is not a directory")
    import order_jax.experiments  # noqa: F401 — registers the baseline kinds

    out = Path(a.out) if a.out else Path(a.run_dir) / "alignment"
    res = alignment(a.run_dir, ratios, a.scenario, a.windows, a.window)
    out.mkdir(parents=True, exist_ok=True)
    from order_jax import atomic

    atomic.write_json(out / "alignment.json", res)
    measure_figure(res, out / "fig6a_measure.png", f"{a.scenario} missing")
    for v, r in res.items():
        print(f"{v:<11} {r['name']:<15} " + " ".join(f"η={e:g}: {m:.3f}±{se:.3f}" for e, m, se in
                                                     zip(r["ratios"], r["measure"], r["measure_se"])))
        if v == "discrete":          # the others' measure is already the normalised MSE
            print(f"{v:<11} {'normalised MSE':<15} " + " ".join(f"η={e:g}: {m:.3f}±{se:.3f}" for e, m, se in
                                                                zip(r["ratios"], r["nmse"], r["nmse_se"])))
    if a.tsne:
        tsne_figure(a.run_dir, out / "fig6a_tsne.png", tsne_ratios, a.scenario, a.windows, a.window, a.points)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

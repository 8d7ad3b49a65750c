"""The measurements behind docs/RESULTS.md "Deviations from the paper": one run per setting.

    python -m order_jax.experiments.deviations train VARIANT --out DIR [--seeds 0,1,2]
        [--env ENV --dataset FILE] [--from RUN_DIR --reuse vq[,head,...]] [--phases P[,P...]]
    python -m order_jax.experiments.deviations eval DIR [DIR ...] --out FILE.json
        [--seeds 0,1,2] [--episodes 10] [--ratios 0,0.5]
    python -m order_jax.experiments.deviations positions DIR [DIR ...] --out FILE.json
    python -m order_jax.experiments.deviations final-metrics DIR [DIR ...] --phase vq --out FILE.json
    python -m order_jax.experiments.deviations inputs DIR [DIR ...] --out FILE.json

VARIANT is a quick-preset config with some of the paper's choices reverted (`VARIANTS`):
  faithful     the preset as it is: head on z (standardised code vectors), Eq. (3) summed,
               proxy sequences from episode starts, masked codes sampled at execution;
  decoded      the head reads Σ(z) (only the head differs: reuse vq and proxy);
  windows      the proxy trains on mid-episode windows (reuse vq and head);
  recon_mean   Eq. (3)'s reconstruction averaged over factors (everything retrains);
  old          all four reverted at once (the earlier defaults);
  noise_aware  past the paper: the proxy also trains under the reading corruptions of
               order_jax.corruptions and predicts every factor's code (reuse vq and head).
Head-only training variants of `faithful` (the head still reads z; reuse vq and proxy), the
candidates for closing the gap between the head on z and the head on Σ(z) (`HEAD_VARIANTS`):
  head_layernorm  LayerNorm on the first hidden layer of the head's actor, critics and value;
  head_lr_high    the head's three learning rates 1e-3 (reference IQL: 3e-4);
  head_lr_low     the head's three learning rates 1e-4;
  head_long       the head's 60k updates, three times the quick preset's 20k (its actor's
                  cosine schedule stretched to match);
  head_state_scale  z of factor i times the data std of s_i (VQConfig.head_input
                  "state_scaled": the per-factor scale the raw state and Σ(z) have);
  decoded_long    the head on Σ(z) with head_long's 60k updates (the budget's effect on the
                  other input, so the two inputs are compared at both budgets).
`--from RUN_DIR --reuse PHASES` copies those phases' checkpoints from a run whose config
trains them identically (checked: the phase configs must be equal), so only the rest trains;
the variant then trains on the source's env and dataset (a train.py or reproduce run of any
env: e.g. reproduce's OUT/main), and the same command again continues the run after an
interruption. `--resume` continues DIR on its own env and dataset. Otherwise --env and
--dataset pick them as in train.py (default: hopper on the embedded data).
The execution rule (sample / argmax) changes nothing in training: `eval` evaluates ORDER both
ways on the same policies (methods "order" and "order_argmax") and the oracle.

`eval --methods oracle` scores only the head on the full state (no proxy phase needed).

`eval` writes, per run directory, mean ± s.e. over training seeds of each method on both
scenarios (same episodes for every method of a training seed, reproduce.evaluate_run's rule);
`positions` writes the proxy's masked-code accuracy by position in the episode (whole dataset
episodes from their first step, η = 0.5, both scenarios); `inputs` describes what each run's
decision head reads, per factor (`input_stats`). All record the command and the git revision.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path

from order_jax import atomic, revision

VARIANTS = {
    "faithful": {},
    "decoded": {"vq": {"head_input": "decoded"}},
    "windows": {"proxy": {"sequences": "windows"}},
    "recon_mean": {"vq": {"recon": "mean"}},
    "old": {"vq": {"head_input": "decoded", "recon": "mean"},
            "proxy": {"sequences": "windows", "execution": "argmax"}},
    "noise_aware": {"proxy": {"corruption": "train"}},
}
HEAD_VARIANTS = {
    "head_layernorm": {"head": {"layer_norm": True}},
    "head_lr_high": {"head": {"actor_lr": 1e-3, "critic_lr": 1e-3, "value_lr": 1e-3}},
    "head_lr_low": {"head": {"actor_lr": 1e-4, "critic_lr": 1e-4, "value_lr": 1e-4}},
    "head_long": {"head": {"steps": 60_000}},
    "head_state_scale": {"vq": {"head_input": "state_scaled"}},
    "decoded_long": {"vq": {"head_input": "decoded"}, "head": {"steps": 60_000}},
}
VARIANTS.update(HEAD_VARIANTS)
EVAL_METHODS = ("oracle", "order", "order_argmax")
# Bins of the position in the episode for `positions`: [e_j, e_{j+1}).
POSITION_EDGES = (0, 32, 100, 300, 1000)


def variant_config(name: str, seeds, preset: str = "quick", env: str = "hopper", dataset: str = "default"):
    from order_jax import config

    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; expected one of {', '.join(VARIANTS)}")
    cfg = config.preset(preset, seeds=tuple(seeds), env=env, dataset=dataset)
    subs = {k: dataclasses.replace(getattr(cfg, k), **v) for k, v in VARIANTS[name].items()}
    return dataclasses.replace(cfg, **subs)


def git_revision() -> str:
    return revision.git_revision() or "unknown"


# What each phase's training reads from the config: its own section, plus the encoder's for
# the phases trained on Φ. head_input changes how Φ is read, not how Φ is trained, so the VQ
# phase is compared without it (tests/test_pipeline.py checks that its numbers are identical).
READS = {"vq": ("vq",), "head": ("vq", "head"), "proxy": ("vq", "proxy")}


def _reads(cfg, phase: str):
    vq_cfg = cfg.vq if phase == "head" else dataclasses.replace(cfg.vq, head_input="codes")
    return tuple(vq_cfg if part == "vq" else getattr(cfg, part) for part in READS[phase])


def reuse_phases(cfg, run_dir: Path, source: Path, phases) -> None:
    """Copies `phases`' checkpoints from `source` into a new run_dir and writes cfg there.
    Each reused phase must be trained identically in both configs (same seeds and the same
    config sections it reads, `READS`); a ValueError names the phase otherwise. The source's
    dataset fingerprint is recorded with cfg."""
    from order_jax import pipeline

    src, src_fp = pipeline.read_run_config(source)
    for p in phases:
        if p not in READS:
            raise ValueError(f"--reuse: expected phases from {', '.join(READS)}, got {p!r}")
        if cfg.seeds != src.seeds or _reads(cfg, p) != _reads(src, p):
            raise ValueError(f"--reuse {p}: {source}/config.json trains it differently; it cannot be reused")
    run_dir.mkdir(parents=True, exist_ok=False)
    for p in phases:
        shutil.copytree(source / "checkpoints" / p, run_dir / "checkpoints" / p)
    # The reused phases were trained on the source's data: its fingerprint goes along, so
    # training here checks the dataset against it.
    fp = {} if src_fp is None else {pipeline.FINGERPRINT_KEY: src_fp}
    atomic.write_json(run_dir / "config.json", {**cfg.to_dict(), **fp})


def cmd_train(a) -> int:
    from order_jax import pipeline

    out = Path(a.out)
    # Where env and dataset come from: the --from run (the reused phases were trained on its
    # data, so the rest trains on it too), else the run being resumed, else the options.
    started = (out / pipeline.CONFIG_FILE).is_file()
    origin = Path(a.source) if a.source else (out if a.resume and started else None)
    env, dataset = a.env or "hopper", a.dataset or "default"
    if origin is not None:
        if not (origin / pipeline.CONFIG_FILE).is_file():
            print(f"deviations train: --from {origin}: no {pipeline.CONFIG_FILE} there "
                  f"(expected a train.py or reproduce run directory)", file=sys.stderr)
            return 2
        src, _ = pipeline.read_run_config(origin)
        for flag, mine, theirs in (("--env", a.env, src.env), ("--dataset", a.dataset, src.dataset)):
            if mine is not None and mine != theirs:
                print(f"deviations train: {flag} {mine} differs from {origin}/{pipeline.CONFIG_FILE}'s "
                      f"{theirs!r}; drop it to train on that run's", file=sys.stderr)
                return 2
        env, dataset = src.env, src.dataset
    cfg = variant_config(a.variant, a.seeds, env=env, dataset=dataset)
    resume = a.resume
    if a.source:
        # The same command again after an interruption continues the run it started (its
        # reused phases are already copied; pipeline.train checks the config is the same).
        if not started:
            reuse_phases(cfg, out, Path(a.source), a.reuse)
        resume = True
    phases = a.phases or tuple(p for p in ("vq", "head", "proxy") if p not in a.reuse)
    t0 = time.time()
    summary = pipeline.train(cfg, out, resume=resume, log=lambda s: print(s, flush=True), phases=phases)
    print(f"[deviations] {a.variant}: trained {','.join(phases)} in {time.time() - t0:.0f} s; "
          f"policies {summary.get('policies')}", flush=True)
    return 0


def _order_variants(spec_cfgs):
    """(method, Policy) pairs for an ORDER policy folder: sampled and argmax execution."""
    from order_jax import iql, policies, proxy, vq

    def build(cls, fields):
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})

    vq_cfg, pc, ic = (build(c, spec_cfgs[n]) for c, n in
                      ((vq.VQConfig, "vq"), (proxy.ProxyConfig, "proxy"), (iql.IQLConfig, "iql")))
    return {"order": policies.order_policy(vq_cfg, dataclasses.replace(pc, execution="sample"), ic),
            "order_argmax": policies.order_policy(vq_cfg, dataclasses.replace(pc, execution="argmax"), ic)}


def evaluate_dir(run_dir: Path, seeds, sweep_kw: dict, env, log=print, methods=EVAL_METHODS) -> dict:
    """{method: curve} for oracle, order (sampled), order_argmax (those in `methods`) on
    every training seed."""
    from order_jax import evaluate, policy_io
    from order_jax.experiments.reproduce import aggregate

    per = {m: {} for m in methods}
    for seed, d in policy_io.seed_run_dirs(run_dir, seeds).items():
        if "oracle" in methods:
            oracle, params, spec = policy_io.load_policy(d, "oracle", env="hopper")
            cfg = evaluate.SweepConfig(seeds=(seed,), **{**sweep_kw, "ratios": (0.0,)})
            log(f"[deviations] eval oracle seed {seed} ({d})")
            per["oracle"][seed] = evaluate.evaluate("hopper", oracle, params, cfg, env=env, full_state=True, log=log)
        if not set(methods) - {"oracle"}:
            continue
        _, params, spec = policy_io.load_policy(d, "order", env="hopper")
        for m, pol in _order_variants(spec["configs"]).items():
            if m not in methods:
                continue
            log(f"[deviations] eval {m} seed {seed} ({d})")
            cfg = evaluate.SweepConfig(seeds=(seed,), **sweep_kw)
            per[m][seed] = evaluate.evaluate("hopper", pol, params, cfg, env=env, log=log)
    return {m: aggregate(v) for m, v in per.items()}


def cmd_eval(a) -> int:
    from order_jax import envs

    env = envs.make_env("hopper")
    sweep_kw = dict(ratios=tuple(a.ratios), episodes=a.episodes, scenarios=("dynamic", "reduction"),
                    episode_length=a.max_steps)
    out = {"command": revision.command_line("python -m order_jax.experiments.deviations", sys.argv[1:]),
           "git_revision": git_revision(), "sweep": {**sweep_kw, "train_seeds": list(a.seeds)}, "runs": {}}
    for d in a.run_dirs:
        d = Path(d)
        t0 = time.time()
        out["runs"][d.name] = {"config": json.loads((d / "config.json").read_text()),
                               "curves": evaluate_dir(d, a.seeds, sweep_kw, env, methods=a.methods),
                               "eval_wall_s": round(time.time() - t0, 1)}
        atomic.write_json(Path(a.out), out)
    print(summary_table(out))
    return 0


def summary_table(results: dict) -> str:
    """Markdown: one row per (run, method), one column per (scenario, η)."""
    lines = []
    for name, r in results["runs"].items():
        for m, c in r["curves"].items():
            cells = []
            for si, sc in enumerate(c["scenarios"]):
                for ei, eta in enumerate(c["ratios"]):
                    cells.append(f"{sc[:3]} {eta:g}: {c['score_mean'][si][ei]:.1f} ± {c['score_se'][si][ei]:.1f}")
            lines.append(f"| {name} | {m} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def position_accuracy(run_dir: Path, seeds, eta: float = 0.5, batch: int = 64, log=print) -> dict:
    """Masked-code accuracy (argmax) by position bin, over every dataset episode from its
    first step (padded), masks at `eta` in each scenario, keyed by the episode's index so
    every run sees the same masks. Per training seed (its saved ORDER policy); mean over seeds."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from order_jax import masks, pipeline, policy_io
    from order_jax.data import dataset as ds

    cfg, _ = pipeline.read_run_config(run_dir)
    data, *_ = pipeline.load_data(cfg)
    episodes = ds.make_episodes(data, min_len=1, from_start=True)
    n_ep = int(episodes.window_starts.shape[0])
    length = min(int(np.asarray(episodes.last - episodes.first).max()) + 1, POSITION_EDGES[-1])
    fn = _pos_fn(cfg)
    params = {s: policy_io.load_policy(d, "order", env=cfg.env)[1]
              for s, d in policy_io.seed_run_dirs(run_dir, seeds).items()}
    out = {}
    for si, scen in enumerate(masks.SCENARIOS):
        correct = np.zeros((len(params), len(POSITION_EDGES) - 1))
        count = np.zeros_like(correct)
        for b0 in range(0, n_ep, batch):
            idx = jnp.arange(b0, min(b0 + batch, n_ep))
            w = ds.windows_at(episodes, episodes.window_starts[idx], length)
            keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(1234 + si), i))(idx)
            m = jax.vmap(lambda k: masks.sample_masks(k, si, eta, 1, length, w.observations.shape[-1])[0])(keys)
            for j, p in enumerate(params.values()):
                c, n = fn(p["proxy"], p["vq"], w.observations, m, w.prev_actions, w.valid)
                correct[j] += np.asarray(c)
                count[j] += np.asarray(n)
        acc = correct / np.maximum(count, 1)
        out[scen] = {"edges": list(POSITION_EDGES), "per_seed": acc.tolist(), "mean": acc.mean(0).tolist(),
                     "masked_pairs": count[0].tolist()}
        log(f"[deviations] {run_dir.name} {scen}: accuracy by position {np.round(acc.mean(0), 3).tolist()}")
    return out


_POS_FNS: dict = {}


def _pos_fn(cfg):
    import jax

    from order_jax import proxy, vq

    key = (cfg.vq, cfg.proxy)
    if key not in _POS_FNS:
        def one(pp, vp, obs, m, prev, valid):
            lg = proxy.logits(pp, cfg.proxy, vp, cfg.vq, obs, m, prev)
            return proxy.accuracy_by_position(lg, vq.encode_indices(vp, cfg.vq, obs), m, valid, POSITION_EDGES)

        _POS_FNS[key] = jax.jit(one)
    return _POS_FNS[key]


def cmd_positions(a) -> int:
    out = {"command": revision.command_line("python -m order_jax.experiments.deviations", sys.argv[1:]),
           "git_revision": git_revision(), "eta": 0.5, "runs": {}}
    for d in a.run_dirs:
        out["runs"][Path(d).name] = position_accuracy(Path(d), a.seeds)
        atomic.write_json(Path(a.out), out)
    return 0


def cmd_final_metrics(a) -> int:
    """The last logged chunk of `--phase` in each run's metrics.jsonl (per seed and mean)."""
    import numpy as np

    out = {"command": revision.command_line("python -m order_jax.experiments.deviations", sys.argv[1:]),
           "git_revision": git_revision(), "phase": a.phase, "runs": {}}
    for d in a.run_dirs:
        rows = [json.loads(line) for line in (Path(d) / "metrics.jsonl").read_text().splitlines() if line.strip()]
        last = [r for r in rows if r["phase"] == a.phase]
        if not last:
            print(f"deviations: error: {d}/metrics.jsonl: no row of phase {a.phase!r}", file=sys.stderr)
            return 2
        r = last[-1]
        out["runs"][Path(d).name] = {"step": r["step"], "per_seed": r["metrics"],
                                     "mean": {k: float(np.mean(v)) for k, v in r["metrics"].items()}}
    atomic.write_json(Path(a.out), out)
    print(json.dumps({k: v["mean"] for k, v in out["runs"].items()}, indent=1))
    return 0


def rank_average(x):
    """Ranks 0..n-1 of x [n], tied values sharing the mean of their ranks."""
    import numpy as np

    x = np.asarray(x)
    ranks = np.empty(len(x))
    ranks[np.argsort(x, kind="stable")] = np.arange(len(x))
    _, inv = np.unique(x, return_inverse=True)
    return (np.bincount(inv, ranks) / np.bincount(inv))[inv]


def spearman(a, b) -> float:
    """Rank correlation of a and b [n] with ties averaged (0 where either is constant)."""
    import numpy as np

    ra, rb = rank_average(a), rank_average(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = np.sqrt((ra**2).sum() * (rb**2).sum())
    return float((ra * rb).sum() / den) if den > 0 else 0.0


def explained(x, groups) -> float:
    """Share of the variance of x [n] explained by the group means of `groups` [n] (ints):
    how much of a factor's value its code alone carries."""
    import numpy as np

    x = np.asarray(x, np.float64)
    _, inv = np.unique(np.asarray(groups), return_inverse=True)
    means = np.bincount(inv, x) / np.bincount(inv)
    var = x.var()
    return float(1.0 - ((x - means[inv]) ** 2).mean() / var) if var > 0 else 1.0


def linear_explains(x, feats) -> float:
    """R² of the least-squares affine fit of x [n] on feats [n, F]: how close to a linear
    function of the state value a factor's head input is."""
    import numpy as np

    x = np.asarray(x, np.float64)
    a = np.concatenate([np.asarray(feats, np.float64), np.ones((len(x), 1))], axis=1)
    coef, *_ = np.linalg.lstsq(a, x, rcond=None)
    var = x.var()
    return float(1.0 - ((a @ coef - x) ** 2).mean() / var) if var > 0 else 1.0


def input_stats(run_dir: Path, seeds, every: int = 10) -> dict:
    """Per training seed and factor i, on every `every`-th dataset state: codes used, the
    share of the most used code, max over the code dimensions of |Spearman(z_i[d], s_i)| (how
    ordered the codes are along the state value), the share of Var(s_i) that factor i's code
    explains (its resolution) and that Σ(z)_i explains (the decoder reads every factor's code),
    the R² of an affine fit of s_i on the head's input for factor i, and the data std of what the head reads for factor i (mean over its coordinates) beside
    s_i's. Means over the seeds in "mean"."""
    import jax.numpy as jnp
    import numpy as np

    from order_jax import pipeline, policy_io, vq

    cfg, _ = pipeline.read_run_config(run_dir)
    data, *_ = pipeline.load_data(cfg)
    obs = np.asarray(data.observations)[::every]
    per = []
    for seed, d in policy_io.seed_run_dirs(run_dir, seeds).items():
        vp = policy_io.load_policy(d, "oracle", env=cfg.env)[1]["vq"]
        idx = vq.encode_indices(vp, cfg.vq, jnp.asarray(obs))
        z = np.asarray(vq.lookup(vp, idx))                                     # [n, M, D]
        dec = np.asarray(vq.decode(vp, cfg.vq, vq.lookup(vp, idx)))             # [n, M]
        feats = np.asarray(vq.head_features(vp, cfg.vq, idx))
        feats = feats.reshape(len(obs), obs.shape[1], -1)                       # [n, M, D or 1]
        idx = np.asarray(idx)
        rows = []
        for i in range(obs.shape[1]):
            counts = np.bincount(idx[:, i])
            rows.append({
                "codes_used": int((counts > 0).sum()),
                "top_code_share": float(counts.max() / counts.sum()),
                "spearman_abs_max": max(abs(spearman(z[:, i, k], obs[:, i])) for k in range(z.shape[-1])),
                "code_explains": explained(obs[:, i], idx[:, i]),
                "decoded_explains": float(1 - ((dec[:, i] - obs[:, i]) ** 2).mean() / obs[:, i].var()),
                "linear_explains": linear_explains(obs[:, i], feats[:, i]),
                "head_input_std": float(feats[:, i].std(0).mean()),
                "state_std": float(obs[:, i].std()),
            })
        per.append(rows)
    keys = per[0][0].keys()
    mean = [{k: float(np.mean([p[i][k] for p in per])) for k in keys} for i in range(obs.shape[1])]
    return {"head_input": cfg.vq.head_input, "states": int(len(obs)), "per_seed": per, "mean": mean}


def cmd_inputs(a) -> int:
    out = {"command": revision.command_line("python -m order_jax.experiments.deviations", sys.argv[1:]),
           "git_revision": git_revision(), "runs": {}}
    for d in a.run_dirs:
        r = out["runs"][Path(d).name] = input_stats(Path(d), a.seeds)
        atomic.write_json(Path(a.out), out)
        for i, m in enumerate(r["mean"]):
            print(f"[deviations] {Path(d).name} factor {i}: " + " ".join(f"{k}={v:.3g}" for k, v in m.items()))
    return 0


def _methods(text):
    ms = tuple(m for m in text.split(",") if m.strip())
    bad = [m for m in ms if m not in EVAL_METHODS]
    if bad or not ms:
        raise argparse.ArgumentTypeError(f"expected methods from {','.join(EVAL_METHODS)}, got {text!r}")
    return ms


def _ints(text):
    return [int(t) for t in text.split(",") if t.strip()]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("variant", choices=list(VARIANTS))
    t.add_argument("--out", required=True)
    t.add_argument("--seeds", type=_ints, default=[0, 1, 2])
    t.add_argument("--env", default=None, help="as train.py's (default hopper, or the --from run's)")
    t.add_argument("--dataset", default=None, help="as train.py's (default the embedded data, or the --from run's)")
    t.add_argument("--from", dest="source", default=None)
    t.add_argument("--reuse", type=lambda s: tuple(x for x in s.split(",") if x), default=())
    t.add_argument("--phases", type=lambda s: tuple(x for x in s.split(",") if x), default=None)
    t.add_argument("--resume", action="store_true")
    e = sub.add_parser("eval")
    e.add_argument("run_dirs", nargs="+")
    e.add_argument("--out", required=True)
    e.add_argument("--seeds", type=_ints, default=[0, 1, 2])
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--ratios", type=lambda s: [float(x) for x in s.split(",")], default=[0.0, 0.5])
    e.add_argument("--max-steps", type=int, default=None, help="episode length (default: the env's); smoke tests")
    e.add_argument("--methods", type=_methods, default=EVAL_METHODS,
                   help=f"comma-separated, from {','.join(EVAL_METHODS)} (default: all)")
    q = sub.add_parser("positions")
    q.add_argument("run_dirs", nargs="+")
    q.add_argument("--out", required=True)
    q.add_argument("--seeds", type=_ints, default=[0, 1, 2])
    f = sub.add_parser("final-metrics")
    f.add_argument("run_dirs", nargs="+")
    f.add_argument("--phase", default="vq")
    f.add_argument("--out", required=True)
    n = sub.add_parser("inputs")
    n.add_argument("run_dirs", nargs="+")
    n.add_argument("--out", required=True)
    n.add_argument("--seeds", type=_ints, default=[0, 1, 2])
    a = p.parse_args(argv)
    if a.cmd == "train" and bool(a.source) != bool(a.reuse):
        p.error("--from and --reuse go together")
    return {"train": cmd_train, "eval": cmd_eval, "positions": cmd_positions,
            "final-metrics": cmd_final_metrics, "inputs": cmd_inputs}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())

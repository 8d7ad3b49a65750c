"""Trains and evaluates every method of the paper's comparison and writes Figures 4, 5, 6b–d.

    python -m order_jax.experiments.reproduce --env hopper --seeds 0,1,2
        [--preset quick|paper|tiny] [--out DIR] [--dataset FILE]
        [--codebook-sizes 5,10,20,40,80] [--episodes N] [--ratios 0,0.1,...,0.9]
        [--max-steps N] [--methods iql_r,iql_r_norew,iql_r_fixed,continuous,raw_proxy]
        [--raw-input raw|standardized] [--iql-updates N] [--block-rows N] [--host-devices N]

What it runs (all training seeds of a run vmapped in one program, see pipeline.py):
  OUT/main     pipeline.train at the preset's codebook size K (ORDER, oracle, IQL_FZ, IQL_FA)
               + experiments.phases.train_extras (IQL_R with and without r_{t-1}, IQL_R fixed,
               Continuous, Raw States)
  OUT/k<K>     pipeline.train with VQConfig.num_codes = K, for each other K of --codebook-sizes
Then every method of every training seed goes through evaluate.evaluate on both scenarios
across the η of --ratios; per training seed the score is the mean over its episodes, and a
curve is the mean over training seeds ± the standard error over training seeds (over the
episodes when only one seed is given; the JSON says which).

Writes OUT/results.json (everything, per-seed means included, and per cell `seed_stats`:
mean, s.e., interquartile mean and their bootstrap intervals over training seeds, see
experiments/stats.py; the command, the git revision the call started from and the main run's
dataset fingerprint), OUT/results.csv,
OUT/fig4_5.png (Figure 4 = dynamic panel, Figure 5 = reduction panel: order, iql_fa, iql_fz,
iql_r, iql_r_fixed), OUT/fig6bc.png (discrete vs continuous vs raw, both scenarios) and
OUT/fig6d.png (score averaged over η vs K, per scenario), and OUT/results.md (the same numbers
as tables). The codebook-size runs skip the raw-state IQL phase (it does not depend on K).

Beside the two random scenarios, every method is also evaluated on the one fixed observation
function IQL_R-fixed was trained on (`phases.fixed_mask`; evaluate's "fixed" scenario), with as
many episodes per training seed as one seed's random sweep has rows, so the compiled sweep is
reused. A run directory that already holds a finished phase set is resumed (pipeline) or
reused (extras with the same config), and an evaluation already in OUT/eval_cache/ with the same
sweep and the same policy checksums is read back, so a second call retrains and re-evaluates
nothing it already has.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import math
import os
import sys
import time
from pathlib import Path

from order_jax import atomic, revision, xla_flags

FIG45_METHODS = ("order", "iql_fa", "iql_fz", "iql_r", "iql_r_norew", "iql_r_fixed")
FIG6BC_METHODS = ("order", "continuous", "raw_proxy")
EXTRA_METHODS = ("iql_r", "iql_r_norew", "iql_r_fixed", "continuous", "raw_proxy")
PIPELINE_METHODS = ("oracle", "order", "iql_fz", "iql_fa")
DEFAULT_K = (5, 10, 20, 40, 80)


def _list(conv, flag):
    def parse(text: str):
        try:
            return [conv(t) for t in text.split(",") if t.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag}: expected a comma list of {conv.__name__}, got {text!r}")
    return parse


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m order_jax.experiments.reproduce",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="See docs/REPRODUCE.md.")
    p.add_argument("--env", default="hopper",
                   help="hopper, walker2d, halfcheetah or maze2d-{umaze,medium,large}[-dense] (default hopper)")
    p.add_argument("--dataset", default="default",
                   help="dataset file (default: the embedded hopper-medium; required for other envs)")
    p.add_argument("--seeds", type=_list(int, "--seeds"), default=[0, 1, 2],
                   help="comma list of training seeds (default 0,1,2)")
    p.add_argument("--preset", default="quick", help="quick (default), paper or tiny")
    p.add_argument("--out", default=None, help="output folder (default runs/reproduce-<env>-<preset>)")
    p.add_argument("--codebook-sizes", type=_list(int, "--codebook-sizes"), default=list(DEFAULT_K),
                   help="comma list of K for Figure 6d (default 5,10,20,40,80; '' to skip)")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per training seed (default 10)")
    p.add_argument("--ratios", type=_list(float, "--ratios"), default=[round(0.1 * i, 1) for i in range(10)],
                   help="comma list of missing ratios η in [0, 1] (default 0,0.1,...,0.9)")
    p.add_argument("--max-steps", type=int, default=None, help="episode length (default the env's 1000)")
    p.add_argument("--methods", type=_list(str, "--methods"), default=list(EXTRA_METHODS),
                   help=f"extra methods to train (default {','.join(EXTRA_METHODS)})")
    # input_norm.RAW_INPUTS, written out: this module imports no JAX before the XLA flags are set
    p.add_argument("--raw-input", default="raw", choices=["raw", "standardized"],
                   help="the raw-state IQL's inputs (TrainConfig.raw_input; default raw)")
    p.add_argument("--iql-updates", type=int, default=None,
                   help="updates of every IQL in the comparison (decision head, raw-state IQL, IQL_R "
                        "variants, continuous head; default the preset's): one budget for all")
    p.add_argument("--block-rows", type=int, default=None,
                   help="evaluation slots per device (default: the evaluator's, as eval.py; results "
                        "depend on it)")
    p.add_argument("--host-devices", type=int, default=None,
                   help="CPU devices to shard evaluation over (default: number of cores)")
    return p


def check_args(p: argparse.ArgumentParser, a) -> None:
    """Checks that need no JAX; each error names its flag."""
    from order_jax import envs
    from order_jax.config import PRESETS

    if a.env not in envs.ENV_SPECS:
        p.error(f"--env: unknown environment {a.env!r}; known: {', '.join(sorted(envs.ENV_SPECS))}")
    if a.preset not in PRESETS:
        p.error(f"--preset: unknown preset {a.preset!r}; expected one of {', '.join(PRESETS)}")
    if a.dataset == "default" and a.env != "hopper":
        p.error(f"--dataset: the embedded dataset is hopper-medium; give a {a.env} dataset file")
    if a.dataset != "default" and not Path(a.dataset).is_file():
        p.error(f"--dataset: {a.dataset} is not a file")
    if not a.seeds or len(set(a.seeds)) != len(a.seeds) or min(a.seeds) < 0:
        p.error(f"--seeds: expected distinct non-negative seeds, at least one, got {a.seeds}")
    if any(k < 2 for k in a.codebook_sizes) or len(set(a.codebook_sizes)) != len(a.codebook_sizes):
        p.error(f"--codebook-sizes: expected distinct sizes >= 2, got {a.codebook_sizes}")
    if a.episodes < 1:
        p.error(f"--episodes: must be >= 1, got {a.episodes}")
    if not a.ratios or any(not 0.0 <= r <= 1.0 for r in a.ratios):
        p.error(f"--ratios: expected missing ratios in [0, 1], at least one, got {a.ratios}")
    if a.max_steps is not None and a.max_steps < 1:
        p.error(f"--max-steps: must be >= 1, got {a.max_steps}")
    bad = [m for m in a.methods if m not in EXTRA_METHODS]
    if bad:
        p.error(f"--methods: unknown method(s) {bad}; expected some of {', '.join(EXTRA_METHODS)}")
    if a.iql_updates is not None:
        step = iql_updates_step(a.preset)
        if a.iql_updates < step or a.iql_updates % step:
            p.error(f"--iql-updates: expected a positive multiple of {step} (the {a.preset} preset's "
                    f"chunks), got {a.iql_updates}")
    if a.block_rows is not None and a.block_rows < 1:
        p.error(f"--block-rows: must be >= 1, got {a.block_rows}")
    if a.host_devices is not None and a.host_devices < 1:
        p.error(f"--host-devices: must be >= 1, got {a.host_devices}")


# --------------------------------------------------------------------------- evaluation


def aggregate(per_seed: dict) -> dict:
    """{train_seed: SweepResult} -> curve {"ratios", "scenarios", "score_mean", "score_se",
    "per_seed_mean", "se_over"}: mean over seeds of each seed's episode mean; s.e. over seeds
    (over episodes when there is one seed)."""
    import numpy as np

    results = list(per_seed.values())
    first = results[0]
    means = np.stack([r.score_mean for r in results])                       # [n, S, E]
    if len(results) > 1:
        mean, se = mean_se_over_seeds(means)
        over = "training seeds"
    else:
        mean, se, over = means.mean(0), first.score_se, "episodes"
    return {"ratios": list(first.config.ratios), "scenarios": list(first.config.scenarios),
            "score_mean": mean.tolist(), "score_se": np.asarray(se).tolist(),
            "per_seed_mean": {str(s): r.score_mean.tolist() for s, r in per_seed.items()},
            "se_over": over, "episodes_per_seed": int(first.config.episodes),
            "episode_length": int(first.episode_length),
            "eval_wall_s": float(sum(r.timings["compile_s"] + r.timings["run_s"] for r in results))}


def mean_se_over_seeds(means):
    """(mean, standard error) over axis 0 of per-seed means [n >= 2, ...]: sample std
    (ddof 1) / sqrt(n). Every curve's score_mean / score_se over training seeds."""
    return means.mean(0), means.std(0, ddof=1) / math.sqrt(means.shape[0])


def seed_statistics(curve: dict, **bootstrap) -> list:
    """[scenario][η] of `stats.seed_summary` over a curve's training seeds (each seed's mean
    over its episodes): n, mean, s.e., IQM and the 95 % stratified-bootstrap intervals of
    the mean and the IQM. `bootstrap` (reps, confidence, seed) goes to seed_summary."""
    from order_jax.experiments import stats

    seeds = [curve["per_seed_mean"][k] for k in sorted(curve["per_seed_mean"], key=int)]
    return [[stats.seed_summary([s[i][j] for s in seeds], **bootstrap) for j in range(len(curve["ratios"]))]
            for i in range(len(curve["scenarios"]))]


def _env_id(env) -> dict:
    """What the cached numbers depend on in the env: its type and its physics options."""
    from order_jax import envs

    try:
        physics = envs.physics_of(env).as_dict()
    except AttributeError:      # a test double
        physics = None
    return {"type": f"{type(env).__module__}.{type(env).__qualname__}", "physics": physics}


def _cache_key(run_dir: Path, seeds, env_name: str, env, method: str, sweep_kw: dict) -> dict | None:
    """What an evaluation depends on: the sweep, the env (name, type, physics), every seed's
    whole policy spec (configs, fill, params checksum) and the code version. None (no caching)
    when a spec is missing, so load_policy reports it."""
    import hashlib

    import order_jax
    from order_jax import policy_io

    specs = {}
    for seed, d in policy_io.seed_run_dirs(Path(run_dir), seeds).items():
        path = d / "policies" / method / "spec.json"
        if not path.exists():
            return None
        specs[str(seed)] = hashlib.sha256(path.read_bytes()).hexdigest()
    return {"env": env_name, "env_id": _env_id(env), "method": method, "run_dir": str(run_dir),
            "sweep": json.loads(json.dumps(sweep_kw)), "spec_sha256": specs,
            "order_jax": order_jax.__version__}


def evaluate_run(run_dir, seeds, env_name: str, methods, sweep_kw: dict, env=None, log=print,
                 cache_dir: Path | None = None) -> dict:
    """{method: curve} for `methods` saved in every training seed's folder of run_dir.
    Each training seed s is evaluated with SweepConfig(seeds=(s,), **sweep_kw), so every method
    of one seed sees the same start states and masks. With `cache_dir`, a curve whose inputs
    (_cache_key) match a file there is read back instead of re-run; new curves are written."""
    from order_jax import envs, evaluate, policy_io

    log = log or (lambda *_: None)
    env = env if env is not None else envs.make_env(env_name)
    out = {}
    for m in methods:
        path = key = None
        if cache_dir is not None:
            key = _cache_key(Path(run_dir), seeds, env_name, env, m, sweep_kw)
            tag = "-".join(sweep_kw.get("scenarios", ("dynamic", "reduction")))
            path = Path(cache_dir) / f"{Path(run_dir).name}-{m}-{tag}.json"
            if key is not None and path.exists():
                try:
                    cached = json.loads(path.read_text())
                except json.JSONDecodeError:
                    cached = {}          # unreadable: evaluate again and overwrite
                if cached.get("key") == key:
                    log(f"[reproduce] eval {m} ({run_dir}, {tag}): cached in {path}")
                    out[m] = cached["curve"]
                    continue
        per_seed = {}
        for seed, d in policy_io.seed_run_dirs(Path(run_dir), seeds).items():
            policy, params, spec = policy_io.load_policy(d, m, env=env_name)
            cfg = evaluate.SweepConfig(seeds=(seed,), **sweep_kw)
            log(f"[reproduce] eval {m} seed {seed} ({d})")
            per_seed[seed] = evaluate.evaluate(env_name, policy, params, cfg, env=env,
                                               full_state=policy_io.full_state(spec), log=log)
        out[m] = aggregate(per_seed)
        if path is not None and key is not None:
            atomic.write_json(path, {"key": key, "curve": out[m]})
    return out


# ------------------------------------------------------------------------------ outputs


def csv_text(results: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "codebook_size", "scenario", "eta", "score_mean", "score_se", "se_over",
                "train_seeds"])
    for key, c in results["methods"].items():
        k = results["codebook_size_of"].get(key, "")
        for i, scen in enumerate(c["scenarios"]):
            for j, eta in enumerate(c["ratios"]):
                w.writerow([key, k, scen, eta, f"{c['score_mean'][i][j]:.4f}",
                            f"{c['score_se'][i][j]:.4f}", c["se_over"], len(c["per_seed_mean"])])
    for key, c in (results.get("fixed") or {}).get("methods", {}).items():
        w.writerow([key, results["codebook_size_of"].get(key, ""), "fixed", c["ratios"][0],
                    f"{c['score_mean'][0][0]:.4f}", f"{c['score_se'][0][0]:.4f}", c["se_over"],
                    len(c["per_seed_mean"])])
    return buf.getvalue()


def k_curve(results: dict) -> dict:
    """Figure 6d's data: {scenario: (K [n], mean over η [n], s.e. [n])}, s.e. over training
    seeds of each seed's η-averaged score (over η-cells' s.e. in quadrature for one seed)."""
    import numpy as np

    rows = sorted((k, key) for key, k in results["codebook_size_of"].items())
    out = {}
    if not rows:
        return out
    for i, scen in enumerate(results["methods"][rows[0][1]]["scenarios"]):
        ks, ms, ses = [], [], []
        for k, key in rows:
            c = results["methods"][key]
            per = np.array([np.mean(v[i]) for v in c["per_seed_mean"].values()])
            ks.append(k)
            ms.append(float(per.mean()))
            if len(per) > 1:
                ses.append(float(per.std(ddof=1) / math.sqrt(len(per))))
            else:
                se = np.asarray(c["score_se"][i])
                ses.append(float(np.sqrt(np.sum(se ** 2)) / len(se)))
        out[scen] = (ks, ms, ses)
    return out


def k_figure(results: dict, path: Path, env: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    data = k_curve(results)
    if not data:
        raise ValueError("k_figure: no codebook-size runs in the results")
    fig, ax = plt.subplots(figsize=(5.2, 4.0))
    for scen, (ks, ms, ses) in data.items():
        ms, ses = np.asarray(ms), np.asarray(ses)
        line, = ax.plot(ks, ms, marker="o", label=scen)
        ax.fill_between(ks, ms - ses, ms + ses, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xscale("log")
    ax.minorticks_off()          # only the K values themselves are labelled
    ax.set_xticks(data[next(iter(data))][0], [str(k) for k in data[next(iter(data))][0]])
    ax.set_xlabel("codebook size K")
    ax.set_ylabel("normalised score (mean over η)")
    ax.set_title(f"{env}: ORDER vs codebook size")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    from order_jax.plots import save_figure

    return save_figure(fig, path, dpi=120)


def _cell(c, i, j) -> str:
    return f"{c['score_mean'][i][j]:.1f} ± {c['score_se'][i][j]:.1f}"


def markdown(results: dict) -> str:
    """The results as Markdown tables: methods × η per scenario, the fixed observation function,
    score vs K, wall times."""
    m = results["methods"]
    budget = f", every IQL at {results['iql_updates']} updates" if "iql_updates" in results else ""
    lines = [f"# {results['env']} ({results['preset']} preset{budget}), training seeds "
             f"{results['train_seeds']}", "",
             f"Normalised score, mean ± s.e. over {next(iter(m.values()))['se_over']}; "
             f"{next(iter(m.values()))['episodes_per_seed']} episodes per training seed per cell.", ""]
    first = next(iter(m.values()))
    for i, scen in enumerate(first["scenarios"]):
        lines += [f"## {scen}", "", "| method | " + " | ".join(f"η={r:g}" for r in first["ratios"]) + " |",
                  "|---|" + "---|" * len(first["ratios"])]
        for key, c in m.items():
            lines.append(f"| {key} | " + " | ".join(_cell(c, i, j) for j in range(len(c["ratios"]))) + " |")
        lines.append("")
    fixed = results.get("fixed")
    if fixed:
        lines += ["## fixed observation function", "",
                  f"mask {fixed['mask']} (1 = observed; hidden: {', '.join(fixed['hidden_factors'])}), "
                  f"{fixed['episodes_per_seed']} episodes per training seed", "",
                  "| method | score |", "|---|---|"]
        for key, c in fixed["methods"].items():
            lines.append(f"| {key} | {_cell(c, 0, 0)} |")
        lines.append("")
    kc = k_curve(results)
    if kc:
        lines += ["## codebook size (mean over η)", "", "| K | " + " | ".join(kc) + " |",
                  "|---|" + "---|" * len(kc)]
        ks = next(iter(kc.values()))[0]
        for n, k in enumerate(ks):
            lines.append(f"| {k} | " + " | ".join(f"{v[1][n]:.1f} ± {v[2][n]:.1f}" for v in kc.values()) + " |")
        lines.append("")
    chunk_s = results.get("train_chunk_seconds", {})
    lines += ["## wall time (s)", "", "Training rows are each run's own wall time (also when this call "
              "reused the run) of the call that finished it; a run resumed over several calls "
              "shows its chunks' seconds over all of them beside it. Evaluation rows and the total "
              "are this call's (a cached evaluation costs nothing).", "",
              "| part | seconds | chunks, every call |", "|---|---|---|"]
    lines += [f"| {k} | {v:.0f} | {'' if chunk_s.get(k) is None else f'{chunk_s[k]:.0f}'} |"
              for k, v in results["wall_seconds"].items()]
    return "\n".join(lines) + "\n"


def read_json(path: str):
    """A JSON file's contents; a one-line ValueError naming the file where it cannot be read
    or is not JSON."""
    try:
        with open(path) as f:
            return json.load(f)
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not JSON ({e.msg}, line {e.lineno})") from None


def read_results(path: str, curve_fields: tuple[str, ...] = ("ratios", "scenarios", "score_mean",
                                                              "score_se"),
                 fixed_fields: tuple[str, ...] = ()) -> dict:
    """A results.json (this module's, or a copy under docs/results/) with `env`, `methods`,
    each method's `curve_fields` and (where the file has a fixed function) each of its
    methods' `fixed_fields` checked; a ValueError naming the file and the field otherwise."""
    return check_results(read_json(path), path, curve_fields, fixed_fields)


def check_results(d, path: str, curve_fields: tuple[str, ...] = ("ratios", "scenarios", "score_mean",
                                                                 "score_se"),
                  fixed_fields: tuple[str, ...] = ()) -> dict:
    """`read_results`' checks on contents already read from `path`; returns them."""
    for k in ("env", "methods"):
        if not isinstance(d, dict) or k not in d:
            raise ValueError(f"{path}: field {k!r} missing; expected a reproduce results.json")
    for name, curve in d["methods"].items():
        missing = [k for k in curve_fields if not isinstance(curve, dict) or k not in curve]
        if missing:
            raise ValueError(f"{path}: methods.{name} lacks {', '.join(missing)}; expected "
                             "a reproduce results.json")
    fixed = d.get("fixed") or {}
    for name, curve in (fixed.get("methods") or {}).items() if fixed_fields else ():
        missing = [k for k in fixed_fields if not isinstance(curve, dict) or k not in curve]
        if missing:
            raise ValueError(f"{path}: fixed.methods.{name} lacks {', '.join(missing)}; "
                             "expected a reproduce results.json")
    return d


def write_outputs(results: dict, out: Path, env: str) -> list[Path]:
    written = []
    json_path = out / "results.json"
    atomic.write_text(json_path, json.dumps(results, indent=1))
    atomic.write_text(out / "results.csv", csv_text(results))
    atomic.write_text(out / "results.md", markdown(results))
    written += [json_path, out / "results.csv", out / "results.md"]
    return written + write_figures(results, out, env)


def write_figures(results: dict, out: Path, env: str, prefix: str = "") -> list[Path]:
    """Figures 4/5, 6b/c and (with a codebook sweep) 6d of a results dict, as
    out/<prefix>fig4_5.png etc.; the methods under the names a reader knows."""
    from order_jax import plots

    written = []
    m = results["methods"]
    # (file, methods, title, fewest curves worth a figure: 6b/c needs ORDER beside an ablation)
    for name, keys, title, least in (
            ("fig4_5.png", FIG45_METHODS, "Figures 4 (dynamic) and 5 (reduction)", 1),
            ("fig6bc.png", FIG6BC_METHODS, "Figure 6b/c: discrete vs continuous vs raw", 2)):
        curves = {plots.method_label(k): m[k] for k in keys if k in m}
        if len(curves) >= least:
            written.append(plots.sweep_figure(curves, Path(out) / f"{prefix}{name}", env, title=title))
    if len(results.get("codebook_size_of") or {}) > 1:
        written.append(k_figure(results, Path(out) / f"{prefix}fig6d.png", env))
    return written


# ---------------------------------------------------------------------------------- main


def _train_order(cfg, run_dir: Path, log, skip=()) -> tuple[float, float | None]:
    """Trains (or reuses) a pipeline run; returns (the wall time of the call that finished it,
    its chunks' seconds over every call) from summary.json, so a reused run reports what it
    took when it was trained and a resumed one what all its calls took."""
    from order_jax import pipeline

    done = (run_dir / "summary.json").exists()
    if done:
        log(f"[reproduce] {run_dir}: pipeline run already finished, reusing it")
        summary = json.loads((run_dir / "summary.json").read_text())
    else:
        summary = pipeline.train(cfg, run_dir, resume=(run_dir / "config.json").exists(), log=log, skip=skip)
    chunks = summary.get("chunk_seconds")     # absent from summaries written before it was
    return float(summary["wall_seconds"]["total"]), (None if chunks is None else round(sum(chunks.values()), 3))


def with_iql_updates(cfg, exp_cfg, n: int):
    """(cfg, exp_cfg) with every IQL of the comparison at n updates: the decision head, the
    raw-state IQL behind the fills, the IQL_R variants and the continuous head. One budget for
    all, so no baseline trains longer than ORDER's head (each actor's cosine schedule spans its
    own n)."""
    from order_jax import config

    cfg = config.with_iql_updates(cfg, n)
    exp_cfg = dataclasses.replace(exp_cfg, iql_r=dataclasses.replace(exp_cfg.iql_r, steps=n),
                                  cont_head=dataclasses.replace(exp_cfg.cont_head, steps=n))
    return cfg, exp_cfg


def iql_updates_step(preset_name: str) -> int:
    """What --iql-updates must be a multiple of: the preset's chunks (pipeline and extras), as
    every phase runs whole chunks."""
    from order_jax import config
    from order_jax.experiments import phases

    return math.lcm(config.preset(preset_name).chunk, phases.preset(preset_name).chunk)


def iql_updates_of(cfg, exp_cfg) -> int | dict:
    """The comparison's IQL budget: one number when every IQL phase has the same, else per phase."""
    steps = {"head": cfg.head.steps, "raw": cfg.raw.steps, "iql_r": exp_cfg.iql_r.steps,
             "cont_head": exp_cfg.cont_head.steps}
    return steps["head"] if len(set(steps.values())) == 1 else steps


def preset_iql_updates(name: str | None):
    """The IQL budget reproduce runs at preset `name` without --iql-updates; None for a name
    that is no preset (or none recorded)."""
    from order_jax import config
    from order_jax.experiments import phases

    return iql_updates_of(config.preset(name), phases.preset(name)) if name in config.PRESETS else None


def recorded_iql_updates(results: dict):
    """A result file's IQL budget: its `iql_updates`, or for a file from before the field was
    recorded its preset's (what reproduce ran then)."""
    if "iql_updates" in results:
        return results["iql_updates"]
    return preset_iql_updates(results.get("preset"))


def _train_extras(cfg, exp_cfg, run_dir: Path, methods, log) -> tuple[float, float | None]:
    """Trains (or reuses) the extra methods; returns (their training wall time, summed phases
    of the calls that finished them; their chunks' seconds over every call)."""
    from order_jax.experiments import phases

    summ, conf = run_dir / "experiments_summary.json", run_dir / "experiments_config.json"
    if summ.exists() and conf.exists():
        old = json.loads(summ.read_text())
        if (phases.ExperimentConfig.complete(json.loads(conf.read_text())) == exp_cfg.to_dict()
                and set(methods) <= set(old["methods"])):
            log(f"[reproduce] {run_dir}: extra methods {methods} already trained, reusing them")
            return float(sum(old["wall_seconds"].values())), phases.chunk_seconds(run_dir, methods)
    summary = phases.train_extras(cfg, exp_cfg, run_dir, methods=methods, log=log)
    return float(sum(summary["wall_seconds"].values())), phases.chunk_seconds(run_dir, methods)


def run(a, env=None, log=print) -> dict:
    """Trains (or reuses) and evaluates everything `a` (parsed args) asks for; writes outputs."""
    import jax

    from order_jax import config, envs, evaluate, pipeline
    from order_jax.experiments import phases

    t0 = time.time()
    # The revision the call starts from: training and evaluation run that code even if the
    # checkout moves on while they do.
    git_rev = revision.git_revision()
    out = Path(a.out or f"runs/reproduce-{a.env}-{a.preset}")
    seeds = tuple(a.seeds)
    base = config.preset(a.preset, env=a.env, dataset=a.dataset, seeds=seeds, raw_input=a.raw_input)
    exp_cfg = phases.preset(a.preset, env=a.env)
    if a.iql_updates is not None:
        base, exp_cfg = with_iql_updates(base, exp_cfg, a.iql_updates)
    default_k = base.vq.num_codes
    wall, chunk_s = {}, {}

    # Training walls are the runs' own (a reused run reports what it took when trained); a
    # run trained over several calls also reports its chunks' seconds over all of them.
    wall["train_order_main"], chunk_s["train_order_main"] = _train_order(base, out / "main", log)
    if a.methods:
        wall["train_extras"], chunk_s["train_extras"] = _train_extras(base, exp_cfg, out / "main",
                                                                      tuple(a.methods), log)
    k_dirs = {default_k: out / "main"}
    for k in a.codebook_sizes:
        if k == default_k:
            continue
        cfg_k = dataclasses.replace(base, vq=dataclasses.replace(base.vq, num_codes=k))
        wall[f"train_order_k{k}"], chunk_s[f"train_order_k{k}"] = _train_order(cfg_k, out / f"k{k}", log,
                                                                            skip=("raw",))
        k_dirs[k] = out / f"k{k}"

    sweep_kw = dict(ratios=tuple(a.ratios), episodes=a.episodes, episode_length=a.max_steps,
                    **({} if a.block_rows is None else {
                        "block_rows": a.block_rows,
                        "queue_rows": max(evaluate.QUEUE_ROWS, a.block_rows)}))
    cache = out / "eval_cache"
    if env is None:
        env = envs.make_env(a.env)      # one env for every sweep: compiled programs are reused
    t = time.time()
    trained = PIPELINE_METHODS + tuple(a.methods)
    methods = evaluate_run(out / "main", seeds, a.env, trained, sweep_kw, env=env, log=log, cache_dir=cache)
    size_of = {"order": default_k} if a.codebook_sizes else {}
    for k, d in k_dirs.items():
        if k == default_k or k not in a.codebook_sizes:
            continue
        methods[f"order_k{k}"] = evaluate_run(d, seeds, a.env, ("order",), sweep_kw, env=env, log=log,
                                              cache_dir=cache)["order"]
        size_of[f"order_k{k}"] = k
    wall["evaluate"] = time.time() - t
    # The fixed observation function: as many episodes as one seed's random sweep has rows.
    M = envs.get_spec(a.env).obs_dim
    mask = phases.fixed_mask(M, exp_cfg.fixed_ratio, exp_cfg.fixed_seed)
    hidden_share = round(1.0 - sum(mask) / M, 3)
    main_scenarios = evaluate.SweepConfig().scenarios          # what the main sweeps ran
    fixed_kw = dict(sweep_kw, scenarios=("fixed",), ratios=(hidden_share,), fixed_mask=mask,
                    episodes=len(main_scenarios) * len(a.ratios) * a.episodes)
    t = time.time()
    fixed_methods = tuple(x for x in trained if x != "oracle")
    fixed = {"mask": list(mask), "hidden_share": hidden_share,
             "hidden_factors": [envs.get_spec(a.env).factor_names[i] for i in range(M) if mask[i] == 0],
             "episodes_per_seed": fixed_kw["episodes"],
             "methods": evaluate_run(out / "main", seeds, a.env, fixed_methods, fixed_kw, env=env,
                                     log=log, cache_dir=cache)}
    wall["evaluate_fixed"] = time.time() - t
    # Derived from per_seed_mean here, not in aggregate, so curves read back from the eval
    # cache get them too.
    methods = {k: dict(c, seed_stats=seed_statistics(c)) for k, c in methods.items()}
    fixed["methods"] = {k: dict(c, seed_stats=seed_statistics(c)) for k, c in fixed["methods"].items()}
    wall["total"] = time.time() - t0
    results = {"env": a.env, "preset": a.preset, "dataset": a.dataset, "train_seeds": list(seeds),
               "default_codebook_size": default_k, "codebook_size_of": size_of,
               "raw_input": base.raw_input,
               # the comparison's IQL budget: every IQL phase's updates (the preset's or --iql-updates)
               "iql_updates": iql_updates_of(base, exp_cfg),
               "command": revision.command_line("python -m order_jax.experiments.reproduce",
                                                getattr(a, "argv", [])),
               "git_revision": git_rev,
               # what the main run was trained on (its config.json's record; None if absent)
               "dataset_fingerprint": pipeline.read_run_config(out / "main")[1],
               "devices": len(jax.devices()), "wall_seconds": wall,
               # each training row's chunks over every call that trained it (None: a run from
               # before its log kept them)
               "train_chunk_seconds": chunk_s, "methods": methods,
               "fixed": fixed}
    written = write_outputs(results, out, a.env)
    log(f"[reproduce] wrote {', '.join(str(p) for p in written)} (total {wall['total']:.0f} s)")
    return results


def main(argv=None) -> int:
    p = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    a = p.parse_args(argv)
    check_args(p, a)
    a.argv = argv
    # Before JAX starts: --host-devices, else a count already in XLA_FLAGS, else one per core.
    xla_flags.set_host_devices(a.host_devices or os.cpu_count() or 1, override=a.host_devices is not None)
    run(a, log=lambda msg: print(msg, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())

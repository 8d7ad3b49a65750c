"""The docs' tables, regenerated from the result files committed under docs/results/.

Every table in docs/*.md (and the README's headline table) that reports measured numbers is
rendered here from its result file(s) and sits in its document between two markers:

    <!-- report:NAME -->
    | ... the table ... |
    <!-- /report:NAME -->

    python -m order_jax.experiments.report            # print every table (Markdown)
    python -m order_jax.experiments.report NAME ...   # only these tables
    python -m order_jax.experiments.report --check    # exit 1 if a docs table differs
    python -m order_jax.experiments.report --write    # rewrite the marked tables in place

A table is a pure function of its files, so a number in the docs can be traced to the file
and to the command and git revision recorded in it. A missing or unreadable result file is a
one-line error naming it (exit 2); with `--check`, a table whose markers are not in its
document is reported and counts as a difference. New tables: a render function here, an
entry in TABLES, the markers in the document, then `--write`.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

ROOT = Path(__file__).resolve().parents[2]
RESULTS = Path("docs/results")


class ReportError(ValueError):
    """A result file is missing, not JSON, or lacks a field a table needs."""


@dataclass(frozen=True)
class Table:
    doc: str                                   # the document holding it, relative to the root
    sources: tuple[str, ...]                   # its result files, relative to the root
    render: Callable[[Callable[[str], dict]], str]   # (file reader) -> Markdown table


def markdown(headers: Sequence[str], rows: Sequence[Sequence]) -> str:
    def line(cells):
        return "|" + "|".join(f" {c} " if str(c) else " " for c in cells) + "|"

    return "\n".join([line(headers), "|" + "---|" * len(headers)] + [line(r) for r in rows])


def _field(d: dict, *path, where: str):
    for k in path:
        if not isinstance(d, dict) or k not in d:
            raise ReportError(f"{where}: missing field {'.'.join(map(str, path))!r}")
        d = d[k]
    return d


def _pm(mean: float, se: float, digits: int = 1) -> str:
    return f"{mean:.{digits}f} ± {se:.{digits}f}"


def _compile_s(seconds: float) -> str:
    """A method's compile seconds in a sweep table; ~0 means it reused another's program."""
    return "0 (shared)" if seconds < 1e-3 else f"{seconds:.1f}"


# --- the tables -----------------------------------------------------------------------------

def eval_default_sweep(read) -> str:
    src = str(RESULTS / "eval_default_sweep_hopper_quick.json")
    methods = _field(read(src), "mjx", "methods", where=src)
    rows = []
    for name, m in sorted(methods.items()):
        rows.append([name, m["episodes"], _compile_s(m["compile_s"]),
                     f"{m['run_s']:.1f}", f"{m['env_steps']:,}", f"{m['env_steps'] / m['episodes']:.0f}",
                     f"{100 * m['slot_use']:.0f} %", f"{m['env_steps_per_s']:,.0f}"])
    return markdown(["method", "episodes", "compile s", "run s", "env-steps (Σ lengths)",
                     "mean length", "slots busy", "env-steps/s"], rows)


def bench_eval(read) -> str:
    src = str(RESULTS / "bench_eval.json")
    d = read(src)
    rate = _field(d, "env_steps_per_s", where=src)
    load = _field(d, "load", where=src)

    def as_list(x):
        return x if isinstance(x, list) else [x]

    sweep = statistics.median(as_list(rate["mjx_sweep"]))
    peers = [("mjx_sweep", f"mjx sweep, {d['devices']} devices × {d['block_rows']} slots", d["batch"]),
             ("mujoco_batch", f"mujoco.batch, {d['cores']} threads", d["batch"]),
             ("one_at_a_time", "one episode at a time (mj_step)", 1)]
    rows = []
    for key, label, in_flight in peers:
        r, ld = as_list(rate[key]), as_list(load[key])
        med = statistics.median(r)
        span = f"{min(ld):.1f}–{max(ld):.1f}" if len(ld) > 1 else f"{ld[0]:.1f}"
        rows.append([label, in_flight, f"{med:,.0f}", f"{max(r):,.0f}", span, f"{sweep / med:.2f}"])
    return markdown(["peer", "in flight", "median env-steps/s", "best", "load", "sweep / this"], rows)


def _datasets(read, src: str) -> str:
    """One row per dataset of a `collect stats --json` file."""
    rows = []
    for ds in _field(read(src), "datasets", where=src):
        parts = ds["parts"]
        role = [p.get("role", ds["level"]) for p in parts]
        if len(parts) == 1 and "replay_steps" in parts[0]:     # a SAC run's own replay data
            a, b = parts[0]["replay_steps"]
            pol = f"the run's replay, env steps {a:,}–{b:,}"
        elif len(parts) == 1:
            pol = f"{role[0]} {parts[0]['checkpoint_step']:,}"
        elif set(role) == {"replay"}:  # a PPO run's checkpoints re-recorded, an equal share each
            steps = [p["checkpoint_step"] for p in parts]
            pol = (f"{len(parts)} checkpoints re-recorded, steps {min(steps):,}–{max(steps):,}: "
                   f"{parts[0]['mean_return']:.1f} to {parts[-1]['mean_return']:.1f}")
        else:
            pol = "; ".join(f"{r} {p['checkpoint_step']:,}: {p['mean_return']:.1f}" for r, p in zip(role, parts))
        rows.append([ds["env"], ds["level"], f"{ds['transitions']:,}", f"{ds['episodes_complete']:,}",
                     _pm(ds["mean_return"], ds["stderr_return"]), f"{ds['normalized']:.1f}",
                     f"{ds['recording_wall_s']:.0f}", pol])
    return markdown(["env", "level", "transitions", "complete episodes", "behaviour return",
                     "normalised", "recording wall (s)", "policies (step: part's return)"], rows)


D4RL_SIZE_FILES = ("datasets-hopper-d4rl-size.json", "datasets-walker2d-d4rl-size.json",
                   "datasets-halfcheetah-d4rl-size.json")


def datasets_d4rl_size(read) -> str:
    """The D4RL-sized datasets of every env recorded so far, one `collect stats` file each."""
    tables = [_datasets(read, str(RESULTS / n)).splitlines() for n in D4RL_SIZE_FILES]
    return "\n".join(tables[0] + [line for t in tables[1:] for line in t[2:]])


def datasets_halfcheetah_medium(read) -> str:
    return _datasets(read, str(RESULTS / "datasets-halfcheetah-medium.json"))


def datasets_embedded(read) -> str:
    return _datasets(read, str(RESULTS / "datasets-embedded-hopper-medium.json"))


SCORE_FILES = ("score-hopper-medium.json", "score-hopper-expert.json", "score-walker2d-medium.json",
               "score-walker2d-expert.json", "score-halfcheetah-medium.json", "score-halfcheetah-expert.json")


def shipped_scores(read) -> str:
    rows = []
    for name in SCORE_FILES:
        src = str(RESULTS / name)
        d = read(src)
        rows.append([d["env"], d["level"], f"{d['policy_step']:,}",
                     f"**{_pm(d['normalized'], d['normalized_stderr'])}** (return {d['mean_return']:.1f})",
                     d["episodes"], f"`{src}`"])
    return markdown(["env", "role", "policy step", "`collect score`", "episodes", "result file"], rows)


def physics_fidelity(read) -> str:
    src = str(RESULTS / "physics_fidelity_hopper.json")
    rows = []
    for r in _field(read(src), "rows", where=src):
        p = r["physics"]
        label = f"{p['iterations']} / {p['ls_iterations']}"
        label += {"default": " (MJX default)", "fast": " (FAST, hopper's)"}.get(r["physics_name"], "")
        rows.append([label, r["policy"], _pm(r["mean_return"], r["stderr_return"]),
                     f"{r['normalized']:.1f}", f"{r['mean_length']:.1f}",
                     f"{r['env_steps_per_s']:,.0f}"])
    return markdown(["physics (iterations / ls)", "policy", "return", "normalised", "mean length",
                     "env-steps/s (both policies' episodes)"], rows)


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def deviations_vq(read) -> str:
    from order_jax import envs

    src = str(RESULTS / "deviations-vq-hopper-quick.json")
    runs = _field(read(src), "runs", where=src)
    m_factors = envs.get_spec("hopper").obs_dim
    now = _field(runs, "faithful", "mean", where=src)      # recon summed over the factors
    old = _field(runs, "old", "mean", where=src)           # recon averaged over the factors
    rows = [["Eq. (3) summed (now)", f"{now['vq/recon'] / m_factors:.4f} (sum {now['vq/recon']:.3f})",
             f"{now['vq/codebook']:.2f}", f"{now['vq/perplexity']:.1f}", _pct(now["vq/dead_codes"])],
            ["averaged (before)", f"{old['vq/recon']:.4f}", f"{old['vq/codebook']:.2f}",
             f"{old['vq/perplexity']:.1f}", _pct(old["vq/dead_codes"])]]
    return markdown(["VQ phase after 3k updates", "reconstruction per factor", "codebook term",
                     "perplexity (of K = 40)", "codes unused in a batch"], rows)


DEVIATION_SCORE_RUNS = (
    ("faithful", "deviations-hopper-quick-faithful.json",
     {"order": "`faithful`: head on z (standardised); masked codes sampled",
      "order_argmax": "the same policies, masked codes argmax"}),
    ("decoded", "deviations-hopper-quick-decoded.json",
     {"order": "`decoded`: head on Σ(z), same VQ and proxy; sampled",
      "order_argmax": "the same policies, masked codes argmax"}),
)
HEAD_VARIANT_RUNS = (
    ("faithful", "deviations-hopper-quick-faithful.json", "reference IQL, z standardised per factor"),
    ("head_state_scale", "deviations-hopper-quick-head_state_scale-oracle.json",
     "z of factor i standardised, then × the data std of s_i (`VQConfig.head_input=\"state_scaled\"`)"),
)


def _run_curves(read, run: str, name: str) -> dict:
    src = str(RESULTS / name)
    return _field(read(src), "runs", run, "curves", where=src)


def _cell(curves: dict, method: str, scenario: str, eta: float) -> str:
    c = curves[method]
    i, j = c["scenarios"].index(scenario), c["ratios"].index(eta)
    return _pm(c["score_mean"][i][j], c["score_se"][i][j])


SCORE_HEADERS = ["", "oracle (full state)", "ORDER, dynamic η = 0", "dynamic η = 0.5",
                 "reduction η = 0.5"]
#: the (scenario, η) of SCORE_HEADERS' method columns
SCORE_CELLS = (("dynamic", 0.0), ("dynamic", 0.5), ("reduction", 0.5))


def _score_rows(read, runs) -> list:
    """One row per (run, method) of `runs` ((run, file, {method: label})): the oracle and the
    method at dynamic η = 0, 0.5 and reduction η = 0.5."""
    rows = []
    for run, name, labels in runs:
        curves = _run_curves(read, run, name)
        oracle = _cell(curves, "oracle", "dynamic", 0.0)
        rows += [[label, oracle, *(_cell(curves, m, scen, eta) for scen, eta in SCORE_CELLS)]
                 for m, label in labels.items()]
    return rows


def deviations_scores(read) -> str:
    return markdown(SCORE_HEADERS, _score_rows(read, DEVIATION_SCORE_RUNS))


RERUN_FILE = "deviations-hopper-quick-rerun.json"
# The same commands on another machine (the faithful preset, then variants reusing its phases).
RERUN_RUNS = (
    ("faithful", RERUN_FILE, {"order": "`faithful`: head on z; masked codes sampled",
                              "order_argmax": "the same policies, masked codes argmax"}),
    ("windows", RERUN_FILE, {"order": "`windows`: proxy on mid-episode windows (faithful VQ, head); sampled",
                             "order_argmax": "the same policies, masked codes argmax"}),
    ("noise_aware", RERUN_FILE, {"order": "`noise_aware` proxy (faithful VQ, head); sampled",
                                 "order_argmax": "the same policies, masked codes argmax"}),
    ("decoded", RERUN_FILE, {"order": "`decoded`: head on Σ(z) (faithful VQ, proxy); sampled",
                             "order_argmax": "the same policies, masked codes argmax"}),
    ("recon_mean", RERUN_FILE, {"order": "`recon_mean`: Eq. (3) averaged (all phases retrained); sampled",
                                "order_argmax": "the same policies, masked codes argmax"}),
)
# (a, b): seed-paired a − b rows of the rerun table, sampled execution
RERUN_PAIRS = (("windows", "faithful"), ("noise_aware", "faithful"), ("decoded", "faithful"),
               ("recon_mean", "faithful"))


def _paired_cell(a: dict, b: dict, scenario: str, eta: float) -> str:
    """Mean ± s.e. over training seeds of a − b (each seed's mean over the same episodes)."""
    i, j = a["scenarios"].index(scenario), a["ratios"].index(eta)
    diffs = [a["per_seed_mean"][k][i][j] - b["per_seed_mean"][k][i][j]
             for k in sorted(a["per_seed_mean"], key=int)]
    n = len(diffs)
    se = statistics.stdev(diffs) / math.sqrt(n) if n > 1 else 0.0
    return _pm(statistics.fmean(diffs), se)


def _paired_cells(a: dict, b: dict) -> list:
    """_paired_cell at each of SCORE_CELLS."""
    return [_paired_cell(a, b, scen, eta) for scen, eta in SCORE_CELLS]


def deviations_rerun(read) -> str:
    rows = _score_rows(read, RERUN_RUNS)
    for a, b in RERUN_PAIRS:
        ca, cb = _run_curves(read, a, RERUN_FILE)["order"], _run_curves(read, b, RERUN_FILE)["order"]
        rows.append([f"`{a}` − `{b}`, seed-paired (sampled)", "", *_paired_cells(ca, cb)])
    return markdown(SCORE_HEADERS, rows)


POSITIONS_RERUN_FILE = "deviations-positions-hopper-quick-rerun.json"


def deviations_positions_rerun(read) -> str:
    """Masked-code accuracy by position in the episode, per run and scenario (mean over the
    training seeds, and the seeds' range)."""
    src = str(RESULTS / POSITIONS_RERUN_FILE)
    d = read(src)
    rows, edges = [], None
    for run, per in _field(d, "runs", where=src).items():
        for scen in ("dynamic", "reduction"):
            r = per[scen]
            edges = r["edges"]
            seeds = list(zip(*r["per_seed"]))
            rows.append([f"`{run}`", scen] + [f"{100 * m:.1f} % ({100 * min(v):.1f}–{100 * max(v):.1f})"
                                             for m, v in zip(r["mean"], seeds)])
    return markdown(["proxy", f"η = {d['eta']:g}"] + [f"steps [{a}, {b})" for a, b in zip(edges, edges[1:])],
                    rows)


#: head-only variants over the rerun's faithful VQ and proxy: (run, result file, option)
HEAD_RERUN_VARIANTS = (
    ("head_layernorm", "deviations-hopper-quick-rerun-head_layernorm-oracle.json",
     "LayerNorm on the first hidden layer (`IQLConfig.layer_norm`)"),
    ("head_lr_high", "deviations-hopper-quick-rerun-head_lr_high-oracle.json",
     "actor, critic and value learning rates 1e-3"),
    ("head_lr_low", "deviations-hopper-quick-rerun-head_lr_low-oracle.json",
     "actor, critic and value learning rates 1e-4"),
    ("head_long", "deviations-hopper-quick-rerun-head_long.json",
     "60k updates, three times the preset's 20k"),
)


def deviations_head_rerun(read) -> str:
    """The head-only variants' full-state scores beside the rerun's faithful head (same VQ)."""
    base = _run_curves(read, "faithful", RERUN_FILE)["oracle"]
    rows = []
    for run, name, option in (("faithful", RERUN_FILE, "reference IQL (learning rates 3e-4), z standardised per factor"),
                              *HEAD_RERUN_VARIANTS):
        curves = _run_curves(read, run, name)
        seeds = curves["oracle"]["per_seed_mean"]
        per_seed = " / ".join(f"{seeds[k][0][0]:.1f}" for k in sorted(seeds, key=int))
        paired = "" if run == "faithful" else _paired_cell(curves["oracle"], base, "dynamic", 0.0)
        rows.append([f"`{run}`", option, f"{_cell(curves, 'oracle', 'dynamic', 0.0)} "
                     f"(seeds {per_seed})", paired])
    return markdown(["head (rerun)", "option", "oracle (full state)", "− faithful, seed-paired"], rows)


#: the head's input at two budgets (the rerun's VQ and proxy for all four): (run, file, label)
HEAD_BUDGET_RUNS = (
    ("faithful", RERUN_FILE, "z (standardised), 20k updates: `faithful`"),
    ("decoded", RERUN_FILE, "Σ(z), 20k updates: `decoded`"),
    ("head_long", "deviations-hopper-quick-rerun-head_long.json", "z (standardised), 60k updates: `head_long`"),
    ("decoded_long", "deviations-hopper-quick-rerun-decoded_long.json", "Σ(z), 60k updates: `decoded_long`"),
)
# (a, b): seed-paired a − b rows of the budget table (the two runs share each seed's VQ and proxy)
HEAD_BUDGET_PAIRS = (("head_long", "faithful"), ("decoded_long", "decoded"), ("decoded", "faithful"),
                     ("decoded_long", "head_long"))


def deviations_head_budget(read) -> str:
    """ORDER (sampled) with the head on z or on Σ(z), each at 20k and 60k updates."""
    files = {run: name for run, name, _ in HEAD_BUDGET_RUNS}
    rows = _score_rows(read, [(run, name, {"order": label}) for run, name, label in HEAD_BUDGET_RUNS])
    for a, b in HEAD_BUDGET_PAIRS:
        ca, cb = _run_curves(read, a, files[a]), _run_curves(read, b, files[b])
        rows.append([f"`{a}` − `{b}`, seed-paired", _paired_cell(ca["oracle"], cb["oracle"], "dynamic", 0.0),
                     *_paired_cells(ca["order"], cb["order"])])
    return markdown(["head input, budget (masked codes sampled)"] + SCORE_HEADERS[1:], rows)


def deviations_head(read) -> str:
    rows = []
    for run, name, option in HEAD_VARIANT_RUNS:
        curves = _run_curves(read, run, name)
        seeds = curves["oracle"]["per_seed_mean"]
        per_seed = " / ".join(f"{seeds[k][0][0]:.1f}" for k in sorted(seeds, key=int))
        rows.append([f"`{run}`", option, f"{_cell(curves, 'oracle', 'dynamic', 0.0)} (seeds {per_seed})"])
    return markdown(["head variant", "option", "oracle (full state)"], rows)


def maze_references(read) -> str:
    src = str(RESULTS / "maze-references.json")
    rows = []
    for r in _field(read(src), "rows", where=src):
        for reward in ("sparse", "dense"):
            name = f"maze2d-{r['layout']}" + ("-dense" if reward == "dense" else "")
            rnd, exp = r[f"random_{reward}"], r[f"expert_{reward}"]
            lo, hi = r["d4rl_published"][reward]
            scale = lambda x: 100 * (x - lo) / (hi - lo)  # noqa: E731  D4RL's normalisation
            rows.append([name, r["episode_length"], _pm(rnd["mean"], rnd["stderr"], 2),
                         _pm(exp["mean"], exp["stderr"], 2), f"{lo:.2f} / {hi:.2f}",
                         f"{scale(rnd['mean']):.1f} / {scale(exp['mean']):.1f}"])
    return markdown(["env", "episode length", "random (ours)", "planner (ours)",
                     "D4RL random / expert (v1)", "ours under D4RL's refs: random / planner"], rows)


def maze_planner_score(read) -> str:
    src = str(RESULTS / "maze-score-umaze-expert.json")
    d = read(src)
    return markdown(["env", "policy", "episodes", "normalised (our references)",
                     "normalised (D4RL's published references)", "mean return"],
                    [[d["env"], d["policy"], d["episodes"],
                      f"**{_pm(d['normalized'], d['normalized_stderr'])}**",
                      _pm(d["normalized_d4rl"], d["normalized_d4rl_stderr"]), f"{d['mean_return']:.1f}"]])


#: `collect stats` files behind the maze2d dataset table, rows in this order (the 200k
#: medium file and the large one were made later than the others, each by its own stats call).
MAZE_DATASET_STATS = ("maze-datasets.json", "maze-datasets-medium-200k.json", "maze-datasets-large.json")


def maze_datasets(read) -> str:
    rows = [[d["file"], d["env"], f"{d['transitions']:,}", f"{d['episodes']:,}", f"{d['mean_length']:.1f}",
             d["episodes_at_limit"], _pm(d["mean_return"], d["stderr_return"], 2),
             _pct(d["reward_mean"]), f"{d['recording_wall_s']:.1f}"]
            for src in (str(RESULTS / f) for f in MAZE_DATASET_STATS)
            for d in _field(read(src), "datasets", where=src)]
    return markdown(["file", "env", "transitions", "episodes", "mean length",
                     "episodes at the 301/601/801-row limit", "return per episode (sparse, mean ± s.e.)",
                     "rows at the goal", "recording wall (s)"], rows)


MAZE_ETAS = (0.0, 0.1, 0.3, 0.5, 0.7, 0.9)


def _methods_but_sweep(d: dict, src: str) -> dict:
    """A `reproduce` file's methods without the codebook sweep's extra ORDER runs
    (`order_k<K>`), which `codebook_table` shows and the other tables leave out."""
    sweep = {name for name in (d.get("codebook_size_of") or {}) if name != "order"}
    return {k: v for k, v in _field(d, "methods", where=src).items() if k not in sweep}


def _reproduce_table(read, src: str, etas: Sequence[float]) -> str:
    """A `reproduce` results file: the full-state rows once (measured at η = 0 only), then
    every other method per scenario and η (the codebook sweep's runs: `codebook_table`)."""
    methods = _methods_but_sweep(read(src), src)
    full = [m for m in ("oracle", "iql_oracle") if m in methods]
    rows = [["full state", name, _cell(methods, name, "dynamic", 0.0)] + [""] * (len(etas) - 1)
            for name in full]
    for scenario in ("dynamic", "reduction"):
        rows += [[scenario, name] + [_cell(methods, name, scenario, e) for e in etas]
                 for name in methods if name not in full]
    return markdown(["scenario", "method"] + [f"η={e:g}" for e in etas], rows)


def _seeds(curve: dict, scenario: str, eta: float) -> list[float]:
    """A cell's per-training-seed means (each over its episodes), seeds in order."""
    i, j = curve["scenarios"].index(scenario), curve["ratios"].index(eta)
    return [curve["per_seed_mean"][k][i][j] for k in sorted(curve["per_seed_mean"], key=int)]


def _interval(est: float, low: float, high: float) -> str:
    return f"{est:.1f} [{low:.1f}, {high:.1f}]"


def _seed_stats_table(read, src: str, cells: Sequence[tuple[str, str, float]], reference: str = "order") -> str:
    """Per method and cell ((label, scenario, η); the full-state rows at dynamic η = 0): the mean
    and the IQM over training seeds with 95 % stratified-bootstrap intervals, and the probability
    that `reference` beats the method (P(X > Y) over seed pairs) with its interval
    (order_jax.experiments.stats; 50,000 resamples, fixed seed)."""
    from order_jax.experiments import stats

    methods = _methods_but_sweep(read(src), src)
    full = {"oracle", "iql_oracle"}
    rows = []
    for label, scenario, eta in cells:
        for name, curve in methods.items():
            if (name in full) != (label == "full state"):
                continue
            x = _seeds(curve, scenario, eta)
            cell = stats.seed_summary(x)
            poi = ""
            if name != reference and reference in methods and label != "full state":
                p = stats.probability_of_improvement_ci(_seeds(methods[reference], scenario, eta), x)
                poi = f"{p.estimate:.2f} [{p.low:.2f}, {p.high:.2f}]"
            rows.append([label, name, cell["n"], _interval(cell["mean"], cell["mean_ci_low"], cell["mean_ci_high"]),
                         _interval(cell["iqm"], cell["iqm_ci_low"], cell["iqm_ci_high"]), poi])
    return markdown(["cell", "method", "seeds", "mean [95 % CI]", "IQM [95 % CI]",
                     f"P({reference} > method) [95 % CI]"], rows)


def maze_umaze_quick(read) -> str:
    return _reproduce_table(read, str(RESULTS / "maze-umaze-quick.json"), MAZE_ETAS)


def maze_umaze_quick_defaults(read) -> str:
    return _reproduce_table(read, str(RESULTS / "maze-umaze-quick-defaults.json"), MAZE_ETAS)


MAZE_QUICK_LN = {"maze-umaze-quick-ln": "maze-umaze-quick-ln.json",
                 "maze-umaze-quick-ln-5seeds": "maze-umaze-quick-ln-5seeds.json",
                 "maze-medium-quick-ln": "maze-medium-quick-ln.json",
                 "maze-medium-quick-ln-5seeds": "maze-medium-quick-ln-5seeds.json"}
# umaze and medium seeds 3-4 with IQL_R without r_{t-1} and IQL_R-fixed beside IQL_R (their fixed tables too)
MAZE_UMAZE_IQLR_34 = "maze-umaze-quick-ln-iqlr-seeds34.json"
MAZE_MEDIUM_IQLR_34 = "maze-medium-quick-ln-iqlr-seeds34.json"


def repro_halfcheetah_medium_quick(read) -> str:
    return _reproduce_table(read, str(RESULTS / "repro-halfcheetah-medium-quick.json"), (0.0, 0.3, 0.5, 0.7))


def _fixed_table(read, src: str) -> str:
    """A `reproduce` file's fixed observation function: which factors it hides, and every
    method's score on it."""
    fixed = _field(read(src), "fixed", where=src)
    share = fixed["hidden_share"]
    rows = [[name, _cell(fixed["methods"], name, "fixed", share)] for name in fixed["methods"]]
    hidden = ", ".join(fixed["hidden_factors"])
    return markdown(["method", f"fixed observation function: {hidden} hidden ({share:.0%})"], rows)


def codebook_table(read, src: str, etas: Sequence[float] = (0.3, 0.5, 0.7)) -> str:
    """A `reproduce` file's codebook sweep (Figure 6d as numbers): per codebook size K (its
    `codebook_size_of`, the default K's ORDER included) ORDER's score on the full state and at
    each η under both scenarios, mean ± s.e. over training seeds."""
    d = read(src)
    size_of = _field(d, "codebook_size_of", where=src)
    if len(size_of) < 2:
        raise ValueError(f"{src}: codebook_size_of: expected a codebook sweep (two or more sizes)")
    methods = d["methods"]
    rows = [[f"{k}" + (" (default)" if k == d.get("default_codebook_size") else ""),
             _cell(methods, name, "dynamic", 0.0)]
            + [_cell(methods, name, scen, e) for scen in ("dynamic", "reduction") for e in etas]
            for name, k in sorted(size_of.items(), key=lambda kv: kv[1])]
    return markdown(["K", "full state"] + [f"{scen} η={e:g}" for scen in ("dynamic", "reduction") for e in etas],
                    rows)


def alignment_table(read, src: str) -> str:
    """An `experiments.alignment` file (Figure 6a as numbers), mean ± s.e. over training seeds
    per η: every proxy variant's normalised MSE in its own representation space (the common
    scale), then the own measure of a variant whose measure is another (the discrete proxy's
    code accuracy)."""
    d = read(src)
    variants = _field(d, "variants", where=src)
    ratios = next(iter(variants.values()))["ratios"]
    row = lambda name, label, vals, ses: [name, label] + [f"{m:.3f} ± {e:.3f}" for m, e in zip(vals, ses)]  # noqa: E731
    rows = [row(name, "normalised MSE", v["nmse"], v["nmse_se"]) for name, v in variants.items()]
    rows += [row(name, v["name"], v["measure"], v["measure_se"]) for name, v in variants.items()
             if v["name"] != "normalised MSE"]
    return markdown(["proxy", "measure"] + [f"η={r:g}" for r in ratios], rows)


#: the cells the statistics tables show: the full state, then η = 0.5 under each scenario
STATS_CELLS = (("full state", "dynamic", 0.0), ("dynamic η = 0.5", "dynamic", 0.5),
               ("reduction η = 0.5", "reduction", 0.5))


REPRO_HOPPER = "repro-hopper-medium-quick.json"
REPRO_HOPPER_5 = "repro-hopper-medium-quick-5seeds.json"
# hopper with IQL_R-fixed (trained on the one fixed observation function), seeds 0-2 and 3-4
# joined by merge_seeds
REPRO_HOPPER_IQLRF_5 = "repro-hopper-medium-quick-iqlrf-5seeds.json"
# hopper's ablations, codebook sweep and alignment: seeds 0-2 and 3-4 joined by merge_seeds
REPRO_HOPPER_ABLATIONS = "repro-hopper-medium-quick-ablations-5seeds.json"
ALIGNMENT_HOPPER = {scen: f"alignment-hopper-quick-{scen}-5seeds.json" for scen in ("dynamic", "reduction")}
REPRO_WALKER2D = "repro-walker2d-medium-quick.json"
REPRO_WALKER2D_5 = "repro-walker2d-medium-quick-5seeds.json"
# walker2d's comparison with the raw-state IQL on standardised states (--raw-input standardized),
# seeds 0-2 and 3-4 joined by merge_seeds
REPRO_WALKER2D_STD_5 = "repro-walker2d-medium-quick-std-5seeds.json"
# the same pipelines with IQL_R-fixed (trained on the one fixed observation function)
REPRO_WALKER2D_STD_IQLRF_5 = "repro-walker2d-medium-quick-std-iqlrf-5seeds.json"
# walker2d's comparison with every IQL at 100k updates (--iql-updates 100000), seeds 0-2
REPRO_WALKER2D_100K = "repro-walker2d-medium-quick-100k.json"
REPRO_HALFCHEETAH_5 = "repro-halfcheetah-medium-quick-5seeds.json"
# halfcheetah with IQL_R (both reward inputs) and IQL_R-fixed: seeds 0-2 and 3-4 joined by merge_seeds
REPRO_HALFCHEETAH_IQLR_5 = "repro-halfcheetah-medium-quick-iqlr-5seeds.json"
# halfcheetah with every IQL at 100k updates and the raw-state IQL on standardised states, seeds 0-2
REPRO_HALFCHEETAH_100K_STD = "repro-halfcheetah-medium-quick-100k-std.json"


def reproduce_tables(name: str, file: str, etas=(0.0, 0.3, 0.5, 0.7)) -> dict[str, "Table"]:
    """A reproduce file's three RESULTS tables: `name` (methods x scenarios x η), `name-fixed`
    (the fixed observation function) and `name-stats` (IQM, intervals, P(ORDER > method))."""
    src = str(RESULTS / file)
    return {name: Table("docs/RESULTS.md", (src,), lambda read: _reproduce_table(read, src, etas)),
            f"{name}-fixed": Table("docs/RESULTS.md", (src,), lambda read: _fixed_table(read, src)),
            f"{name}-stats": Table("docs/RESULTS.md", (src,),
                                   lambda read: _seed_stats_table(read, src, STATS_CELLS))}


def repro_halfcheetah_medium_quick_stats(read) -> str:
    return _seed_stats_table(read, str(RESULTS / "repro-halfcheetah-medium-quick.json"), STATS_CELLS)


# the quick start's eval.py at an earlier revision with its per-method timings (docs/EVAL.md)
QUICKSTART = str(RESULTS / "quickstart-hopper.json")
# the quick start at the current defaults, on another CPU kind: the README's table
README_QUICKSTART = str(RESULTS / "quickstart-hopper-amd.json")
QUICKSTART_ETAS = (0.3, 0.5, 0.7)
# method -> (label, its full-state row): ORDER's oracle is its head on Φ(s), the fills' IQL on s
QUICKSTART_ROWS = {"order": ("ORDER", "oracle"), "iql_fa": ("IQL_FA (last value)", "iql_oracle"),
                   "iql_fz": ("IQL_FZ (zero)", "iql_oracle")}


def readme_quickstart(read) -> str:
    """What the quick start's `eval.py` prints, cut to a few η: one training seed, 5 eval
    seeds x 10 episodes per cell; the full-state rows once."""
    d = read(README_QUICKSTART)
    methods = _field(d, "eval", "methods", where=README_QUICKSTART)
    curves = {k: dict(v, scenarios=d["eval"]["scenarios"], ratios=d["eval"]["ratios"])
              for k, v in methods.items()}
    rows = [[label, _cell(curves, full, "dynamic", 0.0)]
            + [_cell(curves, m, s, e) for s in ("dynamic", "reduction") for e in QUICKSTART_ETAS]
            for m, (label, full) in QUICKSTART_ROWS.items()]
    return markdown(["method", "full state"] + [f"{s} η={e:g}" for s in ("dynamic", "reduction")
                                                for e in QUICKSTART_ETAS], rows)


def eval_quickstart_sweep(read) -> str:
    """The quick start's `eval.py` call, per method: compile, run, throughput."""
    methods = _field(read(QUICKSTART), "eval", "methods", where=QUICKSTART)
    rows = [[name, t["episodes"], _compile_s(t["compile_s"]),
             f"{t['run_s']:.1f}", f"{t['env_steps']:,}", f"{t['env_steps_per_s']:,.0f}",
             f"{t['episodes_per_s']:.1f}"]
            for name, t in ((n, m["timings"]) for n, m in sorted(methods.items()))]
    return markdown(["method", "episodes", "compile s", "run s", "env-steps", "env-steps/s",
                     "episodes/s"], rows)


COMPILE_AHEAD = str(RESULTS / "eval_compile_ahead_hopper_quick.json")


def eval_compile_ahead(read) -> str:
    """The default sweep before and after compiling its programs side by side."""
    d = read(COMPILE_AHEAD)
    rows = []
    for name in ("before", "after"):
        r = _field(d, "runs", name, where=COMPILE_AHEAD)
        ahead = r.get("compile_ahead") or {}
        compile_s = ahead.get("compile_s", sum(m["compile_s"] for m in r["methods"].values()))
        run_s = sum(m["run_s"] for m in r["methods"].values())
        cpu = r["cpu"]["user_s"] + r["cpu"]["system_s"]
        load = r["load_1min_start_end"]
        rows.append([f"{name} ({r['git_revision']})",
                     "side by side, first" if ahead.get("programs") else "one after the other",
                     f"{compile_s:.1f}", f"{run_s:.1f}", f"{r['total_wall_s']:.1f}", f"{cpu:.0f}",
                     f"{min(load):.2f}–{max(load):.2f}"])
    rows.append(["returns of the two runs", "", "", "", "", "",
                 "equal (`==`)" if d["returns_equal"] else "differ"])
    return markdown(["run", "the 2 programs compiled", "compile s", "sweeps s", "total s",
                     "CPU s", "load"], rows)


COMPILE_SETTINGS = str(RESULTS / "eval_compile_settings_hopper_quick.json")


def _against_defaults(c: dict) -> str:
    if c["returns_bitwise_equal"]:
        return "bitwise equal"
    return (f"differ: paired \\|z\\| median {c['paired_abs_z_median']:.2f}, "
            f"{100 * c['paired_abs_z_share_above_2']:.0f} % of {c['cells']} cells > 2")


def eval_compile_settings(read) -> str:
    """The default sweep under XLA compile settings: side by side (loaded), then quiet."""
    d = read(COMPILE_SETTINGS)
    rows = []
    for r in _field(d, "side_by_side", "runs", where=COMPILE_SETTINGS):
        opts = ", ".join(f"{k.removeprefix('xla_')}={v}" for k, v in r["compiler_options"].items()) or "XLA's defaults"
        if "stopped" in r:
            rows.append([f"side by side: {opts}", "", "", "> 400", "", "", "stopped"])
            continue
        load = r["load_1min_start_end"]
        rows.append([f"side by side: {opts}", f"{r['compile_s']:.1f}", f"{r['sweeps_s']:.1f}",
                     f"{r['total_wall_s']:.1f}", f"{r['cpu_s']:.0f}", f"{min(load):.1f}–{max(load):.1f}",
                     _against_defaults(r["against_xla_defaults"]) if r["compiler_options"] else "(the reference)"])
    quiet = _field(d, "quiet", where=COMPILE_SETTINGS)
    for name in ("before", "after"):
        r = quiet["runs"][name]
        load = r["load_1min_start_end"]
        rows.append([f"quiet, {name} ({r['git_revision']})", f"{r['compile_s']:.1f}", f"{r['sweeps_s']:.1f}",
                     f"**{r['total_wall_s']:.1f}**", f"{r['cpu_s']:.0f}", f"{min(load):.1f}–{max(load):.1f}",
                     "" if name == "before" else _against_defaults(quiet["after_against_before"])])
    return markdown(["run: compile options", "compile s", "sweeps s", "total s", "CPU s", "load",
                     "returns against XLA's defaults"], rows)


def _maze_iql_settings(src: str) -> Callable[[Callable[[str], dict]], str]:
    """One row per (expectile, β) of an experiments.iql_settings file: the full-state score at
    each evaluated step (mean ± s.e. over training seeds) and V at rest at the goal cell, one
    cell away and at the cell farthest from it (mean over seeds)."""

    def render(read) -> str:
        d = read(src)
        members = _field(d, "members", where=src)
        curve = _field(d, "curve", where=src)
        table = _field(d, "value_at_rest", where=src)
        dist = table["distance"]
        near, one, far = dist.index(0), dist.index(1), dist.index(max(dist))
        settings = list(dict.fromkeys((m["expectile"], m["beta"]) for m in members))

        def mean_se(xs):       # one training seed: its score alone
            if len(xs) == 1:
                return f"{xs[0]:.1f}"
            return _pm(statistics.fmean(xs), statistics.stdev(xs) / len(xs) ** 0.5)

        rows = []
        for e, b in settings:
            idx = [i for i, m in enumerate(members) if (m["expectile"], m["beta"]) == (e, b)]
            v = [table["v"][i] for i in idx]
            rows.append([f"{e:g}", f"{b:g}"] + [mean_se([c["score"][i] for i in idx]) for c in curve]
                        + [" / ".join(f"{statistics.fmean(x[j] for x in v):.1f}" for j in (near, one, far))])
        return markdown(["expectile", "β"] + [f"{c['step'] // 1000}k updates" for c in curve]
                        + [f"V at rest after {curve[-1]['step'] // 1000}k: goal / 1 cell / {max(dist)} cells away"],
                        rows)

    return render


def _one_setting(d: dict, src: str) -> tuple[list, list]:
    """(members, curve) of an experiments.iql_settings file, checked to hold one (expectile, β)."""
    members = _field(d, "members", where=src)
    if len({(m["expectile"], m["beta"]) for m in members}) != 1:
        raise ValueError(f"{src}: a learning-curve table takes one (expectile, beta) setting")
    return members, _field(d, "curve", where=src)


def _seeds_score(xs: list) -> str:
    """Scores over training seeds: mean ± s.e.; one seed: its score."""
    return (f"{xs[0]:.1f}" if len(xs) == 1
            else _pm(statistics.fmean(xs), statistics.stdev(xs) / len(xs) ** 0.5))


def _iql_curve(src: str) -> Callable[[Callable[[str], dict]], str]:
    """An experiments.iql_settings file of one (expectile, β) as a learning curve: per evaluated
    step the full-state score (mean ± s.e. over training seeds; one seed: its score) and the
    learned V averaged over the chunk's training batches (mean over seeds)."""

    def render(read) -> str:
        members, curve = _one_setting(read(src), src)
        rows = [[f"{c['step']:,}", _seeds_score(c["score"]), f"{statistics.fmean(c['v_mean']):.1f}"]
                for c in curve]
        n = len(members)
        return markdown(["IQL updates", f"full-state score ({n} training seed{'s' * (n > 1)})",
                         "mean V"], rows)

    return render


IQL_CURVES = {"halfcheetah-medium-iql-100k": "halfcheetah-medium-iql-100k.json",
              "halfcheetah-medium-iql-300k": "halfcheetah-medium-iql-300k.json",
              "halfcheetah-medium-iql-1m-std": "iql-halfcheetah-std-1m.json",
              "walker2d-medium-iql-100k": "walker2d-medium-iql-100k.json"}


def _input_curves(files: dict[str, str]) -> Callable[[Callable[[str], dict]], str]:
    """experiments.iql_settings files of one (expectile, β) each, one per raw-state input
    (`raw_input`, checked against the file's own record; a file from before the field
    existed trained on raw states), side by side: per evaluated step the full-state score,
    mean ± s.e. over training seeds (one seed: its score)."""

    def render(read) -> str:
        cols, steps = [], None
        for label, src in files.items():
            d = read(src)
            got = d.get("raw_input", "raw")
            if got != label:
                raise ValueError(f"{src}: raw_input {got!r}, expected {label!r} for this column")
            members, curve = _one_setting(d, src)
            by_step = {c["step"]: c["score"] for c in curve}
            steps = sorted(by_step) if steps is None else [t for t in steps if t in by_step]
            n = len(members)
            cols.append((f"`--raw-input {label}` ({n} training seed{'s' * (n > 1)})", by_step))
        rows = [[f"{t:,}"] + [_seeds_score(c[t]) for _, c in cols] for t in steps]
        return markdown(["IQL updates"] + [h for h, _ in cols], rows)

    return render


#: The raw-state IQL's full-state learning curve on raw and on standardised states.
INPUT_CURVES = {
    "iql-inputs-hopper": {"raw": "iql-hopper-raw-20k.json", "standardized": "iql-hopper-std-20k.json"},
    "iql-inputs-walker2d": {"raw": "walker2d-medium-iql-100k.json", "standardized": "iql-walker2d-std-100k.json"},
    "iql-inputs-halfcheetah": {"raw": "halfcheetah-medium-iql-100k.json",
                               "standardized": "iql-halfcheetah-std-100k.json"},
}


CLAIMS_FILE = "claims-quick.json"
#: the same claims on walker2d's comparison whose fills read standardised states
CLAIMS_WALKER2D_STD = "claims-quick-walker2d-std.json"
# the claims on walker2d's and halfcheetah's comparisons with every IQL at 100k updates
CLAIMS_100K = "claims-quick-100k.json"


def _claims_counts(c: dict) -> str:
    j = [r["judged"] for r in c["comparisons"]]
    if not j:
        return c["verdict"]
    counts = [f"{j.count(k)} {k}" for k in ("for", "against", "unresolved")]
    if j.count("not measured"):
        counts.append(f"{j.count('not measured')} not measured")
    if c.get("from_file"):      # judged from another file than the env's column (its seeds)
        seeds = c.get("train_seeds")
        counts.append(f"from {c['from_file']}" + (f", {len(seeds)} seeds" if seeds else ""))
    return f"{c['verdict']} ({', '.join(counts)})"


def _means(r: dict) -> str:
    """A comparison's two means: scores to 0.1, errors (lower is better) to 0.001."""
    f = ".3f" if r.get("lower_is_better") else ".1f"
    return f"{r['x_mean']:{f}} vs {r['y_mean']:{f}}"


def claims_matrix(read, src: str = str(RESULTS / CLAIMS_FILE)) -> str:
    """The paper's §5 claims × environments (experiments.claims file `src`): the verdict and
    how many of its comparisons were for / against / unresolved."""
    envs = _field(read(src), "envs", where=src)
    rows = [[c["sentence"]] + [_claims_counts(e["claims"][i]) for e in envs]
            for i, c in enumerate(envs[0]["claims"])]
    return markdown(["claim"] + [f"{e['env']} ({len(e.get('train_seeds') or [])} seeds, "
                                 f"{e.get('preset') or 'preset not recorded'}{_budget_label(e)})"
                                 for e in envs], rows)


def _budget_label(e: dict) -> str:
    """', N IQL updates' for a claims entry whose comparison ran another IQL budget than its
    preset's (`reproduce --iql-updates`); '' for the preset's own or one not recorded."""
    from order_jax.experiments import reproduce

    n = e.get("iql_updates")
    if n is None or n == reproduce.preset_iql_updates(e.get("preset")):
        return ""
    return f", {n:,} IQL updates" if isinstance(n, int) else f", IQL updates {n}"


def claims_comparisons(read, src: str = str(RESULTS / CLAIMS_FILE)) -> str:
    """Every comparison behind a claims matrix (file `src`): P(X > Y) over training seeds
    [95 % CI] (a paired one: the share of seeds with X > Y) and the two means."""
    envs = _field(read(src), "envs", where=src)
    rows = [[e["env"], c["claim"], r["comparison"], _means(r),
             f"{r['p']:.2f} [{r['p_low']:.2f}, {r['p_high']:.2f}]", r["judged"]]
            if "p" in r else [e["env"], c["claim"], r["comparison"], "", "", r["judged"]]
            for e in envs for c in e["claims"] for r in c["comparisons"]]
    return markdown(["env", "claim", "X > Y", "means", "P(X > Y) [95 % CI]", "judged"], rows)


#: short method names for the README's claims table (the comparisons name methods by key)
_SHORT = (("iql_r_norew", "IQL_R w/o r"), ("iql_r_fixed", "IQL_R-fixed"), ("iql_fz", "IQL_FZ"),
          ("iql_fa", "IQL_FA"), ("iql_r", "IQL_R"), ("order", "ORDER"))


def _short(text: str) -> str:
    for key, name in _SHORT:       # longest keys first: iql_r_norew before iql_r
        text = re.sub(rf"\b{key}\b", name, text)
    return text


def readme_claims(read, env: str = "hopper", eta: str = "η 0.5") -> str:
    """One environment's column of the claims matrix, as rows: each §5 claim, its verdict with
    the count of comparisons for / against / unresolved, and the comparisons at one η (or on
    the fixed function): the two means and P(X > Y) [95 % CI]."""
    src = str(RESULTS / CLAIMS_FILE)
    envs = [e for e in _field(read(src), "envs", where=src) if e.get("env") == env]
    if not envs:
        raise ValueError(f"{src}: no claims for env {env!r}")
    e = envs[0]
    rows = []
    for c in e["claims"]:
        shown = [r for r in c["comparisons"]
                 if "p" in r and (eta in r["comparison"] or r["comparison"].endswith("fixed"))]
        detail = "; ".join(
            f"{_short(r['comparison'].split(',')[0])}: {_means(r)}, "
            f"{r['p']:.2f} [{r['p_low']:.2f}, {r['p_high']:.2f}]" for r in shown)
        rows.append([c["sentence"], _claims_counts(c), detail])
    n = len(e.get("train_seeds") or [])
    return markdown(["the paper's claim (§5)", f"{env}: verdict ({n} training seeds, "
                     f"{e.get('preset') or 'preset not recorded'} preset)",
                     f"at {eta.replace('η ', 'η = ')} (fixed: its own function): means, "
                     "P(X > Y) [95 % CI]"], rows)


MAZE_IQL_SETTINGS = {"maze-umaze-iql-settings-64": "maze-umaze-iql-settings-64.json",
                     "maze-umaze-iql-settings-64-long": "maze-umaze-iql-settings-64-long.json",
                     "maze-umaze-iql-settings-256": "maze-umaze-iql-settings-256.json",
                     "maze-umaze-iql-settings-256-20k": "maze-umaze-iql-settings-256-20k.json",
                     "maze-umaze-iql-settings-256-ln": "maze-umaze-iql-settings-256-ln.json"}


def multihost_overhead(read) -> str:
    """1 process against 2 (jax.distributed) on one machine: medians (best) of the repeats."""
    src = str(RESULTS / "multihost_overhead.json")
    doc = read(src)
    sweep = _field(doc, "eval_sweep", where=src)
    repeats = _field(doc, "repeats", where=src)
    rows = []
    for work, label in (("eval", f"eval.py: {sweep['episodes']} episodes of ≤ {sweep['max_steps']} steps"),
                        ("train", "train.py: tiny preset, seeds 0,1")):
        for n in ("1", "2"):
            summary = _field(doc, work, n, "summary", where=src)
            cell = lambda k: (f"{summary[k]['median']:.1f} ({summary[k]['best']:.1f})"  # noqa: E731
                              if k in summary else "–")
            rows.append([label, n, repeats, cell("wall_s"), cell("cpu_s"), cell("compile_s"), cell("run_s")])
    return markdown(["workload", "processes", "repeats", "job wall s", "job CPU s (all processes)",
                     "compile s (process 0)", "sweep run s (process 0)"], rows)


def multihost_params(read) -> str:
    """Seed 0's ORDER parameters trained vmapped with seed 1 (1 process) and alone (2 processes)."""
    src = str(RESULTS / "multihost_overhead.json")
    d = _field(read(src), "train_seed0_order_params", where=src)
    return markdown(["seed 0's ORDER policy, 1 process (seeds 0,1 vmapped) vs 2 processes (seed 0 alone)",
                     "params.msgpack bytes equal", "parameter arrays equal", "largest absolute difference"],
                    [["tiny preset, 40 updates per phase", "yes" if d["bytes_equal"] else "no",
                      f"{d['leaves_equal']} of {d['leaves']}", f"{d['max_abs_difference']:.2g}"]])


CORRUPT_FILE = "corrupt-hopper-quick.json"
NOISE_AWARE_FILE = "corrupt-noise-aware-hopper-quick.json"
# Under the corruption scenarios every factor is observed: the raw fills act alike, and ORDER
# acts as its oracle does on the corrupted readings (docs/EVAL.md, "Beyond masks").
CORRUPT_LABELS = {"oracle": "ORDER's oracle, clean state", "iql_oracle": "IQL oracle, clean state",
                  "order": "ORDER: h(Φ(õ))", "iql_fz": "IQL on õ (= IQL_FZ = IQL_FA)",
                  "order_noise_aware": "ORDER, noise-aware proxy",
                  "iql_r": "IQL_R on õ (recurrent)", "iql_r_norew": "IQL_R w/o r_{t−1} on õ",
                  "order-iql_fz": "ORDER − IQL, seed-paired",
                  "order-iql_r": "ORDER − IQL_R, seed-paired",
                  "order-iql_r_norew": "ORDER − IQL_R w/o r_{t−1}, seed-paired",
                  "order_noise_aware-order": "noise-aware − plain ORDER, seed-paired"}


def _corrupt_label(name: str) -> str:
    """CORRUPT_LABELS, and the gated noise-aware ORDERs (`order_gate<G>`) and their pairs."""
    if name in CORRUPT_LABELS:
        return CORRUPT_LABELS[name]
    m = re.fullmatch(r"order_gate([0-9.]+)(-order)?", name)
    if m:
        return (f"gate {m.group(1)} − plain ORDER, seed-paired" if m.group(2)
                else f"ORDER, noise-aware proxy, gate {m.group(1)}")
    return name


def _corruption_table(read, name: str, sym: str = "s", pairs: Sequence[str] | None = None) -> str:
    """Methods (and seed-paired differences: all, or those named in `pairs`) × strengths
    (`sym` s, or η for mask scenarios) per scenario of a corruption_study file."""
    src = str(RESULTS / name)
    d = read(src)
    methods = _field(d, "methods", where=src)
    strengths = _field(d, "ratios", where=src)
    E = len(strengths)
    shown = {k: p for k, p in d["paired"].items() if pairs is None or k in pairs}

    def cells(mean, se, i):
        return [f"{mean[i][j]:.1f}" if se is None else _pm(mean[i][j], se[i][j]) for j in range(E)]

    rows = [["clean", _corrupt_label(m), _pm(c["score_mean"][0][0], c["score_se"][0][0])]
            + [""] * (E - 1) for m, c in methods.items() if c["full_state"]]
    for i, scen in enumerate(_field(d, "scenarios", where=src)):
        rows += [[scen, _corrupt_label(m)] + cells(c["score_mean"], c["score_se"], i)
                 for m, c in methods.items() if not c["full_state"]]
        rows += [[scen, _corrupt_label(k)] + cells(p["mean"], p["se"], i) for k, p in shown.items()]
    return markdown(["scenario", "method"] + [f"{sym}={s:g}" for s in strengths], rows)


def corrupt_hopper_quick(read) -> str:
    return _corruption_table(read, CORRUPT_FILE)


def corrupt_noise_aware(read) -> str:
    return _corruption_table(read, NOISE_AWARE_FILE)


GATE_FILE = "corrupt-noise-aware-gate-hopper-quick.json"
CORRUPT_WALKER2D = "corrupt-walker2d-quick.json"
CORRUPT_HOPPER_IQL_R = "corrupt-hopper-quick-seeds34.json"


def corrupt_noise_aware_gate(read) -> str:
    """The gated noise-aware ORDER beside plain ORDER and the ungated variant; the pairs are
    each gate against plain ORDER."""
    return _corruption_table(read, GATE_FILE, pairs=("order_gate0.6-order", "order_gate0.9-order"))


PROFILE_FILES = ("profile_phases_quick.json", "profile_phases_paper.json")


def corrupt_walker2d_quick(read) -> str:
    """walker2d: the oracles, ORDER, raw IQL, the noise-aware proxy and its 0.9 gate, with every
    seed-paired difference the study computed."""
    return _corruption_table(read, CORRUPT_WALKER2D)


def corrupt_hopper_iql_r(read) -> str:
    """hopper's training seeds 3 and 4, the run that has IQL_R: every method, ORDER paired with
    raw IQL and both IQL_R variants."""
    return _corruption_table(read, CORRUPT_HOPPER_IQL_R)


def profile_phases(read) -> str:
    """benchmarks/profile_phases.py per preset and phase: rates, the sampler's and the update's
    share of a step, XLA's counts and the share of the matmul peak measured in the same run."""
    rows = []
    for name in PROFILE_FILES:
        src = str(RESULTS / name)
        d = read(src)
        peak = _field(d, "peak", "gflops", where=src)
        for r in _field(d, "rows", where=src):
            hours = r["phase_steps"] / r["updates_per_s"] / 3600
            rows.append([r["preset"], r["phase"], f"{r['updates_per_s']:.1f}", f"{r['ms_per_update']['step']:.2f}",
                         f"{r['sample_share']:.0%}", f"{r['update_share']:.0%}", f"{r['mflop_per_update']:,.0f}",
                         f"{r['gflops']:.1f} of {peak:.0f}", f"{r['share_of_peak']:.0%}",
                         f"{r['phase_steps']:,} = {hours:.2f} h"])
    return markdown(["preset", "phase", "updates/s", "ms per update", "sampler alone", "update alone",
                     "XLA MFLOP per update", "GFLOP/s of peak", "share", "steps = hours at this rate"], rows)


PROFILE_ADAM_FILES = ("profile_phases_quick_adam.json", "profile_phases_paper_adam.json")


def profile_adam(read) -> str:
    """benchmarks/profile_phases.py's Adam-alone program beside the step it is part of."""
    rows = []
    for name in PROFILE_ADAM_FILES:
        src = str(RESULTS / name)
        for r in _field(read(src), "rows", where=src):
            ms = r["ms_per_update"]
            rows.append([r["preset"], r["phase"], f"{r['parameters']:,}", f"{ms['step']:.2f}",
                         f"{ms['update']:.2f}", f"{ms['adam']:.3f}", f"{r['adam_share']:.1%}"])
    return markdown(["preset", "phase", "parameters with an optimiser", "ms per step", "update alone",
                     "Adam alone", "Adam's share of the step"], rows)


FLOOR_FILE = "profile_phases_paper_floor.json"


def phase_floor(read) -> str:
    """benchmarks/profile_phases.py's full FLOP count (loops counted by trip count) and each
    phase's floor: its steps at 100 % of the measured float32 peak."""
    src = str(RESULTS / FLOOR_FILE)
    data = read(src)
    peak = _field(_field(data, "peak", where=src), "gflops", where=src)
    rows = [[r["phase"], f"{r['phase_steps']:,}", f"{r['mflop_per_update']:,.0f}",
             f"{r['mflop_per_update_loops_counted']:,.0f}", f"{r['updates_per_s']:.1f}",
             f"{r['share_of_peak_loops_counted']:.0%}", f"{r['projected_h']:.2f}", f"{r['floor_h']:.2f}"]
            for r in _field(data, "rows", where=src)]
    total = [sum(r[k] for r in data["rows"]) for k in ("projected_h", "floor_h")]
    rows.append(["**all four**", "", "", "", "", "", f"**{total[0]:.2f}**", f"**{total[1]:.2f}**"])
    return markdown(["phase", "steps", "XLA MFLOP per update (loop bodies once)",
                     "MFLOP per update, every loop step counted", "updates/s",
                     f"of the {peak:.0f} GFLOP/s peak", "hours at this rate", "floor: hours at the peak"], rows)


PAPER_SEEDS_FILES = ("bench_paper_seeds1.json", "bench_paper_seeds3.json")


def paper_seeds(read) -> str:
    """benchmarks/bench_paper.py alone and with --seeds 3: updates per second (summed over the
    seeds trained together) and the projected hours per seed of the paper preset, by phase."""
    runs = []
    for name in PAPER_SEEDS_FILES:
        src = str(RESULTS / name)
        rows = [r for r in _field(read(src), "rows", where=src) if r["preset"] == "paper"]
        n = round(rows[0]["projected_s"] * rows[0]["updates_per_s"] / rows[0]["steps"])   # seeds
        runs.append((n, {r["phase"]: r for r in rows}))
    (n1, one), (n3, many) = runs
    out = []
    for phase in one:
        a, b = one[phase], many[phase]
        out.append([phase, f"{a['updates_per_s']:.1f}", f"{b['updates_per_s']:.1f}",
                    f"{a['projected_s'] / n1 / 3600:.2f}", f"{b['projected_s'] / n3 / 3600:.2f}"])
    out.append(["**all four**", "", "",
                *(f"**{sum(r['projected_s'] for r in run.values()) / n / 3600:.2f}**" for n, run in runs)])
    return markdown(["phase", f"updates/s, {n1} seed", f"updates/s summed over {n3} seeds vmapped",
                     f"hours per seed, {n1} seed", f"hours per seed, {n3} seeds"], out)


LEVERS_FILE = "training_levers.json"


def training_levers(read) -> str:
    """benchmarks/training_levers.py: each form's time beside the project's, interleaved."""
    src = str(RESULTS / LEVERS_FILE)
    rows = [[r["group"], r["preset"], r["shape"], f"`{r['form']}`", f"{r['ms_median']:.2f} ({r['ms_best']:.2f})",
             f"{r['speedup_median']:.2f} ({r['speedup_best']:.2f})", "yes" if r["bitwise_equal"] else "no",
             f"{r['max_rel_diff']:.1e}"] for r in _field(read(src), "rows", where=src)]
    return markdown(["gradient / output", "preset", "shape", "form", "ms per call, median (best)",
                     "speed-up over `today`, median (best)", "same bits", "largest difference / largest entry"],
                    rows)


TABLES: dict[str, Table] = {
    "eval-default-sweep": Table("docs/EVAL.md", (str(RESULTS / "eval_default_sweep_hopper_quick.json"),),
                                eval_default_sweep),
    "eval-quickstart-sweep": Table("docs/EVAL.md", (QUICKSTART,), eval_quickstart_sweep),
    "eval-compile-ahead": Table("docs/EVAL.md", (COMPILE_AHEAD,), eval_compile_ahead),
    "eval-compile-settings": Table("docs/EVAL.md", (COMPILE_SETTINGS,), eval_compile_settings),
    "bench-eval": Table("docs/EVAL.md", (str(RESULTS / "bench_eval.json"),), bench_eval),
    "profile-phases": Table("docs/BENCHMARKS.md", tuple(str(RESULTS / n) for n in PROFILE_FILES), profile_phases),
    "training-levers": Table("docs/BENCHMARKS.md", (str(RESULTS / LEVERS_FILE),), training_levers),
    "paper-seeds": Table("docs/BENCHMARKS.md", tuple(str(RESULTS / n) for n in PAPER_SEEDS_FILES), paper_seeds),
    "phase-floor": Table("docs/BENCHMARKS.md", (str(RESULTS / FLOOR_FILE),), phase_floor),
    "profile-adam": Table("docs/BENCHMARKS.md", tuple(str(RESULTS / n) for n in PROFILE_ADAM_FILES), profile_adam),
    "datasets-d4rl-size": Table("docs/DATASETS.md", tuple(str(RESULTS / n) for n in D4RL_SIZE_FILES),
                                datasets_d4rl_size),
    "datasets-halfcheetah-medium": Table("docs/DATASETS.md", (str(RESULTS / "datasets-halfcheetah-medium.json"),),
                                         datasets_halfcheetah_medium),
    "datasets-embedded": Table("docs/DATASETS.md",
                               (str(RESULTS / "datasets-embedded-hopper-medium.json"),), datasets_embedded),
    "shipped-scores": Table("docs/DATASETS.md", tuple(str(RESULTS / n) for n in SCORE_FILES),
                            shipped_scores),
    "physics-fidelity": Table("docs/ENVS.md", (str(RESULTS / "physics_fidelity_hopper.json"),),
                              physics_fidelity),
    "deviations-vq": Table("docs/RESULTS.md", (str(RESULTS / "deviations-vq-hopper-quick.json"),),
                           deviations_vq),
    "deviations-scores": Table("docs/RESULTS.md",
                               tuple(str(RESULTS / n) for _, n, _ in DEVIATION_SCORE_RUNS),
                               deviations_scores),
    "readme-quickstart": Table("README.md", (README_QUICKSTART,), readme_quickstart),
    "deviations-positions-rerun": Table("docs/RESULTS.md", (str(RESULTS / POSITIONS_RERUN_FILE),),
                                        deviations_positions_rerun),
    "deviations-head-rerun": Table("docs/RESULTS.md",
                                   (str(RESULTS / RERUN_FILE), *(str(RESULTS / f) for _, f, _ in HEAD_RERUN_VARIANTS)),
                                   deviations_head_rerun),
    "deviations-rerun": Table("docs/RESULTS.md", (str(RESULTS / RERUN_FILE),), deviations_rerun),
    "deviations-head-budget": Table("docs/RESULTS.md", tuple(sorted({str(RESULTS / n) for _, n, _ in HEAD_BUDGET_RUNS})),
                                    deviations_head_budget),
    "readme-headline": Table("README.md", tuple(str(RESULTS / n) for _, n, _ in DEVIATION_SCORE_RUNS),
                             deviations_scores),
    "deviations-head": Table("docs/RESULTS.md", tuple(str(RESULTS / n) for _, n, _ in HEAD_VARIANT_RUNS),
                             deviations_head),
    "maze-references": Table("docs/ENVS.md", (str(RESULTS / "maze-references.json"),), maze_references),
    "maze-datasets": Table("docs/DATASETS.md", tuple(str(RESULTS / f) for f in MAZE_DATASET_STATS),
                           maze_datasets),
    "maze-umaze-quick": Table("docs/RESULTS.md", (str(RESULTS / "maze-umaze-quick.json"),), maze_umaze_quick),
    "maze-umaze-quick-defaults": Table("docs/RESULTS.md", (str(RESULTS / "maze-umaze-quick-defaults.json"),),
                                       maze_umaze_quick_defaults),
    **{name: Table("docs/RESULTS.md", (str(RESULTS / f),),
                   lambda read, f=f: _reproduce_table(read, str(RESULTS / f), MAZE_ETAS))
       for name, f in MAZE_QUICK_LN.items()},
    **{f"{name}-stats": Table("docs/RESULTS.md", (str(RESULTS / f),),
                              lambda read, f=f: _seed_stats_table(read, str(RESULTS / f), STATS_CELLS))
       for name, f in MAZE_QUICK_LN.items()},
    **reproduce_tables("maze-umaze-quick-ln-iqlr-seeds34", MAZE_UMAZE_IQLR_34, etas=MAZE_ETAS),
    **reproduce_tables("maze-medium-quick-ln-iqlr-seeds34", MAZE_MEDIUM_IQLR_34, etas=MAZE_ETAS),
    "repro-halfcheetah-medium-quick": Table("docs/RESULTS.md", (str(RESULTS / "repro-halfcheetah-medium-quick.json"),),
                                            repro_halfcheetah_medium_quick),
    **reproduce_tables("repro-hopper-medium-quick", REPRO_HOPPER),
    **reproduce_tables("repro-hopper-medium-quick-5seeds", REPRO_HOPPER_5),
    **reproduce_tables("repro-hopper-medium-quick-ablations-5seeds", REPRO_HOPPER_ABLATIONS),
    "repro-hopper-medium-quick-ablations-5seeds-codebook": Table(
        "docs/RESULTS.md", (str(RESULTS / REPRO_HOPPER_ABLATIONS),),
        lambda read: codebook_table(read, str(RESULTS / REPRO_HOPPER_ABLATIONS))),
    **{f"alignment-hopper-quick-{scen}-5seeds": Table("docs/RESULTS.md", (str(RESULTS / f),),
                                               lambda read, f=f: alignment_table(read, str(RESULTS / f)))
       for scen, f in ALIGNMENT_HOPPER.items()},
    **reproduce_tables("repro-hopper-medium-quick-iqlrf-5seeds", REPRO_HOPPER_IQLRF_5),
    **reproduce_tables("repro-walker2d-medium-quick", REPRO_WALKER2D),
    **reproduce_tables("repro-walker2d-medium-quick-5seeds", REPRO_WALKER2D_5),
    **reproduce_tables("repro-walker2d-medium-quick-std-5seeds", REPRO_WALKER2D_STD_5),
    **reproduce_tables("repro-walker2d-medium-quick-std-iqlrf-5seeds", REPRO_WALKER2D_STD_IQLRF_5),
    **reproduce_tables("repro-walker2d-medium-quick-100k", REPRO_WALKER2D_100K),
    **reproduce_tables("repro-halfcheetah-medium-quick-5seeds", REPRO_HALFCHEETAH_5),
    **reproduce_tables("repro-halfcheetah-medium-quick-iqlr-5seeds", REPRO_HALFCHEETAH_IQLR_5),
    **reproduce_tables("repro-halfcheetah-medium-quick-100k-std", REPRO_HALFCHEETAH_100K_STD),
    "repro-halfcheetah-medium-quick-stats": Table("docs/RESULTS.md",
                                                  (str(RESULTS / "repro-halfcheetah-medium-quick.json"),),
                                                  repro_halfcheetah_medium_quick_stats),
    **{name: Table("docs/RESULTS.md", (str(RESULTS / f),), _maze_iql_settings(str(RESULTS / f)))
       for name, f in MAZE_IQL_SETTINGS.items()},
    **{name: Table("docs/RESULTS.md", (str(RESULTS / f),), _iql_curve(str(RESULTS / f)))
       for name, f in IQL_CURVES.items()},
    **{name: Table("docs/RESULTS.md", tuple(str(RESULTS / f) for f in files.values()),
                   _input_curves({k: str(RESULTS / f) for k, f in files.items()}))
       for name, files in INPUT_CURVES.items()},
    "readme-claims-hopper": Table("README.md", (str(RESULTS / CLAIMS_FILE),), readme_claims),
    "claims-quick": Table("docs/RESULTS.md", (str(RESULTS / CLAIMS_FILE),), claims_matrix),
    "claims-quick-comparisons": Table("docs/RESULTS.md", (str(RESULTS / CLAIMS_FILE),), claims_comparisons),
    "claims-quick-walker2d-std": Table(
        "docs/RESULTS.md", (str(RESULTS / CLAIMS_WALKER2D_STD),),
        lambda read: claims_comparisons(read, str(RESULTS / CLAIMS_WALKER2D_STD))),
    "claims-quick-100k": Table("docs/RESULTS.md", (str(RESULTS / CLAIMS_100K),),
                               lambda read: claims_matrix(read, str(RESULTS / CLAIMS_100K))),
    "maze-planner-score": Table("docs/RESULTS.md", (str(RESULTS / "maze-score-umaze-expert.json"),),
                                maze_planner_score),
    "multihost-overhead": Table("docs/SCALING.md", (str(RESULTS / "multihost_overhead.json"),),
                                multihost_overhead),
    "multihost-params": Table("docs/SCALING.md", (str(RESULTS / "multihost_overhead.json"),),
                              multihost_params),
    "corrupt-hopper-quick": Table("docs/RESULTS.md", (str(RESULTS / CORRUPT_FILE),), corrupt_hopper_quick),
    "corrupt-noise-aware-gate": Table("docs/RESULTS.md", (str(RESULTS / GATE_FILE),), corrupt_noise_aware_gate),
    "corrupt-noise-aware": Table("docs/RESULTS.md", (str(RESULTS / NOISE_AWARE_FILE),), corrupt_noise_aware),
    "corrupt-hopper-quick-seeds34": Table("docs/RESULTS.md", (str(RESULTS / CORRUPT_HOPPER_IQL_R),),
                                          corrupt_hopper_iql_r),
    "corrupt-walker2d-quick": Table("docs/RESULTS.md", (str(RESULTS / CORRUPT_WALKER2D),), corrupt_walker2d_quick),
}


# --- reading, checking and writing ------------------------------------------------------------

def reader(root: Path) -> Callable[[str], dict]:
    def read(rel: str) -> dict:
        path = root / rel
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            raise ReportError(f"{path}: result file not found") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ReportError(f"{path}: not valid JSON ({e})") from None
    return read


def render(name: str, root: Path = ROOT) -> str:
    try:
        return TABLES[name].render(reader(root))
    except (KeyError, IndexError, TypeError, ValueError) as e:
        if isinstance(e, ReportError):
            raise
        raise ReportError(f"table {name!r} from {', '.join(TABLES[name].sources)}: "
                          f"unexpected content ({type(e).__name__}: {e})") from None


def _block(name: str) -> re.Pattern:
    return re.compile(rf"(<!-- report:{re.escape(name)} -->)\n(.*?)\n?(<!-- /report:{re.escape(name)} -->)",
                      re.S)


def placed(name: str, root: Path = ROOT) -> str | None:
    """The table as it stands in its document, or None where its markers are absent."""
    m = _block(name).search((root / TABLES[name].doc).read_text())
    return m.group(2) if m else None


def replace_in(text: str, name: str, table: str) -> str:
    return _block(name).sub(lambda m: f"{m.group(1)}\n{table}\n{m.group(3)}", text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m order_jax.experiments.report",
                                description="Regenerates the docs' tables from docs/results/.")
    p.add_argument("names", nargs="*", metavar="NAME", help=f"tables (default: all): {', '.join(TABLES)}")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--check", action="store_true",
                   help="exit 1 if a table in docs/ differs from what its files give")
    g.add_argument("--write", action="store_true", help="rewrite the marked tables in docs/")
    p.add_argument("--root", type=Path, default=ROOT, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    unknown = [n for n in a.names if n not in TABLES]
    if unknown:
        p.error(f"NAME: unknown table(s) {unknown}; expected names among {list(TABLES)}")
    names = a.names or list(TABLES)
    try:
        tables = {n: render(n, a.root) for n in names}
    except ReportError as e:
        print(f"report: {e}", file=sys.stderr)
        return 2
    if a.write:
        from order_jax import atomic

        for doc in sorted({TABLES[n].doc for n in names}):
            path = a.root / doc
            text = new = path.read_text()
            for n in names:
                if TABLES[n].doc == doc:
                    if placed(n, a.root) is None:
                        print(f"{doc}: no markers for table {n!r}; not written", file=sys.stderr)
                    new = replace_in(new, n, tables[n])
            if new != text:
                atomic.write_text(path, new)
                print(f"wrote {doc}")
        return 0
    if a.check:
        bad = 0
        for n in names:
            have = placed(n, a.root)
            if have != tables[n]:
                bad += 1
                why = "markers missing" if have is None else "differs from its result files"
                print(f"{TABLES[n].doc}: table {n!r} {why} ({', '.join(TABLES[n].sources)})")
        print(f"{len(names) - bad} of {len(names)} tables match their result files")
        return 1 if bad else 0
    for n in names:
        print(f"<!-- report:{n} --> {TABLES[n].doc}, from {', '.join(TABLES[n].sources)}\n{tables[n]}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

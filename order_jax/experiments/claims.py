"""The paper's qualitative claims (§5) judged on `reproduce` result files, one verdict per claim
and environment, with the comparisons behind it.

    python -m order_jax.experiments.claims hopper=repro-hopper.json halfcheetah=... \\
        [--alignment hopper=alignment.json ...] [--codebook hopper=repro-k.json ...] \\
        [--etas 0.3,0.5,0.7] --json OUT.json

A claim is a set of comparisons "X beats Y" between two cells (a method under a scenario at a
missing ratio η, or on the fixed observation function), each judged by the probability of
improvement P(X > Y) over training seeds and its 95 % bootstrap interval (rliable's
definitions, `order_jax.experiments.stats`): **for** when the interval lies above ½, **against**
when it lies below ½, **unresolved** otherwise; a comparison whose cell the file lacks is
**not measured** and does not count. A claim then

- **holds** where every comparison is for;
- **does not hold** where some are against and none for;
- is **mixed** where some are for and some against;
- is **unresolved** where none is against and not all are for;
- is **not measured** where the file lacks the methods or cells it compares.

One claim compares a method with itself under two scenarios (`order_degrades_more_under_
reduction`): there the cells share their training seeds, so it is paired: the share of seeds
whose dynamic-missing score is above their reduction score, with its bootstrap interval.

The claims (the η of each comparison: `--etas`, those the file has):

- `order_best_dynamic`: under dynamic missing ORDER beats each baseline (IQL_FZ, IQL_FA,
  IQL_R and IQL_R without r_{t−1}, those the file has) at every η.
- `fa_ge_fz_dynamic`: under dynamic missing IQL_FA beats IQL_FZ at every η (the paper's
  FA ≥ FZ; equal scores count as not for).
- `r_worst_dynamic`: under dynamic missing IQL_R (the paper's, reading r_{t−1}) is beaten by
  ORDER, IQL_FZ and IQL_FA at every η.
- `r_good_fixed`: on the fixed observation function IQL_R beats both fills (and so does
  IQL_R-fixed, trained on that function, where the file has it); where the two fills score the
  same seed by seed (a factor hidden from the start has no last value), they are one
  comparison.
- `order_degrades_more_under_reduction`: ORDER under dynamic missing beats ORDER under factor
  reduction at the same η (paired by training seed).
- `discrete_aligns_better` (Figure 6a): the discrete proxy's masked-factor representation is
  closer to the true one than the continuous and the raw-state proxies', at every η: each
  variant's normalised MSE per training seed (`experiments.alignment`'s "nmse_per_seed", one
  scale for the three), lower is better, so X beats Y where X's error is below Y's. Judged
  from an alignment file given with `--alignment ENV=FILE`; not measured without one.
- `saturates_above_40_codes` (Figure 6d): on a `reproduce` file with a codebook sweep
  (`codebook_size_of`; the ENV=FILE one, or another given with `--codebook ENV=FILE`, whose
  training seeds the claim's entry then records), ORDER with K = 40 codes beats each smaller
  K, and no larger K is credibly above K = 40, under both scenarios at every η. A plateau cannot be shown by a test
  of difference, so a larger K's comparison is one-sided: **against** the claim when
  P(K > 40 beats K = 40)'s interval lies above ½, **for** it otherwise (no credible gain;
  with few seeds that is weak evidence, and the rising part carries the claim's weight).
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from order_jax import atomic
from order_jax.experiments import reproduce, stats
from order_jax.revision import command_line, git_revision

DEFAULT_ETAS = (0.3, 0.5, 0.7)
BASELINES = ("iql_fz", "iql_fa", "iql_r", "iql_r_norew")

#: claim name -> the sentence of the paper's §5 it tests
CLAIMS = {
    "order_best_dynamic": "ORDER is the best under dynamic missing",
    "fa_ge_fz_dynamic": "IQL_FA ≥ IQL_FZ under dynamic missing",
    "r_worst_dynamic": "IQL_R is the worst under dynamic missing",
    "r_good_fixed": "IQL_R does well under one fixed observation function",
    "order_degrades_more_under_reduction":
        "ORDER degrades more under factor reduction than under dynamic missing",
    "discrete_aligns_better": "discrete proxies align better than continuous and raw ones",
    "saturates_above_40_codes": "performance saturates above ~40 codes",
}
#: the codebook size the paper's saturation claim is about
SATURATION_K = 40
#: the proxies discrete_aligns_better compares the discrete one with (alignment's variants)
ALIGNMENT_OTHERS = ("continuous", "raw")


def _cell(results: dict, method: str, scenario: str, eta: float | None) -> list[float] | None:
    """Per-training-seed scores of a cell, seeds in order; None where the file lacks it.
    scenario 'fixed' reads the fixed observation function (eta ignored)."""
    if scenario == "fixed":
        curve = (results.get("fixed") or {}).get("methods", {}).get(method)
        i, j = 0, 0
    else:
        curve = results.get("methods", {}).get(method)
        if curve is None or scenario not in curve["scenarios"] or eta not in curve["ratios"]:
            return None
        i, j = curve["scenarios"].index(scenario), curve["ratios"].index(eta)
    if curve is None:
        return None
    per_seed = curve["per_seed_mean"]
    return [float(per_seed[k][i][j]) for k in sorted(per_seed, key=int)]


def compare(x: Sequence[float], y: Sequence[float], **kw) -> dict:
    """P(X > Y) over seeds (every seed of X against every seed of Y) with its interval, the two
    means, and the judgement."""
    p = stats.probability_of_improvement_ci(x, y, **kw)
    return _judged(p, x, y)


def compare_paired(x: Sequence[float], y: Sequence[float], **kw) -> dict:
    """For two cells of the same training seeds (X[i] and Y[i] from seed i): the share of
    seeds with X above Y (ties count ½) and its bootstrap interval over seeds."""
    if len(x) != len(y):
        raise ValueError(f"compare_paired: {len(x)} seeds against {len(y)}; expected the same seeds")
    wins = [1.0 if a > b else 0.5 if a == b else 0.0 for a, b in zip(x, y)]
    p = stats.stratified_bootstrap_ci(wins, stats.aggregate_mean, **kw)
    return {**_judged(p, x, y), "paired": True}


def compare_not_above(x: Sequence[float], y: Sequence[float], **kw) -> dict:
    """One-sided: X is *not* credibly above Y. P(X > Y) as `compare`, judged against where its
    interval lies above ½ and for otherwise (no credible gain of X over Y)."""
    p = stats.probability_of_improvement_ci(x, y, **kw)
    return {**_judged(p, x, y), "judged": "against" if p.low > 0.5 else "for", "one_sided": True}


def compare_lower(x: Sequence[float], y: Sequence[float], **kw) -> dict:
    """X beats Y where X is *lower* (an error): P(X < Y) over seeds, judged as `compare`; the
    means are X's and Y's own."""
    p = stats.probability_of_improvement_ci([-v for v in x], [-v for v in y], **kw)
    return {**_judged(p, x, y), "lower_is_better": True}


def _judged(p, x, y) -> dict:
    judged = "for" if p.low > 0.5 else "against" if p.high < 0.5 else "unresolved"
    return {"p": p.estimate, "p_low": p.low, "p_high": p.high,
            "x_mean": sum(x) / len(x), "y_mean": sum(y) / len(y), "n_x": len(x), "n_y": len(y),
            "judged": judged}


def verdict(judgements: Sequence[str]) -> str:
    """The claim's verdict from its comparisons' judgements (module docstring); comparisons
    whose cells a file lacks ("not measured") do not count."""
    judgements = [j for j in judgements if j != "not measured"]
    if not judgements:
        return "not measured"
    n_for, n_against = judgements.count("for"), judgements.count("against")
    if n_against and n_for:
        return "mixed"
    if n_against:
        return "does not hold"
    return "holds" if n_for == len(judgements) else "unresolved"


def _same_fills(results: dict) -> bool:
    """Whether IQL_FZ and IQL_FA score the same seed by seed on the fixed function (a factor
    hidden from the start has no last value to carry, so the two fills act alike)."""
    a, b = _cell(results, "iql_fz", "fixed", None), _cell(results, "iql_fa", "fixed", None)
    return a is not None and a == b


def _pairs(results: dict, claim: str, etas: Sequence[float]):
    """(label, X cell, Y cell, how) of each comparison of `claim` among the methods the file
    has, `how` one of COMPARE's keys; a cell the file lacks (an η, a scenario) is judged "not
    measured" later."""
    methods = results.get("methods", {})
    if claim == "order_best_dynamic":
        if "order" not in methods:
            return []
        return [(f"order > {m}, dynamic η {e:g}", ("order", "dynamic", e), (m, "dynamic", e), "x > y")
                for e in etas for m in BASELINES if m in methods]
    if claim == "fa_ge_fz_dynamic":
        if "iql_fa" not in methods or "iql_fz" not in methods:
            return []
        return [(f"iql_fa > iql_fz, dynamic η {e:g}", ("iql_fa", "dynamic", e),
                 ("iql_fz", "dynamic", e), "x > y") for e in etas]
    if claim == "r_worst_dynamic":
        if "iql_r" not in methods:
            return []
        return [(f"{m} > iql_r, dynamic η {e:g}", (m, "dynamic", e), ("iql_r", "dynamic", e), "x > y")
                for e in etas for m in ("order", "iql_fz", "iql_fa") if m in methods]
    if claim == "r_good_fixed":
        fixed = (results.get("fixed") or {}).get("methods", {})
        # identical fills are one piece of evidence, not two
        fills = (("iql_fz = iql_fa", "iql_fz"),) if _same_fills(results) else \
            tuple((m, m) for m in ("iql_fz", "iql_fa") if m in fixed)
        return [(f"{r} > {label}, fixed", (r, "fixed", None), (m, "fixed", None), "x > y")
                for r in ("iql_r", "iql_r_fixed") if r in fixed for label, m in fills]
    if claim == "order_degrades_more_under_reduction":
        if "order" not in methods:
            return []
        return [(f"order dynamic > order reduction, η {e:g} (paired by seed)",
                 ("order", "dynamic", e), ("order", "reduction", e), "paired") for e in etas]
    if claim == "saturates_above_40_codes":
        by_k = {int(k): m for m, k in (results.get("codebook_size_of") or {}).items() if m in methods}
        if SATURATION_K not in by_k or len(by_k) < 2:
            return []
        ref = by_k[SATURATION_K]
        out = []
        for scen in ("dynamic", "reduction"):
            for e in etas:
                for k in sorted(by_k):
                    if k < SATURATION_K:
                        out.append((f"K={SATURATION_K} > K={k}, {scen} η {e:g}", (ref, scen, e),
                                    (by_k[k], scen, e), "x > y"))
                    elif k > SATURATION_K:
                        out.append((f"K={k} not above K={SATURATION_K}, {scen} η {e:g}",
                                    (by_k[k], scen, e), (ref, scen, e), "x not above y"))
        return out
    return []


COMPARE = {"x > y": compare, "paired": compare_paired, "x not above y": compare_not_above,
           "x below y": compare_lower}


def _alignment_pairs(alignment: dict, etas: Sequence[float]):
    """discrete_aligns_better's comparisons on an alignment file: (label, X, Y) per-seed
    normalised MSEs of the discrete proxy and of each other variant at each η; None where the
    file lacks the variant or the η."""
    variants = alignment.get("variants", {})
    if "discrete" not in variants:
        return []
    scen = alignment.get("scenario", "dynamic")

    def per_seed(v, e):
        c = variants.get(v)
        if c is None or e not in c["ratios"]:
            return None
        j = c["ratios"].index(e)
        return [float(c["nmse_per_seed"][s][j]) for s in sorted(c["nmse_per_seed"], key=int)]

    return [(f"discrete < {o} (normalised MSE), {scen} η {e:g}", per_seed("discrete", e), per_seed(o, e))
            for e in etas for o in ALIGNMENT_OTHERS]


def judge(results: dict, claim: str, etas: Sequence[float] = DEFAULT_ETAS,
          alignment: dict | None = None, sweep: dict | None = None, **kw) -> dict:
    """One claim on one `reproduce` result dict (for discrete_aligns_better an alignment file's
    dict, for saturates_above_40_codes `sweep`, a reproduce dict with the codebook sweep, where
    given): its verdict and every comparison."""
    if claim not in CLAIMS:
        raise ValueError(f"claim: unknown {claim!r}; expected one of {', '.join(CLAIMS)}")
    if claim == "saturates_above_40_codes" and sweep is not None:
        results = sweep
    if claim == "discrete_aligns_better":
        cells = [(label, x, y, "x below y") for label, x, y in _alignment_pairs(alignment or {}, etas)]
    else:
        cells = [(label, _cell(results, *xc), _cell(results, *yc), how)
                 for label, xc, yc, how in _pairs(results, claim, etas)]
    rows = []
    for label, x, y, how in cells:
        if x is None or y is None:
            rows.append({"comparison": label, "judged": "not measured"})
            continue
        rows.append({"comparison": label, **COMPARE[how](x, y, **kw)})
    return {"claim": claim, "sentence": CLAIMS[claim],
            "verdict": verdict([r["judged"] for r in rows]), "comparisons": rows}


def _parse_files(items: Sequence[str], what: str = "files",
                 kind: str = "a reproduce results.json") -> list[tuple[str, str]]:
    out = []
    for it in items:
        env, sep, path = it.partition("=")
        if not sep or not env or not path:
            raise ValueError(f"{what}: expected ENV=FILE ({kind}), got {it!r}")
        out.append((env, path))
    return out


def _read_results(path: str) -> dict:
    """A reproduce results file with the fields the claims read."""
    return reproduce.read_results(path, ("ratios", "scenarios", "per_seed_mean"), ("per_seed_mean",))


def _side_files(items: Sequence[str], flag: str, kind: str, reader, envs) -> dict:
    """{env: (path, contents)} of a repeatable `flag` ENV=FILE, each env named once and among
    `envs` (those with a result file)."""
    parsed = _parse_files(items, flag, kind)
    out = {env: (path, reader(path)) for env, path in parsed}
    if len(out) != len(parsed):
        raise ValueError(f"{flag}: name each environment once")
    stray = sorted(set(out) - set(envs))
    if stray:
        raise ValueError(f"{flag}: {', '.join(stray)} has no result file among {', '.join(envs)}")
    return out


def _sourced(judged: dict, claim: str, align, sweep) -> dict:
    """A judged claim with the file it was judged from, where that is not ENV's own (`align`,
    `sweep`: that env's (path, contents) or None)."""
    if claim == "discrete_aligns_better" and align:
        return {**judged, "from_file": align[0].rsplit("/", 1)[-1]}
    if claim == "saturates_above_40_codes" and sweep:
        return {**judged, "from_file": sweep[0].rsplit("/", 1)[-1],
                "train_seeds": sweep[1].get("train_seeds")}
    return judged


def read_alignment(path: str) -> dict:
    """An `experiments.alignment` file (its alignment.json), checked for what the claim reads:
    "variants" -> {variant: {"ratios": [η], "nmse_per_seed": {seed: [per η]}}}."""
    return check_alignment(reproduce.read_json(path), path)


def check_alignment(d, path: str) -> dict:
    """`read_alignment`'s checks on contents already read from `path`; returns them."""
    variants = d.get("variants") if isinstance(d, dict) else None
    if not isinstance(variants, dict) or "discrete" not in variants:
        raise ValueError(f"{path}: variants: expected an alignment file's variants with 'discrete' "
                         "(python -m order_jax.experiments.alignment RUN_DIR writes it)")
    for v, c in variants.items():
        n = len(c.get("ratios") or []) if isinstance(c, dict) else 0
        per = c.get("nmse_per_seed") if isinstance(c, dict) else None
        if not n or not isinstance(per, dict) or not per or any(
                not isinstance(r, list) or len(r) != n for r in per.values()):
            raise ValueError(f"{path}: variants.{v}: expected 'ratios' and 'nmse_per_seed' "
                             f"(per training seed, one value per ratio)")
    return d


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m order_jax.experiments.claims",
                                description="The paper's §5 claims judged on reproduce result files.")
    p.add_argument("files", nargs="+", metavar="ENV=FILE")
    p.add_argument("--alignment", action="append", default=[], metavar="ENV=FILE",
                   help="an alignment file (experiments.alignment's alignment.json) for ENV, "
                        "for discrete_aligns_better; repeatable")
    p.add_argument("--codebook", action="append", default=[], metavar="ENV=FILE",
                   help="a reproduce results file with a codebook sweep for ENV, for "
                        "saturates_above_40_codes (default: ENV's own file); repeatable")
    p.add_argument("--etas", default=",".join(f"{e:g}" for e in DEFAULT_ETAS),
                   help="missing ratios of the dynamic / reduction comparisons")
    p.add_argument("--json", required=True, help="the claims file (written atomically)")
    a = p.parse_args(argv)
    try:
        etas = tuple(float(e) for e in a.etas.split(","))
    except ValueError:
        p.error(f"--etas: expected comma-separated numbers, got {a.etas!r}")
    try:
        files = _parse_files(a.files)
        read = {env: _read_results(path) for env, path in files}
        if len(read) != len(files):
            raise ValueError("files: name each environment once")
        align = _side_files(a.alignment, "--alignment", "an alignment.json", read_alignment, read)
        sweeps = _side_files(a.codebook, "--codebook", "a reproduce results.json", _read_results, read)
        for path, sweep in sweeps.values():
            if len(sweep.get("codebook_size_of") or {}) < 2:
                raise ValueError(f"{path}: codebook_size_of: expected a codebook sweep (reproduce "
                                 "--codebook-sizes with two or more sizes)")
        have = {e for d in read.values() for c in d["methods"].values() for e in c["ratios"]}
        absent = [e for e in etas if e not in have]
        if absent:
            raise ValueError(f"--etas: {', '.join(f'{e:g}' for e in absent)} in no file's ratios "
                             f"(they have {', '.join(f'{e:g}' for e in sorted(have))})")
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = {"command": command_line("python -m order_jax.experiments.claims", argv),
           "git_revision": git_revision(), "etas": list(etas),
           "rule": "P(X > Y) over training seeds, 95 % bootstrap interval: for above 1/2, "
                   "against below 1/2 (order_jax.experiments.claims)",
           # a list, in the order given (the file is written with sorted keys)
           "envs": [{"env": env, "file": path.rsplit("/", 1)[-1],
                     "train_seeds": read[env].get("train_seeds"), "preset": read[env].get("preset"),
                     "iql_updates": reproduce.recorded_iql_updates(read[env]),
                     "claims": [_sourced(judge(read[env], c, etas, align.get(env, (None, None))[1],
                                               sweeps.get(env, (None, None))[1]),
                                         c, align.get(env), sweeps.get(env)) for c in CLAIMS]}
                    for env, path in files]}
    atomic.write_json(a.json, out, indent=1)
    for e in out["envs"]:
        for c in e["claims"]:
            print(f"{e['env']:>14}  {c['claim']:<38} {c['verdict']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

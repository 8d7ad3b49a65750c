"""The paper's qualitative claims (§5) judged on `reproduce` result files, one verdict per claim
and environment, with the comparisons behind it.

    python -m order_jax.experiments.claims hopper=repro-hopper.json halfcheetah=... \\
        [--etas 0.3,0.5,0.7] --json OUT.json

A claim is a set of comparisons "X beats Y" between two cells (a method under a scenario at a
missing ratio η, or on the fixed observation function), each judged by the probability of
improvement P(X > Y) over training seeds and its 95 % bootstrap interval (rliable's
definitions, `order_jax.experiments.stats`): **for** when the interval lies above ½, **against**
when it lies below ½, **unresolved** otherwise. A claim then

- **holds** where every comparison is for;
- **does not hold** where some are against and none for;
- is **mixed** where some are for and some against;
- is **unresolved** where none is against and not all are for;
- is **not measured** where the file lacks the methods or cells it compares.

The claims (the η of each comparison: `--etas`, those the file has):

- `order_best_dynamic`: under dynamic missing ORDER beats each baseline (IQL_FZ, IQL_FA,
  IQL_R and IQL_R without r_{t−1}, those the file has) at every η.
- `fa_ge_fz_dynamic`: under dynamic missing IQL_FA beats IQL_FZ at every η (the paper's
  FA ≥ FZ; equal scores count as not for).
- `r_worst_dynamic`: under dynamic missing IQL_R (the paper's, reading r_{t−1}) is beaten by
  ORDER, IQL_FZ and IQL_FA at every η.
- `r_good_fixed`: on the fixed observation function IQL_R beats both fills (and so does
  IQL_R-fixed, trained on that function, where the file has it).
- `order_degrades_more_under_reduction`: ORDER under dynamic missing beats ORDER under factor
  reduction at the same η (the same training seeds, different masks).
- `discrete_aligns_better`, `saturates_above_40_codes`: the alignment figure and the codebook
  sweep; judged from their own files, not from a `reproduce` file (not measured here).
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
NOT_FROM_REPRODUCE = ("discrete_aligns_better", "saturates_above_40_codes")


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
    """P(X > Y) over seeds with its interval, the two means, and the judgement."""
    p = stats.probability_of_improvement_ci(x, y, **kw)
    judged = "for" if p.low > 0.5 else "against" if p.high < 0.5 else "unresolved"
    return {"p": p.estimate, "p_low": p.low, "p_high": p.high,
            "x_mean": sum(x) / len(x), "y_mean": sum(y) / len(y), "n_x": len(x), "n_y": len(y),
            "judged": judged}


def verdict(judgements: Sequence[str]) -> str:
    """The claim's verdict from its comparisons' judgements (module docstring)."""
    if not judgements:
        return "not measured"
    n_for, n_against = judgements.count("for"), judgements.count("against")
    if n_against and n_for:
        return "mixed"
    if n_against:
        return "does not hold"
    return "holds" if n_for == len(judgements) else "unresolved"


def _pairs(results: dict, claim: str, etas: Sequence[float]):
    """(label, X cell, Y cell) of each comparison of `claim` the file can make."""
    methods = results.get("methods", {})
    file_etas = [e for e in etas if "order" in methods and e in methods["order"]["ratios"]]
    if claim == "order_best_dynamic":
        return [(f"order > {m}, dynamic η {e:g}", ("order", "dynamic", e), (m, "dynamic", e))
                for e in file_etas for m in BASELINES if m in methods]
    if claim == "fa_ge_fz_dynamic":
        return [(f"iql_fa > iql_fz, dynamic η {e:g}", ("iql_fa", "dynamic", e), ("iql_fz", "dynamic", e))
                for e in file_etas if "iql_fa" in methods and "iql_fz" in methods]
    if claim == "r_worst_dynamic":
        if "iql_r" not in methods:
            return []
        return [(f"{m} > iql_r, dynamic η {e:g}", (m, "dynamic", e), ("iql_r", "dynamic", e))
                for e in file_etas for m in ("order", "iql_fz", "iql_fa") if m in methods]
    if claim == "r_good_fixed":
        fixed = (results.get("fixed") or {}).get("methods", {})
        return [(f"{r} > {m}, fixed", (r, "fixed", None), (m, "fixed", None))
                for r in ("iql_r", "iql_r_fixed") if r in fixed
                for m in ("iql_fz", "iql_fa") if m in fixed]
    if claim == "order_degrades_more_under_reduction":
        return [(f"order dynamic > order reduction, η {e:g}", ("order", "dynamic", e),
                 ("order", "reduction", e)) for e in file_etas]
    return []


def judge(results: dict, claim: str, etas: Sequence[float] = DEFAULT_ETAS, **kw) -> dict:
    """One claim on one `reproduce` result dict: its verdict and every comparison."""
    if claim not in CLAIMS:
        raise ValueError(f"claim: unknown {claim!r}; expected one of {', '.join(CLAIMS)}")
    rows = []
    for label, xc, yc in _pairs(results, claim, etas):
        x, y = _cell(results, *xc), _cell(results, *yc)
        if x is None or y is None:
            continue
        rows.append({"comparison": label, **compare(x, y, **kw)})
    return {"claim": claim, "sentence": CLAIMS[claim],
            "verdict": verdict([r["judged"] for r in rows]), "comparisons": rows}


def _parse_files(items: Sequence[str]) -> list[tuple[str, str]]:
    out = []
    for it in items:
        env, sep, path = it.partition("=")
        if not sep or not env or not path:
            raise ValueError(f"files: expected ENV=FILE (a reproduce results.json), got {it!r}")
        out.append((env, path))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m order_jax.experiments.claims",
                                description="The paper's §5 claims judged on reproduce result files.")
    p.add_argument("files", nargs="+", metavar="ENV=FILE")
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
        read = {env: reproduce.read_results(path, ("ratios", "scenarios", "per_seed_mean"))
                for env, path in files}
        if len(read) != len(files):
            raise ValueError("files: name each environment once")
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
                     "claims": [judge(read[env], c, etas) for c in CLAIMS]} for env, path in files]}
    atomic.write_json(a.json, out, indent=1)
    for e in out["envs"]:
        for c in e["claims"]:
            print(f"{e['env']:>14}  {c['claim']:<38} {c['verdict']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

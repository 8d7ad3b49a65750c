"""The corruption study's result file: eval.py sweeps of several training seeds, summarised.

    python -m order_jax.experiments.corruption_study [TAG=]EVAL.json [...] --out FILE
        [--note TEXT]

Each EVAL.json is one `eval.py RUN_DIR --scenarios noise,bias,stale,delay,stuck ...` output for
one training seed's policies (the same sweep in each: scenarios, strengths, evaluation seeds,
episodes); a seed may come in several files (e.g. methods added to its run later), as long as
no method repeats. `TAG=EVAL.json` names that file's methods `<method>_<TAG>` (e.g. the noise-aware
proxy's `order` as `order_noise_aware`, beside the plain run's `order`). Per method, a
training seed's score in a cell is the mean over its episodes; the
file holds the mean over training seeds ± the standard error over training seeds (over the
episodes when there is one), each seed's means, and for each pair of methods named in PAIRS
the seed-paired difference (same training seed, same episodes). It records the eval commands,
their backends and wall times, the git revision that summarised them and `--note` (e.g. the
machine's load), small enough to commit under docs/results/ (no per-episode returns). In
the recorded commands the run directory is written RUN_DIR and any other absolute path by its
file name (`portable_command`), so the file names no path of the machine it ran on.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from order_jax import atomic
from order_jax.revision import git_revision

# (a, b): the difference a − b per training seed, where the study has both; IQL_FZ stands for
# every raw-state fill, which act alike when every factor is observed; the recurrent IQL_R
# variants read the same corrupted history ORDER's proxy does. Every tagged ORDER
# (`order_<TAG>`, e.g. the noise-aware proxy, or it with a gate) is also paired with the
# plain `order` (`pairs`).
PAIRS = (("order", "iql_fz"), ("order", "iql_r"), ("order", "iql_r_norew"))
SWEEP_FIELDS = ("env", "scenarios", "ratios", "seeds", "episodes", "episode_length", "corruption_scale")


def portable_command(command: str | None) -> str | None:
    """eval.py's command with its RUN_DIR argument as 'RUN_DIR' and other absolute paths cut
    to their file names."""
    if not command:
        return command
    out, run_seen = [], False
    for tok in command.split():
        if not run_seen and not tok.startswith("-") and not tok.endswith(".py"):
            out.append("RUN_DIR")
            run_seen = True
        else:
            out.append(Path(tok).name if tok.startswith("/") else tok)
    return " ".join(out)


def _mean_se(values: list[float], within_se: float | None) -> tuple[float, float]:
    """Mean of per-seed values; s.e. over them (n > 1) or the one seed's own s.e."""
    n = len(values)
    mean = sum(values) / n
    if n == 1:
        return mean, float(within_se or 0.0)
    var = sum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var / n)


def _grid(per_seed: dict, se_one=None) -> tuple[list, list]:
    """{seed: [S][E]} -> (mean [S][E], se [S][E]) over seeds."""
    seeds = sorted(per_seed)
    S, E = len(per_seed[seeds[0]]), len(per_seed[seeds[0]][0])
    out = [[_mean_se([per_seed[s][i][j] for s in seeds], se_one[i][j] if se_one else None)
            for j in range(E)] for i in range(S)]
    return [[c[0] for c in row] for row in out], [[c[1] for c in row] for row in out]


def pairs(tags) -> list[tuple[str, str]]:
    """PAIRS, then (order_<tag>, order) for each tag in the order given."""
    return list(PAIRS) + [(f"order_{t}", "order") for t in tags]


def summarise(docs: list[tuple[str, dict]], tags=None) -> dict:
    """[(file, eval.py JSON)] of one training seed each -> the study's summary dict; tags[k]
    (or None) suffixes the k-th file's method names. ValueError naming the file when sweeps
    differ or a (method, training seed) repeats."""
    tags = tags or [None] * len(docs)
    first_file, first = docs[0]
    per_method: dict = {}
    evals = []
    for (name, d), tag in zip(docs, tags):
        for f in SWEEP_FIELDS:
            if d.get(f) != first.get(f):
                raise ValueError(f"{name}: field {f!r} is {d.get(f)!r}, but {first_file} has "
                                 f"{first.get(f)!r} (every file must hold the same sweep)")
        seeds = {m["spec"].get("train_seed") for m in d["methods"].values()}
        if len(seeds) != 1 or None in seeds:
            raise ValueError(f"{name}: field 'methods.*.spec.train_seed': expected one training "
                             f"seed for every method, got {sorted(map(str, seeds))}")
        seed = seeds.pop()
        evals.append({"file": Path(name).name, "tag": tag, "command": portable_command(d.get("command")),
                      "backend": d.get("backend"),
                      "train_seed": seed, "total_wall_s": d.get("total_wall_s")})
        for m0, r in d["methods"].items():
            m = m0 if tag is None else f"{m0}_{tag}"
            entry = per_method.setdefault(m, {"per_seed_mean": {}, "full_state": bool(
                r["spec"].get("full_state", r["spec"].get("fill") == "none")), "se": r["score_se"]})
            if str(seed) in entry["per_seed_mean"]:
                raise ValueError(f"{name}: training seed {seed} of {m!r} given twice")
            entry["per_seed_mean"][str(seed)] = r["score_mean"]
    methods = {}
    for m, e in per_method.items():
        mean, se = _grid(e["per_seed_mean"], e["se"])
        methods[m] = {"score_mean": mean, "score_se": se, "per_seed_mean": e["per_seed_mean"],
                      "se_over": "training seeds" if len(e["per_seed_mean"]) > 1 else "episodes",
                      "full_state": e["full_state"]}
    paired = {}
    for a, b in pairs([t for t in dict.fromkeys(tags) if t is not None]):
        if a in methods and b in methods:
            common = sorted(set(methods[a]["per_seed_mean"]) & set(methods[b]["per_seed_mean"]))
            if not common:      # trained on other seeds: nothing to pair
                continue
            diff = {s: [[x - y for x, y in zip(ra, rb)] for ra, rb in
                         zip(methods[a]["per_seed_mean"][s], methods[b]["per_seed_mean"][s])]
                    for s in common}
            mean, se = _grid(diff) if len(common) > 1 else (diff[common[0]], None)
            paired[f"{a}-{b}"] = {"mean": mean, "se": se, "train_seeds": common}
    return {**{f: first.get(f) for f in SWEEP_FIELDS},
            "train_seeds": sorted({e["train_seed"] for e in evals}),
            "corruption_scale_source": first.get("corruption_scale_source"), "evals": evals,
            "methods": methods, "paired": paired}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m order_jax.experiments.corruption_study",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="+", metavar="EVAL.json", help="eval.py outputs, one per training seed")
    p.add_argument("--out", required=True, help="the summary JSON to write")
    p.add_argument("--note", default=None, help="free text stored with it (e.g. the load)")
    a = p.parse_args(argv)
    docs, tags = [], []
    for arg in a.files:
        tag, f = arg.split("=", 1) if "=" in arg else (None, arg)
        tags.append(tag)
        try:
            docs.append((f, json.loads(Path(f).read_text())))
        except (OSError, json.JSONDecodeError) as e:
            print(f"corruption_study: error: {f}: {e}", file=sys.stderr)
            return 2
    try:
        out = summarise(docs, tags)
    except (ValueError, KeyError) as e:
        print(f"corruption_study: error: {e}", file=sys.stderr)
        return 2
    args = [t.split("=", 1)[0] + "=" + Path(t.split("=", 1)[1]).name if "=/" in t
            else Path(t).name if t.startswith("/") else t for t in (argv if argv is not None else sys.argv[1:])]
    out["command"] = "python -m order_jax.experiments.corruption_study " + " ".join(args)
    out["revision"] = git_revision()
    out["note"] = a.note
    atomic.write_text(Path(a.out), json.dumps(out, indent=1))
    print(f"wrote {a.out}: {len(out['methods'])} methods, training seeds {out['train_seeds']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Joins `reproduce` result files of the same comparison trained on disjoint training seeds.

    python -m order_jax.experiments.merge_seeds A.json B.json [...] --out MERGED.json

Why: a comparison grows seed by seed (three training seeds in one call, two more in a later one,
on another machine), and the paper's protocol is five. Every statistic of a reproduce file is a
function of its per-seed means (`per_seed_mean`: each training seed's mean over its episodes),
so the merged file recomputes them from the union of those: the mean and standard error over
training seeds (`reproduce.mean_se_over_seeds`, as `reproduce.aggregate` computes them) and
`seed_stats` (`reproduce.seed_statistics`).

The files must describe the same experiment, or the union is not a sample of one thing: the same
env, preset, dataset (its name, and its sha256 where the files record `dataset_fingerprint`, as
reproduce does), the raw-state IQL's input (`raw_input`; "raw" where a file does not record it),
the IQL budget (`iql_updates`; the preset's where a file does not record it),
codebook sizes, and per method the same missing ratios, scenarios, episodes
per seed and episode length; the same fixed observation function (mask, episodes per seed).
Their training seeds must not overlap. A method missing from some file is left out of the merged
one and listed in `dropped_methods` (a curve over fewer seeds than the file's `train_seeds`
would be read as the five-seed number). Each source's revision, command and note are kept under
`sources`. Any mismatch is a one-line error naming the file and the field, exit 2, nothing written.

`experiments.alignment` files (Figure 6a's alignment.json: "variants") are joined the same way:
the same scenario, windows and window length, per variant the same method, measure and ratios;
each variant's `per_seed` / `nmse_per_seed` joined over disjoint training seeds and its means
and standard errors over seeds recomputed by `alignment.mean_se_over_seeds`, as `alignment`
computes them. Every call of
`alignment` draws its windows and masks from the same fixed key, so on the same data the seeds
of two files saw the same windows.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

from order_jax import atomic
from order_jax.experiments import alignment, reproduce
from order_jax.revision import command_line, git_revision

#: top-level fields that must agree between the files
SAME_TOP = ("env", "preset", "dataset", "default_codebook_size", "codebook_size_of")
#: per-curve fields that must agree (the sweep each seed was evaluated with)
SAME_CURVE = ("ratios", "scenarios", "episodes_per_seed", "episode_length")
#: fixed-function fields that must agree
SAME_FIXED = ("mask", "hidden_share", "hidden_factors", "episodes_per_seed")


def merge_curves(curves: Sequence[dict]) -> dict:
    """One curve from curves over disjoint training seeds: per_seed_mean joined, then mean and
    s.e. over all training seeds and seed_stats recomputed from it (one seed: s.e. over its
    episodes is not recoverable from the means, so a merged curve needs two seeds or more)."""
    import numpy as np

    per_seed = {}
    for c in curves:
        twice = sorted(set(per_seed) & set(c["per_seed_mean"]), key=int)
        if twice:
            raise ValueError(f"per_seed_mean: training seed(s) {', '.join(twice)} in two curves")
        per_seed.update(c["per_seed_mean"])
    if len(per_seed) < 2:
        raise ValueError("per_seed_mean: need two training seeds or more")
    keys = sorted(per_seed, key=int)
    try:
        means = np.stack([np.asarray(per_seed[k], dtype=np.float64) for k in keys])   # [n, S, E]
    except (TypeError, ValueError) as e:
        raise ValueError(f"per_seed_mean: expected a [scenario][η] grid of numbers per seed, "
                         f"all of one shape ({e})") from None
    first = curves[0]
    mean, se = reproduce.mean_se_over_seeds(means)
    out = {"ratios": list(first["ratios"]), "scenarios": list(first["scenarios"]),
           "score_mean": mean.tolist(), "score_se": se.tolist(),
           "per_seed_mean": {k: per_seed[k] for k in keys}, "se_over": "training seeds",
           "episodes_per_seed": first["episodes_per_seed"], "episode_length": first["episode_length"],
           "eval_wall_s": float(sum(c.get("eval_wall_s", 0.0) for c in curves))}
    out["seed_stats"] = reproduce.seed_statistics(out)
    return out


def _check_same(paths, values, where: str) -> None:
    for path, v in zip(paths[1:], values[1:]):
        if v != values[0]:
            raise ValueError(f"{path}: {where} is {v!r}, {paths[0]} has {values[0]!r}; "
                             "expected the same experiment")


def _merge_methods(paths, groups: Sequence[dict], where: str) -> tuple[dict, dict]:
    """{method: merged curve} over the methods every group has, and {method: [paths having it]}
    for the others."""
    common = [m for m in groups[0] if all(m in g for g in groups)]
    dropped = {m: [p for p, g in zip(paths, groups) if m in g]
               for m in sorted({m for g in groups for m in g} - set(common))}
    merged = {}
    for m in common:
        for field in SAME_CURVE:
            _check_same(paths, [g[m].get(field) for g in groups], f"{where}.{m}.{field}")
        try:
            merged[m] = merge_curves([g[m] for g in groups])
        except ValueError as e:
            raise ValueError(f"{', '.join(paths)}: {where}.{m}.{e}") from None
    return merged, dropped


def _check_seeds(path: str, group: dict, seeds, where: str) -> None:
    for name, curve in group.items():
        have = sorted(int(k) for k in curve["per_seed_mean"])
        if have != sorted(seeds):
            raise ValueError(f"{path}: {where}.{name}.per_seed_mean has seeds {have}, train_seeds "
                             f"{sorted(seeds)}; expected the same")


def _source_name(path: str) -> str:
    """The file's name, with its folder's when it is a run's results.json (two runs' files
    would otherwise read alike)."""
    p = Path(path)
    return f"{p.parent.name}/{p.name}" if p.name == "results.json" and p.parent.name else p.name


def merge(paths: Sequence[str], argv: Sequence[str] = (), contents: Sequence | None = None) -> dict:
    """The merged results dict of the reproduce files at `paths` (ValueError on a mismatch);
    `contents`: the files already read (reproduce.read_json), else they are read here."""
    if len(paths) < 2:
        raise ValueError("files: give two result files or more")
    contents = [reproduce.read_json(p) for p in paths] if contents is None else contents
    files = [reproduce.check_results(d, p, ("ratios", "scenarios", "per_seed_mean", "episodes_per_seed",
                                            "episode_length"), ("per_seed_mean",))
             for p, d in zip(paths, contents)]
    for field in SAME_TOP:
        _check_same(paths, [f.get(field) for f in files], field)
    # the raw-state IQL's input (TrainConfig.raw_input); a file from before the field was
    # recorded trained on raw states
    _check_same(paths, [f.get("raw_input", "raw") for f in files], "raw_input")
    # the IQL budget (--iql-updates; the preset's where a file does not record it)
    budgets = [reproduce.recorded_iql_updates(f) for f in files]
    _check_same(paths, budgets, "iql_updates")
    # The data's own hash, where recorded (reproduce writes it; older files lack it): one dataset
    # name can hold other data on another machine.
    known = [(p, f["dataset_fingerprint"]) for p, f in zip(paths, files) if f.get("dataset_fingerprint")]
    for p, fp in known[1:]:
        if fp.get("sha256") != known[0][1].get("sha256"):
            raise ValueError(f"{p}: dataset_fingerprint.sha256 is {fp.get('sha256')!r}, {known[0][0]} has "
                             f"{known[0][1].get('sha256')!r}; expected the same data")
    seen: dict[int, str] = {}
    for p, f in zip(paths, files):
        seeds = f.get("train_seeds")
        if not isinstance(seeds, list) or not seeds:
            raise ValueError(f"{p}: field 'train_seeds' missing or empty; expected a list of seeds")
        for s in seeds:
            if s in seen:
                raise ValueError(f"{p}: training seed {s} is also in {seen[s]}; expected disjoint seeds")
            seen[s] = p
        _check_seeds(p, f["methods"], seeds, "methods")
        _check_seeds(p, (f.get("fixed") or {}).get("methods") or {}, seeds, "fixed.methods")
    methods, dropped = _merge_methods(paths, [f["methods"] for f in files], "methods")
    out = {k: files[0][k] for k in SAME_TOP}
    out.update(raw_input=files[0].get("raw_input", "raw"), iql_updates=budgets[0],
               train_seeds=sorted(seen), methods=methods,
               command=command_line("python -m order_jax.experiments.merge_seeds", argv),
               git_revision=git_revision(),
               **({"dataset_fingerprint": known[0][1]} if known else {}),
               sources=[{"file": _source_name(p), "train_seeds": f["train_seeds"],
                         **{k: f[k] for k in ("git_revision", "command", "note", "wall_seconds",
                                               "train_chunk_seconds")
                            if k in f}} for p, f in zip(paths, files)])
    fixed = [f.get("fixed") for f in files]
    if any(x is not None for x in fixed):
        if any(x is None for x in fixed):
            raise ValueError(f"{paths[fixed.index(None)]}: no fixed observation function, "
                             "another file has one; expected the same experiment")
        for field in SAME_FIXED:
            _check_same(paths, [x.get(field) for x in fixed], f"fixed.{field}")
        fixed_methods, fixed_dropped = _merge_methods(paths, [x.get("methods") or {} for x in fixed],
                                                      "fixed.methods")
        out["fixed"] = {k: fixed[0][k] for k in SAME_FIXED if k in fixed[0]}
        out["fixed"]["methods"] = fixed_methods
        dropped.update({f"fixed.{m}": v for m, v in fixed_dropped.items()})
    if dropped:
        out["dropped_methods"] = dropped
    return out


#: alignment-file fields that must agree, at the top and per variant
SAME_ALIGNMENT = ("scenario", "window", "windows")
SAME_VARIANT = ("method", "name", "ratios")


def merge_alignment(paths: Sequence[str], files: Sequence[dict], argv: Sequence[str] = ()) -> dict:
    """The merged alignment dict of the alignment files at `paths` (ValueError on a mismatch)."""
    for field in SAME_ALIGNMENT:
        _check_same(paths, [f.get(field) for f in files], field)
    _check_same(paths, [sorted(f["variants"]) for f in files], "variants")
    variants, seen, file_seeds = {}, {}, {}
    for name in files[0]["variants"]:
        group = [f["variants"][name] for f in files]
        for field in SAME_VARIANT:
            _check_same(paths, [g.get(field) for g in group], f"variants.{name}.{field}")
        joined = {"per_seed": {}, "nmse_per_seed": {}}
        for p, g in zip(paths, group):
            mine = sorted(g.get("per_seed", {}))
            if mine != sorted(g.get("nmse_per_seed", {})) or mine != file_seeds.setdefault(p, mine):
                raise ValueError(f"{p}: variants.{name}: per_seed and nmse_per_seed name other seeds "
                                 "than this file's other variants; expected one set of seeds")
            for k in g["per_seed"]:
                if k in seen and seen[k] != p:
                    raise ValueError(f"{p}: training seed {k} is also in {seen[k]}; expected disjoint seeds")
                seen[k] = p
                for field in joined:
                    v = g[field][k]
                    if not isinstance(v, list) or len(v) != len(g["ratios"]):
                        raise ValueError(f"{p}: variants.{name}.{field}.{k}: expected one number per ratio")
                    joined[field][k] = v
        if len(joined["per_seed"]) < 2:
            raise ValueError(f"{', '.join(paths)}: variants.{name}.per_seed: need two training seeds or more")
        keys = sorted(joined["per_seed"], key=int)
        measure, measure_se = alignment.mean_se_over_seeds([joined["per_seed"][k] for k in keys])
        nmse, nmse_se = alignment.mean_se_over_seeds([joined["nmse_per_seed"][k] for k in keys])
        variants[name] = {**{k: group[0][k] for k in SAME_VARIANT}, "measure": measure,
                          "measure_se": measure_se, "nmse": nmse, "nmse_se": nmse_se,
                          "per_seed": {k: joined["per_seed"][k] for k in keys},
                          "nmse_per_seed": {k: joined["nmse_per_seed"][k] for k in keys}}
    return {"command": command_line("python -m order_jax.experiments.merge_seeds", argv),
            "git_revision": git_revision(), **{k: files[0][k] for k in SAME_ALIGNMENT},
            "variants": variants,
            "sources": [{"file": _source_name(p), **{k: f[k] for k in ("git_revision", "command", "revision_note")
                                                     if k in f}} for p, f in zip(paths, files)]}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python -m order_jax.experiments.merge_seeds",
                                description="Joins reproduce result files trained on disjoint "
                                            "training seeds into one.")
    p.add_argument("files", nargs="+", metavar="FILE",
                   help="reproduce results.json files, or alignment.json files")
    p.add_argument("--out", required=True, help="the merged file (written atomically)")
    a = p.parse_args(argv)
    try:
        if len(a.files) < 2:
            raise ValueError("files: give two result files or more")
        raw = [reproduce.read_json(f) for f in a.files]   # each file read once
        kinds = ["alignment" if isinstance(d, dict) and "variants" in d else "reproduce" for d in raw]
        if len(set(kinds)) > 1:
            raise ValueError(f"{a.files[kinds.index(kinds[-1])]}: a {kinds[-1]} file, {a.files[0]} is "
                             f"a {kinds[0]} file; expected files of one kind")
        if kinds[0] == "alignment":
            merged = merge_alignment(a.files, raw, argv)
            atomic.write_text(a.out, json.dumps(merged, indent=1))
            seeds = sorted(next(iter(merged["variants"].values()))["per_seed"], key=int)
            print(f"wrote {a.out}: {len(merged['variants'])} alignment variants over "
                  f"{len(seeds)} training seeds [{', '.join(seeds)}]")
            return 0
        merged = merge(a.files, argv, raw)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    # in the sources' order (methods as reproduce lists them), not sorted
    atomic.write_text(a.out, json.dumps(merged, indent=1))
    n = len(merged["train_seeds"])
    print(f"wrote {a.out}: {len(merged['methods'])} methods over {n} training seeds "
          f"{merged['train_seeds']}" + (f"; dropped (not in every file): "
                                        f"{', '.join(merged['dropped_methods'])}"
                                        if "dropped_methods" in merged else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())

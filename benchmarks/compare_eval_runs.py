#!/usr/bin/env python
"""Compare two eval.py result files cell by cell (e.g. --backend mjx vs --backend native).

For every method in both files and every (scenario, η): the two mean normalised scores, their
difference and its standard error (the cells hold the same episodes — same start states, masks
and policy keys — so the per-episode differences are paired), and |diff| / s.e.; plus each
file's wall time and per-method run time. Writes a small JSON summary with --out.

    python benchmarks/compare_eval_runs.py A.json B.json [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from order_jax import atomic  # noqa: E402


def compare(a: dict, b: dict) -> dict:
    cells = []
    for m in a["methods"]:
        if m not in b["methods"]:
            continue
        sa, sb = np.asarray(a["methods"][m]["scores"]), np.asarray(b["methods"][m]["scores"])
        if sa.shape != sb.shape:
            raise ValueError(f"method {m}: score shapes differ {sa.shape} vs {sb.shape}")
        full = bool(a["methods"][m]["timings"].get("full_state"))
        for i, scen in enumerate(a["scenarios"]):
            for j, eta in enumerate(a["ratios"]):
                if full and (i, j) != (0, 0):
                    continue               # an oracle's cells are copies of its η = 0 cell
                d = (sa[i, j] - sb[i, j]).ravel()
                se = float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else float("nan")
                cells.append({"method": m, "scenario": "full state" if full else scen,
                              "eta": 0.0 if full else eta, "a": float(sa[i, j].mean()),
                              "b": float(sb[i, j].mean()), "diff": float(d.mean()), "diff_se": se,
                              "z": float(d.mean() / se) if se > 0 else float("nan")})
    return {"cells": cells,
            "wall_s": {"a": a.get("total_wall_s"), "b": b.get("total_wall_s")},
            "run_s": {"a": {m: r["timings"]["run_s"] for m, r in a["methods"].items()},
                      "b": {m: r["timings"]["run_s"] for m, r in b["methods"].items()}}}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    try:
        a, b = (json.loads(Path(f).read_text()) for f in (args.a, args.b))
    except (OSError, json.JSONDecodeError) as e:
        print(f"compare_eval_runs.py: error: {e}", file=sys.stderr)
        return 2
    res = compare(a, b)
    print(f"{'method':<12} {'scenario':<11} {'η':>4} {'A':>7} {'B':>7} {'A−B':>7} {'s.e.':>6} {'|z|':>5}")
    for c in res["cells"]:
        print(f"{c['method']:<12} {c['scenario']:<11} {c['eta']:>4g} {c['a']:>7.1f} {c['b']:>7.1f} "
              f"{c['diff']:>7.2f} {c['diff_se']:>6.2f} {abs(c['z']):>5.1f}")
    z = np.array([abs(c["z"]) for c in res["cells"] if math.isfinite(c["z"])])
    if z.size:
        print(f"{z.size} cells: |z| median {np.median(z):.2f}, share > 2: {np.mean(z > 2):.0%}, "
              f"max {z.max():.1f}")
        res["summary"] = {"cells": int(z.size), "median_abs_z": float(np.median(z)),
                          "share_abs_z_gt_2": float(np.mean(z > 2)), "max_abs_z": float(z.max())}
    print(f"wall: A {res['wall_s']['a']:.1f} s, B {res['wall_s']['b']:.1f} s")
    if args.out:
        res["command"] = "python benchmarks/compare_eval_runs.py " + " ".join(argv if argv is not None else sys.argv[1:])
        atomic.write_text(Path(args.out), json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

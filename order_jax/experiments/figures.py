"""The paper's figures redrawn from committed `reproduce` result files, one set per file.

    python -m order_jax.experiments.figures docs/results/repro-hopper-medium-quick.json ... \\
        --out docs/figures

For each FILE (a `reproduce` results.json, e.g. one copied under docs/results/) it writes
`OUT/<file stem>-fig4_5.png` (Figures 4 and 5: score against η under dynamic missing and
factor reduction, one line per method), `-fig6bc.png` where the file has the continuous or
raw-state ablation, and `-fig6d.png` where it has a codebook-size sweep, with the methods under
the names a reader knows (`plots.METHOD_LABELS`). Every file is read and its fields checked
before anything is drawn, so a file that fails the checks (unreadable, not JSON, a field
missing) leaves OUT as it was; each PNG is written atomically.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence


def main(argv: Sequence[str] | None = None) -> int:
    from order_jax.experiments import reproduce

    p = argparse.ArgumentParser(prog="python -m order_jax.experiments.figures",
                                description="Figures 4, 5 and 6b-d redrawn from reproduce result files.")
    p.add_argument("files", nargs="+", metavar="FILE")
    p.add_argument("--out", required=True, help="folder for the PNGs (created)")
    a = p.parse_args(argv)
    try:
        read = [(Path(f).stem, reproduce.read_results(f)) for f in a.files]
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    stems = [s for s, _ in read]
    if len(set(stems)) != len(stems):
        print("error: files: two files share a name; their figures would overwrite each other",
              file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for stem, d in read:
        for path in reproduce.write_figures(d, out, d["env"], prefix=f"{stem}-"):
            print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())

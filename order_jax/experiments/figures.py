"""The paper's figures redrawn from committed result files, one set per file.

    python -m order_jax.experiments.figures docs/results/repro-hopper-medium-quick.json ... \\
        --out docs/figures

For each FILE, by what it holds:
- a `reproduce` results.json (e.g. one copied under docs/results/): `OUT/<file stem>-fig4_5.png`
  (Figures 4 and 5: score against η under dynamic missing and factor reduction, one line per
  method), `-fig6bc.png` where the file has the continuous or raw-state ablation, and
  `-fig6d.png` where it has a codebook-size sweep, with the methods under the names a reader
  knows (`plots.METHOD_LABELS`);
- an `experiments.alignment` alignment.json: `OUT/<file stem>-fig6a_measure.png` (Figure 6a's
  numeric measure against η);
- an `experiments.alignment --tsne` tsne.json: `OUT/<file stem>-fig6a_tsne.png` (the t-SNE
  panels, from the points the file holds).
Every file is read and its fields checked before anything is drawn, so a file that fails the
checks (unreadable, not JSON, a field missing) leaves OUT as it was; each PNG is written
atomically.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence


def read(path: str) -> tuple[str, dict]:
    """(kind, contents) of one FILE: "tsne" (a "panels" field), "alignment" (a "variants"
    field) or "reproduce"; read once and checked as its reader checks it (a one-line ValueError
    naming the file)."""
    from order_jax.experiments import alignment, claims, reproduce

    d = reproduce.read_json(path)
    if isinstance(d, dict) and "panels" in d:
        return "tsne", alignment.check_tsne(d, path)
    if isinstance(d, dict) and "variants" in d:
        claims.check_alignment(d, path)
        for v, c in d["variants"].items():
            if not {"measure", "nmse"} <= set(c):
                raise ValueError(f"{path}: variants.{v}: expected 'measure' and 'nmse' (the figure's two panels)")
        return "alignment", d
    return "reproduce", reproduce.check_results(d, path)


def draw(kind: str, d: dict, out: Path, stem: str) -> list[Path]:
    """The PNGs of one file read by `read`, under OUT with the file's stem as prefix."""
    from order_jax.experiments import alignment, reproduce

    if kind == "tsne":
        return [alignment.draw_tsne(d, out / f"{stem}-fig6a_tsne.png")]
    if kind == "alignment":
        return [alignment.measure_figure(d["variants"], out / f"{stem}-fig6a_measure.png",
                                         f"{d.get('scenario', 'dynamic')} missing")]
    return list(reproduce.write_figures(d, out, d["env"], prefix=f"{stem}-"))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m order_jax.experiments.figures",
                                description="Figures 4, 5 and 6a-d redrawn from reproduce and alignment result files.")
    p.add_argument("files", nargs="+", metavar="FILE")
    p.add_argument("--out", required=True, help="folder for the PNGs (created)")
    a = p.parse_args(argv)
    try:
        files = [(Path(f).stem, *read(f)) for f in a.files]
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    stems = [s for s, *_ in files]
    if len(set(stems)) != len(stems):
        print("error: files: two files share a name; their figures would overwrite each other",
              file=sys.stderr)
        return 2
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for stem, kind, d in files:
        for path in draw(kind, d, out, stem):
            print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())

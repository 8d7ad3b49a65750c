"""Seeds trained together (one vmapped program) vs one by one: the pipeline's speed-up.

    python benchmarks/bench_seeds.py                 # shortened quick preset, 3 seeds, hopper data
    python benchmarks/bench_seeds.py --quick         # tiny preset on a synthetic dataset (smoke test)

For each phase it prints the steady-state seconds (chunks after the first, so compile is
excluded) of S seeds vmapped against S × the one-seed time, and the wall times including
compile (S separate one-seed runs compile S times). Same machine, same run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from order_jax import config, pipeline  # noqa: E402


def _shortened(preset: str, dataset: str):
    base = config.preset(preset, dataset=dataset)
    if preset == "tiny":
        return base
    return dataclasses.replace(
        base, vq=dataclasses.replace(base.vq, steps=2000), head=dataclasses.replace(base.head, steps=3000),
        raw=dataclasses.replace(base.raw, steps=3000), proxy=dataclasses.replace(base.proxy, steps=2000))


def _synthetic(path: Path) -> None:
    from order_jax.data.synthetic import write_synthetic

    write_synthetic(path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny preset on synthetic data (CI smoke test)")
    p.add_argument("--seeds", type=int, default=3, help="number of seeds trained together")
    p.add_argument("--dataset", default="default")
    args = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="bench_seeds-"))
    dataset = args.dataset
    if args.quick:
        dataset = str(tmp / "synthetic.hdf5")
        _synthetic(Path(dataset))
    cfg = _shortened("tiny" if args.quick else "quick", dataset)
    res = {}
    for seeds in (tuple(range(args.seeds)), (0,)):
        out = tmp / f"seeds-{len(seeds)}"
        t = time.time()
        pipeline.train(dataclasses.replace(cfg, seeds=seeds), out, log=lambda s: None)
        wall = time.time() - t
        rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        steady = {ph: sum(r["seconds"] for r in rows if r["phase"] == ph and r["chunk"] > 0) for ph in pipeline.PHASES}
        res[len(seeds)] = (wall, steady)
    s = args.seeds
    print(f"| phase | {s} seeds vmapped, s | {s} x one seed, s | speed-up |")
    print("|---|---|---|---|")
    for ph in pipeline.PHASES:
        together, alone = res[s][1][ph], s * res[1][1][ph]
        print(f"| {ph} (steady) | {together:.1f} | {alone:.1f} | {alone / together:.2f}x |" if together > 0 else
              f"| {ph} (steady) | – | – | one chunk only |")
    print(f"| wall, compile included | {res[s][0]:.1f} | {s * res[1][0]:.1f} | {s * res[1][0] / res[s][0]:.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

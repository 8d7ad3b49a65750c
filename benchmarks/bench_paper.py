"""What `python train.py --preset paper` costs on this machine: per phase, the steady-state
update rate of the paper preset's jitted chunk, and the projected wall time of its step count,
beside the quick preset's measured in the same run.

    python benchmarks/bench_paper.py                 # hopper-medium (embedded), 1 seed
    python benchmarks/bench_paper.py --seeds 3       # 3 seeds trained together (one vmapped program)
    python benchmarks/bench_paper.py --quick         # smoke test: the tiny preset on synthetic data

For each phase and preset it builds the pipeline's own chunk program (`pipeline.chunk_fns`,
the same code train.py runs) with `--updates` updates per call, calls it once (compile + run)
and then times `--repeats` further calls. Initial states come from `pipeline.phase_inits`
(an untrained encoder for the head and proxy: the cost per update does not depend on the
values). Projected seconds = the preset's steps / measured updates per second; checkpoints,
logging and compile are left out (compile is printed separately).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

from order_jax import atomic, config, pipeline  # noqa: E402
from order_jax.revision import command_line, git_revision  # noqa: E402

from _common import (add_phase_options, machine_info, markdown_table, parse_phase_options,  # noqa: E402
                     tiny_synthetic_preset)


def phase_rates(cfg: config.TrainConfig, updates: dict[str, int], repeats: int, log=print) -> list[dict]:
    data, _meta, _scale, _path = pipeline.load_data(cfg)
    chunks = tuple(updates[p] for p in pipeline.PHASES)
    fns = pipeline.chunk_fns(cfg, chunks)
    inits = pipeline.phase_inits(cfg, data)
    seeds = jax.numpy.asarray(cfg.seeds, jax.numpy.uint32)
    keys = jax.vmap(lambda s: jax.random.PRNGKey(s))(seeds)
    deps, rows = {}, []
    for name in pipeline.PHASES:
        init_fn, data_fn = inits[name]
        state = init_fn(keys, deps)
        phase_data = data_fn(deps)
        t0 = time.perf_counter()
        state, m = fns[name](state, phase_data, keys)
        jax.block_until_ready(m)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for r in range(repeats):
            state, m = fns[name](state, phase_data, jax.vmap(lambda k: jax.random.fold_in(k, r + 1))(keys))
        jax.block_until_ready(m)
        per_call = (time.perf_counter() - t0) / repeats
        rate = updates[name] * len(cfg.seeds) / per_call
        steps = cfg.phase_steps()[name]
        rows.append({"preset": cfg.preset, "phase": name, "steps": steps, "updates_per_call": updates[name],
                     "updates_per_s": rate, "compile_and_first_call_s": first,
                     "projected_s": steps * len(cfg.seeds) / rate})
        log(f"[bench_paper] {cfg.preset} {name}: {rate:.1f} updates/s (first call {first:.1f} s)")
        deps[name] = state
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_phase_options(p, quick_help="tiny preset on a synthetic dataset (smoke test)", updates=200,
                      updates_help="updates per timed call (proxy: a quarter)", repeats=2,
                      repeats_help="timed calls per phase after the first")
    p.add_argument("--seeds", type=int, default=None,
                   help="seeds trained together, vmapped as train.py --seeds does (default: the preset's, 1)")
    a, updates = parse_phase_options(p, argv)
    if a.seeds is not None and a.seeds < 1:
        p.error(f"--seeds must be >= 1, got {a.seeds}")
    info = machine_info()
    if a.quick:
        presets = {"tiny": tiny_synthetic_preset()}
    else:
        presets = {name: config.preset(name) for name in ("quick", "paper")}
    if a.seeds is not None:
        presets = {k: dataclasses.replace(c, seeds=tuple(range(a.seeds))) for k, c in presets.items()}
    rows = []
    for cfg in presets.values():
        rows += phase_rates(cfg, updates, a.repeats)
    print(f"\n# `--preset paper` projected on {info['cpu']} ({info['cores']} cores), "
          f"jax {info['jax']}, load at start {info['loadavg_start'][0]:.1f}\n")
    print(markdown_table(
        ["preset", "phase", "steps", "updates/s", "first call (s)", "projected (s)"],
        [[r["preset"], r["phase"], f"{r['steps']:,}", f"{r['updates_per_s']:.1f}",
          f"{r['compile_and_first_call_s']:.1f}", f"{r['projected_s']:,.0f}"] for r in rows]))
    for preset in presets:
        total = sum(r["projected_s"] for r in rows if r["preset"] == preset)
        n = len(presets[preset].seeds)
        print(f"\n{preset}: {total:,.0f} s = {total / 3600:.2f} h of updates for {n} seed(s) "
              "(compile, checkpoints and logging not included)"
              + (f"; {total / 3600 / n:.2f} h per seed" if n > 1 else ""))
    if a.out:
        atomic.write_json(a.out, {"command": command_line("python benchmarks/bench_paper.py", argv or sys.argv[1:]),
                                  "revision": git_revision(), "machine": info, "rows": rows}, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())

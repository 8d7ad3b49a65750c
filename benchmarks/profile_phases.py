"""Where each training phase's update time goes on this machine: sampling against the update,
XLA's operation counts, and how far the step is from this CPU's float32 matmul peak.

    python benchmarks/profile_phases.py                        # quick preset, embedded hopper-medium, 1 seed
    python benchmarks/profile_phases.py --preset paper --out docs/results/profile_phases_paper.json
    python benchmarks/profile_phases.py --quick                # smoke test: tiny preset, synthetic data

For every phase it builds, from the pipeline's own update and batch sampler
(`pipeline.update_and_sampler`, what train.py's chunks scan) and initial state
(`pipeline.phase_inits`; the head and proxy read an untrained encoder: the cost of an update does
not depend on the values), four programs of `--updates` scanned steps, vmapped over the seeds:

  step      sample a batch, then update on it (train.py's chunk);
  sample    the sampler alone (each batch reduced to one number, so it is computed, not dropped);
  update    the update alone, on one batch drawn before the scan;
  adam      the optimiser alone: Adam (every phase's optimiser) stepping every parameter set
            in the phase's state that has an optimiser state (the VQ-VAE; IQL's actor, critics
            and value, not its target network; the proxy), on a gradient-shaped input, with the
            parameter update applied; what the optimisers cost of an update, measured apart.

They are timed with their repeats interleaved (`_common.measure_group`), so a shared machine's
slow moments hit all four alike. XLA's cost analysis of one unscanned step gives its FLOPs
(XLA counts every elementwise op, integer ones too), bytes accessed and transcendentals; the
step's FLOP rate is set against the float32 matmul peak measured in the same run
(`_common.measure_peak`). `sample + update` above `step` means the two overlap or share work
inside one program; the rest of `step` is what neither accounts for alone.

XLA counts a loop's body once, so the proxy's update (its GRU is a `lax.scan` over the window,
and the gradient a second loop) is also compiled with the scan unrolled whole
(`ProxyConfig.unroll = window`, the same function) for its full count. From that count the
**floor** of each phase: its steps × FLOPs per update / the measured float32 peak, the hours it
would take at 100 % of the peak.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

from order_jax import atomic, config, pipeline, training  # noqa: E402
from order_jax.revision import command_line, git_revision  # noqa: E402

from _common import (add_phase_options, block, machine_info, markdown_table, measure_group, measure_peak,  # noqa: E402
                     parse_phase_options, tiny_synthetic_preset)


def _cost(compiled) -> dict:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    ca = ca or {}
    return {k: float(ca[key]) for k, key in (("flops", "flops"), ("bytes", "bytes accessed"),
                                             ("transcendentals", "transcendentals")) if key in ca}


def programs(update, sample, n: int, data_axes):
    """(step, sample-only, update-only) chunk programs of n scanned steps, vmapped over seeds."""
    step = jax.jit(jax.vmap(lambda s, d, k: training.scan_fn(update, sample)(s, d, k, n),
                            in_axes=(0, data_axes, 0)))

    def sample_only(d, k):
        def body(acc, kk):
            batch = sample(kk, d)
            return acc + sum(jnp.sum(x.astype(jnp.float32)) for x in jax.tree.leaves(batch)), None
        return jax.lax.scan(body, jnp.zeros(()), jax.random.split(k, n))[0]

    def update_only(s, b, k):
        return jax.lax.scan(lambda st, kk: update(st, b, kk), s, jax.random.split(k, n))

    return (step, jax.jit(jax.vmap(sample_only, in_axes=(data_axes, 0))),
            jax.jit(jax.vmap(update_only, in_axes=(0, 0, 0))),
            jax.jit(jax.vmap(lambda st: adam_only(st, n))))


def train_states(state) -> list:
    """Every parameter set with an optimiser state inside a phase's state, in tree order: each
    training.TrainState, and the proxy's ProxyState (TrainState's fields plus its stream)."""
    is_ts = lambda x: hasattr(x, "params") and hasattr(x, "opt_state")  # noqa: E731
    return [x for x in jax.tree.leaves(state, is_leaf=is_ts) if is_ts(x)]


def adam_only(state, n: int):
    """n Adam steps on every parameter set of `state` (a fresh Adam state each: the phases'
    schedules change a scalar, not the work). The gradient is the parameters scaled, so
    it is computed from the carry and nothing folds to a constant; the sum returned keeps
    every update alive."""
    tx = optax.adam(1e-4)
    params = [t.params for t in train_states(state)]

    def body(carry, _):
        out = []
        for p, o in carry:
            u, o = tx.update(jax.tree.map(lambda x: 1e-3 * x, p), o, p)
            out.append((optax.apply_updates(p, u), o))
        return out, None

    final, _ = jax.lax.scan(body, [(p, tx.init(p)) for p in params], None, length=n)
    return sum(jnp.sum(x) for p, _ in final for x in jax.tree.leaves(p))


def one_update(update, sample, axes):
    """One update on a freshly sampled batch, vmapped over seeds: the program whose cost XLA counts."""
    return jax.jit(jax.vmap(lambda s, d, k: update(s, sample(k, d), k), in_axes=(0, axes, 0)))


def counted_flops(cfg: config.TrainConfig, name: str, state, phase_data, keys, rolled: float) -> float:
    """XLA's FLOPs of one update of phase `name` with every loop's body counted by its trip
    count: the proxy compiled again with its GRU scan unrolled over the whole window; the other
    phases have no loop, so their count is `rolled`, the one already compiled."""
    if name != "proxy":
        return rolled
    cfg = dataclasses.replace(cfg, proxy=dataclasses.replace(cfg.proxy, unroll=cfg.proxy.window))
    update, sample = pipeline.update_and_sampler(cfg.vq, cfg.head, cfg.raw, cfg.proxy)[name]
    return _cost(one_update(update, sample, pipeline.DATA_AXES[name]).lower(state, phase_data, keys).compile()).get(
        "flops", float("nan"))


def profile(cfg: config.TrainConfig, updates: dict[str, int], repeats: int, peak: float, log=print) -> list[dict]:
    data, _meta, _scale, _path = pipeline.load_data(cfg)
    steps = pipeline.update_and_sampler(cfg.vq, cfg.head, cfg.raw, cfg.proxy)
    inits = pipeline.phase_inits(cfg, data)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(cfg.seeds, jnp.uint32))
    n_seeds = len(cfg.seeds)
    deps, rows = {}, []
    for name in pipeline.PHASES:
        init_fn, data_fn = inits[name]
        state, phase_data = init_fn(keys, deps), data_fn(deps)
        update, sample = steps[name]
        axes = pipeline.DATA_AXES[name]
        n = updates[name]
        step, sample_only, update_only, adam = programs(update, sample, n, axes)
        batch = block(jax.jit(jax.vmap(lambda d, k: sample(k, d), in_axes=(axes, 0)))(phase_data, keys))
        cost = _cost(one_update(update, sample, axes).lower(state, phase_data, keys).compile())
        full = counted_flops(cfg, name, state, phase_data, keys, cost.get("flops", float("nan"))) / n_seeds
        timings = measure_group({
            "step": lambda: block(step(state, phase_data, keys)),
            "sample": lambda: block(sample_only(phase_data, keys)),
            "update": lambda: block(update_only(state, batch, keys)),
            "adam": lambda: block(adam(state)),
        }, repeats=repeats, min_time=0.5)
        per = {k: t.per_call_s / (n * n_seeds) for k, t in timings.items()}   # s per update per seed
        best = timings["step"].best_s / (n * n_seeds)
        flops = cost.get("flops", float("nan")) / n_seeds
        row = {"preset": cfg.preset, "phase": name, "updates_per_call": n, "seeds": n_seeds,
               "ms_per_update": {k: 1e3 * v for k, v in per.items()},
               "ms_per_update_best": 1e3 * best,
               "spread": {k: t.spread for k, t in timings.items()},
               "updates_per_s": 1.0 / per["step"], "sample_share": per["sample"] / per["step"],
               "update_share": per["update"] / per["step"], "adam_share": per["adam"] / per["step"],
               "parameters": sum(x.size for t in train_states(state) for x in jax.tree.leaves(t.params)) // n_seeds,
               "mflop_per_update": flops / 1e6,
               "mbytes_per_update": cost.get("bytes", float("nan")) / n_seeds / 1e6,
               "transcendentals_per_update": cost.get("transcendentals", float("nan")) / n_seeds,
               "gflops": flops / per["step"] / 1e9, "share_of_peak": flops / per["step"] / 1e9 / peak,
               "mflop_per_update_loops_counted": full / 1e6,
               "share_of_peak_loops_counted": full / per["step"] / 1e9 / peak,
               "phase_steps": cfg.phase_steps()[name],
               "floor_h": cfg.phase_steps()[name] * full / (peak * 1e9) / 3600,
               "projected_h": cfg.phase_steps()[name] * per["step"] / 3600}
        rows.append(row)
        log(f"[profile] {cfg.preset} {name}: {row['updates_per_s']:.1f} updates/s, "
            f"sample {row['sample_share']:.0%} / update {row['update_share']:.0%} / Adam "
            f"{row['adam_share']:.0%} of a step, "
            f"{row['mflop_per_update']:.1f} MFLOP/update = {row['gflops']:.1f} GFLOP/s "
            f"({row['share_of_peak']:.0%} of the matmul peak)")
        deps[name] = state   # an untrained encoder for the next phases (see the docstring)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="quick", choices=["quick", "paper"], help="preset to profile (default quick)")
    add_phase_options(p, quick_help="smoke test: the tiny preset on a synthetic dataset", updates=100,
                      updates_help="scanned updates per timed call (proxy: a quarter)", repeats=3,
                      repeats_help="interleaved timed repeats per program")
    a, updates = parse_phase_options(p, argv)
    info = machine_info()
    if a.quick:
        cfg = tiny_synthetic_preset()
        peak = measure_peak((256,), repeats=1, min_time=0.05)
    else:
        cfg = config.preset(a.preset)
        peak = measure_peak()
    print(f"[profile] float32 matmul peak here: {peak['gflops']:.1f} GFLOP/s (n = {peak['size']})")
    rows = profile(cfg, updates, a.repeats, peak["gflops"])
    print(f"\n# {cfg.preset} preset on {info['cpu']} ({info['cores']} cores), jax {info['jax']}, "
          f"load at start {info['loadavg_start'][0]:.1f}; float32 matmul peak {peak['gflops']:.1f} GFLOP/s\n")
    print(markdown_table(
        ["phase", "updates/s", "ms/update: step", "sample alone", "update alone", "Adam alone",
         "MFLOP/update", "MB accessed/update", "GFLOP/s", "of peak"],
        [[r["phase"], f"{r['updates_per_s']:.1f}", f"{r['ms_per_update']['step']:.2f}",
          f"{r['ms_per_update']['sample']:.2f} ({r['sample_share']:.0%})",
          f"{r['ms_per_update']['update']:.2f} ({r['update_share']:.0%})",
          f"{r['ms_per_update']['adam']:.2f} ({r['adam_share']:.0%})", f"{r['mflop_per_update']:.1f}",
          f"{r['mbytes_per_update']:.1f}", f"{r['gflops']:.1f}", f"{r['share_of_peak']:.0%}"] for r in rows]))
    print(f"\nloops counted by trip count (proxy unrolled), at the measured peak of {peak['gflops']:.1f} GFLOP/s:\n")
    print(markdown_table(
        ["phase", "steps", "MFLOP/update", "of peak", "projected (h)", "floor at the peak (h)"],
        [[r["phase"], f"{r['phase_steps']:,}", f"{r['mflop_per_update_loops_counted']:.1f}",
          f"{r['share_of_peak_loops_counted']:.0%}", f"{r['projected_h']:.2f}", f"{r['floor_h']:.2f}"] for r in rows]))
    print(f"\n{cfg.preset}: projected {sum(r['projected_h'] for r in rows):.2f} h, floor "
          f"{sum(r['floor_h'] for r in rows):.2f} h of updates per seed")
    if a.out:
        atomic.write_json(a.out, {"command": command_line("python benchmarks/profile_phases.py", argv or sys.argv[1:]),
                                  "revision": git_revision(), "machine": info, "peak": peak, "rows": rows},
                          default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""Evaluate a run directory's policies over a sweep of partial-observability settings.

    python eval.py RUN_DIR [--env hopper] [--scenarios dynamic,reduction[,fixed,noise,...]]
                   [--fixed-mask 1,0,1,...] [--ratios 0,0.1,...,0.9] [--episodes 10] [--seeds 0,1,2,3,4]
                   [--dataset PATH]
                   [--methods oracle,order,iql_fz,iql_fa] [--out FILE] [--max-steps N]
                   [--backend mjx|native] [--compile-cache DIR|off]
                   [--coordinator HOST:PORT --num-processes N --process-id I]

Loads RUN_DIR/policies/<method>/ (order_jax.policy_io), runs every method's whole sweep —
scenarios × η × seeds × episodes — with one jitted program per policy kind over all host
devices (order_jax.evaluate; --backend native: order_jax.native_eval), prints a table of
normalised score ± standard error (methods × η per scenario; oracles, measured at η = 0 only,
once), and writes FILE (JSON: everything, per-episode returns included), FILE with .csv (one
row per method, scenario, η) and FILE with .png (Figure 4/5-style curves).
Default FILE: RUN_DIR/eval/<env>.json. See docs/EVAL.md. Several processes (one per host,
jax.distributed, docs/SCALING.md): each steps its share of the episodes on its own devices,
and process 0 gathers the results, prints the table and writes the files; the others write
nothing. The returns are those of one process.

The corruption scenarios (noise, bias, stale, delay, stuck; order_jax.corruptions) keep every
factor observed and corrupt the readings instead, with strength s = the --ratios values; noise
and bias are drawn on the scale of each factor's std over the policies' training dataset
(--dataset).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import sys
import time
from pathlib import Path

from order_jax import atomic, distributed  # no JAX import: XLA_FLAGS can still be set in main()


def _floats(text: str) -> list[float]:
    return [float(t) for t in text.split(",") if t.strip()]


def _ints(text: str) -> list[int]:
    return [int(t) for t in text.split(",") if t.strip()]


def _names(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


SCENARIO_HELP = {
    "dynamic": "each factor missing each step w.p. η",
    "reduction": "each factor missing for the whole episode w.p. η",
    "official": "the authors' code: each step int(d·η)+1 factor indices, drawn with replacement, masked",
    "fixed": "the one mask of --fixed-mask at every step (η is then only a label)",
}


def _scenario_lines() -> str:
    """One line per scenario for --help (the corruption ones from order_jax.corruptions)."""
    from order_jax import corruptions
    from order_jax.evaluate import SCENARIOS

    helps = {**SCENARIO_HELP, **corruptions.DESCRIPTIONS}
    return "scenarios (--scenarios; η = the --ratios value, s for a corruption):\n" + "\n".join(
        f"  {name:<10} {helps[name]}" for name in SCENARIOS)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="eval.py", description=__doc__.split("\n\n")[0] + "\n\n" + __doc__.split("\n\n")[2],
        epilog=_scenario_lines(), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", metavar="RUN_DIR", help="run directory holding policies/<method>/")
    p.add_argument("--env", default=None, help="environment (default: the one the policies name)")
    from order_jax.evaluate import SCENARIOS   # the names come from order_jax.masks

    p.add_argument("--scenarios", type=_names, default=["dynamic", "reduction"],
                   help=f"comma list of {', '.join(SCENARIOS)}, one line each below "
                        "(default dynamic,reduction)")
    p.add_argument("--fixed-mask", type=_floats, default=None, metavar="M0,M1,...",
                   help="the 'fixed' scenario's observation function: one 0/1 per factor, 1 = observed")
    p.add_argument("--ratios", type=_floats, default=[round(0.1 * i, 1) for i in range(10)],
                   help="comma list of missing ratios η in [0, 1], the strengths s of the "
                        "corruption scenarios (default 0,0.1,...,0.9)")
    p.add_argument("--dataset", default=None, metavar="PATH",
                   help="noise / bias scenarios: the dataset whose per-factor std scales them "
                        "(default: the one the policies were trained on, as their spec records "
                        "it; 'default' is the embedded one)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per seed (default 10)")
    p.add_argument("--seeds", type=_ints, default=[0, 1, 2, 3, 4],
                   help="comma list of evaluation seeds (default 0,1,2,3,4)")
    p.add_argument("--methods", type=_names, default=None,
                   help="comma list of methods to evaluate (default: all in RUN_DIR)")
    p.add_argument("--out", default=None, help="JSON output path; .csv and .png written beside it")
    p.add_argument("--max-steps", type=int, default=None,
                   help="episode length (default: the env's, 1000); short for smoke tests")
    p.add_argument("--host-devices", type=int, default=None,
                   help="CPU devices to shard episodes over (default: number of CPU cores; "
                        "sets XLA_FLAGS --xla_force_host_platform_device_count)")
    p.add_argument("--block-rows", type=int, default=None,
                   help="episodes stepped side by side per device (the slots; a finished "
                        "episode's slot takes the next one). Results depend on this, not on the "
                        "device count or the sweep's size (default 64)")
    p.add_argument("--queue-rows", type=int, default=None,
                   help="episodes queued per device per program call, at least --block-rows "
                        "(default 512): the sweep is cut into queues of this many episodes in "
                        "one fixed order, each run by one device (of any process); the slot a "
                        "row gets does not change its result (evaluate.SLOT_PAD), but another "
                        "queue length is another compiled program")
    p.add_argument("--compile-cache", default=None, metavar="DIR|off",
                   help="JAX's persistent compilation cache: a later run with the same sweep "
                        "shapes skips compiling (default: $ORDER_JAX_COMPILE_CACHE, else "
                        "~/.cache/order-jax/jax; 'off' turns it off)")
    p.add_argument("--backend", choices=("mjx", "native"), default="mjx",
                   help="mjx (default): the jitted MJX sweep; native: MuJoCo's C batch "
                        "(mujoco.batch, float64) with the same policies, start states and masks")
    p.add_argument("--proxy-gate", type=float, default=None, metavar="G",
                   help="noise-aware ORDER policies only (ProxyConfig.corruption 'train'): an "
                        "observed factor keeps its reading's code unless its proxy head puts "
                        "probability >= G on one code, then takes that code (0: every code "
                        "from the heads, as trained); default out RUN_DIR/eval/<env>-gateG.json")
    p.add_argument("--quiet", action="store_true", help="no progress lines, only the table")
    distributed.add_arguments(p)
    return p


def check_args(p: argparse.ArgumentParser, a) -> None:
    """Input checks that need no JAX; each error names its flag."""
    from order_jax import envs

    if a.env is not None and a.env not in envs.ENV_SPECS:
        p.error(f"--env: unknown environment {a.env!r}; known: {', '.join(sorted(envs.ENV_SPECS))}")
    from order_jax.evaluate import BLOCK_ROWS, SCENARIOS

    for s in a.scenarios:
        if s not in SCENARIOS:
            p.error(f"--scenarios: unknown scenario {s!r}; expected some of {', '.join(SCENARIOS)}")
    if ("fixed" in a.scenarios) != (a.fixed_mask is not None):
        p.error("--fixed-mask: give it exactly when --scenarios includes fixed")
    if a.fixed_mask is not None:
        if any(v not in (0.0, 1.0) for v in a.fixed_mask):
            p.error(f"--fixed-mask: expected 0/1 per factor, got {a.fixed_mask}")
        n = envs.get_spec(a.env).obs_dim if a.env is not None else None
        if n is not None and len(a.fixed_mask) != n:
            p.error(f"--fixed-mask: {len(a.fixed_mask)} entries, but {a.env} has {n} factors")
    if a.dataset is not None and a.dataset != "default" and not Path(a.dataset).exists():
        p.error(f"--dataset: {a.dataset} does not exist")
    if not a.scenarios or len(set(a.scenarios)) != len(a.scenarios):
        p.error("--scenarios: give each scenario once, at least one")
    if not a.ratios:
        p.error("--ratios: at least one missing ratio")
    if len(set(a.ratios)) != len(a.ratios):  # a repeated cell repeats its episodes: a smaller s.e.
        p.error(f"--ratios: give each missing ratio once, got {a.ratios}")
    for r in a.ratios:
        if not (0.0 <= r <= 1.0):
            p.error(f"--ratios: missing ratio {r} outside [0, 1]")
    if a.episodes < 1:
        p.error(f"--episodes: must be >= 1, got {a.episodes}")
    if not a.seeds:
        p.error("--seeds: at least one seed")
    if any(s < 0 for s in a.seeds) or len(set(a.seeds)) != len(a.seeds):
        p.error(f"--seeds: expected distinct non-negative integers, got {a.seeds}")
    if max(a.seeds) > 2**32 - 1:  # seeds become uint32 PRNG keys
        p.error(f"--seeds: expected seeds <= 4294967295 (2**32 - 1), got {max(a.seeds)}")
    if a.methods is not None and (not a.methods or len(set(a.methods)) != len(a.methods)):
        p.error(f"--methods: expected distinct method names, at least one, got {a.methods}")
    if a.max_steps is not None and a.max_steps < 1:
        p.error(f"--max-steps: must be >= 1, got {a.max_steps}")
    if a.proxy_gate is not None and not a.proxy_gate >= 0.0:
        p.error(f"--proxy-gate: expected a probability threshold >= 0, got {a.proxy_gate}")
    if a.host_devices is not None and a.host_devices < 1:
        p.error(f"--host-devices: must be >= 1, got {a.host_devices}")
    if a.block_rows is not None and a.block_rows < 1:
        p.error(f"--block-rows: must be >= 1, got {a.block_rows}")
    block = a.block_rows if a.block_rows is not None else BLOCK_ROWS
    if a.queue_rows is not None and a.queue_rows < block:
        p.error(f"--queue-rows: must be >= --block-rows ({block}), got {a.queue_rows}")
    try:
        a.launch = distributed.launch_from_args(a)
    except ValueError as e:
        p.error(str(e))
    if a.launch is not None and a.backend == "native":
        p.error("--backend native: runs in one process (MuJoCo's C batch has no mesh); "
                "leave out --coordinator / --num-processes")
    if not Path(a.run_dir).is_dir():
        p.error(f"RUN_DIR: {a.run_dir} is not a directory")
    root = Path(a.run_dir) / "policies"
    incomplete = sorted(d.name for d in root.iterdir() if d.is_dir() and not (d / "spec.json").exists()
                        and (a.methods is None or d.name in a.methods)) if root.is_dir() else []
    if incomplete:
        p.error(f"RUN_DIR: {root / incomplete[0]} has no spec.json (a policy cut short while being "
                "written: train.py --resume on the run writes it again"
                + ("; or leave it out with --methods" if a.methods is None else "") + ")")
    if a.out is not None:  # checked now: the files are written only after the whole sweep
        above = next(q for q in Path(a.out).absolute().parents if q.exists())
        if Path(a.out).is_dir() or not above.is_dir():
            p.error(f"--out: {a.out if Path(a.out).is_dir() else above} is a "
                    f"{'directory' if Path(a.out).is_dir() else 'file'}, expected a JSON file path")


def set_xla_flags(host_devices: int | None) -> None:
    """Before JAX starts: N host devices (--host-devices, else a count already in XLA_FLAGS,
    else one per core), and single-threaded Eigen per device so results are bitwise the same
    whatever N (multi-threaded Eigen kernels change summation order)."""
    from order_jax import xla_flags

    xla_flags.set_host_devices(host_devices or os.cpu_count() or 1, override=host_devices is not None)
    xla_flags.single_thread_eigen()


def scale_from_dataset(a, loaded: dict, env_name: str):
    """(σ per factor, where it came from) for the noise / bias scenarios: the std of the
    observations of --dataset, else of the dataset the loaded policies record (they must agree).
    Raises ValueError naming --dataset and what is wrong."""
    from order_jax import corruptions, pipeline
    from order_jax.data import fingerprint, formats

    recorded = sorted({str(s["dataset"]) for _, _, s in loaded.values() if "dataset" in s})
    name = a.dataset
    if name is None:
        if len(recorded) != 1:
            raise ValueError("--dataset: the noise / bias scale is the training dataset's std, but "
                             + ("the policies record no dataset" if not recorded
                                else f"the policies record several ({', '.join(recorded)})")
                             + "; give --dataset PATH")
        name = recorded[0]
    try:
        path = pipeline.resolve_dataset(name)
        arrays, meta = formats.read_dataset(str(path), env=env_name)
    except (FileNotFoundError, formats.DatasetError, OSError) as e:
        raise ValueError(f"--dataset: {name}: {e}") from e
    fp = fingerprint.of_arrays(arrays, meta["format"]["path"])
    config = Path(a.run_dir) / "config.json"
    if config.exists():
        trained = json.loads(config.read_text()).get("dataset_fingerprint")
        if trained and fingerprint.differences(trained, fp):
            raise ValueError(f"--dataset: {name} is not the data {config} was trained on (differs in "
                             f"{', '.join(fingerprint.differences(trained, fp))})")
    source = {"dataset": name, "sha256": fp["sha256"], "transitions": fp["transitions"]}
    return corruptions.observation_scale(arrays["observations"]), source


def format_table(env: str, results: dict, scenarios, ratios, full_state=()) -> str:
    """Methods × η per scenario, cells 'mean ± se' of the normalised score; methods in
    `full_state` (oracles, measured at η = 0 only) get one line each, below. A corruption
    scenario's columns are its strengths s."""
    from order_jax import corruptions
    from order_jax.plots import method_label

    out = io.StringIO()
    partial = {m: r for m, r in results.items() if m not in full_state}
    labels = {m: method_label(m) for m in results}
    width = max([len(v) for v in labels.values()] + [6])
    for i, scen in enumerate(scenarios if partial else ()):
        sym = "s" if scen in corruptions.NAMES else "η"
        out.write(f"\n{env} — {scen} (normalised score ± s.e.)\n")
        out.write(f"{'method':<{width}} " + " ".join(f"{sym + '=' + format(r, 'g'):>13}" for r in ratios) + "\n")
        for m, r in partial.items():
            cells = " ".join(f"{r.score_mean[i, j]:>6.1f} ± {r.score_se[i, j]:<4.1f}" for j in range(len(ratios)))
            out.write(f"{labels[m]:<{width}} {cells}\n")
    oracles = {m: r for m, r in results.items() if m in full_state}
    if oracles:
        out.write(f"\n{env} — full state, η = 0 (normalised score ± s.e.)\n")
        for m, r in oracles.items():
            out.write(f"{labels[m]:<{width}} {r.score_mean[0, 0]:>6.1f} ± {r.score_se[0, 0]:<4.1f}\n")
    return out.getvalue()


def csv_text(results: dict) -> str:
    import numpy as np

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["method", "scenario", "eta", "score_mean", "score_se", "episodes",
                "return_mean", "length_mean", "nonfinite"])
    for m, r in results.items():
        c = r.config
        for i, scen in enumerate(c.scenarios):
            for j, eta in enumerate(c.ratios):
                w.writerow([m, scen, eta, f"{r.score_mean[i, j]:.4f}", f"{r.score_se[i, j]:.4f}",
                            r.returns[i, j].size, f"{np.mean(r.returns[i, j]):.4f}",
                            f"{np.mean(r.lengths[i, j]):.2f}", int(np.sum(r.nonfinite[i, j]))])
    return buf.getvalue()


def main(argv=None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    check_args(p, a)
    set_xla_flags(a.host_devices)
    t_start = time.perf_counter()
    distributed.initialize(a.launch)   # before the first computation

    import jax  # noqa: E402 — XLA_FLAGS must be set first

    import order_jax.baselines  # noqa: F401  (registers the baselines' policy kinds)
    from order_jax import (compile_cache, envs, evaluate, native_eval, plots, policy_io,
                           sweep_programs)

    try:
        cache_dir = compile_cache.enable_option(a.compile_cache)
    except ValueError as e:
        print(f"eval.py: error: --compile-cache: {e}", file=sys.stderr)
        return 2

    # Every process runs the same sweep; process 0 alone reports and writes (the lead).
    lead = distributed.current().lead
    log = (lambda *_: None) if a.quiet or not lead else (lambda msg: print(msg, flush=True))
    available = policy_io.list_methods(a.run_dir)
    if not available:
        p.error(f"RUN_DIR: no saved policies under {Path(a.run_dir) / 'policies'}")
    methods = a.methods or available
    unknown = [m for m in methods if m not in available]
    if unknown:
        p.error(f"--methods: unknown method(s) {unknown} in {a.run_dir}; available: {', '.join(available)}")
    try:
        loaded = policy_io.load_policies(a.run_dir, methods, env=a.env)
    except policy_io.PolicyFileError as e:
        print(f"eval.py: error: {e}", file=sys.stderr)
        return 2
    if a.proxy_gate is not None:
        try:
            loaded = policy_io.with_proxy_gate(loaded, a.proxy_gate)
        except ValueError as e:
            print(f"eval.py: error: --proxy-gate: {e}", file=sys.stderr)
            return 2
    env_name = a.env or next(iter(loaded.values()))[2]["env"]
    spec = envs.get_spec(env_name)
    if a.fixed_mask is not None and len(a.fixed_mask) != spec.obs_dim:
        print(f"eval.py: error: --fixed-mask: {len(a.fixed_mask)} entries, but {env_name} has "
              f"{spec.obs_dim} factors", file=sys.stderr)
        return 2
    if a.backend == "native" and env_name not in native_eval.SUPPORTED:
        print(f"eval.py: error: --backend native: env {env_name!r} not supported; supported: "
              f"{', '.join(native_eval.SUPPORTED)}", file=sys.stderr)
        return 2
    from order_jax import corruptions

    scale, scale_source = None, None
    if any(s in corruptions.NAMES for s in a.scenarios):
        try:
            scale, scale_source = scale_from_dataset(a, loaded, env_name)
        except ValueError as e:
            print(f"eval.py: error: {e}", file=sys.stderr)
            return 2
        log(f"[eval.py] corruption scale: per-factor std of {scale_source['dataset']} "
            f"({scale_source['transitions']} transitions): {', '.join(f'{v:.3g}' for v in scale)}")
    cfg = evaluate.SweepConfig(scenarios=tuple(a.scenarios), ratios=tuple(a.ratios),
                               seeds=tuple(a.seeds), episodes=a.episodes,
                               episode_length=a.max_steps,
                               **({} if a.block_rows is None else {"block_rows": a.block_rows}),
                               queue_rows=(a.queue_rows if a.queue_rows is not None
                                           else max(evaluate.QUEUE_ROWS, a.block_rows or 0)),
                               fixed_mask=None if a.fixed_mask is None else tuple(a.fixed_mask),
                               corruption_scale=None if scale is None else tuple(scale.tolist()))
    log(f"[eval.py] {env_name}, methods {methods}, {len(jax.devices())} device(s) in "
        f"{jax.process_count()} process(es), physics "
        f"{spec.physics.as_dict()}; sweep {cfg.shape[0]} scenarios x {cfg.shape[1]} ratios x "
        f"{cfg.shape[2]} seeds x {cfg.shape[3]} episodes; backend {a.backend}, compile cache "
        f"{cache_dir or 'off'}")
    t0 = time.perf_counter()
    env = envs.make_env(env_name)
    log(f"[eval.py] env built in {time.perf_counter() - t0:.1f} s")

    results = {}
    compile_ahead = None
    if a.backend == "mjx":
        # One compiled program per policy kind: the raw fills share one (run-time fill). The
        # distinct programs compile side by side before any sweep runs.
        swept = {m: sweep_programs.shared(*loaded[m]) for m in methods}
        compile_ahead = evaluate.compile_ahead(
            env_name, [(*swept[m], policy_io.full_state(loaded[m][2])) for m in methods], cfg,
            env=env, log=log)
    t_methods = time.perf_counter()
    for k, m in enumerate(methods):
        policy, params, pspec = loaded[m]
        done_s = time.perf_counter() - t_methods
        # The ETA extrapolates the mean time of the methods done so far (rough: their episode
        # counts and lengths differ).
        eta = f", ETA {done_s / k * (len(methods) - k):.0f} s" if k else ""
        log(f"[eval.py] method {k + 1} of {len(methods)}: {m} (kind {pspec['kind']}"
            f"{', fill ' + pspec['fill'] if 'fill' in pspec else ''}); {done_s:.0f} s on methods so far{eta}")
        full = policy_io.full_state(pspec)
        if a.backend == "native":
            results[m] = native_eval.evaluate(env_name, policy, params, cfg, env=env,
                                              full_state=full, log=log)
        else:
            results[m] = evaluate.evaluate(env_name, *swept[m], cfg, env=env, full_state=full,
                                           log=log)
    total = time.perf_counter() - t_start
    if not lead:
        return 0

    full_methods = {m for m in methods if policy_io.full_state(loaded[m][2])}
    print(format_table(env_name, results, cfg.scenarios, cfg.ratios, full_methods))
    gate = "" if a.proxy_gate is None else f"-gate{a.proxy_gate:g}"    # not over the ungated file
    out = Path(a.out) if a.out else Path(a.run_dir) / "eval" / f"{env_name}{gate}.json"
    doc = {
        "env": env_name, "command": " ".join([Path(sys.argv[0]).name] + list(argv if argv is not None else sys.argv[1:])),
        "physics": spec.physics.as_dict(), "devices": len(jax.devices()),
        "processes": jax.process_count(),
        "scenarios": list(cfg.scenarios), "ratios": list(cfg.ratios), "seeds": list(cfg.seeds),
        "fixed_mask": None if cfg.fixed_mask is None else list(cfg.fixed_mask),
        "corruption_scale": None if scale is None else [float(v) for v in scale],
        "corruption_scale_source": scale_source,
        "proxy_gate": a.proxy_gate,
        "episodes": cfg.episodes, "episode_length": int(a.max_steps or spec.episode_length),
        "total_wall_s": total, "backend": a.backend, "compile_ahead": compile_ahead,
        "methods": {m: dict(r.to_dict(), spec={k: v for k, v in loaded[m][2].items() if k != "configs"})
                    for m, r in results.items()},
    }
    atomic.write_text(out, json.dumps(doc, indent=1))
    atomic.write_text(out.with_suffix(".csv"), csv_text(results))
    plots.sweep_figure({plots.method_label(m): dict(r.to_dict(), full_state=m in full_methods)
                        for m, r in results.items()}, out.with_suffix(".png"), env_name)
    print(f"wrote {out}, {out.with_suffix('.csv')}, {out.with_suffix('.png')}  (total {total:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

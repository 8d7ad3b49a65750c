"""Train ORDER end to end: state encoder Φ, decision head h(a|z), proxy encoder Φ̃, and the
raw-state IQL behind the zero-fill / last-value-fill baselines.

    python train.py                                  # quick preset, embedded hopper-medium data
    python train.py --preset paper --seeds 0,1,2 --out runs/hopper-paper
    python train.py --out runs/x --resume            # continue an interrupted run
    python train.py --eval-every 5                   # also evaluate in MJX every 5 chunks (eval.jsonl)
    python train.py --out runs/x --resume --phases proxy   # beside another process on head,raw
    python train.py --seeds 0,1,2,3 --coordinator host0:12355 --num-processes 2 --process-id I
                                                     # seeds split over 2 hosts (docs/SCALING.md)

Then evaluate the run directory it prints with `python eval.py RUN_DIR`.
"""

from __future__ import annotations

import argparse
import os
import sys
import textwrap
import time

from order_jax import distributed  # imports no JAX

MAX_SEED = 2**32 - 1  # seeds become uint32 PRNG keys


def _seeds(text: str) -> tuple[int, ...]:
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}")
    if not seeds or any(s < 0 for s in seeds) or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected distinct non-negative integers, got {text!r}")
    if max(seeds) > MAX_SEED:
        raise argparse.ArgumentTypeError(f"expected seeds <= {MAX_SEED} (2**32 - 1), got {max(seeds)}")
    return seeds


def _out_problem(out: str) -> str | None:
    """Why `out` cannot be a run directory (it or a folder above it is a file), or None."""
    path = os.path.abspath(out)
    while not os.path.exists(path):
        parent = os.path.dirname(path)
        if parent == path:
            return None
        path = parent
    if not os.path.isdir(path):
        return f"{path} is a file, expected a run directory" + ("" if path == os.path.abspath(out)
                                                                else " or a folder to create it in")
    return None


OUTPUTS = """the run directory (--out) holds:
  config.json          the TrainConfig and the dataset's fingerprint (a resume must match both)
  metrics.jsonl        one row per phase chunk: step, seconds, steps/s, mean metrics per seed
  eval.jsonl           with --eval-every: one row per evaluation between chunks
  checkpoints/<phase>/ the newest two checkpoints of each phase (what --resume continues from)
  policies/<method>/   oracle, order, iql_fz, iql_fa, iql_oracle: what eval.py loads
  seed-<s>/policies/   with several seeds: each seed's policies (policies/ holds the first's)
  checkpoints/process-<i>-of-<n>/  with --num-processes n > 1: process i's seeds' checkpoints
  summary.json         wall times, final metrics, the dataset read
  failed.json          only after a phase diverged: why"""


def presets_text() -> str:
    """The presets' sizes, read from order_jax.config (imports JAX: only for --help)."""
    from order_jax import config

    lines = ["presets (updates x batch per phase):"]
    for name in config.PRESETS:
        c = config.preset(name)
        lines.append(f"  {name:<6} vq {c.vq.steps} x {c.vq.batch_size} (K={c.vq.num_codes} codes of D={c.vq.code_dim}); "
                     f"head {c.head.steps} x {c.head.batch_size}; raw {c.raw.steps} x {c.raw.batch_size}; "
                     f"proxy {c.proxy.steps} x {c.proxy.batch_size} sequences of {c.proxy.window} steps; "
                     f"chunks of {c.chunk} updates, a checkpoint every {c.checkpoint_every} chunks")
    return "\n".join(lines)


def parse_args(argv=None):
    args_in = sys.argv[1:] if argv is None else list(argv)
    wants_help = any(a in ("-h", "--help") for a in args_in)
    p = argparse.ArgumentParser(
        description=textwrap.fill(
            "Train ORDER (VQ state encoder -> IQL decision head -> proxy encoder) and the IQL "
            "raw-state baselines on an offline dataset; writes a run directory for eval.py.", 78),
        epilog=(presets_text() + "\n\n" if wants_help else "") + OUTPUTS,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="hopper",
                   help="environment the dataset comes from (hopper, walker2d, halfcheetah, "
                        "maze2d-{umaze,medium,large}[-dense]); "
                        "observation and action sizes are checked against it (default hopper)")
    p.add_argument("--dataset", default="default",
                   help="dataset file (D4RL HDF5, Minari folder, or order-jax HDF5), or 'default' for "
                        "the embedded hopper-medium data (default)")
    p.add_argument("--preset", default="quick", choices=["quick", "paper", "tiny"],
                   help="quick (default): minutes on a 2-core CPU; paper: the paper's scale; tiny: a "
                        "smoke test of a few steps (sizes below)")
    p.add_argument("--seeds", type=_seeds, default=(0,), metavar="S[,S...]",
                   help="training seeds, e.g. 0,1,2 (default 0); all seeds train in one program (vmapped)")
    # input_norm.RAW_INPUTS, written out: this module imports no JAX before the XLA flags are set
    p.add_argument("--raw-input", default="raw", choices=["raw", "standardized"],
                   help="the raw-state IQL's inputs (IQL_FZ / IQL_FA / full-state oracle): raw "
                        "(default; unscaled, as the reference IQL) or standardized (by the data's "
                        "mean and std, as ORDER's head and IQL_R read theirs)")
    p.add_argument("--iql-updates", type=int, default=None, metavar="N",
                   help="updates of the decision head and of the raw-state IQL alike (default the "
                        "preset's: quick 20000); a multiple of the preset's chunk")
    p.add_argument("--out", default=None, metavar="RUN_DIR",
                   help="run directory (default: runs/<env>-<preset>-<timestamp>)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last checkpoint (same options required)")
    p.add_argument("--phases", type=lambda t: tuple(s.strip() for s in t.split(",") if s.strip()),
                   default=None, metavar="P[,P...]",
                   help="train only these phases (of vq, head, raw, proxy) now; the others are "
                        "restored from --out when complete there, or left for a later --resume. "
                        "head and proxy need vq complete. Two processes may train different phases "
                        "of one run at once (e.g. --phases head,raw and --phases proxy after vq): "
                        "on a CPU the proxy's recurrent scan leaves cores idle that IQL can use. "
                        "summary.json is written by the call that ends last, finding every phase "
                        "complete; each call writes the policies whose phases are complete "
                        "(iql_* once raw is; default: all phases)")
    g = p.add_argument_group(
        "evaluation between chunks", textwrap.fill(
        "run the policy a phase is training in the MJX env after every N-th chunk and at the "
        "phase's end (head: oracle on the full state; raw: raw-state IQL on the full state; "
        "proxy: ORDER under masks); rows go to RUN_DIR/eval.jsonl. Costs one compile per "
        "policy kind (tens of seconds here) plus the episodes. Not part of the run's config: "
        "--resume may change these", 78))
    g.add_argument("--eval-every", type=int, default=0, metavar="N",
                   help="evaluate after every N-th chunk (0: no evaluation during training)")
    g.add_argument("--eval-episodes", type=int, default=5, metavar="N", help="episodes per training seed (default 5)")
    g.add_argument("--eval-scenario", default="dynamic", choices=["dynamic", "reduction"],
                   help="mask scenario of the proxy phase's evaluation (default dynamic)")
    g.add_argument("--eval-eta", type=float, default=0.5, metavar="ETA",
                   help="missing ratio of the proxy phase's evaluation (default 0.5)")
    g.add_argument("--eval-max-steps", type=int, default=None, metavar="N",
                   help="episode length (default: the env's 1000)")
    g.add_argument("--eval-seed", type=int, default=0, metavar="S", help="seed of the evaluation episodes (default 0)")
    p.add_argument("--host-devices", type=int, default=None, metavar="N",
                   help="expose N CPU devices to XLA (sets --xla_force_host_platform_device_count "
                        "before JAX starts); training itself runs on one")
    p.add_argument("--compile-cache", default=None, metavar="DIR|off",
                   help="JAX's persistent compilation cache: a resumed run, or another of the same "
                        "shapes, reads its compiled programs back (default: $ORDER_JAX_COMPILE_CACHE, "
                        "else ~/.cache/order-jax/jax; 'off' turns it off)")
    distributed.add_arguments(p)
    args = p.parse_args(args_in)
    if args.resume and args.out is None:
        p.error("--resume needs --out RUN_DIR (the run to continue)")
    if args.eval_every < 0:
        p.error(f"--eval-every: expected N >= 0, got {args.eval_every}")
    if args.host_devices is not None and args.host_devices < 1:
        p.error(f"--host-devices: expected N >= 1, got {args.host_devices}")
    if args.out is not None and _out_problem(args.out):
        p.error(f"--out: {_out_problem(args.out)}")
    try:
        args.launch = distributed.launch_from_args(args)
    except ValueError as e:
        p.error(str(e))
    if args.launch is not None:
        # Each process trains a contiguous block of the seeds (order_jax.distributed.share).
        n = args.launch.num_processes
        if n is not None and n > len(args.seeds):
            p.error(f"--seeds: {len(args.seeds)} seed(s) for --num-processes {n}: every process "
                    "trains at least one")
        if args.out is None:
            p.error("--out: needed with several processes (every process must name the same run directory)")
        if args.eval_every:
            p.error("--eval-every: evaluation between chunks runs in one process only; evaluate "
                    "the run afterwards with eval.py")
    return args


def chunk_eval_config(args):
    """The ChunkEvalConfig the --eval-* options ask for, or None (--eval-every 0)."""
    if not args.eval_every:
        return None
    from order_jax.chunk_eval import ChunkEvalConfig

    return ChunkEvalConfig(every=args.eval_every, episodes=args.eval_episodes,
                           scenario=args.eval_scenario, eta=args.eval_eta,
                           episode_length=args.eval_max_steps, seed=args.eval_seed)


def main(argv=None) -> int:
    args = parse_args(argv)
    from order_jax import xla_flags  # imports no JAX

    if args.host_devices is not None:
        xla_flags.set_host_devices(args.host_devices)
    distributed.initialize(args.launch)   # before the first computation
    import order_jax.baselines  # noqa: F401  (registers the baselines' policy kinds)
    from order_jax import compile_cache, config, pipeline  # after XLA_FLAGS: JAX reads them at start
    from order_jax.data.formats import DatasetError
    from order_jax.envs import get_spec

    try:
        get_spec(args.env)
    except ValueError as e:
        print(f"train.py: error: --env: {e}", file=sys.stderr)
        return 2
    try:
        chunk_eval = chunk_eval_config(args)
    except ValueError as e:
        print(f"train.py: error: --eval-* options: {e}", file=sys.stderr)
        return 2
    try:
        pipeline.phases_to_train((), args.phases)
    except ValueError as e:
        print(f"train.py: error: --phases: {e}", file=sys.stderr)
        return 2
    try:
        compile_cache.enable_option(args.compile_cache)
    except ValueError as e:
        print(f"train.py: error: --compile-cache: {e}", file=sys.stderr)
        return 2
    out = args.out or os.path.join("runs", f"{args.env}-{args.preset}-{time.strftime('%Y%m%d-%H%M%S')}")
    cfg = config.preset(args.preset, env=args.env, dataset=args.dataset, seeds=args.seeds,
                        raw_input=args.raw_input)
    if args.iql_updates is not None:
        try:
            cfg = config.with_iql_updates(cfg, args.iql_updates)
        except ValueError as e:
            print(f"train.py: error: --iql-updates: {e}", file=sys.stderr)
            return 2
    procs = distributed.current()
    if procs.count > len(args.seeds):   # --coordinator auto: the count is known only now
        print(f"train.py: error: --seeds: {len(args.seeds)} seed(s) for {procs.count} processes: "
              "every process trains at least one", file=sys.stderr)
        return 2
    # Every process prints its own progress; the others' lines say whose they are.
    tag = "" if procs.lead else f"[process {procs.index}/{procs.count}] "
    print(f"{tag}[train] preset {args.preset}, env {args.env}, seeds {list(args.seeds)}"
          + (f" (this process: {list(procs.share(args.seeds))} of {procs.count} processes)"
             if procs.count > 1 else "") + f", run dir {out}", flush=True)
    try:
        summary = pipeline.train(cfg, out, resume=args.resume, log=lambda s: print(tag + s, flush=True),
                                 phases=args.phases, chunk_eval=chunk_eval, processes=procs)
    except (DatasetError, FileNotFoundError, pipeline.CheckpointError, pipeline.TrainingDiverged) as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    if not procs.lead:
        return 0
    wall = summary["wall_seconds"]
    print(f"[train] done in {wall['total']:.0f} s ("
          + ", ".join(f"{k} {v:.0f} s" for k, v in wall.items() if k != "total") + ")")
    print(f"[train] run directory: {out}")
    if summary.get("pending"):
        resume = [f"--env {args.env}", f"--dataset {args.dataset}", f"--preset {args.preset}",
                  "--seeds " + ",".join(map(str, args.seeds)), f"--out {out}", "--resume"]
        if args.raw_input != "raw":   # part of the run's config: a resume without it is refused
            resume.insert(3, f"--raw-input {args.raw_input}")
        if args.iql_updates is not None:   # so is the budget
            resume.insert(3, f"--iql-updates {args.iql_updates}")
        print(f"[train] phases still to train: {', '.join(summary['pending'])}; "
              f"next: python train.py {' '.join(resume)}")
        if summary["policies"]:
            print(f"[train] policies already written: {', '.join(summary['policies'])}; evaluate them "
                  f"with: python eval.py {out} --methods {','.join(summary['policies'])}")
    else:
        print(f"[train] next: python eval.py {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The overhead of running eval.py and train.py as 2 processes (jax.distributed) instead of 1,
on one machine, measured side by side.

    python benchmarks/bench_multihost.py --out docs/results/multihost_overhead.json
    python benchmarks/bench_multihost.py --quick     # one short repeat of each (smoke test)

Workloads (each a fresh job of subprocesses, as a user would launch it):
  eval   a random-weight IQL actor (iql_fz) on hopper: 2 scenarios x 2 η x 2 seeds x E episodes
         of up to T steps, --block-rows 16 --queue-rows 16 (several queues, so both processes
         step episodes), compile cache off;
  train  the tiny preset on the synthetic dataset with seeds 0,1.
Layouts: 1 process with 2 host devices (eval) or both seeds vmapped (train), against 2
processes on 127.0.0.1 with 1 device / 1 seed each. The repeats alternate the layouts
(1, 2, 1, 2), so a busy phase of a shared machine hits both. Recorded per repeat: wall
seconds of the whole job, CPU seconds of all its processes (getrusage of the children), and
for eval process 0's compile and run seconds (the JSON's timings). The 2-process returns are
compared with the 1-process ones (`==`), and seed 0's trained ORDER parameters of the two
layouts with each other (they differ: the seed-vmapped program is compiled for another width).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from order_jax import atomic, revision  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cpu_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_job(script: str, args: list, n: int, extra=lambda i: []) -> dict:
    """`script` as an n-process job; wall and CPU seconds of the whole job."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_") or k == "JAX_PLATFORMS"}
    env.pop("XLA_FLAGS", None)
    coord = f"127.0.0.1:{_free_port()}"
    launch = (lambda i: []) if n == 1 else (
        lambda i: ["--coordinator", coord, "--num-processes", str(n), "--process-id", str(i)])
    cpu0, t0 = _cpu_children(), time.perf_counter()
    procs = [subprocess.Popen([sys.executable, str(ROOT / script), *map(str, args), *launch(i),
                               *map(str, extra(i))], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
             for i in range(n)]
    outs = [p.communicate() for p in procs]
    wall, cpu = time.perf_counter() - t0, _cpu_children() - cpu0
    for p, (_, err) in zip(procs, outs):
        if p.returncode != 0:
            raise RuntimeError(f"{script} exited {p.returncode}: {err[-2000:]}")
    return {"wall_s": round(wall, 2), "cpu_s": round(cpu, 2)}


def make_policy(run: Path) -> None:
    import jax

    from order_jax import iql, policy_io

    cfg = iql.IQLConfig(hidden=(64, 64))
    actor = iql.init(jax.random.PRNGKey(0), cfg, 11, 3).actor.params
    policy_io.save_policy(run, "iql_fz", "raw", actor, {
        "env": "hopper", "obs_dim": 11, "act_dim": 3, "fill": "zero",
        "configs": {"iql": policy_io.config_dict(cfg)}})


def _params(path: Path):
    """(the file's bytes, its parameter leaves as numpy arrays)."""
    import jax
    import numpy as np
    from flax import serialization

    blob = path.read_bytes()
    return blob, [np.asarray(x) for x in jax.tree.leaves(serialization.msgpack_restore(blob))]


def summarise(repeats: list[dict]) -> dict:
    keys = [k for k in repeats[0] if isinstance(repeats[0][k], (int, float))]
    return {k: {"median": round(statistics.median(r[k] for r in repeats), 2),
                "best": round(min(r[k] for r in repeats), 2)} for k in keys}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--episodes", type=int, default=8, help="eval episodes per seed and cell")
    p.add_argument("--max-steps", type=int, default=100, help="eval episode length")
    p.add_argument("--quick", action="store_true", help="1 repeat, 2 episodes of 20 steps")
    p.add_argument("--out", default=None, help="result JSON (default: print only)")
    a = p.parse_args(argv)
    if a.quick:
        a.repeats, a.episodes, a.max_steps = 1, 2, 20
    tmp = Path(tempfile.mkdtemp(prefix="bench_multihost-"))
    make_policy(tmp / "run")
    from order_jax.data.synthetic import write_synthetic

    write_synthetic(tmp / "synthetic.hdf5")
    sweep = ["--methods", "iql_fz", "--episodes", a.episodes, "--max-steps", a.max_steps,
             "--seeds", "0,1", "--ratios", "0,0.5", "--block-rows", "16", "--queue-rows", "16",
             "--compile-cache", "off", "--quiet"]
    load_before = Path("/proc/loadavg").read_text().split()[:3]
    results = {"eval": {1: [], 2: []}, "train": {1: [], 2: []}}
    returns = {}
    if a.out:  # the repeats so far, after each one (a long run killed midway keeps them)
        partial = Path(a.out).with_suffix(".partial.json")
    for r in range(a.repeats):
        for n in (1, 2):
            out = tmp / f"eval-{n}-{r}.json"
            job = run_job("eval.py", [tmp / "run", *sweep, "--host-devices", 2 // n, "--out", out], n)
            doc = json.loads(out.read_text())
            t = doc["methods"]["iql_fz"]["timings"]
            returns[n] = doc["methods"]["iql_fz"]["returns"]
            results["eval"][n].append({**job, "compile_s": round(t["compile_s"], 2),
                                       "run_s": round(t["run_s"], 2), "env_steps": t["env_steps"]})
            print(f"eval  {n} process(es), repeat {r + 1}: {results['eval'][n][-1]}", flush=True)
        for n in (1, 2):
            job = run_job("train.py", ["--preset", "tiny", "--dataset", tmp / "synthetic.hdf5",
                                       "--seeds", "0,1", "--out", tmp / f"train-{n}-{r}"], n)
            results["train"][n].append(job)
            print(f"train {n} process(es), repeat {r + 1}: {job}", flush=True)
        if a.out:
            atomic.write_text(partial, json.dumps({"repeats_done": r + 1, "results": results}, indent=1))
    # What the seed-vmapped program's width does to the numbers: seed 0's ORDER policy of the
    # 1-process run (both seeds vmapped) against the 2-process run's (seed 0 alone).
    params = [_params(tmp / f"train-{n}-0" / "seed-0" / "policies" / "order" / "params.msgpack")
              for n in (1, 2)]
    doc = {
        "train_seed0_order_params": {
            "bytes_equal": params[0][0] == params[1][0],
            "max_abs_difference": max(float(abs(a - b).max()) for a, b in zip(params[0][1], params[1][1])),
            "leaves_equal": sum(bool((a == b).all()) for a, b in zip(params[0][1], params[1][1])),
            "leaves": len(params[0][1])},
        "command": "python benchmarks/bench_multihost.py" + "".join(f" {x}" for x in (argv if argv is not None else sys.argv[1:])),
        "revision": revision.git_revision(), "cpus": os.cpu_count(),
        "loadavg_before": load_before, "loadavg_after": Path("/proc/loadavg").read_text().split()[:3],
        "eval_sweep": {"episodes": 2 * 2 * 2 * a.episodes, "max_steps": a.max_steps,
                       "block_rows": 16, "queue_rows": 16},
        "eval_returns_equal": returns[1] == returns[2],
        "repeats": a.repeats,
        "eval": {str(n): {"repeats": v, "summary": summarise(v)} for n, v in results["eval"].items()},
        "train": {str(n): {"repeats": v, "summary": summarise(v)} for n, v in results["train"].items()},
    }
    print(json.dumps({k: doc[k] for k in ("eval_returns_equal", "train_seed0_order_params",
                                           "loadavg_before", "loadavg_after")}))
    for w in ("eval", "train"):
        for n in ("1", "2"):
            print(w, n, doc[w][n]["summary"])
    if a.out:
        atomic.write_text(Path(a.out), json.dumps(doc, indent=1))
        partial.unlink(missing_ok=True)
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

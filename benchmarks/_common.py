"""Timing, FLOP-counting and table helpers shared by the benchmark scripts in benchmarks/.

* `compile_aot(fn, *args)` jit-compiles ahead of time and returns the compiled callable, the
  compile time (trace + lower + compile) and XLA's own FLOP count of the program;
* `measure(call)` times a zero-argument callable that runs one unit of work and blocks until
  its result is ready: it warms up, picks how many calls make one repeat last `min_time`,
  and returns the median time per call over `repeats` repeats plus the spread between them;
  `measure_group` does the same for several callables with their repeats interleaved, so
  that we and a peer see the same machine when it is shared;
* `measure_peak(sizes)` is this CPU's float32 matmul throughput in jax (the roofline peak);
* `dense_flops` / `mlp_flops` count matmul FLOPs from layer shapes;
* `markdown_table` renders rows as a markdown table; `machine_info` says where a run happened;
* `tiny_synthetic_preset()` and `phase_updates(n)` are the training-phase benchmarks' smoke-test
  preset and their updates per timed call;

Result files record the checkout's revision with order_jax.revision.git_revision and are
written with order_jax.atomic.write_json, as the project's other result files are.

No timing here asserts anything: these helpers only measure and print.
"""

from __future__ import annotations

import math
import os
import platform
import statistics
import time
from dataclasses import asdict, dataclass
from typing import Callable, Sequence

import jax
import jax.numpy as jnp


@dataclass
class Timing:
    per_call_s: float      # median seconds per call over the repeats
    spread: float          # (slowest - fastest) / median over the repeats; noise indicator
    repeats: int
    number: int            # calls per repeat
    best_s: float = float("nan")  # fastest repeat's seconds per call (kept in the JSON)

    @property
    def calls_per_s(self) -> float:
        return 1.0 / self.per_call_s

    def to_dict(self) -> dict:
        return {**asdict(self), "calls_per_s": self.calls_per_s}


def measure(call: Callable[[], object], *, repeats: int = 5, min_time: float = 0.2,
            warmup: int = 1) -> Timing:
    """Median time per call of `call()` (which must block on its own result)."""
    return measure_group({"call": call}, repeats=repeats, min_time=min_time, warmup=warmup)["call"]


def measure_group(calls: dict, *, repeats: int = 5, min_time: float = 0.2,
                  warmup: int = 1) -> dict:
    """Times several callables with their repeats interleaved (A B C, A B C, ...).

    `calls` maps a name to `call` or to `(setup, call)`; `call()` must block on its own
    result, `setup()` (untimed) runs before each of that entry's repeats (e.g. to set a
    thread count). Each entry first runs `warmup` untimed calls (compilation, caches), then
    one calibration call that sets how many calls make one of its repeats last about
    `min_time` seconds. Interleaving the repeats means a slow phase of a shared machine
    hits every entry alike, so ratios between entries hold better than their absolute rates.
    Returns {name: Timing}.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    entries = {}
    for name, c in calls.items():
        setup, call = c if isinstance(c, tuple) else (None, c)
        if setup is not None:
            setup()
        for _ in range(max(warmup, 1)):
            call()
        t0 = time.perf_counter()
        call()
        single = max(time.perf_counter() - t0, 1e-9)
        entries[name] = (setup, call, max(1, int(math.ceil(min_time / single))), [])
    for _ in range(repeats):
        for setup, call, number, per_call in entries.values():
            if setup is not None:
                setup()
            t0 = time.perf_counter()
            for _ in range(number):
                call()
            per_call.append((time.perf_counter() - t0) / number)
    out = {}
    for name, (_, _, number, per_call) in entries.items():
        med = statistics.median(per_call)
        out[name] = Timing(med, (max(per_call) - min(per_call)) / med, repeats, number,
                           min(per_call))
    return out


def xla_flops(compiled) -> float | None:
    """XLA's FLOP count for a compiled program (None if the backend does not report one).

    XLA's cost analysis counts every elementwise op (integer ones too) and counts the body of
    a loop (`lax.scan`) once, not once per iteration.
    """
    try:
        ca = compiled.cost_analysis()
    except Exception:  # some backends do not implement it
        return None
    if isinstance(ca, (list, tuple)):  # older jax returned one dict per program
        ca = ca[0] if ca else None
    if not ca or "flops" not in ca:
        return None
    return float(ca["flops"])


def compile_aot(fn: Callable, *args):
    """jit + lower + compile `fn` for `args` -> (compiled, compile seconds, XLA FLOPs)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0, xla_flops(compiled)


def block(tree):
    """Blocks until every array in `tree` is computed; returns `tree`."""
    return jax.block_until_ready(tree)


def dense_flops(batch: int, n_in: int, n_out: int) -> int:
    """Matmul FLOPs of one dense layer's forward pass: a multiply and an add per weight per row."""
    return 2 * batch * n_in * n_out


def mlp_flops(batch: int, sizes: Sequence[int]) -> tuple[int, int]:
    """(forward, backward) matmul FLOPs of an MLP with layer widths sizes = (in, h1, ..., out).

    Backward = weight gradients (one matmul per layer, same cost as its forward) plus input
    gradients for every layer but the first (nothing upstream needs the gradient of the
    input). Bias adds, activations and optimiser arithmetic are not counted (they are
    O(batch x width), small next to the matmuls).
    """
    layers = list(zip(sizes[:-1], sizes[1:]))
    fwd = sum(dense_flops(batch, i, o) for i, o in layers)
    bwd = fwd + sum(dense_flops(batch, i, o) for i, o in layers[1:])
    return fwd, bwd


def measure_peak(sizes: Sequence[int] = (1024, 2048, 4096), *, repeats: int = 5,
                 min_time: float = 0.2, dtype=jnp.float32) -> dict:
    """Matmul throughput of jax on this machine: best median GFLOP/s over `sizes`.

    This is the 'peak' the roofline shares are taken against: what a large, perfectly
    shaped matmul achieves here, not the vendor's theoretical number. dtype float32 (the
    default, what every block here runs in) or bfloat16: bfloat16 inputs accumulated in
    float32 (`preferred_element_type`), the mixed precision a bf16 update would use.
    """
    per_size = {}
    matmul = (jnp.matmul if dtype == jnp.float32 else
              lambda x, y: jnp.matmul(x, y, preferred_element_type=jnp.float32))
    for n in sizes:
        a = jax.random.normal(jax.random.key(n), (n, n), jnp.float32).astype(dtype)
        b = jax.random.normal(jax.random.key(n + 1), (n, n), jnp.float32).astype(dtype)
        compiled, _, _ = compile_aot(matmul, a, b)
        t = measure(lambda: block(compiled(a, b)), repeats=repeats, min_time=min_time, warmup=1)
        per_size[n] = {"gflops": 2 * n**3 / t.per_call_s / 1e9, "spread": t.spread}
    best = max(per_size, key=lambda n: per_size[n]["gflops"])
    return {"gflops": per_size[best]["gflops"], "size": best, "per_size": per_size}


def fmt(x, digits: int = 3) -> str:
    """Short human number: 3 significant digits, k/M/G suffixes for large values."""
    if x is None:
        return "—"
    if isinstance(x, str):
        return x
    if not math.isfinite(x):
        return str(x)
    ax = abs(x)
    for div, suf in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if ax >= div:
            return f"{x / div:.{digits}g}{suf}"
    return f"{x:.{digits}g}"


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence]) -> str:
    """Rows (already formatted or numbers) as a markdown table string."""
    cells = [[fmt(c) if not isinstance(c, str) else c for c in row] for row in rows]
    for row in cells:
        if len(row) != len(headers):
            raise ValueError(f"row has {len(row)} cells, table has {len(headers)} columns: {row}")
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h)
              for i, h in enumerate(headers)]
    line = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(headers), sep, *(line(r) for r in cells)])


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info() -> dict:
    """Where and with what a run happened (printed with the tables)."""
    info = {
        "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
        "loadavg_start": os.getloadavg(),
    }
    return info


def tiny_synthetic_preset():
    """The tiny preset on a synthetic hopper-shaped dataset written to a fresh temporary folder
    (the `--quick` smoke test of the training-phase benchmarks)."""
    import tempfile
    from pathlib import Path

    from order_jax import config
    from order_jax.data.synthetic import write_synthetic

    path = Path(tempfile.mkdtemp()) / "synthetic.hdf5"
    write_synthetic(path)
    return config.preset("tiny", dataset=str(path))


def phase_updates(n: int) -> dict[str, int]:
    """Updates per timed call of each training phase: n, the proxy a quarter (its update scans
    a whole window)."""
    return {"vq": n, "head": n, "raw": n, "proxy": max(n // 4, 1)}


def add_phase_options(p, *, quick_help: str, updates: int, updates_help: str, repeats: int,
                      repeats_help: str) -> None:
    """--quick, --updates, --repeats, --out: the options the training-phase benchmarks
    (bench_paper.py, profile_phases.py) share, with each script's defaults and wording."""
    p.add_argument("--quick", action="store_true", help=quick_help)
    p.add_argument("--updates", type=int, default=updates, help=updates_help)
    p.add_argument("--repeats", type=int, default=repeats, help=repeats_help)
    p.add_argument("--out", default=None, help="JSON output (default: print only)")


def parse_phase_options(p, argv):
    """(args, updates per timed call of each phase): 4 each with --quick, else
    phase_updates(--updates); --updates below 4 or --repeats below 1 is a usage error."""
    a = p.parse_args(argv)
    if a.updates < 4 or a.repeats < 1:
        p.error("--updates must be >= 4 and --repeats >= 1")
    per_phase = phase_updates(a.updates)
    return a, (dict.fromkeys(per_phase, 4) if a.quick else per_phase)

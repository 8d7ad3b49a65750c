"""The host loop every training phase runs, the pipeline's and the extra methods' alike.

A phase is `total // chunk` calls of one jitted chunk program — `chunk` scanned updates,
vmapped over training seeds (`vmapped_chunk`) — and chunk c always runs with
fold_in(phase key, c), so a phase resumed after any checkpoint repeats the uninterrupted
run's numbers. After each chunk the loop refuses non-finite metrics (`on_nonfinite`), logs
one row per chunk (mean metrics per seed) to a shared JSONL log (order_jax.run_log.Log) and a
progress line with the phase's elapsed time and ETA, runs the caller's `after_chunk` hook
(evaluation between chunks), then saves a checkpoint every `checkpoint_every` chunks and at
the phase's end. Where the checkpoints live and how they are restored is the caller's
(`Checkpoints`); both the pipeline and the extra methods use order_jax.checkpoints (orbax).

  vmapped_chunk(update, sample, n, data_axes) -> chunk(state[S], data, keys[S]) -> (state, metrics[S, n])
  chunk_means(metrics) -> {name: [mean per seed]} ; format_means(means) -> one log line's metrics
  Progress(total_chunks, done)       elapsed and ETA of a phase, compile (first chunk) excluded
  run_chunks(...) -> (state, stopped)
"""

from __future__ import annotations

import time
from typing import Callable, Protocol

import jax
import numpy as np

from order_jax import training


def vmapped_chunk(update: Callable, sample: Callable, n: int, data_axes):
    """`n` sample+update steps in one lax.scan, vmapped over seeds (state and keys on axis 0,
    data on `data_axes`), jitted."""
    run = training.scan_fn(update, sample)
    return jax.jit(jax.vmap(lambda s, d, k: run(s, d, k, n), in_axes=(0, data_axes, 0)))


def chunk_keys(keys, c: int):
    """The keys of chunk c: fold_in(key, c) for every seed's phase key."""
    return jax.vmap(lambda k: jax.random.fold_in(k, c))(keys)


def chunk_means(metrics) -> dict[str, list[float]]:
    """Mean over the chunk's updates, one value per seed."""
    return {k: [float(x) for x in np.asarray(v).mean(axis=1)] for k, v in metrics.items()}


def format_means(means: dict[str, list[float]]) -> str:
    """The metrics of a progress line (seed means; diagnostics such as /v and /q left out)."""
    keep = [k for k in means if not k.endswith(("/v", "/q", "/commit", "/observed", "/adv_weight"))]
    return "  ".join(f"{k.split('/')[-1]}={np.mean(means[k]):.4g}" for k in keep)


def format_seconds(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else (f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s")


class Progress:
    """Elapsed time and ETA of a phase: the ETA extrapolates the chunks after the first one
    this call ran (that one includes compiling), so it settles from the second chunk on."""

    def __init__(self, total_chunks: int, done: int):
        self.total, self.start = total_chunks, done
        self.t0 = time.time()
        self.t_first = None

    def tick(self, c: int) -> str:
        """Called after chunk c finished: 'elapsed E, ETA T' (ETA '?' after the first chunk)."""
        now = time.time()
        if self.t_first is None:
            self.t_first = now
        left = self.total - c - 1
        ran = c - self.start                      # chunks timed after the first (compiled) one
        eta = "?" if ran < 1 else format_seconds((now - self.t_first) / ran * left)
        return f"elapsed {format_seconds(now - self.t0)}, ETA {eta if left else '0s'}"


class Checkpoints(Protocol):
    def save(self, chunks_done: int, step: int, state) -> None: ...


def run_chunks(name: str, chunk_fn: Callable, state, data, keys, *, total: int, chunk: int,
               n_seeds: int, start: int, rows, log: Callable[[str], None],
               on_nonfinite: Callable[[int, list[str]], None],
               checkpoints: Checkpoints | None = None, checkpoint_every: int = 0,
               after_chunk: Callable | None = None, stop_after: int | None = None,
               gather: Callable | None = None):
    """Runs chunks start .. total // chunk − 1 of phase `name`; returns (state, stopped).

    rows: a run_log.Log (one row per chunk: phase, chunk, step, seconds, steps_per_s,
    metrics). on_nonfinite(c, bad_names) must raise. after_chunk(c, step, state, n_chunks) runs
    after the row is logged and before the checkpoint (a kill in between redoes the chunk and
    its row). With `checkpoints` the state is saved every `checkpoint_every` chunks and after
    the last. stop_after=c: returns (state, True) right after chunk c's checkpoint decision.
    gather(means, seconds) -> (means, seconds): under jax.distributed, every process's seeds'
    means and the slowest process's time (before the non-finite check, so every process stops
    at the same chunk); n_seeds then counts every process's seeds."""
    n_chunks = total // chunk
    progress = Progress(n_chunks, start)
    for c in range(start, n_chunks):
        t_c = time.time()
        state, metrics = chunk_fn(state, data, chunk_keys(keys, c))
        means = chunk_means(metrics)
        dt = time.time() - t_c
        if gather is not None:
            means, dt = gather(means, dt)
        bad = [k for k, v in means.items() if not np.all(np.isfinite(v))]
        if bad:
            on_nonfinite(c, bad)
            raise FloatingPointError(f"[{name}] non-finite metrics {bad} at chunk {c}")
        step = (c + 1) * chunk
        row = {"phase": name, "chunk": c, "step": step, "seconds": round(dt, 3),
               "steps_per_s": round(chunk * n_seeds / dt, 1), "metrics": means}
        rows.append(row)
        log(f"[{name}] step {step}/{total}  {format_means(means)}  ({row['steps_per_s']:.0f} steps/s"
            f"{', compile included' if c == start else ''}; {progress.tick(c)})")
        if after_chunk is not None:
            after_chunk(c, step, state, n_chunks)
        if checkpoints is not None and checkpoint_every and (
                (c + 1) % checkpoint_every == 0 or c + 1 == n_chunks):
            checkpoints.save(c + 1, step, state)
        if stop_after == c:
            return state, True
    return state, False

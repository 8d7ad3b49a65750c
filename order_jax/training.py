"""Generic pieces every phase trains with: a pytree train state and `n` updates as one scan.

Every phase writes its update as a pure `(state, batch, key) -> (state, metrics)` and a
sampler `(key, data) -> batch` that reads a dataset already on device. `scan_fn` fuses `n`
sample+update pairs into one `lax.scan`, so no Python loop runs per update; the dataset is
an argument (not a closed-over constant), so the result can be jitted once and vmapped over
seeds, with per-seed or shared data. `map_rows` applies a row-wise function (a frozen encoder)
to a whole dataset a block of rows at a time, so its intermediates do not grow with the data.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax


class TrainState(NamedTuple):
    params: Any
    opt_state: Any
    step: Any  # int32 scalar


def create(params, optimizer: optax.GradientTransformation) -> TrainState:
    return TrainState(params, optimizer.init(params), jnp.zeros((), jnp.int32))


def apply_gradients(state: TrainState, grads, optimizer) -> TrainState:
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    return TrainState(optax.apply_updates(state.params, updates), opt_state, state.step + 1)


def scan_fn(update: Callable, sample: Callable) -> Callable:
    """Unjitted `run(state, data, key, n) -> (state, metrics stacked over n)`."""

    def run(state, data, key, n: int):
        def body(state, k):
            k_batch, k_update = jax.random.split(k)
            return update(state, sample(k_batch, data), k_update)

        return jax.lax.scan(body, state, jax.random.split(key, n))

    return run


def scan_updates(update: Callable, sample: Callable, data: Any = None) -> Callable:
    """Jitted `train(state, key, n)` over a fixed on-device `data`; n is static."""
    run = jax.jit(scan_fn(update, sample), static_argnums=3)
    return lambda state, key, n: run(state, data, key, n)


#: Rows per block of `map_rows`. The VQ encoder's activations are ~2 KB per row and training
#: seed ([factors, hidden] float32 per hidden layer, plus the code distances), so a block keeps
#: them near 35 MB per seed. Mapped over all rows at once they grew 6 KB per row at 3 seeds
#: (peak RSS 1.8 GB at 200k rows, 3.7 GB at 500k; docs/results/maze-head-memory.json): the
#: out-of-memory kill of a 1M-transition run.
ROW_BLOCK = 1 << 14


def map_rows(f: Callable, params: Any, rows, block: int = ROW_BLOCK, row_axis: int = 0):
    """`f(params, rows)` for a row-wise `f` (output row i depends on input row i alone),
    computed `block` rows at a time in one `lax.map`; the last block is padded with zero rows
    whose outputs are dropped. `row_axis`: the axis of the rows in f's outputs (1 when f is
    vmapped over seeds). Call it inside jit."""
    n = rows.shape[0]
    block = max(1, min(block, n))
    nb = -(-n // block)
    padded = jnp.pad(rows, [(0, nb * block - n)] + [(0, 0)] * (rows.ndim - 1))
    outs = jax.lax.map(lambda xb: f(params, xb), padded.reshape((nb, block) + rows.shape[1:]))

    def merge(y):                      # [nb, ..., block, ...] -> [..., n, ...]
        y = jnp.moveaxis(y, 0, row_axis)
        y = y.reshape(y.shape[:row_axis] + (nb * block,) + y.shape[row_axis + 2:])
        return jax.lax.slice_in_dim(y, 0, n, axis=row_axis)

    return jax.tree.map(merge, outs)


def map_rows_per_seed(f: Callable) -> Callable:
    """jit(params [S, ...], rows [N, ...]) -> f(params_s, rows) for every seed s, stacked
    [S, N, ...]: one set of rows shared by every seed's params, mapped in row blocks."""
    per_seed = jax.vmap(f, in_axes=(0, None))
    return jax.jit(lambda params, rows: map_rows(per_seed, params, rows, row_axis=1))

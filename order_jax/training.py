"""Generic pieces every phase trains with: a pytree train state and `n` updates as one scan.

Every phase writes its update as a pure `(state, batch, key) -> (state, metrics)` and a
sampler `(key, data) -> batch` that reads a dataset already on device. `scan_fn` fuses `n`
sample+update pairs into one `lax.scan`, so no Python loop runs per update; the dataset is
an argument (not a closed-over constant), so the result can be jitted once and vmapped over
seeds, with per-seed or shared data.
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

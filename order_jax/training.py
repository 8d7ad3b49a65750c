"""Generic pieces every phase trains with: a pytree train state and `n` updates as one scan.

Every phase writes its update as a pure `(state, batch, key) -> (state, metrics)` and a
sampler `key -> batch` that reads a dataset already on device; `scan_updates` fuses `n`
sample+update pairs into one jitted `lax.scan`, so no Python loop runs per update.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import optax


class TrainState(NamedTuple):
    params: Any
    opt_state: Any
    step: Any  # int32 scalar


def create(params, optimizer: optax.GradientTransformation) -> TrainState:
    import jax.numpy as jnp

    return TrainState(params, optimizer.init(params), jnp.zeros((), jnp.int32))


def apply_gradients(state: TrainState, grads, optimizer) -> TrainState:
    updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
    return TrainState(optax.apply_updates(state.params, updates), opt_state, state.step + 1)


def scan_updates(update: Callable, sample: Callable) -> Callable:
    """Returns jitted `run(state, key, n) -> (state, metrics stacked over n)`; n is static."""

    def body(state, key):
        k_batch, k_update = jax.random.split(key)
        return update(state, sample(k_batch), k_update)

    def run(state, key, n: int):
        return jax.lax.scan(body, state, jax.random.split(key, n))

    return jax.jit(run, static_argnums=2)

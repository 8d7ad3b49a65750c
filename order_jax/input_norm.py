"""Standardised inputs for the raw-state IQL, an option (`TrainConfig.raw_input`).

By default the raw-state IQL behind IQL_FZ / IQL_FA / the full-state oracle reads unscaled
states, as the reference IQL does on locomotion (`raw_input="raw"`). ORDER's decision head
reads z standardised per factor (`VQConfig.head_input`) and IQL_R standardises its
observations by the data's mean and std (baselines.recurrent_iql); `raw_input="standardized"`
gives the raw-state IQL the same (CORL's IQL does this, with the same ε). Measured at the
quick preset's 20k updates it helps on walker2d and halfcheetah and hurts on hopper
(docs/RESULTS.md, "The raw-state IQL's inputs"), so it is not the default.

The raw phase trains on standardised observations; the actor it exports has the affine map
folded into its first layer (W' = W / σ, b' = b − μ · W'), so a saved raw-state policy reads
raw observations whichever way it was trained and everything downstream (fills, eval.py,
the raw-state proxy) is unchanged. The fold is exact in real arithmetic; in float32 the
actions agree to ~1e-6 for offsets |μ / σ| of order 1 and to ~1e-5 where they reach tens
(cancellation in x · W' − μ · W'; tests/test_input_norm.py).

Public: RAW_INPUTS, EPS, Stats, observation_stats, stats_for, standardize, standardize_batch,
fold_into_first_layer.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from order_jax.choices import check_choice

#: TrainConfig.raw_input values: the default first.
RAW_INPUTS = ("raw", "standardized")

#: Added to every factor's std: a factor constant in the data gets scale 1 / EPS, not 1 / 0.
EPS = 1e-3


class Stats(NamedTuple):
    mean: Any   # [M] float32
    std: Any    # [M] float32, std + EPS


def observation_stats(observations) -> Stats:
    """Per-factor mean and std + EPS of `observations` [N, M], computed in float64 on host."""
    o = np.asarray(observations, np.float64)
    return Stats(jnp.asarray(o.mean(0), jnp.float32), jnp.asarray(o.std(0) + EPS, jnp.float32))


def stats_for(raw_input: str, observations) -> Stats | None:
    """The statistics the raw phase standardises by, or None for raw_input="raw"."""
    check_choice("TrainConfig", "raw_input", raw_input, RAW_INPUTS)
    return observation_stats(observations) if raw_input == "standardized" else None


def standardize(x, stats: Stats):
    """(x − mean) / std over the last axis."""
    return (x - stats.mean) / stats.std


def standardize_batch(batch, stats: Stats | None):
    """A transition batch (any NamedTuple with observations / next_observations) with both
    standardised; unchanged for stats None."""
    if stats is None:
        return batch
    return batch._replace(observations=standardize(batch.observations, stats),
                          next_observations=standardize(batch.next_observations, stats))


def fold_into_first_layer(params, stats: Stats | None):
    """Network variables trained on standardised inputs -> the same function of raw inputs.

    `params`: flax variables of a `nets.MLP`-trunk network (GaussianActor, ValueNet), possibly
    stacked over leading (seed) axes: the first layer is params["params"]["MLP_0"]["Dense_0"]
    with kernel [..., M, H]. Returns new variables; stats None returns `params` itself."""
    if stats is None:
        return params
    try:
        first = params["params"]["MLP_0"]["Dense_0"]
        kernel, bias = first["kernel"], first["bias"]
    except (KeyError, TypeError):
        raise ValueError("fold_into_first_layer: expected params['params']['MLP_0']['Dense_0'] "
                         "with a kernel and a bias") from None
    if kernel.shape[-2] != stats.mean.shape[-1]:
        raise ValueError(f"fold_into_first_layer: the first layer reads {kernel.shape[-2]} inputs, "
                         f"the statistics have {stats.mean.shape[-1]} factors")
    k = kernel / stats.std[:, None]
    b = bias - jnp.einsum("m,...mh->...h", stats.mean, k)
    trunk = {**params["params"]["MLP_0"], "Dense_0": {**first, "kernel": k, "bias": b}}
    return {**params, "params": {**params["params"], "MLP_0": trunk}}

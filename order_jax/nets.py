"""Flax (linen) networks shared by every phase: MLPs, the IQL actor and critics, and a GRU
that runs over time as a `lax.scan`."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class MLP(nn.Module):
    """ReLU MLP; `features` lists every layer width, the last one is the output.
    `layer_norm` normalises the first layer's pre-activations (LayerNorm, learned scale and
    offset), so the rest of the network sees the same scale whatever the input's."""

    features: Sequence[int]
    activate_final: bool = False
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x):
        for i, width in enumerate(self.features):
            x = nn.Dense(width, kernel_init=nn.initializers.variance_scaling(
                2.0 if i < len(self.features) - 1 else 1.0, "fan_avg", "uniform"))(x)
            hidden = i < len(self.features) - 1 or self.activate_final
            if hidden and i == 0 and self.layer_norm:
                x = nn.LayerNorm()(x)
            if hidden:
                x = nn.relu(x)
        return x


class GaussianActor(nn.Module):
    """Gaussian policy with tanh-squashed mean and a state-independent log-std (IQL's actor)."""

    hidden: Sequence[int]
    act_dim: int
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x):
        h = MLP(tuple(self.hidden), activate_final=True, layer_norm=self.layer_norm)(x)
        mean = jnp.tanh(nn.Dense(self.act_dim)(h))
        log_std = self.param("log_std", nn.initializers.zeros, (self.act_dim,))
        log_std = jnp.clip(log_std, self.log_std_min, self.log_std_max)
        return mean, jnp.broadcast_to(log_std, mean.shape)


class ValueNet(nn.Module):
    hidden: Sequence[int]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x):
        return MLP((*self.hidden, 1), layer_norm=self.layer_norm)(x)[..., 0]


class TwinQ(nn.Module):
    """Two independent Q(s, a) heads; returns (q1, q2)."""

    hidden: Sequence[int]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x, a):
        xa = jnp.concatenate([x, a], axis=-1)
        q1 = MLP((*self.hidden, 1), name="q1", layer_norm=self.layer_norm)(xa)[..., 0]
        q2 = MLP((*self.hidden, 1), name="q2", layer_norm=self.layer_norm)(xa)[..., 0]
        return q1, q2


def gaussian_log_prob(mean, log_std, x):
    """Log density of a diagonal Gaussian, summed over the last axis."""
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gru_scan(cell: nn.GRUCell, params, carry, xs, resets=None, unroll: int = 1):
    """Runs a GRU cell over time axis 1 of xs [B, T, F]; returns (final carry, outputs [B, T, H]).

    `resets` [B, T] (1 at an episode's first step) zeroes the carry before that step, so one
    window can hold the end of one episode and the start of the next. `unroll`: steps per loop
    iteration (lax.scan's unroll); on a CPU a short scan of small matmuls is dominated by the
    loop's per-iteration cost, which unrolling removes.
    """
    xs_t = jnp.swapaxes(xs, 0, 1)
    resets_t = None if resets is None else jnp.swapaxes(resets, 0, 1)

    def step(h, inp):
        if resets_t is None:
            x = inp
        else:
            x, r = inp
            h = jnp.where(r[:, None] > 0, jnp.zeros_like(h), h)
        h, y = cell.apply(params, h, x)
        return h, y

    inputs = xs_t if resets_t is None else (xs_t, resets_t)
    carry, ys = jax.lax.scan(step, carry, inputs, unroll=unroll)
    return carry, jnp.swapaxes(ys, 0, 1)

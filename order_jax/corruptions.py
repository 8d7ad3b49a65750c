"""Observation corruptions beyond masks: noisy, biased, stale, delayed and stuck sensors.

The paper leaves "perturbations and noises" to future work; these scenarios evaluate a policy
trained on clean states when its sensors misreport instead of going silent. Each has a
strength s in [0, 1], swept like the missing ratio η (the sweep's `ratios`), and nothing
tells the policy which readings are wrong: it is handed the corrupted observation with a mask
of all ones. For factor i with dataset standard deviation σ_i (`scale`), true reading o_t^i
and shown reading õ_t^i:

  noise  õ_t^i = o_t^i + s σ_i ε_t^i,   ε_t^i ~ N(0, 1), a fresh draw every step;
  bias   õ_t^i = o_t^i + s σ_i b^i,     b^i ~ N(0, 1), drawn once per episode;
  stale  õ_t^i = õ_{t−1}^i if u_t^i < s and t ≥ 1, else o_t^i;   u_t^i ~ U[0, 1) every step
         (sample-and-hold: a stale reading repeats what the sensor showed last, never flagged);
  delay  õ_t = o_{max(t−k, 0)}, k = delay_steps(s) = round(MAX_DELAY · s), halves rounded up
         (s = 0.25: k = 3); the whole observation arrives k steps late, and until k steps have
         passed the sensor shows the episode's first reading;
  stuck  õ_t^i = o_0^i at every t if v^i < s, else o_t^i;   v^i ~ U[0, 1), once per episode.

Every draw comes from the row's own corruption key and does not depend on s, so for one key
the corruptions are nested across strengths: a reading stale, stuck or delayed at s is so at
every s' > s, and noise and bias are the same draw scaled by s. s = 0 shows o_t exactly.

The state a row needs between steps (the last shown readings, the first reading, the last
MAX_DELAY + 1 true readings) is a `Carry`; it is re-initialised at a row's step 0, so a slot
that takes a new episode never shows the previous one's readings.

  NAMES, DESCRIPTIONS, MAX_DELAY, NONE / NOISE / BIAS / STALE / DELAY / STUCK (kind codes 0..5)
  Rows(kind [B] int32, strength [B] f32, key [B, 2])   what corrupts each row; kind 0 = clean
  delay_steps(strength) -> int32 k
  init_carry(B, M) -> Carry
  observe(rows, scale [M], carry, obs [B, M], t [B]) -> (shown [B, M], carry)
      skips all work (one lax.cond) when no row of the batch is corrupted
  observation_scale(observations [N, M]) -> [M] float32   the per-factor std σ
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

NAMES = ("noise", "bias", "stale", "delay", "stuck")
NONE, NOISE, BIAS, STALE, DELAY, STUCK = range(6)
DESCRIPTIONS = {
    "noise": "additive Gaussian noise every step, σ = s × the factor's dataset std",
    "bias": "a constant offset per factor for the episode, N(0, (s × dataset std)²)",
    "stale": "each factor, each step, repeats its last shown reading w.p. s (sample-and-hold)",
    "delay": "the whole observation arrives k = round(10 s) steps late (halves up)",
    "stuck": "each factor w.p. s shows its first reading for the whole episode",
}
MAX_DELAY = 10
# round(MAX_DELAY · s) is meant of the decimal s: MAX_DELAY · s in float32 can land just below
# a half it equals exactly (s = 0.35 gives 3.4999998), so a small tolerance rounds it up.
_HALF_TOL = 1e-4


class Rows(NamedTuple):
    kind: jax.Array        # [B] int32: NONE (clean) or one of NOISE..STUCK
    strength: jax.Array    # [B] float32 s in [0, 1]
    key: jax.Array         # [B, 2] the row's corruption key


class Carry(NamedTuple):
    held: jax.Array        # [B, M] what the stale sensor showed last
    first: jax.Array       # [B, M] the episode's first true reading
    history: jax.Array     # [B, MAX_DELAY + 1, M] true readings, history[:, j] = o_{t−1−j}


def kind_of(name: str) -> int:
    """The kind code of a corruption name (NOISE..STUCK)."""
    if name not in NAMES:
        raise ValueError(f"unknown corruption {name!r}; expected one of {NAMES}")
    return NAMES.index(name) + 1


def delay_steps(strength):
    """k = round(MAX_DELAY · s), halves rounded up, as int32 (elementwise)."""
    s = jnp.asarray(strength, jnp.float32)
    return jnp.floor(MAX_DELAY * s + 0.5 + _HALF_TOL).astype(jnp.int32)


def init_carry(batch_size: int, num_factors: int) -> Carry:
    z = jnp.zeros((batch_size, num_factors), jnp.float32)
    return Carry(z, z, jnp.zeros((batch_size, MAX_DELAY + 1, num_factors), jnp.float32))


def _draws(key, t, M: int):
    """One row's draws: (ε_t, u_t) of step t and (b, v) of the episode, each [M]."""
    k_step, k_episode = jax.random.fold_in(key, 0), jax.random.fold_in(key, 1)
    k_t = jax.random.fold_in(k_step, t)
    eps = jax.random.normal(jax.random.fold_in(k_t, 0), (M,))
    u = jax.random.uniform(jax.random.fold_in(k_t, 1), (M,))
    b = jax.random.normal(jax.random.fold_in(k_episode, 0), (M,))
    v = jax.random.uniform(jax.random.fold_in(k_episode, 1), (M,))
    return eps, u, b, v


def _corrupt(rows: Rows, scale, carry: Carry, obs, t):
    B, M = obs.shape
    start = (t == 0)[:, None]
    first = jnp.where(start, obs, carry.first)
    held = jnp.where(start, obs, carry.held)             # at t = 0 there is nothing to repeat
    # Before step 0 the history holds the first reading, so a delay shows o_0 until k steps pass.
    past = jnp.where(start[:, None], obs[:, None], carry.history)
    history = jnp.concatenate([obs[:, None], past[:, :-1]], axis=1)   # history[:, j] = o_{t−j}
    eps, u, b, v = jax.vmap(_draws, in_axes=(0, 0, None))(rows.key, t, M)
    s = rows.strength[:, None]
    sigma = s * jnp.asarray(scale, jnp.float32)
    stale = jnp.where(u < s, held, obs)
    k = jnp.clip(delay_steps(rows.strength), 0, MAX_DELAY)
    delayed = jnp.take_along_axis(history, k[:, None, None], axis=1)[:, 0]
    options = jnp.stack([obs, obs + sigma * eps, obs + sigma * b, stale, delayed,
                         jnp.where(v < s, first, obs)])                # [6, B, M], by kind
    kind = jnp.clip(rows.kind, NONE, STUCK)
    shown = jnp.take_along_axis(options, kind[None, :, None], axis=0)[0]
    return shown, Carry(stale, first, history)


def observe(rows: Rows, scale, carry: Carry, obs, t):
    """The readings B rows show at their steps t [B] (t = 0: a row's first step), and the
    carry for the next step. Rows of kind NONE show `obs` unchanged."""
    t = jnp.broadcast_to(jnp.asarray(t, jnp.int32), rows.kind.shape)
    # A batch without a corrupted row (every mask scenario) skips the draws entirely.
    return jax.lax.cond(jnp.any(rows.kind != NONE), _corrupt, lambda r, s, c, o, t_: (o, c),
                        rows, scale, carry, obs, t)


def observation_scale(observations) -> np.ndarray:
    """σ: each factor's standard deviation over the dataset's observations [N, M] (float64
    accumulation, as float32), the scale noise and bias are drawn with."""
    obs = np.asarray(observations, np.float64)
    if obs.ndim != 2 or obs.shape[0] < 2:
        raise ValueError(f"observation_scale: expected observations [N >= 2, M], got shape {obs.shape}")
    return obs.std(axis=0).astype(np.float32)

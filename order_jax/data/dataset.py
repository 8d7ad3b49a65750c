"""Datasets on device: ``Transitions`` pytree, episode boundaries, reward scaling, statistics,
and jit-able sampling of transition batches and fixed-length trajectory windows.

Host side (NumPy, once): ``episode_ends`` (boundaries as the IQL reference finds them, plus
timeouts), ``episode_returns``, ``from_arrays`` (D4RL-schema dict -> device ``Transitions``),
``scale_rewards``, ``make_episodes`` (the window index), ``dataset_stats``.
Device side (inside jit): ``sample_batch``, ``sample_windows`` and ``windows_at``.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from order_jax.data.formats import validate_arrays

#: Two observations closer than this (L2) are the same state (the IQL reference's threshold).
MISMATCH_TOL = 1e-6


class Transitions(NamedTuple):
    """Flat transitions, N rows. ``dones`` = 1 only at true terminals (no bootstrapping);
    ``episode_ends`` = 1 at the last row of every episode (terminal, timeout, obs/next_obs
    mismatch, or the dataset's last row) -- the reference IQL's ``dones_float`` plus timeouts."""

    observations: jax.Array  # [N, M] float32
    actions: jax.Array  # [N, A] float32
    rewards: jax.Array  # [N] float32
    next_observations: jax.Array  # [N, M] float32
    dones: jax.Array  # [N] float32
    episode_ends: jax.Array  # [N] float32


class Episodes(NamedTuple):
    """Window index over ``data``, built once on host by :func:`make_episodes`."""

    data: Transitions
    first: jax.Array  # [N] int32: row index of the first step of each row's episode
    last: jax.Array  # [N] int32: row index of the last step of each row's episode
    window_starts: jax.Array  # [W] int32: rows a window may start at (uniformly drawn)


class Windows(NamedTuple):
    """B windows of T consecutive steps of one episode each; steps past the episode's end are
    zero-padded and have ``valid`` = 0."""

    observations: jax.Array  # [B, T, M]
    actions: jax.Array  # [B, T, A]
    prev_actions: jax.Array  # [B, T, A]  a_{t-1}; zeros at the episode's first step
    rewards: jax.Array  # [B, T]
    prev_rewards: jax.Array  # [B, T]  r_{t-1}; zero at the episode's first step
    next_observations: jax.Array  # [B, T, M]
    dones: jax.Array  # [B, T]  1 at a true terminal
    valid: jax.Array  # [B, T]  1 inside the episode
    starts: jax.Array  # [B, T]  1 at the episode's first step (reset a recurrent carry)
    rows: jax.Array  # [B, T] int32 row of each step in the flat data (clipped where invalid)


# ---------------------------------------------------------------------------------------------
# host: episodes, returns, conversion


def episode_ends(arrays: Mapping[str, np.ndarray]) -> np.ndarray:
    """[N] bool, True at the last row of each episode: ``terminals`` or ``timeouts`` set, or
    ``observations[i+1]`` differs from ``next_observations[i]`` (L2 > 1e-6, as the IQL
    reference's ``dones_float``), and always at the last row."""
    obs = np.asarray(arrays["observations"])
    nxt = np.asarray(arrays["next_observations"])
    ends = np.asarray(arrays["terminals"]).astype(bool) | np.asarray(arrays["timeouts"]).astype(bool)
    if len(obs) > 1:
        gap = np.linalg.norm(obs[1:].astype(np.float64) - nxt[:-1].astype(np.float64), axis=-1)
        ends[:-1] |= gap > MISMATCH_TOL
    ends[-1] = True
    return ends


def episode_bounds(ends: Any) -> tuple[np.ndarray, np.ndarray]:
    """(first row, length) of every episode from an [N] 0/1 ``episode_ends`` array."""
    ends = np.asarray(ends).astype(bool)
    last = np.flatnonzero(ends)
    first = np.concatenate([[0], last[:-1] + 1])
    return first, last - first + 1


def episode_returns(rewards: Any, ends: Any) -> np.ndarray:
    """[E] float64 undiscounted return of each episode (``ends`` as from :func:`episode_ends`
    or ``Transitions.episode_ends``)."""
    first, _ = episode_bounds(ends)
    return np.add.reduceat(np.asarray(rewards, dtype=np.float64), first)


def from_arrays(arrays: Mapping[str, np.ndarray], action_clip: float | None = None) -> Transitions:
    """Validated D4RL-schema dict (as the readers return) -> ``Transitions`` on device (float32).

    ``action_clip``: clip actions to [-c, c] (the IQL reference uses 1 - 1e-5 so that a tanh
    actor's log-likelihood stays finite); None keeps them as they are."""
    validate_arrays(arrays, "<arrays>")
    actions = np.asarray(arrays["actions"], np.float32)
    if action_clip is not None:
        actions = np.clip(actions, -action_clip, action_clip)
    return Transitions(
        observations=jnp.asarray(arrays["observations"], jnp.float32),
        actions=jnp.asarray(actions),
        rewards=jnp.asarray(arrays["rewards"], jnp.float32),
        next_observations=jnp.asarray(arrays["next_observations"], jnp.float32),
        dones=jnp.asarray(np.asarray(arrays["terminals"]).astype(np.float32)),
        episode_ends=jnp.asarray(episode_ends(arrays).astype(np.float32)),
    )


def reward_scale(data: Transitions, target: float = 1000.0) -> float:
    """``target / (max episode return - min episode return)`` (the IQL reference's locomotion
    normalisation); raises ValueError when all episodes have the same return."""
    rets = episode_returns(data.rewards, data.episode_ends)
    spread = float(rets.max() - rets.min())
    if not spread > 0:
        raise ValueError(
            f"reward scaling needs episodes with different returns; got {len(rets)} episode(s) "
            f"with returns in [{rets.min()}, {rets.max()}]"
        )
    return target / spread


def scale_rewards(data: Transitions, target: float = 1000.0) -> tuple[Transitions, float]:
    """Rewards × ``target / (max_return - min_return)`` over episodes; returns (data, factor)."""
    factor = reward_scale(data, target)
    return data._replace(rewards=data.rewards * jnp.float32(factor)), factor


def dataset_stats(data: Transitions | Mapping[str, np.ndarray]) -> dict[str, float]:
    """Episodes, transitions, terminals and episode return/length statistics (host floats).
    Accepts ``Transitions`` or a D4RL-schema dict of arrays."""
    if isinstance(data, Transitions):
        rewards, ends, dones = data.rewards, data.episode_ends, data.dones
    else:
        rewards, ends, dones = data["rewards"], episode_ends(data), data["terminals"]
    rets = episode_returns(rewards, ends)
    _, lengths = episode_bounds(ends)
    return {
        "num_transitions": int(len(np.asarray(rewards))),
        "num_episodes": int(len(rets)),
        "num_terminals": int(np.asarray(dones).astype(bool).sum()),
        "return_mean": float(rets.mean()),
        "return_std": float(rets.std()),
        "return_min": float(rets.min()),
        "return_max": float(rets.max()),
        "length_mean": float(lengths.mean()),
        "length_min": int(lengths.min()),
        "length_max": int(lengths.max()),
    }


def make_episodes(data: Transitions, min_len: int = 1, from_start: bool = False) -> Episodes:
    """Window index for :func:`sample_windows`. A window may start at any row that has at least
    ``min_len`` steps left in its episode (episodes shorter than ``min_len`` still offer their
    first row), so ``min_len`` = T avoids padded windows except in short episodes.
    ``from_start``: windows start only at episodes' first rows (each episode equally likely),
    so a recurrent model run over a window starts from the episode's start."""
    first, lengths = episode_bounds(np.asarray(data.episode_ends))
    ep_first = np.repeat(first, lengths).astype(np.int32)
    ep_last = np.repeat(first + lengths - 1, lengths).astype(np.int32)
    rows = np.arange(len(ep_first))
    left = ep_last - rows + 1
    ep_len = np.repeat(lengths, lengths)
    ok = (left >= min_len) | ((rows == ep_first) & (ep_len < min_len))
    if from_start:
        ok = rows == ep_first
    return Episodes(
        data=data,
        first=jnp.asarray(ep_first),
        last=jnp.asarray(ep_last),
        window_starts=jnp.asarray(rows[ok].astype(np.int32)),
    )


# ---------------------------------------------------------------------------------------------
# device: sampling (call inside jit; sizes are static)


def sample_batch(key: jax.Array, data, batch_size: int):
    """``batch_size`` rows drawn uniformly with replacement from any pytree of arrays with
    the rows on axis 0 and a ``rewards`` field (``Transitions``, ``iql.Batch``)."""
    idx = jax.random.randint(key, (batch_size,), 0, data.rewards.shape[0])
    return jax.tree.map(lambda x: x[idx], data)


@partial(jax.jit, static_argnames=("batch_size", "length"))
def sample_windows(key: jax.Array, episodes: Episodes, batch_size: int, length: int) -> Windows:
    """``batch_size`` windows of ``length`` steps, each starting at a row drawn uniformly from
    ``episodes.window_starts`` and staying inside that row's episode (padded past its end)."""
    start = episodes.window_starts[
        jax.random.randint(key, (batch_size,), 0, episodes.window_starts.shape[0])
    ]
    return windows_at(episodes, start, length)


def windows_at(episodes: Episodes, start: jax.Array, length: int) -> Windows:
    """Windows of ``length`` steps starting at rows ``start`` [B] (any rows, e.g. a stream's
    current position), each staying inside its start row's episode (padded past its end)."""
    d = episodes.data
    n = d.rewards.shape[0]
    t = start[:, None] + jnp.arange(length)[None, :]  # [B, T]
    valid = t <= episodes.last[start][:, None]
    rows = jnp.minimum(t, n - 1)
    first = episodes.first[start][:, None]
    has_prev = valid & (t > first)  # a previous step of the same episode exists
    prev = jnp.maximum(t - 1, 0)
    vf = valid.astype(jnp.float32)

    def take(x, r, m):
        m = m.astype(x.dtype).reshape(m.shape + (1,) * (x.ndim - 1))
        return x[r] * m

    return Windows(
        observations=take(d.observations, rows, valid),
        actions=take(d.actions, rows, valid),
        prev_actions=take(d.actions, prev, has_prev),
        rewards=take(d.rewards, rows, valid),
        prev_rewards=take(d.rewards, prev, has_prev),
        next_observations=take(d.next_observations, rows, valid),
        dones=take(d.dones, rows, valid),
        valid=vf,
        starts=((t == first) & valid).astype(jnp.float32),
        rows=rows.astype(jnp.int32),
    )

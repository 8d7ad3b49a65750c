"""A small synthetic hopper-sized dataset, for tests and benchmarks that need a file to train
on without the embedded data's size.

  write_synthetic(path, n=2400, obs_dim=11, act_dim=3, seed=0)   order-jax HDF5 at `path`:
      random-walk episodes of 120 steps driven by the actions; every other episode ends in a
      terminal, the rest in a timeout; reward obs[0] − 0.1·|a|².
"""

from __future__ import annotations

import numpy as np

from order_jax.data import formats


def write_synthetic(path, n=2400, obs_dim=11, act_dim=3, seed=0):
    """Hopper-sized random-walk episodes; the reward depends on state and action."""
    rng = np.random.default_rng(seed)
    ep_len = 120
    obs = np.zeros((n + 1, obs_dim), np.float32)
    act = np.tanh(rng.normal(size=(n, act_dim))).astype(np.float32)
    for t in range(n):
        start = t % ep_len == 0
        base = rng.normal(size=obs_dim) if start else obs[t]
        obs[t] = base if start else obs[t]
        obs[t + 1] = 0.9 * obs[t] + 0.1 * np.pad(act[t], (0, obs_dim - act_dim)) + 0.05 * rng.normal(size=obs_dim)
    nxt = obs[1:].copy()
    obs = obs[:-1]
    ends = (np.arange(n) % ep_len) == ep_len - 1
    term = ends & ((np.arange(n) // ep_len) % 2 == 0)
    rew = (obs[:, 0] - 0.1 * np.sum(act**2, axis=1)).astype(np.float32)
    formats.write_dataset(str(path), dict(observations=obs, actions=act, rewards=rew, next_observations=nxt,
                                          terminals=term, timeouts=ends & ~term), {"env": "hopper", "level": "synthetic"})

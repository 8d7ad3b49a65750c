#!/usr/bin/env python
"""Does a row of vmap(env.step) (MJX hopper) depend on the slot it sits in?

Steps 64 hopper states 30 times with random actions, then the same states and actions with
the rows rolled by 1, 3 and 8 slots, and prints how many rows' observations differ (bitwise)
and by how much. One host device, single-threaded Eigen.

    python benchmarks/slot_dependence.py
"""
import os
os.environ["XLA_FLAGS"]="--xla_force_host_platform_device_count=1 --xla_cpu_multi_thread_eigen=false"
import jax, jax.numpy as jnp, numpy as np
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from order_jax import envs  # noqa: E402
env = envs.make_env("hopper")
B = 64
keys = jax.random.split(jax.random.PRNGKey(1), B)
st = jax.jit(jax.vmap(env.reset))(keys)
step = jax.jit(jax.vmap(env.step))
acts = jax.random.uniform(jax.random.PRNGKey(2), (30, B, 3), minval=-1, maxval=1)
s = st
for t in range(30): s = step(s, acts[t])
for shift in (1, 3, 8):
    p = np.roll(np.arange(B), shift)
    s2 = jax.tree.map(lambda a: a[p], st)
    for t in range(30): s2 = step(s2, acts[t][p])
    d = np.abs(np.asarray(s.obs)[p] - np.asarray(s2.obs))
    print(shift, "max |obs diff| after 30 steps", d.max(), "rows differing", int((d > 0).any(1).sum()), flush=True)

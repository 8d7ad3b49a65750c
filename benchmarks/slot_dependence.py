#!/usr/bin/env python
"""Does a row of vmap(env.step) (MJX hopper) depend on the slot it sits in?

Steps 64 hopper states 30 times with random actions, then the same states and actions with
the rows rolled by 1, 3 and 8 slots, and prints how many rows' observations differ (bitwise)
and by how much; then keeps the even slots' rows and puts other states and actions in the
odd slots, and prints how many of the kept rows change. One host device, single-threaded Eigen.

    python benchmarks/slot_dependence.py
"""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from order_jax import xla_flags  # noqa: E402  (imports no JAX)

xla_flags.set_host_devices(1)
xla_flags.single_thread_eigen()
import jax, jax.numpy as jnp, numpy as np  # noqa: E402, E401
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
# The same slots with other neighbours: even slots keep their rows, odd slots get other states
# and actions; a row that depended on its neighbours' data would change here.
st_other = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(9), B))
acts_o = jax.random.uniform(jax.random.PRNGKey(5), (30, B, 3), minval=-1, maxval=1)
keep = np.arange(B) % 2 == 0
mix = jax.tree.map(lambda a, b: jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), st, st_other)
s2 = mix
for t in range(30): s2 = step(s2, jnp.where(keep[:, None], acts[t], acts_o[t]))
d = np.abs(np.asarray(s.obs)[keep] - np.asarray(s2.obs)[keep])
print("same slots, other neighbours: max |obs diff|", d.max(), "rows differing", int((d > 0).any(1).sum()),
      "of", int(keep.sum()), flush=True)

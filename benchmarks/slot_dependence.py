#!/usr/bin/env python
"""Does a row of vmap(env.step) (MJX hopper) depend on the slot it sits in?

Steps 64 hopper states 30 times with random actions, then the same states and actions with
the rows rolled by 1, 3 and 8 slots, and prints how many rows' observations differ (bitwise)
and by how much; then keeps the even slots' rows and puts other states and actions in the
odd slots, and prints how many of the kept rows change. One host device, single-threaded Eigen.

    python benchmarks/slot_dependence.py
    python benchmarks/slot_dependence.py --classes 16,48,64,72 [--out FILE.json]

`--classes B1,B2,...`: for each batch width B, B copies of one start state stepped 60 times
with one action sequence (3 start states), compiled with the sweep's compiler options
(evaluate.SWEEP_COMPILER_OPTIONS); positions whose observations end bitwise equal form a class.
Prints each class as a range of positions, and writes them to FILE.json.
"""
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from order_jax import xla_flags  # noqa: E402  (imports no JAX)

xla_flags.set_host_devices(1)
xla_flags.single_thread_eigen()
import jax, jax.numpy as jnp, numpy as np  # noqa: E402, E401
from order_jax import atomic, envs, evaluate, revision  # noqa: E402
env = envs.make_env("hopper")


def position_classes(B: int, states: int = 3, steps: int = 60) -> list:
    """[(first, last) position ranges of each class] per start state, for batch width B."""
    spec = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), B))
    step = jax.jit(jax.vmap(env.step)).lower(spec, jax.ShapeDtypeStruct((B, 3), jnp.float32)) \
        .compile(evaluate.compiler_options())
    out = []
    for seed in range(states):
        s = jax.vmap(env.reset)(jnp.broadcast_to(jax.random.PRNGKey(seed), (B, 2)))
        acts = jax.random.uniform(jax.random.PRNGKey(100 + seed), (steps, 1, 3), minval=-1, maxval=1)
        for t in range(steps):
            s = step(s, jnp.broadcast_to(acts[t], (B, 3)))
        _, cls = np.unique(np.asarray(s.obs), axis=0, return_inverse=True)
        cls = cls.reshape(-1)
        runs, start = [], 0
        for k in range(1, B + 1):
            if k == B or cls[k] != cls[start]:
                runs.append((start, k - 1))
                start = k
        out.append(runs)
    return out


if "--classes" in sys.argv:
    widths = [int(b) for b in sys.argv[sys.argv.index("--classes") + 1].split(",")]
    result = {"command": "python benchmarks/slot_dependence.py " + " ".join(sys.argv[1:]),
              "git_revision": revision.git_revision(),
              "load_1min": os.getloadavg()[0], "steps": 60,
              "compile": evaluate.compiler_options(), "classes": {}}
    for B in widths:
        runs = position_classes(B)
        result["classes"][str(B)] = runs
        print(f"B = {B}: classes per start state {runs}", flush=True)
    if "--out" in sys.argv:
        atomic.write_json(sys.argv[sys.argv.index("--out") + 1], result, indent=1)
    sys.exit(0)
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

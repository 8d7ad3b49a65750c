"""The XLA:CPU flag order_jax sets on import (order_jax/__init__.py): without it the recurrent
IQL update vmapped over seeds at the quick preset's GRU width deadlocks in its first call on
this 2-core machine (measured: every thread in a futex wait, 0 % CPU, for minutes). Each case
runs in a fresh process (XLA reads its flags once) under a timeout, so a hang fails the test
instead of stalling the suite."""

import os
import subprocess
import sys

import pytest

SCRIPT = r"""
import os, sys
import numpy as np
import order_jax  # sets the flag
assert "--xla_cpu_enable_concurrency_optimized_scheduler" in os.environ["XLA_FLAGS"]
import jax
from order_jax import chunk_loop
from order_jax.baselines import recurrent_iql as R
from order_jax.data import dataset as ds

rng = np.random.default_rng(0)
n, M, A = 640, 11, 3
ends = (np.arange(n) % 160) == 159
arrays = dict(observations=rng.normal(size=(n, M)).astype(np.float32),
              actions=np.tanh(rng.normal(size=(n, A))).astype(np.float32),
              rewards=rng.normal(size=n).astype(np.float32),
              next_observations=rng.normal(size=(n, M)).astype(np.float32),
              terminals=np.zeros(n, bool), timeouts=ends)
data = ds.from_arrays(arrays)
rc = R.RecurrentIQLConfig(gru_hidden=64, embed=(64,), batch_size=8, window=16, steps=1)
episodes = ds.make_episodes(data, min_len=rc.window)
keys = jax.random.split(jax.random.PRNGKey(0), 2)
state = jax.jit(jax.vmap(lambda k: R.init(k, rc, M, A)))(keys)
chunk = chunk_loop.vmapped_chunk(R.make_update(rc), R.window_sampler(rc), 1, None)
state, metrics = chunk(state, episodes, keys)
loss = np.asarray(metrics["iql_r/critic_loss"])
assert loss.shape == (2, 1) and np.isfinite(loss).all(), loss
print("OK", float(loss.mean()))
"""


def _run(env_flags: str):
    env = {**os.environ, "XLA_FLAGS": env_flags, "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True,
                          timeout=240)


def test_vmapped_recurrent_update_runs_with_the_flag_order_jax_sets():
    out = _run("")
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-2000:]


@pytest.mark.slow
def test_without_the_flag_the_same_program_hangs_here():
    """The reason for the flag (positive control; machine- and XLA-version-dependent, so slow-
    marked): with the scheduler on, the program does not finish within 60 s."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": "--xla_cpu_enable_concurrency_optimized_scheduler=true"}
    try:
        out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                             text=True, timeout=60)
    except subprocess.TimeoutExpired:
        return
    assert out.returncode == 0, out.stderr[-2000:]        # a crash is a failure, not a skip
    pytest.skip("the program finished without the flag here: the XLA deadlock this flag "
                "avoids did not occur on this machine / version")

"""The XLA:CPU flag order_jax sets on import (order_jax/__init__.py): without it the recurrent
IQL update vmapped over seeds at the quick preset's GRU width deadlocked in its first call on a
2-core machine (every thread in a futex wait, 0 % CPU). XLA reads its flags once per process,
so each case runs in a fresh process; a run that does not finish in time fails the test."""

import os
import subprocess
import sys

import pytest

FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"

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


def _run(env_flags: str, script: str = SCRIPT, timeout: float = 150):
    env = {**os.environ, "XLA_FLAGS": env_flags, "JAX_PLATFORMS": "cpu"}
    try:
        return subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                              text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the program did not finish within {timeout:.0f} s (a hang?)")


@pytest.mark.parametrize("given", ["", "--xla_force_host_platform_device_count=2"],
                         ids=["unset", "another-flag"])
def test_importing_order_jax_turns_the_scheduler_off_and_keeps_other_flags(given):
    out = _run(given, "import os, order_jax; print(os.environ['XLA_FLAGS'])", timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    flags = out.stdout.strip().splitlines()[-1].split()
    assert f"{FLAG}=false" in flags and set(given.split()) <= set(flags), flags


@pytest.mark.slow
def test_vmapped_recurrent_update_runs_with_the_flag_order_jax_sets():
    out = _run("")
    assert out.returncode == 0 and "OK" in out.stdout, out.stderr[-2000:]

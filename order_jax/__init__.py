"""order_jax: ORDER (offline RL with discrete proxy representations) in functional JAX.

Modules: vq (per-factor VQ-VAE state encoder), masks (missing-factor scenarios and fills),
iql (implicit Q-learning), proxy (masked recurrent proxy encoder), nets (Flax networks),
envs / evaluate / policies (MJX environments and the batched sweep), data (datasets),
pipeline (the three phases chained).
"""

import os as _os

# XLA:CPU's concurrency-optimised scheduler deadlocks on some of our programs (measured with
# jax 0.10.2 on 2 cores: the recurrent IQL update vmapped over 2+ seeds at GRU width 64 hangs
# in its first call, every thread in a futex wait, 0 % CPU; with the flag off it runs). XLA
# reads XLA_FLAGS when the CPU backend starts, so this works as long as order_jax is imported
# before the first computation; tests/test_xla_flags.py runs the program that used to hang.
_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"
if _FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = f"{_os.environ.get('XLA_FLAGS', '')} {_FLAG}=false".strip()

__version__ = "0.1.0"

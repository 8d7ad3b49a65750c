"""order_jax: ORDER (offline RL with discrete proxy representations) in functional JAX.

Modules: vq (per-factor VQ-VAE state encoder), masks (missing-factor scenarios and fills),
iql (implicit Q-learning), proxy (masked recurrent proxy encoder), nets (Flax networks),
envs / evaluate / policies (MJX environments and the batched sweep), data (datasets),
pipeline (the three phases chained).
"""

from order_jax import xla_flags as _xla_flags

# Before the first computation: order_jax must be imported before JAX starts computing.
_xla_flags.disable_concurrency_scheduler()

__version__ = "0.1.0"

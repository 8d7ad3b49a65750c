"""Baselines and ablations of the paper, each behind the project's one Policy interface.

* `recurrent_iql` — IQL_R (Ni et al. 2022 style): GRU encoders over masked observations,
  the mask, a_{t−1} (and optionally r_{t−1}), trained with IQL on masked trajectory windows;
  option `fixed_mask` trains it on one fixed observation function.
* `continuous` — the "Continuous Reprs" ablation: a per-factor Gaussian VAE replaces the
  VQ-VAE in phase 1, and the phase-3 proxy predicts a Gaussian over the masked factors'
  latent means (Gaussian NLL on masked factors). Also holds the Gaussian proxy core that
  `raw_proxy` reuses.
* `raw_proxy` — the "Raw States" ablation: identity encoder; the proxy predicts a Gaussian
  over the missing (standardised) raw factors.

This file holds only the two small helpers the submodules share (the Policy type and a
memoiser); it imports no submodule, so `from order_jax.baselines import recurrent_iql` loads
just what it needs.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

try:  # the project's Policy type (order_jax/policies.py); a field-compatible copy otherwise
    from order_jax.policies import Policy
except ImportError:  # pragma: no cover - only while policies.py does not exist yet
    class Policy(NamedTuple):
        init_carry: Callable[[Any, int], Any]
        act: Callable[..., tuple]


def memo(fn):
    """lru_cache on the (hashable, frozen-dataclass) config arguments, so the same configs give
    the same function objects and a jitted evaluator is not recompiled; falls back to a fresh
    build when an argument is unhashable (e.g. a config holding a list)."""
    cached = functools.lru_cache(maxsize=None)(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return cached(*args, **kwargs)
        except TypeError:
            return fn(*args, **kwargs)

    return wrapper


__all__ = ["Policy", "memo"]

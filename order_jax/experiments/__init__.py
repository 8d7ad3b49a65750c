"""Experiments: training drivers for the extra methods (`phases`), the
reproduction CLI (`reproduce`) and the representation-alignment measure (`alignment`).

Importing this package registers the baselines' policy kinds ("iql_r", "continuous",
"raw_proxy") with `policy_io`, so `policy_io.load_policies` can load what `phases` saves
(policy_io also registers them lazily on first need; registering here makes it explicit).
"""

from __future__ import annotations

from order_jax import policy_io as _policy_io
from order_jax.baselines import policy_kinds as _policy_kinds


def register_kinds() -> None:
    """Registers every baseline kind with policy_io (idempotent)."""
    for kind, builder in _policy_kinds().items():
        _policy_io.register_kind(kind, builder)


register_kinds()

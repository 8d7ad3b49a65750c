"""Experiments: training drivers for the extra methods (`phases`), the
reproduction CLI (`reproduce`) and the representation-alignment measure (`alignment`).

Importing this package imports order_jax.baselines, which registers the baselines' policy
kinds ("iql_r", "continuous", "raw_proxy") with order_jax.policy_spec, so
`policy_io.load_policies` can load what `phases` saves.
"""

from __future__ import annotations

import order_jax.baselines  # noqa: F401  (registers the baselines' policy kinds)

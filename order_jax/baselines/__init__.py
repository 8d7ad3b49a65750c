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
* `kinds` — their saved-policy kinds ("iql_r", "continuous", "raw_proxy").

Importing this package registers those kinds with order_jax.policy_spec, so that
order_jax.policy_io can save and load the baselines' policies; the entry points (train.py,
eval.py, order_jax.experiments) import it. A broken baseline module fails that import.
"""

from __future__ import annotations

from order_jax.baselines.kinds import policy_kinds

__all__ = ["policy_kinds"]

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

This file holds the small helpers the submodules share (the Policy type, a memoiser) and
`policy_kinds()`, the policy_io builders for saved baseline policies; it imports no
submodule at load time, so `from order_jax.baselines import recurrent_iql` loads just what
it needs.
"""

from __future__ import annotations

from order_jax.policies import Policy, memo  # noqa: F401  (re-exported for the submodules)


def policy_kinds() -> dict:
    """{kind: builder(spec, where) -> Policy} for `policy_io.register_kind`:

    "iql_r"       configs {"iql_r": RecurrentIQLConfig}; params recurrent_iql.policy_params(state)
    "continuous"  configs {"vae": VAEConfig, "proxy": ProxyConfig, "iql": IQLConfig};
                  params {"vae", "proxy", "actor"}
    "raw_proxy"   configs {"proxy": ProxyConfig, "iql": IQLConfig}; params {"enc", "proxy", "actor"}
    """
    from order_jax import iql, policy_io, proxy
    from order_jax.baselines import continuous, raw_proxy, recurrent_iql

    def cfg(spec, where, cls, name, names):
        return policy_io._config(cls, policy_io._configs(spec, where, names)[name],
                                 f"{where}: configs.{name}")

    def build_iql_r(spec, where):
        c = cfg(spec, where, recurrent_iql.RecurrentIQLConfig, "iql_r", ("iql_r",))
        return recurrent_iql.policy(c, int(spec["act_dim"]))

    def build_continuous(spec, where):
        names = ("vae", "proxy", "iql")
        return continuous.policy(cfg(spec, where, continuous.VAEConfig, "vae", names),
                                 cfg(spec, where, proxy.ProxyConfig, "proxy", names),
                                 cfg(spec, where, iql.IQLConfig, "iql", names))

    def build_raw_proxy(spec, where):
        names = ("proxy", "iql")
        return raw_proxy.policy(cfg(spec, where, proxy.ProxyConfig, "proxy", names),
                                cfg(spec, where, iql.IQLConfig, "iql", names))

    return {"iql_r": build_iql_r, "continuous": build_continuous, "raw_proxy": build_raw_proxy}


__all__ = ["Policy", "memo", "policy_kinds"]

"""The baselines' saved-policy kinds, registered with order_jax.policy_spec on import (the
package's __init__ imports this module, so importing order_jax.baselines registers them):

    "iql_r"       configs {"iql_r": RecurrentIQLConfig}; params recurrent_iql.policy_params(state)
    "continuous"  configs {"vae": VAEConfig, "proxy": ProxyConfig, "iql": IQLConfig};
                  params {"vae", "proxy", "actor"}
    "raw_proxy"   configs {"proxy": ProxyConfig, "iql": IQLConfig}; params {"enc", "proxy", "actor"}
"""

from __future__ import annotations

from order_jax import iql, policy_spec, proxy
from order_jax.baselines import continuous, raw_proxy, recurrent_iql


def build_iql_r(spec, where):
    c = policy_spec.spec_config(spec, where, recurrent_iql.RecurrentIQLConfig, "iql_r", ("iql_r",))
    return recurrent_iql.policy(c, int(spec["act_dim"]))


def build_continuous(spec, where):
    names = ("vae", "proxy", "iql")
    return continuous.policy(policy_spec.spec_config(spec, where, continuous.VAEConfig, "vae", names),
                             policy_spec.spec_config(spec, where, proxy.ProxyConfig, "proxy", names),
                             policy_spec.spec_config(spec, where, iql.IQLConfig, "iql", names))


def build_raw_proxy(spec, where):
    names = ("proxy", "iql")
    return raw_proxy.policy(policy_spec.spec_config(spec, where, proxy.ProxyConfig, "proxy", names),
                            policy_spec.spec_config(spec, where, iql.IQLConfig, "iql", names))


def policy_kinds() -> dict:
    """{kind: builder(spec, where) -> Policy} of the baselines."""
    return {"iql_r": build_iql_r, "continuous": build_continuous, "raw_proxy": build_raw_proxy}


for _kind, _builder in policy_kinds().items():
    policy_spec.register_kind(_kind, _builder)

"""Which saved policies share one compiled sweep program.

The sweep compiles one program per (env, Policy object, shapes). The raw-state methods
(iql_fz, iql_fa, iql_oracle: policy kind "raw") differ only in how masked factors are filled,
so `shared(policy, params, spec)` hands them one policy whose fill is read from the params at
run time: params = {"actor": the IQL actor, "fill": int32 code of FILL_CODES}. Its actions
are those of `policies.iql_raw_policy(cfg, fill, M)` (the same fill functions, selected with
`where`; tests/test_evaluate.py checks it). Other kinds pass through unchanged (ORDER and its
full-state oracle already share one: the oracle is the same policy with every factor observed).

  runtime_fill_policy(iql_cfg, obs_dim) -> Policy
  shared(policy, params, spec) -> (policy, params)
"""

from __future__ import annotations

import jax.numpy as jnp

from order_jax import masks as masks_lib
from order_jax import policies

FILL_CODES = {"none": 0, "zero": 1, "last": 2}


@policies.memo
def runtime_fill_policy(iql_cfg, obs_dim: int) -> policies.Policy:
    """A raw-state IQL actor whose fill ("none" / "zero" / "last") is params["fill"]."""
    from order_jax import iql

    def init_carry(params, batch_size):
        # last observed values (read only under fill "last"); 0 before the first observation
        return jnp.zeros((batch_size, obs_dim), jnp.float32)

    def act(params, carry, obs, mask, prev_action, key):
        clean = masks_lib.fill_zeros(obs, mask)
        last = masks_lib.fill_last_step(carry, clean, mask)
        x = jnp.where(params["fill"] == FILL_CODES["last"], last, clean)
        return iql.act(iql_cfg, params["actor"], x), last

    return policies.Policy(init_carry, act)


def _iql_config(fields: dict):
    from order_jax import iql

    return iql.IQLConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})


def shared(policy: policies.Policy, params, spec: dict):
    """(policy, params) to evaluate a loaded policy with: the run-time-fill policy for kind
    "raw" (one program for every fill), the policy itself otherwise."""
    if spec.get("kind") != "raw":
        return policy, params
    cfg = _iql_config(spec["configs"]["iql"])
    return (runtime_fill_policy(cfg, int(spec["obs_dim"])),
            {"actor": params, "fill": jnp.int32(FILL_CODES[spec["fill"]])})

"""The one Policy interface every method is evaluated through, and its constructors.

A `Policy` is a NamedTuple of two pure, batched functions:

    init_carry(params, batch_size) -> carry
    act(params, carry, obs [B, M], mask [B, M], prev_action [B, A], key [B]) -> (action [B, A], carry)

and a flag `uses_reward` (default False): when True the evaluator also passes
`prev_reward=` [B], the environment reward of the previous step (0 at an episode's first step),
as a keyword argument — recurrent baselines in the style of Ni et al. read r_{t−1}.

`mask` is 1 where a factor is observed. Masked slots of `obs` may hold anything (the
evaluator puts 0 there, tests put NaN): every constructor here clears them with
`jnp.where(mask > 0, obs, 0)` before reading, never `obs * mask` (NaN * 0 = NaN). `key` is one
PRNG key per batch row (deterministic policies ignore it), so an episode's actions never
depend on which other episodes share its batch.

Constructors:
  raw_policy(action_fn, fill, obs_dim)   an actor on raw states, `action_fn(params, x) -> a`;
      fill "none" (oracle: handed the full state), "zero" (IQL_FZ), "last" (IQL_FA: last
      observed value per factor, 0 before the first observation; the carry holds it).
  iql_raw_policy(iql_cfg, fill, obs_dim) the same on an IQL actor (`iql.act`).
  order_policy(vq_cfg, proxy_cfg, iql_cfg) ORDER: proxy encoder Φ̃ (single-step form, GRU state
      in the carry) -> predicted codes (masked ones sampled from ω^i with the row's key, or
      the argmax) -> z (vq.head_features: the code vectors, standardised or not, or Σ(z))
      -> IQL decision head.
      params = {"vq": ..., "proxy": ..., "actor": ...}.

Saved-policy kinds registered here with order_jax.policy_spec (policy_io builds them):
  "raw"    spec["fill"] in FILLS, configs {"iql"}          -> iql_raw_policy
  "order"  configs {"vq", "proxy", "iql"}                  -> order_policy

Constructors are memoised, so the same arguments give the same function objects and the
evaluator's compiled program is reused (jit caches on function identity).
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple

import jax.numpy as jnp

from order_jax import masks as masks_lib
from order_jax import policy_spec

FILLS = ("none", "zero", "last")


class Policy(NamedTuple):
    init_carry: Callable[[Any, int], Any]
    act: Callable[..., tuple]
    uses_reward: bool = False


def memo(fn):
    """lru_cache that falls back to a fresh build for unhashable arguments (e.g. list fields)."""
    cached = functools.lru_cache(maxsize=None)(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return cached(*args, **kwargs)
        except TypeError:
            return fn(*args, **kwargs)

    return wrapper


def check_fill(fill: str) -> str:
    if fill not in FILLS:
        raise ValueError(f"unknown fill {fill!r}; expected one of {FILLS}")
    return fill


@memo
def raw_policy(action_fn: Callable, fill: str, obs_dim: int) -> Policy:
    """Policy acting on (filled) raw observations with `action_fn(params, x [B, M]) -> [B, A]`.

    "none": the policy expects the full state (the oracle; the evaluator hands it mask = 1
    everywhere). If it is handed masked slots anyway they are zeroed, so nothing masked is read.
    "zero": masked factors are 0. "last": masked factors hold their last observed value
    (0 before any observation); carry = that vector [B, M].
    """
    check_fill(fill)

    if fill == "last":
        def init_carry(params, batch_size):
            return jnp.zeros((batch_size, obs_dim), jnp.float32)

        def act(params, carry, obs, mask, prev_action, key):
            clean = masks_lib.fill_zeros(obs, mask)
            filled = masks_lib.fill_last_step(carry, clean, mask)
            return action_fn(params, filled), filled
    else:
        def init_carry(params, batch_size):
            return ()

        def act(params, carry, obs, mask, prev_action, key):
            return action_fn(params, masks_lib.fill_zeros(obs, mask)), carry

    return Policy(init_carry, act)


@memo
def _iql_action_fn(iql_cfg) -> Callable:
    from order_jax import iql

    def action_fn(params, x):
        return iql.act(iql_cfg, params, x)

    return action_fn


def iql_raw_policy(iql_cfg, fill: str, obs_dim: int) -> Policy:
    """raw_policy on an IQL actor; params = the actor's Flax params."""
    return raw_policy(_iql_action_fn(iql_cfg), fill, obs_dim)


@memo
def order_policy(vq_cfg, proxy_cfg, iql_cfg) -> Policy:
    """ORDER's deployed policy: a(t) = h(Φ̃(o_≤t, m_≤t, a_<t)).

    Observed factors keep their own code Φ^i(s^i); masked ones are drawn from the proxy
    head's ω^i with the row's `key` (proxy_cfg.execution "sample", Eq. (5)) or take its argmax
    ("argmax"); see proxy.step. The carry is the proxy GRU state [B, hidden].
    """
    from order_jax import iql, proxy

    def init_carry(params, batch_size):
        return proxy.init_carry(proxy_cfg, batch_size)

    def act(params, carry, obs, mask, prev_action, key):
        clean = masks_lib.fill_zeros(obs, mask)
        z, carry = proxy.represent(params["proxy"], proxy_cfg, params["vq"], vq_cfg,
                                   carry, clean, mask, prev_action, key)
        return iql.act(iql_cfg, params["actor"], z), carry

    return Policy(init_carry, act)


# ----------------------------------------------------------------- saved-policy kinds


def build_raw(spec: dict, where: str) -> Policy:
    """The "raw" kind: an IQL actor on raw states with spec["fill"]."""
    from order_jax import iql

    fill = spec.get("fill")
    if fill not in FILLS:
        raise policy_spec.PolicyFileError(f"{where}: field 'fill' must be one of {FILLS}, got {fill!r}")
    cfg = policy_spec.spec_config(spec, where, iql.IQLConfig, "iql", ("iql",))
    return iql_raw_policy(cfg, fill, int(spec["obs_dim"]))


def build_order(spec: dict, where: str) -> Policy:
    """The "order" kind: ORDER's proxy policy from configs {"vq", "proxy", "iql"}."""
    from order_jax import iql, proxy, vq

    names = ("vq", "proxy", "iql")
    c = policy_spec.spec_configs(spec, where, names)
    proxy_c = c["proxy"]
    if isinstance(proxy_c, dict) and "execution" not in proxy_c:
        # Specs written before `execution` existed acted by the argmax: keep them doing so.
        proxy_c = {**proxy_c, "execution": "argmax"}
    return order_policy(policy_spec.spec_config(spec, where, vq.VQConfig, "vq", names),
                        policy_spec.config_from_json(proxy.ProxyConfig, proxy_c, f"{where}: configs.proxy"),
                        policy_spec.spec_config(spec, where, iql.IQLConfig, "iql", names))


policy_spec.register_kind("raw", build_raw)
policy_spec.register_kind("order", build_order)

"""Behaviour policies as files: the shipped `<env>-<role>` policies, loading either trainer's
policy (brax PPO or our SAC), and scoring one in the MJX env.

A policy is two files: `<name>.msgpack` (parameters) and `<name>.json` with `env`, `role`,
`trainer` ('ppo' when absent: the first shipped files predate the field), the trainer's
settings under its name (`ppo` / `sac`), `physics`, `seed`, `step` and the training run's
evaluation return (`eval_return`; `ppo_eval_return` in the PPO files).

Holds:
  POLICY_DIR, ROLES, policy_path(env, role, folder)
  load_behaviour(env, role, folder=None) -> BehaviourPolicy(act, params, info)
  load_policy_file(path, env) -> BehaviourPolicy
  export_sac_policy(path, actor_params, info)   writes a shipped-policy pair
  rollout_returns(env, policy, episodes, key, episode_length=None) -> (returns, lengths)
  score_summary(env, returns) -> dict, score_line(summary) -> the `collect score` line
"""

from __future__ import annotations

import json
import os
from typing import Any, Callable, NamedTuple

import numpy as np

from order_jax import atomic

POLICY_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                          "assets", "policies")
ROLES = ("medium", "expert")


class BehaviourPolicy(NamedTuple):
    act: Callable  # act(params, obs [M], key) -> action [A] (stochastic, as recorded)
    params: Any
    info: dict


def policy_path(env: str, role: str, folder: str | None = None) -> str:
    if role not in ROLES:
        raise ValueError(f"unknown behaviour policy role {role!r}; expected one of "
                         f"{', '.join(ROLES)}")
    return os.path.join(folder or POLICY_DIR, f"{env}-{role}.msgpack")


def _read_info(path: str) -> dict:
    jpath = os.path.splitext(path)[0] + ".json"
    if not os.path.exists(path) or not os.path.exists(jpath):
        raise ValueError(f"{path}: no behaviour policy there (need {os.path.basename(path)} "
                         f"and {os.path.basename(jpath)})")
    try:
        with open(jpath) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{jpath}: not valid JSON ({e})") from None


def load_policy_file(path: str, env: str) -> BehaviourPolicy:
    """A behaviour policy from its .msgpack/.json pair; checks env and physics against the
    project's env spec (a policy trained under other physics makes other data)."""
    from order_jax.envs import get_spec

    spec = get_spec(env)
    info = _read_info(path)
    jpath = os.path.splitext(path)[0] + ".json"
    if info.get("env") != env:
        raise ValueError(f"{jpath}: field 'env': expected {env!r}, got {info.get('env')!r}")
    if info.get("physics") != spec.physics.as_dict():
        raise ValueError(f"{jpath}: field 'physics': expected {spec.physics.as_dict()} (the "
                         f"env's), got {info.get('physics')}")
    trainer = info.get("trainer", "ppo")
    if trainer == "ppo":
        from order_jax.data import ppo

        settings = ppo.PPOSettings.from_dict(info["ppo"])
        params = ppo.load_params(path, env, settings)[:2]
        return BehaviourPolicy(ppo.make_policy(env, settings), params, info)
    if trainer == "sac":
        from order_jax.data import sac

        settings = sac.SACSettings.from_dict(info["sac"])
        params = sac.load_actor(path, spec.obs_dim, spec.act_dim, settings)
        return BehaviourPolicy(sac.make_act(settings, spec.act_dim), params, info)
    raise ValueError(f"{jpath}: field 'trainer': expected 'ppo' or 'sac', got {trainer!r}")


def load_behaviour(env: str, role: str, folder: str | None = None) -> BehaviourPolicy:
    """The shipped (or `folder`'s) `<env>-<role>` behaviour policy."""
    return load_policy_file(policy_path(env, role, folder), env)


def export_sac_policy(path: str, actor_params, info: dict) -> None:
    """Writes a SAC actor and its .json sidecar (both atomically)."""
    from order_jax.data import sac

    atomic.write_bytes(path, sac.actor_to_bytes(actor_params))
    atomic.write_json(os.path.splitext(path)[0] + ".json", info, indent=1)


def rollout_returns(env: str, policy: BehaviourPolicy, episodes: int, key,
                    episode_length: int | None = None):
    """(returns [episodes], lengths [episodes]) of full episodes of the stochastic policy in
    the MJX env (recording.make_evaluator: vmap over episodes, lax.scan over steps)."""
    import jax

    from order_jax.data.recording import make_evaluator
    from order_jax.envs import get_spec, make_env

    length = episode_length or get_spec(env).episode_length
    evaluate = make_evaluator(make_env(env), policy.act, episodes, length)
    rets, lens = jax.device_get(evaluate(policy.params, key))
    return np.asarray(rets, np.float64), np.asarray(lens, np.float64)


def score_summary(env: str, returns) -> dict:
    """Mean return, mean normalised score and its standard error (sample std, ddof=1, over
    sqrt(N)) over episodes."""
    from order_jax.envs import normalized_score

    r = np.asarray(returns, np.float64)
    if r.size < 2:
        raise ValueError(f"a score needs at least 2 episodes, got {r.size}")
    s = np.asarray(normalized_score(env, r), np.float64)
    return {"env": env, "episodes": int(r.size), "mean_return": float(r.mean()),
            "normalized": float(s.mean()), "normalized_stderr": float(s.std(ddof=1)
                                                                    / np.sqrt(r.size))}


def score_line(summary: dict) -> str:
    return (f"normalised score {summary['normalized']:.1f} ± {summary['normalized_stderr']:.1f} "
            f"(return {summary['mean_return']:.1f} over {summary['episodes']} episodes)")

"""Behaviour-policy training with brax PPO in MJX: settings, networks, checkpoint I/O, the
resumable driver, and the PPO policy the recorder runs (the `collect` command's `train
--trainer ppo`; SAC lives in order_jax.data.sac).

  PPOSettings, default_ppo_settings(env)   the PPO settings measured to work here.
  train_behaviour(env, run_dir, ...)        resumable brax PPO run; writes a checkpoint and a
                                            progress line (eval return) every eval interval.
  list_checkpoints(run_dir), load_params(path, env, settings), save_policy(...), params_to_bytes
  make_policy(env, settings) -> act(params, obs [M], key) -> action [A]  (tanh-Gaussian PPO
                                            policy; stochastic, as D4RL records its data).

Design notes:
  * brax 0.14.2's trainers call `jax.device_put_replicated`, which jax 0.10.2 no longer exports;
    `_patch_jax()` re-exports jax's own internal implementation before the trainers are used
    (a one-line shim; no version pin needed).
  * Resume: brax PPO can restore network + normaliser params (`restore_params`) but not the
    optimiser state or its step counter; a resumed run restarts Adam from the last
    checkpoint's params and we offset the step count ourselves.
"""

from __future__ import annotations

import dataclasses
import functools
import glob
import json
import os
import re
import time
from typing import Any, Callable

import numpy as np

from order_jax import atomic
from order_jax.data.serial import JSONSettings, restore_like

# The collect command's format version, recorded in a behaviour run's config and in datasets.
COLLECT_VERSION = 1
_CKPT_RE = re.compile(r"step_(\d{10})\.msgpack$")


def _patch_jax():
    """brax 0.14.2 trainers need `jax.device_put_replicated` (removed from jax's namespace)."""
    import jax

    if not hasattr(jax, "device_put_replicated"):
        from jax._src import api as _api

        jax.device_put_replicated = _api.device_put_replicated


# ---------------------------------------------------------------------------------------------
# PPO settings


@dataclasses.dataclass(frozen=True)
class PPOSettings(JSONSettings):
    """brax PPO settings (~11k env-steps/s on MJX hopper, 2 host devices, measured here)."""

    num_timesteps: int = 3_000_000
    num_evals: int = 41            # eval + checkpoint every num_timesteps / (num_evals - 1)
    num_envs: int = 128
    unroll_length: int = 20
    batch_size: int = 64
    num_minibatches: int = 8
    num_updates_per_batch: int = 4
    learning_rate: float = 3e-4
    discounting: float = 0.99
    entropy_cost: float = 1e-3
    normalize_observations: bool = True
    hidden: tuple[int, ...] = (256, 256)
    num_eval_envs: int = 32
    episode_length: int = 1000


def default_ppo_settings(env: str) -> PPOSettings:
    if env == "hopper":   # 3169 return at 2.6M steps, measured here
        return PPOSettings(num_timesteps=3_000_000, num_evals=41)
    if env == "walker2d":  # ~1600-2000 at 5-6M steps
        return PPOSettings(num_timesteps=6_000_000, num_evals=41)
    if env == "halfcheetah":  # trained without NaN only with default physics, discount 0.95
        return PPOSettings(num_timesteps=2_000_000, num_evals=41, discounting=0.95)
    from order_jax.envs import get_spec

    get_spec(env)  # raises the unknown-env error
    raise AssertionError("unreachable")


# ---------------------------------------------------------------------------------------------
# networks, params, checkpoints


def _networks(env: str, settings: PPOSettings):
    from brax.training.acme import running_statistics
    from brax.training.agents.ppo import networks as ppo_networks

    from order_jax.envs import get_spec

    spec = get_spec(env)
    normalize = running_statistics.normalize if settings.normalize_observations else (
        lambda x, y: x)
    return ppo_networks.make_ppo_networks(
        spec.obs_dim, spec.act_dim, preprocess_observations_fn=normalize,
        policy_hidden_layer_sizes=settings.hidden, value_hidden_layer_sizes=settings.hidden)


def _network_factory(settings: PPOSettings):
    from brax.training.agents.ppo import networks as ppo_networks

    return functools.partial(ppo_networks.make_ppo_networks,
                             policy_hidden_layer_sizes=settings.hidden,
                             value_hidden_layer_sizes=settings.hidden)


def _param_template(env: str, settings: PPOSettings, with_value: bool = True):
    import jax
    import jax.numpy as jnp
    from brax.training.acme import running_statistics, specs

    from order_jax.envs import get_spec

    nets = _networks(env, settings)
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    norm = running_statistics.init_state(specs.Array((get_spec(env).obs_dim,), jnp.float32))
    policy = nets.policy_network.init(k1)
    if not with_value:
        return (norm, policy)
    return (norm, policy, nets.value_network.init(k2))


def params_to_bytes(params) -> bytes:
    import jax
    from flax import serialization

    return serialization.to_bytes(jax.device_get(params))


def load_params(path: str, env: str, settings: PPOSettings):
    """(normaliser, policy[, value]) params from a checkpoint or an exported policy file."""
    from flax import serialization

    with open(path, "rb") as f:
        data = f.read()
    raw = serialization.msgpack_restore(data)
    with_value = len(raw) == 3
    template = _param_template(env, settings, with_value)
    try:
        return restore_like(template, data)
    except ValueError as e:  # wrong env / sizes: name file + expectation
        raise ValueError(f"{path}: not a PPO checkpoint for env {env!r} with hidden "
                         f"{settings.hidden}: {e}") from e


def save_policy(path: str, params, info: dict) -> None:
    """Writes normaliser + policy params (no value net: smaller) and a .json sidecar."""
    atomic.write_bytes(path, params_to_bytes(tuple(params[:2])))
    atomic.write_json(os.path.splitext(path)[0] + ".json", info, indent=1)


def list_checkpoints(run_dir: str) -> list[dict]:
    """Checkpoints with their eval returns, sorted by env step: [{step, path, eval_return,
    eval_return_std, wall_s}]. Only checkpoints with a progress record are listed."""
    prog = {}
    ppath = os.path.join(run_dir, "progress.jsonl")
    if os.path.exists(ppath):
        with open(ppath) as f:
            for line in f:
                line = line.strip()
                if line:
                    try:
                        rec = json.loads(line)
                    except json.JSONDecodeError:
                        continue  # a line cut by an interruption: its checkpoint is redone
                    prog[int(rec["step"])] = rec
    out = []
    for p in sorted(glob.glob(os.path.join(run_dir, "ckpt", "step_*.msgpack"))):
        m = _CKPT_RE.search(p)
        if m and int(m.group(1)) in prog:
            rec = dict(prog[int(m.group(1))])
            rec["path"] = p
            out.append(rec)
    return sorted(out, key=lambda r: r["step"])


# ---------------------------------------------------------------------------------------------
# training


def train_behaviour(env: str, run_dir: str, settings: PPOSettings | None = None, seed: int = 0,
                    log: Callable[[str], None] = print) -> list[dict]:
    """Trains (or resumes, or just returns) a PPO behaviour run in `run_dir`.

    Writes run_dir/config.json, run_dir/ckpt/step_XXXXXXXXXX.msgpack (normaliser, policy,
    value) and one progress.jsonl line per evaluation; run_dir/DONE when finished.
    Returns list_checkpoints(run_dir).
    """
    import jax

    from order_jax.envs import get_spec, make_env

    spec = get_spec(env)
    settings = settings or default_ppo_settings(env)
    os.makedirs(os.path.join(run_dir, "ckpt"), exist_ok=True)
    cfg = {"env": env, "seed": seed, "ppo": settings.as_dict(),
           "physics": spec.physics.as_dict(), "collect_version": COLLECT_VERSION}
    cpath = os.path.join(run_dir, "config.json")
    if os.path.exists(cpath):
        with open(cpath) as f:
            old = json.load(f)
        if old != cfg:
            raise ValueError(f"{cpath}: run directory holds a different run ({old}); expected "
                             f"{cfg}. Use another --run-dir.")
    else:
        atomic.write_json(cpath, cfg, indent=1)
    if os.path.exists(os.path.join(run_dir, "DONE")):
        log(f"[collect] {run_dir}: training already finished")
        return list_checkpoints(run_dir)

    _patch_jax()
    from brax.training.agents.ppo import train as ppo

    env_steps_per_iter = settings.batch_size * settings.unroll_length * settings.num_minibatches
    n_after_init = max(settings.num_evals - 1, 1)
    iters_per_eval = -(-settings.num_timesteps // (n_after_init * env_steps_per_iter))
    interval = iters_per_eval * env_steps_per_iter
    total = interval * n_after_init

    ckpts = list_checkpoints(run_dir)
    start = ckpts[-1]["step"] if ckpts else 0
    restore = load_params(ckpts[-1]["path"], env, settings) if ckpts else None
    if start >= total:
        atomic.write_bytes(os.path.join(run_dir, "DONE"), b"")
        return ckpts
    remaining_evals = (total - start) // interval
    if restore is not None:
        log(f"[collect] resuming {run_dir} from step {start} (optimiser state restarts)")

    t0 = time.time()
    prev_wall = ckpts[-1].get("wall_s", 0.0) if ckpts else 0.0
    pending_params: dict[int, Any] = {}
    pending_metrics: dict[int, dict] = {}
    done_steps = {c["step"] for c in ckpts}

    def _flush(local_step: int):
        step = start + local_step
        if local_step not in pending_params or local_step not in pending_metrics:
            return
        params = pending_params.pop(local_step)
        m = pending_metrics.pop(local_step)
        if step in done_steps:
            return
        ret = float(m.get("eval/episode_reward", np.nan))
        rec = {"step": step, "eval_return": ret,
               "eval_return_std": float(m.get("eval/episode_reward_std", np.nan)),
               "eval_length": float(m.get("eval/avg_episode_length", np.nan)),
               "normalized": float(spec_score(ret)),
               "wall_s": round(prev_wall + time.time() - t0, 1)}
        if not np.isfinite(ret):
            raise FloatingPointError(f"PPO eval return is {ret} at step {step} ({env}, physics "
                                     f"{spec.physics.as_dict()}): the simulation diverged")
        atomic.write_bytes(os.path.join(run_dir, "ckpt", f"step_{step:010d}.msgpack"),
                            params_to_bytes(params))
        with open(os.path.join(run_dir, "progress.jsonl"), "a") as f:
            f.write(json.dumps(rec) + "\n")
            f.flush()
            os.fsync(f.fileno())
        done_steps.add(step)
        log(f"[collect] {env} step {step:>9d}  eval return {ret:8.1f} ± "
            f"{rec['eval_return_std']:6.1f}  (normalised {rec['normalized']:5.1f})  "
            f"len {rec['eval_length']:6.1f}  wall {rec['wall_s']:7.1f} s")

    def spec_score(r):
        return 100.0 * (r - spec.d4rl_random) / (spec.d4rl_expert - spec.d4rl_random)

    def progress_fn(step, metrics):
        pending_metrics[int(step)] = {k: float(v) for k, v in metrics.items()
                                      if k.startswith("eval/")}
        _flush(int(step))

    def policy_params_fn(step, make_policy, params):
        pending_params[int(step)] = jax.device_get(params)
        _flush(int(step))

    ppo.train(
        environment=make_env(env),
        num_timesteps=total - start,
        num_evals=remaining_evals + 1,
        num_envs=settings.num_envs,
        episode_length=settings.episode_length,
        unroll_length=settings.unroll_length,
        batch_size=settings.batch_size,
        num_minibatches=settings.num_minibatches,
        num_updates_per_batch=settings.num_updates_per_batch,
        learning_rate=settings.learning_rate,
        discounting=settings.discounting,
        entropy_cost=settings.entropy_cost,
        normalize_observations=settings.normalize_observations,
        network_factory=_network_factory(settings),
        num_eval_envs=settings.num_eval_envs,
        deterministic_eval=False,  # the data are recorded with the stochastic policy
        seed=seed + start // interval,
        restore_params=restore,
        progress_fn=progress_fn,
        policy_params_fn=policy_params_fn,
    )
    atomic.write_bytes(os.path.join(run_dir, "DONE"), b"")
    return list_checkpoints(run_dir)


def make_policy(env: str, settings: PPOSettings, deterministic: bool = False):
    """act(params, obs [M], key) -> action [A] for a PPO (normaliser, policy) params pair."""
    from brax.training.agents.ppo import networks as ppo_networks

    make = ppo_networks.make_inference_fn(_networks(env, settings))

    def act(params, obs, key):
        a, _ = make((params[0], params[1]), deterministic=deterministic)(obs[None], key)
        return a[0]

    return act

"""Recording behaviour data in batched MJX rollouts, D4RL-style, and episode statistics.

  random_policy(env) -> act(params, obs, key)   uniform actions (the "random" level)
  make_recorder(env_obj, act, num_envs, num_steps, episode_length)   vmap over envs x
                                            lax.scan over steps, sharded over host devices
  record(env, act, params_list, n_per_policy, ...)  D4RL arrays (observations, actions,
                                            rewards, next_observations, terminals, timeouts)
  flatten_streams(out, n)                   the recorder's [B, T] streams as flat rows
  episode_returns(rewards, terminals, timeouts, complete_only=True) -> (returns, lengths)
  make_evaluator(env_obj, act, episodes)    returns of full episodes (done-masked scan)

Each of the B parallel env streams ends with a partial episode; its last transition is marked
`timeouts=1` (truncated by the end of recording), as D4RL marks its final one. Behaviour-return
statistics use complete episodes only (terminal, or 1000 steps). Each env carries its own key,
so the recorded data do not depend on the number of devices.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

import numpy as np

from order_jax.data import dataset


def random_policy(env: str):
    """act(params, obs, key) -> uniform action in [-1, 1]^A (params ignored)."""
    import jax

    from order_jax.envs import get_spec

    a_dim = get_spec(env).act_dim

    def act(params, obs, key):
        return jax.random.uniform(key, (a_dim,), minval=-1.0, maxval=1.0)

    return act


def _device_mesh():
    import jax
    from jax.sharding import Mesh

    return Mesh(np.array(jax.devices()), ("b",))


_RECORDERS: dict = {}


def make_recorder(env_obj, act: Callable, num_envs: int, num_steps: int, episode_length: int):
    """A jitted recorder(params [B, ...], keys [B, 2]) -> dict of [B, T, ...] arrays.

    params carry a leading env axis (each env its own policy), so one program records many
    checkpoints at once (medium-replay, medium-expert) with long streams for each.

    Every env runs T steps; after a terminal or the `episode_length`-th step of an episode it
    is reset (fresh random start from its own key) inside the scan. Transitions are those of
    the step taken, next_observations the state reached before any reset.
    The batch is sharded over all jax devices with shard_map (no cross-env communication).
    """
    import jax
    import jax.numpy as jnp
    from jax.sharding import PartitionSpec as P

    def one_env(params, key):
        k0, key = jax.random.split(key)
        state = env_obj.reset(k0)

        def body(carry, _):
            state, t, key = carry
            key, k_act, k_reset = jax.random.split(key, 3)
            obs = state.obs
            action = jnp.clip(act(params, obs, k_act), -1.0, 1.0)
            nstate = env_obj.step(state, action)
            t1 = t + 1
            terminal = nstate.done > 0
            timeout = jnp.logical_and(t1 >= episode_length, jnp.logical_not(terminal))
            end = jnp.logical_or(terminal, timeout)
            rstate = env_obj.reset(k_reset)
            carry_state = jax.tree_util.tree_map(lambda r, n: jnp.where(end, r, n),
                                                 rstate, nstate)
            out = {"observations": obs, "actions": action, "rewards": nstate.reward,
                   "next_observations": nstate.obs, "terminals": terminal,
                   "timeouts": timeout}
            return (carry_state, jnp.where(end, 0, t1), key), out

        _, out = jax.lax.scan(body, (state, jnp.int32(0), key), None, length=num_steps)
        return out  # [T, ...]

    batched = jax.vmap(one_env, in_axes=(0, 0))
    mesh = _device_mesh()
    ndev = mesh.devices.size
    if num_envs % ndev:
        raise ValueError(f"num_envs={num_envs} must be divisible by the {ndev} jax devices")
    sharded = jax.shard_map(batched, mesh=mesh, in_specs=(P("b"), P("b")), out_specs=P("b"),
                            check_vma=False)
    return jax.jit(sharded)


def flatten_streams(out: dict, n: int) -> dict[str, np.ndarray]:
    """[B, T, ...] streams -> first n transitions of the concatenated streams; the last
    transition of every stream (and the very last kept one) gets timeouts=1 unless it is
    already terminal, so no episode runs across a stream boundary."""
    out = {k: np.asarray(v) for k, v in out.items()}
    b, t = out["rewards"].shape
    end = np.zeros((b, t), bool)
    end[:, -1] = True
    out["timeouts"] = np.logical_or(out["timeouts"], np.logical_and(end, ~out["terminals"]))
    flat = {k: v.reshape((b * t,) + v.shape[2:])[:n] for k, v in out.items()}
    if not flat["terminals"][-1]:
        flat["timeouts"][-1] = True
    return flat


def record(env: str, act: Callable, params_list: Sequence[Any], n_per_policy: int,
           key, num_envs: int = 64, env_obj=None, log: Callable[[str], None] = print,
           cache_key: Any = None):
    """Records n_per_policy transitions from each params in params_list, all in one batched
    program: the ~num_envs envs are split evenly over the policies (at least 1 env each, the
    total a multiple of the device count), so every policy gets equally long streams.
    Returns (arrays dict of float32 / bool numpy, concatenated policy by policy; per-policy
    stats list). cache_key (hashable, naming the policy kind): keep the compiled recorder."""
    import jax

    from order_jax.envs import get_spec, make_env

    spec = get_spec(env)
    n_pol = len(params_list)
    ndev = jax.device_count()
    envs_per = max(1, num_envs // n_pol)
    while (envs_per * n_pol) % ndev:
        envs_per += 1
    batch = envs_per * n_pol
    num_steps = -(-n_per_policy // envs_per)
    ckey = None if cache_key is None else (env, spec.physics, cache_key, batch, num_steps)
    if ckey is not None and ckey in _RECORDERS:
        rec = _RECORDERS[ckey]  # same env + policy kind + shapes: reuse the compiled program
    else:
        env_obj = env_obj if env_obj is not None else make_env(env)
        rec = make_recorder(env_obj, act, batch, num_steps, spec.episode_length)
        if ckey is not None:
            _RECORDERS[ckey] = rec
    per_env = [p for p in params_list for _ in range(envs_per)]
    params_b = jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs]),
                                      *per_env)
    t0 = time.time()
    out = jax.device_get(rec(params_b, jax.random.split(key, batch)))
    dt = time.time() - t0
    log(f"[collect] recorded {n_pol} x {n_per_policy} transitions ({n_pol} policies x "
        f"{envs_per} envs x {num_steps} steps) in {dt:.1f} s "
        f"({batch * num_steps / dt:.0f} env-steps/s, compile included)")
    parts, stats = [], []
    for i in range(n_pol):
        flat = flatten_streams({k: v[i * envs_per:(i + 1) * envs_per] for k, v in out.items()},
                                n_per_policy)
        for name in ("observations", "next_observations", "rewards", "actions"):
            if not np.all(np.isfinite(flat[name])):
                raise FloatingPointError(
                    f"{env}: non-finite {name} in recorded rollouts (physics "
                    f"{spec.physics.as_dict()}): the simulation diverged")
        rets, lens = episode_returns(flat["rewards"], flat["terminals"], flat["timeouts"],
                                     spec.episode_length)
        stats.append({"n": int(n_per_policy), "envs": envs_per, "steps_per_env": num_steps,
                      "episodes": int(len(rets)),
                      "mean_return": float(np.mean(rets)) if len(rets) else float("nan")})
        if n_pol <= 4 or i == n_pol - 1:
            log(f"[collect]   policy {i + 1}/{n_pol}: {len(rets)} complete episodes, mean "
                f"return {stats[-1]['mean_return']:.1f}")
        parts.append(flat)
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    for k in ("observations", "next_observations", "actions", "rewards"):
        arrays[k] = arrays[k].astype(np.float32)
    for k in ("terminals", "timeouts"):
        arrays[k] = arrays[k].astype(bool)
    return arrays, stats


def episode_returns(rewards, terminals, timeouts, episode_length: int = 1000,
                    complete_only: bool = True):
    """(returns [E], lengths [E]) of the episodes split at terminals | timeouts (rows after the
    last end belong to no episode). With complete_only, only episodes that end in a terminal
    or last `episode_length` steps count (the partial episodes cut by the end of recording are
    left out)."""
    ends = np.logical_or(terminals, timeouts)
    last = np.flatnonzero(ends)
    if not len(last):
        return np.zeros(0, np.float64), np.zeros(0, np.int64)
    n = last[-1] + 1
    rets = dataset.episode_returns(np.asarray(rewards, np.float64)[:n], ends[:n])
    _, lens = dataset.episode_bounds(ends[:n])
    if complete_only:
        keep = np.logical_or(np.asarray(terminals)[last], lens >= episode_length)
        rets, lens = rets[keep], lens[keep]
    return rets, lens


def make_evaluator(env_obj, act: Callable, episodes: int, episode_length: int = 1000):
    """A jitted evaluate(params, key) -> (returns [episodes], lengths [episodes]) of full
    episodes: vmap over episodes, lax.scan over steps, no reset, reward stops at done."""
    import jax
    import jax.numpy as jnp

    def one(params, key):
        k0, key = jax.random.split(key)
        state = env_obj.reset(k0)

        def body(carry, _):
            state, alive, ret, length, key = carry
            key, k = jax.random.split(key)
            nstate = env_obj.step(state, jnp.clip(act(params, state.obs, k), -1.0, 1.0))
            # where, not alive * reward: a fallen body stepped on may go non-finite
            ret = ret + jnp.where(alive > 0, nstate.reward, 0.0)
            length = length + alive
            alive = alive * (1.0 - nstate.done)
            return (nstate, alive, ret, length, key), None

        init = (state, jnp.float32(1.0), jnp.float32(0.0), jnp.float32(0.0), key)
        (_, _, ret, length, _), _ = jax.lax.scan(body, init, None, length=episode_length)
        return ret, length

    batched = jax.vmap(one, in_axes=(None, 0))
    return jax.jit(lambda params, key: batched(params, jax.random.split(key, episodes)))

"""The evaluation sweep on MuJoCo's own C batch (`mujoco.batch`, float64), MJX's CPU peer.

`eval.py --backend native` runs the same sweep as `order_jax.evaluate` — the same rows
(`evaluate.sweep_rows`), the same start states (those MJX's `env.reset` draws from each row's
key, `start_states`, copied into the native batch), the same masks and policy keys (`evaluate.row_inputs`), the same
corruptions of the readings (`evaluate.corruption_rows`, `corruptions.observe`) and the same
`Policy` objects (one jitted policy call per control step for every episode still running) —
but steps the physics with `mujoco.batch.Batch` on C threads, in float64, only the episodes
still running. The observation, reward and termination are brax's (hopper, walker2d: torso
world z, qpos[2:], clip(qvel, ±10); forward velocity + healthy reward − control cost; the
healthy ranges read from the brax env), computed here in numpy from the batch's live views.
halfcheetah is not offered (its reset noise and reward differ; MJX covers it).

float64 vs float32 and contact make single episodes drift apart after a few hundred steps,
so returns agree with MJX's in distribution (tests/test_native_eval.py), not per episode.
MJX stays the default; this is the measured CPU alternative (docs/EVAL.md).

  evaluate(env_name, policy, params, cfg, env=None, full_state=False, log=print, nthread=None)
      -> evaluate.SweepResult (timings["backend"] == "native")
"""

from __future__ import annotations

import os
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from order_jax import corruptions
from order_jax import envs as envs_lib
from order_jax import evaluate as ev
from order_jax.policies import Policy

SUPPORTED = ("hopper", "walker2d")


def native_model(env):
    """A copy of the env's compiled MuJoCo model with its MJX solver options."""
    m = env.sys.mj_model.__copy__()
    phys = envs_lib.physics_of(env)
    m.opt.iterations = phys.iterations
    m.opt.ls_iterations = phys.ls_iterations
    return m


def start_states(env, reset_keys):
    """(qpos [B, nq], qvel [B, nv]) float32 that brax's hopper / walker2d `env.reset` draws for
    each key (uniform noise of ±reset_noise_scale around init_q, and for qvel), computed
    without MJX's forward pass (nothing of MJX to compile); tests check it against env.reset."""
    u = env.unwrapped
    lo, hi = -u._reset_noise_scale, u._reset_noise_scale
    nq, nv = u.sys.q_size(), u.sys.qd_size()

    def one(key):
        _, k1, k2 = jax.random.split(key, 3)
        return (u.sys.init_q + jax.random.uniform(k1, (nq,), minval=lo, maxval=hi),
                jax.random.uniform(k2, (nv,), minval=lo, maxval=hi))

    return jax.jit(jax.vmap(one))(reset_keys)


class _Task:
    """brax's hopper / walker2d observation, reward and health test on batched numpy views."""

    def __init__(self, env):
        u = env.unwrapped
        self.fwd, self.ctrl_w = float(u._forward_reward_weight), float(u._ctrl_cost_weight)
        self.healthy_reward = float(u._healthy_reward)
        self.z_range, self.angle_range = u._healthy_z_range, u._healthy_angle_range
        self.state_range = getattr(u, "_healthy_state_range", None)   # hopper only
        self.dt = float(u.dt)
        if not u._terminate_when_unhealthy or not u._exclude_current_positions_from_observation:
            raise ValueError("native_eval: expects brax's default env options")

    def obs(self, xpos, qpos, qvel):
        return np.concatenate([xpos[:, 1, 2:3], qpos[:, 2:], np.clip(qvel, -10, 10)], -1)

    def reward_done(self, x_before, xpos, qpos, qvel, action):
        z, angle = xpos[:, 1, 2], qpos[:, 2]
        healthy = (self.z_range[0] < z) & (z < self.z_range[1])
        healthy &= (self.angle_range[0] < angle) & (angle < self.angle_range[1])
        if self.state_range is not None:
            sv = np.concatenate([qpos[:, 2:], qvel], -1)
            healthy &= np.all((self.state_range[0] < sv) & (sv < self.state_range[1]), -1)
        x_vel = (xpos[:, 1, 0] - x_before) / self.dt
        reward = self.fwd * x_vel + self.healthy_reward - self.ctrl_w * np.sum(np.square(action), -1)
        return reward, ~healthy


def _step_fn(policy: Policy, T: int):
    """jit(params, (carry, corruption carry), obs, masks [B, T, M], t, prev_a, prev_r,
    pol_keys, masked_value, (corruptions.Rows, scale)) -> (action, carries)."""

    def step(params, carries, obs, masks, t, prev_a, prev_r, pol_keys, masked_value, corrupt):
        carry, ccarry = carries
        mask_t = jax.lax.dynamic_index_in_dim(masks, t, axis=1, keepdims=False)
        readings, ccarry = corruptions.observe(corrupt[0], corrupt[1], ccarry, obs, t)
        seen = jnp.where(mask_t > 0, readings, masked_value)
        keys_t = jax.vmap(jax.random.fold_in, in_axes=(0, None))(pol_keys, t)
        extra = {"prev_reward": prev_r} if policy.uses_reward else {}
        action, carry = policy.act(params, carry, seen, mask_t, prev_a, keys_t, **extra)
        return action, (carry, ccarry)

    return jax.jit(step)


def evaluate(env_name: str, policy: Policy, params, cfg: ev.SweepConfig | None = None, *,
             env=None, full_state: bool = False, log: Callable | None = print,
             nthread: int | None = None) -> ev.SweepResult:
    """`order_jax.evaluate.evaluate` on mujoco.batch (see the module docstring)."""
    from mujoco import batch as mjbatch

    if env_name not in SUPPORTED:
        raise ValueError(f"native backend: env {env_name!r} not supported; supported: "
                         f"{', '.join(SUPPORTED)} (use the default mjx backend)")
    cfg = cfg or ev.SweepConfig()
    log = log or (lambda *_: None)
    spec = envs_lib.get_spec(env_name)
    env = env if env is not None else envs_lib.make_env(env_name)
    task = _Task(env)
    T, M = int(cfg.episode_length or spec.episode_length), spec.obs_dim
    rows = ev.sweep_rows(env_name, cfg, full_state)
    n = rows.n
    t0 = time.perf_counter()
    reset_k, pol_k, masks = jax.jit(lambda k, s, e: ev.row_inputs(k, s, e, T, M))(
        rows.keys, rows.scen, rows.eta)
    masks = jnp.where(jnp.asarray(rows.scen == ev.FIXED)[:, None, None],
                      jnp.broadcast_to(jnp.asarray(rows.fixed), masks.shape), masks)
    corrupt = (ev.corruption_rows(jnp.asarray(rows.keys), jnp.asarray(rows.scen),
                                  jnp.asarray(rows.eta)), jnp.asarray(rows.scale))
    qpos0, qvel0 = (np.asarray(x, np.float64) for x in start_states(env, reset_k))
    step = _step_fn(policy, T)
    m = native_model(env)
    b = mjbatch.Batch(m, n, nthread=nthread or os.cpu_count() or 1, persistent=True)
    qpos, qvel, ctrl, xpos = b.bind("qpos"), b.bind("qvel"), b.bind("ctrl"), b.bind("xpos")
    qpos[:], qvel[:] = qpos0, qvel0
    b.forward()
    n_frames = envs_lib.frame_skip(env)
    carry = (policy.init_carry(params, n), corruptions.init_carry(n, M))
    prev_a = jnp.zeros((n, env.action_size), jnp.float32)
    prev_r = np.zeros(n, np.float32)
    ret, length = np.zeros(n, np.float64), np.zeros(n, np.int64)
    bad, live = np.zeros(n, bool), np.ones(n, bool)
    mv = jnp.float32(cfg.masked_value)
    log(f"[eval native] {env_name}: {n} episodes x ≤{T} steps on mujoco.batch ({b.nthread} "
        f"threads, float64){', full state' if full_state else ''}; set up in "
        f"{time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    for t in range(T):
        obs = task.obs(xpos, qpos, qvel).astype(np.float32)
        action, carry = step(params, carry, obs, masks, t, prev_a, jnp.asarray(prev_r), pol_k, mv,
                             corrupt)
        prev_a = action
        a = np.asarray(action, np.float64)
        ids = np.flatnonzero(live)
        ctrl[ids] = a[ids]
        x_before = xpos[:, 1, 0].copy()
        b.step(ids=ids, nstep=n_frames)
        reward, unhealthy = task.reward_done(x_before, xpos, qpos, qvel, a)
        finite = np.isfinite(reward) & np.all(np.isfinite(task.obs(xpos, qpos, qvel)), -1)
        ret += np.where(live & finite, reward, 0.0)
        length += live & finite
        bad |= live & ~finite
        prev_r = np.where(finite, reward, 0.0).astype(np.float32)
        live &= finite & ~unhealthy
        if not live.any():
            break
    t_run = time.perf_counter() - t0
    env_steps = int(length.sum())
    log(f"[eval native] ran in {t_run:.1f} s: {env_steps / t_run:,.0f} env-steps/s, "
        f"{n / t_run:,.1f} episodes/s ({env_steps:,} env-steps)")
    timings = {"compile_s": 0.0, "run_s": t_run, "env_steps": env_steps,
               "env_steps_per_s": env_steps / t_run, "episodes": int(n), "episodes_per_s": n / t_run,
               "threads": int(b.nthread), "full_state": bool(full_state), "backend": "native"}
    return ev.sweep_result(env_name, cfg, rows, T, ret, length, bad, timings,
                           dict(envs_lib.physics_of(env).as_dict(), precision="float64"))

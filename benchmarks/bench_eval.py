#!/usr/bin/env python
"""Evaluation throughput: the MJX sweep (order_jax.evaluate) vs two native-MuJoCo peers.

All three step the same model — brax's hopper XML as compiled by brax (`env.sys.mj_model`) —
with the same frame skip (4 × 0.002 s) and the same solver options (the env spec's physics,
written into the native model's `opt`), and act with the same jitted JAX policy (an IQL actor,
(256, 256) ReLU MLP):

  mjx sweep    order_jax.evaluate: B episodes in one jitted program, lax.scan over steps,
               rows sharded over the host devices (XLA_FLAGS device count = CPU cores).
  native (a)   one episode at a time: mj_step(model, data, 4) then one jitted policy call
               per step (batch 1) — what offline-RL codebases do with gym.
  native (b)   B MjData stepped by a thread pool (one thread per core; mj_step releases the
               GIL), one jitted policy call per step for the whole batch.

Every setup steps a fixed number of steps per episode (no termination), so env-steps/s
compare like with like; MJX figures exclude compilation (printed separately).

    python benchmarks/bench_eval.py [--quick] [--batch 512] [--steps 1000]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

N_CORES = os.cpu_count() or 1
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               f" --xla_force_host_platform_device_count={N_CORES}"
                               " --xla_cpu_multi_thread_eigen=false").strip()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from order_jax import envs, evaluate, iql, policies  # noqa: E402


def native_model(env, spec):
    m = env.sys.mj_model.__copy__() if hasattr(env.sys.mj_model, "__copy__") else env.sys.mj_model
    m.opt.iterations = spec.physics.iterations
    m.opt.ls_iterations = spec.physics.ls_iterations
    return m


def _obs_into(out, d):
    # brax hopper layout: torso z, qpos[2:], clip(qvel, ±10)
    out[0] = d.xpos[1, 2]
    out[1:5] = d.qpos[2:]
    out[5:] = np.clip(d.qvel, -10, 10)


def _reset(m, d, rng):
    mujoco.mj_resetData(m, d)
    d.qpos[:] = m.qpos0 + rng.uniform(-5e-3, 5e-3, m.nq)
    d.qvel[:] = rng.uniform(-5e-3, 5e-3, m.nv)
    mujoco.mj_forward(m, d)


def native_one_at_a_time(m, act, params, episodes: int, steps: int, n_frames: int):
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    obs = np.zeros((1, 11), np.float32)
    act(params, obs).block_until_ready()          # compile outside the timing
    t0 = time.perf_counter()
    for _ in range(episodes):
        _reset(m, d, rng)
        for _ in range(steps):
            _obs_into(obs[0], d)
            d.ctrl[:] = np.asarray(act(params, obs))[0]
            mujoco.mj_step(m, d, n_frames)
    dt = time.perf_counter() - t0
    return episodes * steps / dt, dt


def native_batched(m, act, params, batch: int, steps: int, n_frames: int, threads: int):
    datas = [mujoco.MjData(m) for _ in range(batch)]
    rng = np.random.default_rng(0)
    for d in datas:
        _reset(m, d, rng)
    obs = np.zeros((batch, 11), np.float32)
    chunks = np.array_split(np.arange(batch), threads)

    def work(idx, actions):
        for i in idx:
            d = datas[i]
            d.ctrl[:] = actions[i]
            mujoco.mj_step(m, d, n_frames)
            _obs_into(obs[i], d)

    for i, d in enumerate(datas):
        _obs_into(obs[i], d)
    act(params, obs).block_until_ready()
    with ThreadPoolExecutor(threads) as pool:
        t0 = time.perf_counter()
        for _ in range(steps):
            actions = np.asarray(act(params, obs))
            list(pool.map(work, chunks, [actions] * threads))
        dt = time.perf_counter() - t0
    return batch * steps / dt, dt


def same_physics_check(env, m, n_frames: int, steps: int = 20):
    """Max |obs difference| between MJX (float32) and native MuJoCo (float64) stepped from the
    same state with the same actions: evidence that the peers simulate the same model."""
    state = jax.jit(env.reset)(jax.random.PRNGKey(7))
    step = jax.jit(env.step)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state.pipeline_state.q)
    d.qvel[:] = np.asarray(state.pipeline_state.qd)
    mujoco.mj_forward(m, d)
    actions = np.asarray(jax.random.uniform(jax.random.PRNGKey(8), (steps, m.nu), minval=-1, maxval=1))
    o = np.zeros(11)
    diffs = []
    for t in range(steps):
        state = step(state, jnp.asarray(actions[t], jnp.float32))
        d.ctrl[:] = actions[t]
        mujoco.mj_step(m, d, n_frames)
        _obs_into(o, d)
        diffs.append(float(np.abs(np.asarray(state.obs) - o).max()))
    return diffs


def mjx_sweep(env, policy, params, rows: int, steps: int, devices):
    per_dev = rows // len(devices)
    # seeds × episodes = rows, one scenario/η cell; one block per device
    cfg = evaluate.SweepConfig(scenarios=("dynamic",), ratios=(0.3,), seeds=(0,), episodes=rows,
                               episode_length=steps, block_rows=per_dev)
    res = evaluate.evaluate("hopper", policy, params, cfg, env=env, devices=devices, log=None)
    return res.timings


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="short episodes, fewer setups (~3-5 min)")
    p.add_argument("--batch", type=int, default=512, help="episodes in flight for the batched setups")
    p.add_argument("--steps", type=int, default=None, help="steps per episode (default 1000, quick 200)")
    a = p.parse_args(argv)
    steps = a.steps or (200 if a.quick else 1000)
    spec = envs.get_spec("hopper")
    env = envs.make_env("hopper")
    m = native_model(env, spec)
    n_frames = int(env._n_frames)
    cfg = iql.IQLConfig()
    params = iql.init(jax.random.PRNGKey(0), cfg, spec.obs_dim, spec.act_dim).actor.params
    act = jax.jit(lambda p_, x: iql.act(cfg, p_, x))
    policy = policies.iql_raw_policy(cfg, "zero", spec.obs_dim)
    devs = jax.devices()
    print(f"hopper, physics {spec.physics.as_dict()}, frame skip {n_frames} x {m.opt.timestep} s, "
          f"{N_CORES} CPU cores, {len(devs)} JAX host devices, policy IQL actor {tuple(cfg.hidden)}, "
          f"{steps} steps/episode; load average {os.getloadavg()[0]:.1f}", flush=True)

    rows = []
    t = mjx_sweep(env, policy, params, a.batch, steps, devs)
    mjx_rate = t["env_steps_per_s"]
    rows.append((f"mjx sweep, {len(devs)} devices", a.batch, mjx_rate, t["run_s"], t["compile_s"]))
    print(f"  mjx sweep done: {mjx_rate:,.0f} steps/s (compile {t['compile_s']:.1f} s)", flush=True)
    if not a.quick and len(devs) > 1:
        t1 = mjx_sweep(env, policy, params, a.batch // 2, steps, devs[:1])
        rows.append(("mjx sweep, 1 device", a.batch // 2, t1["env_steps_per_s"], t1["run_s"], t1["compile_s"]))
        print(f"  mjx 1 device done: {t1['env_steps_per_s']:,.0f} steps/s", flush=True)
    rate_a, dt_a = native_one_at_a_time(m, act, params, episodes=10 if a.quick else 5,
                                        steps=steps, n_frames=n_frames)
    rows.append(("native (a): one episode at a time", 1, rate_a, dt_a, None))
    print(f"  native (a) done: {rate_a:,.0f} steps/s", flush=True)
    rate_b, dt_b = native_batched(m, act, params, a.batch, steps, n_frames, threads=N_CORES)
    rows.append((f"native (b): {a.batch} MjData, {N_CORES} threads", a.batch, rate_b, dt_b, None))
    print(f"  native (b) done: {rate_b:,.0f} steps/s", flush=True)

    if not a.quick:
        diffs = same_physics_check(env, m, n_frames)
        print(f"  same-physics check (MJX vs native, same start state and actions): max |obs diff| "
              f"after 1 / 5 / 20 steps = {diffs[0]:.1e} / {diffs[4]:.1e} / {diffs[-1]:.1e}", flush=True)

    print(f"\n{'setup':<42} {'in flight':>9} {'env-steps/s':>12} {'run s':>7} {'compile s':>9} "
          f"{'mjx / this':>10}")
    for name, n, rate, run_s, comp in rows:
        print(f"{name:<42} {n:>9} {rate:>12,.0f} {run_s:>7.1f} "
              f"{(f'{comp:.1f}' if comp is not None else '-'):>9} {mjx_rate / rate:>10.2f}")
    print(f"\nper env-step CPU time: mjx {N_CORES / mjx_rate * 1e6:.0f} µs, native (b) "
          f"{N_CORES / rate_b * 1e6:.0f} µs (core-µs, policy included)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

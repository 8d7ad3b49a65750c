#!/usr/bin/env python
"""Evaluation throughput: the MJX sweep (order_jax.evaluate) vs MuJoCo's own C batch.

All peers step the same model — brax's hopper XML as compiled by brax (`env.sys.mj_model`) —
with the same frame skip (4 × 0.002 s) and the same solver options (the env spec's physics,
written into the native model's `opt`), from start states drawn the same way, and act with the
same jitted JAX policy (an IQL actor, (256, 256) ReLU MLP, randomly initialised):

  mjx sweep       order_jax.evaluate: the sweep program (slots refilled from a queue,
                  `lax.while_loop` over steps), sharded over the host devices (one per core).
  mujoco.batch    MuJoCo 4's C-thread batch: Batch(model, B, nthread=cores, persistent=True),
                  qpos / qvel / ctrl / xpos as live views (`bind`), per control step one jitted
                  policy call for the whole batch then `step(nstep=frames)`.
  one at a time   one MjData: mj_step(model, data, frames) and one jitted policy call (batch 1)
                  per step — what offline-RL codebases do with gym.

Termination is off in every peer (brax's `terminate_when_unhealthy=False`; native peers never
stop), so each peer steps exactly B × steps env-steps and env-steps/s compare like with like.
The batched peers' repeats are interleaved (mjx, batch, mjx, batch, ...) so a busy phase of a
shared machine hits both; each row gives the median and the best repeat, with the 1-minute load
average seen around its repeats. MJX figures exclude compilation (printed separately).

    python benchmarks/bench_eval.py [--quick] [--batch 512] [--steps 500] [--repeats 3]
                                    [--out FILE.json]

Ends with the line `sweep / mujoco.batch = R` (ratio of the median env-steps/s).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

N_CORES = os.cpu_count() or 1
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from order_jax import xla_flags  # noqa: E402  (imports no JAX)

xla_flags.set_host_devices(N_CORES, override=False)
xla_flags.single_thread_eigen()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import _common  # noqa: E402
from order_jax import atomic, envs, evaluate, iql, policies, revision  # noqa: E402


def native_model(env, spec):
    """The env's compiled MuJoCo model with the spec's solver options (a copy)."""
    m = env.sys.mj_model.__copy__()
    m.opt.iterations = spec.physics.iterations
    m.opt.ls_iterations = spec.physics.ls_iterations
    return m


def _obs(xpos_z, qpos, qvel):
    # brax hopper layout: torso world z, qpos[2:], clip(qvel, ±10)
    return np.concatenate([xpos_z[:, None], qpos[:, 2:], np.clip(qvel, -10, 10)], -1)


def _start_states(m, batch: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return (m.qpos0 + rng.uniform(-5e-3, 5e-3, (batch, m.nq)),
            rng.uniform(-5e-3, 5e-3, (batch, m.nv)))


def one_at_a_time(m, act, params, episodes: int, steps: int, n_frames: int):
    d = mujoco.MjData(m)
    qpos, qvel = _start_states(m, episodes)
    obs = np.zeros((1, 11), np.float32)
    act(params, obs).block_until_ready()          # compile outside the timing
    t0 = time.perf_counter()
    for e in range(episodes):
        mujoco.mj_resetData(m, d)
        d.qpos[:], d.qvel[:] = qpos[e], qvel[e]
        mujoco.mj_forward(m, d)
        for _ in range(steps):
            obs[0] = _obs(d.xpos[1:2, 2], d.qpos[None], d.qvel[None])[0]
            d.ctrl[:] = np.asarray(act(params, obs))[0]
            mujoco.mj_step(m, d, n_frames)
    dt = time.perf_counter() - t0
    return episodes * steps / dt, dt


class BatchPeer:
    """mujoco.batch.Batch with live views; `run(steps)` is one timed repeat of B episodes."""

    def __init__(self, m, act, params, batch: int, n_frames: int, threads: int):
        from mujoco import batch as mjbatch

        self.b = mjbatch.Batch(m, batch, nthread=threads, persistent=True)
        self.qpos, self.qvel = self.b.bind("qpos"), self.b.bind("qvel")
        self.ctrl, self.xpos = self.b.bind("ctrl"), self.b.bind("xpos")
        self.start = _start_states(m, batch)
        self.act, self.params, self.n_frames = act, params, n_frames
        act(params, np.zeros((batch, 11), np.float32)).block_until_ready()

    def run(self, steps: int):
        b = self.b
        b.reset()
        self.qpos[:], self.qvel[:] = self.start
        b.forward()
        t0 = time.perf_counter()
        for _ in range(steps):
            obs = _obs(self.xpos[:, 1, 2], self.qpos, self.qvel).astype(np.float32)
            self.ctrl[:] = np.asarray(self.act(self.params, obs))
            b.step(nstep=self.n_frames)
        dt = time.perf_counter() - t0
        return self.qpos.shape[0] * steps / dt, dt


def mjx_sweep_cfg(rows: int, steps: int):
    # one scenario / η cell; every row runs `steps` steps (termination is off in this env)
    return evaluate.SweepConfig(scenarios=("dynamic",), ratios=(0.3,), seeds=(0,), episodes=rows,
                                episode_length=steps)


def same_physics_check(env, m, n_frames: int, steps: int = 20):
    """Max |obs difference| between MJX (float32) and native MuJoCo (float64) stepped from the
    same state with the same actions: evidence that the peers simulate the same model."""
    state = jax.jit(env.reset)(jax.random.PRNGKey(7))
    step = jax.jit(env.step)
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(state.pipeline_state.qpos)
    d.qvel[:] = np.asarray(state.pipeline_state.qvel)
    mujoco.mj_forward(m, d)
    actions = np.asarray(jax.random.uniform(jax.random.PRNGKey(8), (steps, m.nu), minval=-1, maxval=1))
    diffs = []
    for t in range(steps):
        state = step(state, jnp.asarray(actions[t], jnp.float32))
        d.ctrl[:] = actions[t]
        mujoco.mj_step(m, d, n_frames)
        o = _obs(d.xpos[1:2, 2], d.qpos[None], d.qvel[None])[0]
        diffs.append(float(np.abs(np.asarray(state.obs) - o).max()))
    return diffs


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="short episodes, 1 repeat, no physics check")
    p.add_argument("--batch", type=int, default=512, help="episodes in flight for the batched peers")
    p.add_argument("--steps", type=int, default=None, help="steps per episode (default 500, quick 100)")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats per batched peer (default 3, quick 1)")
    p.add_argument("--out", default=None, help="also write the figures to this JSON file")
    a = p.parse_args(argv)
    if a.batch < 1 or (a.steps is not None and a.steps < 1) or (a.repeats is not None and a.repeats < 1):
        p.error("--batch, --steps and --repeats must be >= 1")
    git_rev = revision.git_revision()         # the code that runs, read before it does
    steps = a.steps or (100 if a.quick else 500)
    repeats = a.repeats or (1 if a.quick else 3)
    spec = envs.get_spec("hopper")
    env = envs.make_env("hopper", terminate=False)
    m = native_model(env, spec)
    n_frames = envs.frame_skip(env)
    cfg = iql.IQLConfig()
    params = iql.init(jax.random.PRNGKey(0), cfg, spec.obs_dim, spec.act_dim).actor.params
    act = jax.jit(lambda p_, x: iql.act(cfg, p_, x))
    policy = policies.iql_raw_policy(cfg, "zero", spec.obs_dim)
    devs = jax.devices()
    print(f"hopper, physics {spec.physics.as_dict()}, frame skip {n_frames} x {m.opt.timestep} s, "
          f"{N_CORES} CPU cores, {len(devs)} JAX host devices, policy IQL actor {tuple(cfg.hidden)}, "
          f"{a.batch} episodes x {steps} steps, {repeats} repeat(s); load {os.getloadavg()[0]:.1f}",
          flush=True)

    sweep_cfg = mjx_sweep_cfg(a.batch, steps)
    t0 = time.perf_counter()
    first = evaluate.evaluate("hopper", policy, params, sweep_cfg, env=env, log=None)
    compile_s = first.timings["compile_s"]
    print(f"  mjx sweep compiled in {compile_s:.1f} s (first run {time.perf_counter() - t0:.1f} s "
          f"total)", flush=True)
    peer = BatchPeer(m, act, params, a.batch, n_frames, threads=N_CORES)
    rates = {"mjx": [], "batch": []}
    loads = {"mjx": [], "batch": []}
    for r in range(repeats):
        loads["mjx"].append(os.getloadavg()[0])
        res = evaluate.evaluate("hopper", policy, params, sweep_cfg, env=env, log=None)
        assert res.timings["env_steps"] == a.batch * steps, res.timings
        rates["mjx"].append(res.timings["env_steps_per_s"])
        loads["batch"].append(os.getloadavg()[0])
        rates["batch"].append(peer.run(steps)[0])
        print(f"  repeat {r + 1}/{repeats}: mjx {rates['mjx'][-1]:,.0f}, mujoco.batch "
              f"{rates['batch'][-1]:,.0f} env-steps/s (load {loads['mjx'][-1]:.1f})", flush=True)
    load_one = os.getloadavg()[0]
    rate_one, _ = one_at_a_time(m, act, params, episodes=2 if a.quick else 4, steps=steps,
                                n_frames=n_frames)

    diffs = None if a.quick else same_physics_check(envs.make_env("hopper"), m, n_frames)
    med = {k: statistics.median(v) for k, v in rates.items()}
    rows = [
        (f"mjx sweep, {len(devs)} devices x {sweep_cfg.block_rows} slots", a.batch, med["mjx"],
         max(rates["mjx"]), loads["mjx"]),
        (f"mujoco.batch, {N_CORES} threads", a.batch, med["batch"], max(rates["batch"]), loads["batch"]),
        ("one episode at a time (mj_step)", 1, rate_one, rate_one, [load_one]),
    ]
    print(f"\n{'peer':<36} {'in flight':>9} {'median env-steps/s':>19} {'best':>9} {'load':>9} "
          f"{'sweep / this':>12}")
    for name, n, rate, best, ld in rows:
        print(f"{name:<36} {n:>9} {rate:>19,.0f} {best:>9,.0f} "
              f"{min(ld):>4.1f}-{max(ld):<4.1f} {med['mjx'] / rate:>12.2f}")
    print(f"mjx compile {compile_s:.1f} s (not in the rates); per env-step CPU time: mjx "
          f"{N_CORES / med['mjx'] * 1e6:.0f} core-µs, mujoco.batch {N_CORES / med['batch'] * 1e6:.0f} "
          "core-µs (policy included)")
    if diffs is not None:
        print(f"same-physics check (MJX vs native, same start state and actions): max |obs diff| "
              f"after 1 / 5 / 20 steps = {diffs[0]:.1e} / {diffs[4]:.1e} / {diffs[-1]:.1e}")
    ratio = med["mjx"] / med["batch"]
    if a.out:
        doc = {"command": " ".join(["python", "benchmarks/bench_eval.py"] + list(argv if argv is not None else sys.argv[1:])),
               "git_revision": git_rev, "cores": N_CORES, "devices": len(devs), "batch": a.batch,
               "steps": steps, "repeats": repeats, "physics": spec.physics.as_dict(),
               "block_rows": sweep_cfg.block_rows, "compile_s": compile_s,
               "env_steps_per_s": {"mjx_sweep": rates["mjx"], "mujoco_batch": rates["batch"],
                                   "one_at_a_time": rate_one},
               "load": {"mjx_sweep": loads["mjx"], "mujoco_batch": loads["batch"],
                        "one_at_a_time": load_one},
               "same_physics_obs_diff": diffs, "sweep_over_mujoco_batch": ratio}
        atomic.write_text(Path(a.out), json.dumps(doc, indent=1))
    print(f"\nsweep / mujoco.batch = {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

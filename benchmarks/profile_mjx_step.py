#!/usr/bin/env python
"""Where one MJX hopper step's time goes on XLA:CPU.

Times, on one host device, a vmapped batch of B hopper states taken mid-episode (feet on the
floor, so contacts are live), each stage of `mjx.step` jitted on its own (smooth.kinematics,
com_pos, crb, factor_m, collision, make_constraint, transmission, fwd_velocity, fwd_actuation,
fwd_acceleration, solver.solve, euler), the whole `mjx.step`, brax's `env.step` (frame skip 4 +
reward / observation) and the policy (IQL actor (256, 256)); plus XLA's cost analysis (FLOPs,
bytes accessed) and the optimised HLO's instruction count of `env.step`. Stage times are
medians of interleaved repeats (benchmarks/_common.measure_group); the stages run alone do not
sum exactly to the fused step (XLA fuses across stage borders), but show the shares.

    python benchmarks/profile_mjx_step.py [--batch 64] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from order_jax import xla_flags  # noqa: E402  (imports no JAX)

xla_flags.set_host_devices(1)
xla_flags.single_thread_eigen()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import _common  # noqa: E402
from order_jax import atomic, envs, iql, revision  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    from mujoco.mjx._src import collision_driver, constraint, forward, smooth, solver

    env = envs.make_env("hopper")
    sys_ = env.unwrapped.sys
    B = a.batch
    cfg = iql.IQLConfig()
    actor = iql.init(jax.random.PRNGKey(0), cfg, 11, 3).actor.params
    keys = jax.random.split(jax.random.PRNGKey(1), B)
    state = jax.jit(jax.vmap(env.reset))(keys)
    step_b = jax.jit(jax.vmap(env.step))
    act = jnp.zeros((B, 3))
    for _ in range(30):                       # fall onto the foot: contacts active
        state = step_b(state, act)
    d = state.pipeline_state
    stages = {
        "kinematics": smooth.kinematics, "com_pos": smooth.com_pos, "crb": smooth.crb,
        "factor_m": smooth.factor_m, "collision": collision_driver.collision,
        "make_constraint": constraint.make_constraint, "transmission": smooth.transmission,
        "fwd_velocity": forward.fwd_velocity, "fwd_actuation": forward.fwd_actuation,
        "fwd_acceleration": forward.fwd_acceleration, "solver.solve": solver.solve,
        "euler": forward.euler,
    }
    calls, compiled = {}, {}
    for name, fn in stages.items():
        f = jax.jit(jax.vmap(lambda dd, fn=fn: fn(sys_, dd)))
        compiled[name] = f
        calls[name] = lambda f=f: jax.block_until_ready(f(d))
    from mujoco import mjx
    mstep = jax.jit(jax.vmap(lambda dd: mjx.step(sys_, dd)))
    calls["mjx.step (1 substep)"] = lambda: jax.block_until_ready(mstep(d))
    calls["env.step (4 substeps + reward, obs)"] = lambda: jax.block_until_ready(step_b(state, act))
    pol = jax.jit(lambda x: iql.act(cfg, actor, x))
    calls["policy (IQL actor 256x256)"] = lambda: jax.block_until_ready(pol(state.obs))
    t = _common.measure_group(calls, repeats=5, min_time=0.3)
    env_c = jax.jit(jax.vmap(env.step)).lower(state, act).compile()
    ca = env_c.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    hlo = env_c.as_text()
    n_instr = sum(1 for line in hlo.splitlines() if " = " in line and not line.lstrip().startswith("//"))
    n_while = hlo.count(" while(")
    whole = t["env.step (4 substeps + reward, obs)"].per_call_s
    rows = []
    print(f"hopper, physics {envs.get_spec('hopper').physics.as_dict()}, batch {B}, 1 device; "
          f"load {os.getloadavg()[0]:.1f}")
    print(f"{'stage (vmapped over the batch, jitted alone)':<40} {'µs / call':>10} {'core-µs / env':>14} {'share of 4 substeps':>20}")
    for name, tm in t.items():
        per_env = tm.per_call_s / B * 1e6
        share = tm.per_call_s / whole if name not in ("env.step (4 substeps + reward, obs)", "policy (IQL actor 256x256)") else None
        if name in stages or name.startswith("mjx.step"):
            share = 4 * tm.per_call_s / whole
        rows.append({"stage": name, "us_per_call": tm.per_call_s * 1e6, "core_us_per_env": per_env,
                     "best_us_per_call": tm.best_s * 1e6, "spread": tm.spread,
                     "share_of_env_step": share})
        print(f"{name:<40} {tm.per_call_s * 1e6:>10.0f} {per_env:>14.1f} "
              f"{('' if share is None else f'{share:.0%}'):>20}")
    info = {"flops": ca.get("flops"), "bytes_accessed": ca.get("bytes accessed"),
            "hlo_instructions": n_instr, "while_loops": n_while}
    print(f"env.step cost analysis: {info}")
    if a.out:
        atomic.write_text(Path(a.out), json.dumps({
            "command": "python benchmarks/profile_mjx_step.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "git_revision": revision.git_revision(), "batch": B, "load_1min": os.getloadavg()[0], "stages": rows, "env_step_cost": info}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

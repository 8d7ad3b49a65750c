"""Speed vs fidelity of the MJX solver settings: one fixed behaviour policy, several physics.

For each physics setting (default: the MJX default 4 / 50 and the project's FAST 1 / 4) the
shipped behaviour policy (`order_jax/assets/policies/<env>-<role>`, or `--policies DIR`) runs `--episodes` full
episodes, deterministic (tanh of the mean) and stochastic (as the data are recorded), in one
jitted program per setting: vmap over episodes, `lax.scan` over the episode's steps, the
reward counted until the first `done`. It reports return (mean ± standard error), normalised
score, mean length and env-steps/s of a second call (compile excluded), and writes them with
the command, git revision and machine load to a JSON file (atomically).

    python benchmarks/physics_fidelity.py --env hopper --role expert --episodes 32 \
        --policies order_jax/assets/policies/hopper-ppo-3m --out docs/results/physics_fidelity_hopper.json

(the committed file was measured with the hopper expert shipped then, kept in `hopper-ppo-3m/`).

`python -m order_jax.experiments.report` renders the file as the table of docs/ENVS.md.
Speeds depend on the machine and its load; the returns do not (fixed keys).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from order_jax import xla_flags  # noqa: E402  (imports no JAX)

xla_flags.set_host_devices(1, override=False)   # one device, unless XLA_FLAGS names a count

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402
from order_jax import atomic, envs, revision  # noqa: E402
from order_jax.data import behaviour, collect  # noqa: E402

SETTINGS = {"default": envs.MJX_DEFAULT, "fast": envs.FAST}


def make_rollout(env_obj, act_det, act_sto, episodes: int, length: int):
    """run(params, key) -> (returns, lengths) [2, episodes]: row 0 deterministic, row 1
    stochastic, the same start states (same keys) for both."""

    def one(params, key, stochastic):
        k0, key = jax.random.split(key)
        state = env_obj.reset(k0)

        def body(carry, _):
            state, alive, ret, n, key = carry
            key, k = jax.random.split(key)
            a = jnp.where(stochastic, act_sto(params, state.obs, k), act_det(params, state.obs, k))
            nxt = env_obj.step(state, jnp.clip(a, -1.0, 1.0))
            # where, not alive * reward: a fallen body stepped on may go non-finite
            ret = ret + jnp.where(alive > 0, nxt.reward, 0.0)
            return (nxt, alive * (1.0 - nxt.done), ret, n + alive, key), None

        init = (state, jnp.float32(1.0), jnp.float32(0.0), jnp.float32(0.0), key)
        (_, _, ret, n, _), _ = jax.lax.scan(body, init, None, length=length)
        return ret, n

    def run(params, key):
        keys = jax.random.split(key, episodes)
        both = jax.vmap(lambda s: jax.vmap(lambda k: one(params, k, s))(keys))
        return both(jnp.array([False, True]))

    return jax.jit(run)


def measure(env: str, role: str, physics_name: str, episodes: int, seed: int,
            policies: str | None = None) -> list[dict]:
    pol = behaviour.load_behaviour(env, role, policies)
    if pol.info.get("trainer", "ppo") != "ppo":
        raise SystemExit(f"physics_fidelity: --role {role}: a PPO policy is needed for the "
                         f"deterministic variant, the file holds {pol.info.get('trainer')!r}")
    settings = collect.PPOSettings.from_dict(pol.info["ppo"])
    physics = SETTINGS[physics_name]
    env_obj = envs.make_env(env, physics)
    length = envs.get_spec(env).episode_length
    run = make_rollout(env_obj, collect.make_policy(env, settings, deterministic=True), pol.act,
                       episodes, length)
    key = jax.random.PRNGKey(seed)
    t0 = time.perf_counter()
    jax.block_until_ready(run(pol.params, key))
    compile_and_first = time.perf_counter() - t0
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    rets, lens = jax.device_get(run(pol.params, key))
    wall = time.perf_counter() - t0
    rows = []
    for i, mode in enumerate(("deterministic", "stochastic")):
        r, n = np.asarray(rets[i], np.float64), np.asarray(lens[i], np.float64)
        rows.append({"physics": physics.as_dict(), "physics_name": physics_name, "policy": mode,
                     "episodes": episodes, "mean_return": float(r.mean()),
                     "stderr_return": float(r.std(ddof=1) / np.sqrt(r.size)),
                     "normalized": float(envs.normalized_score(env, r.mean())),
                     "mean_length": float(n.mean()), "returns": r.tolist()})
    # both variants ran in the same program: its env-steps/s counts both rows' steps
    steps = float(np.sum(lens))
    for row in rows:
        row.update(env_steps_per_s=steps / wall, second_call_s=wall,
                   first_call_s=compile_and_first, load_1min=[load0, os.getloadavg()[0]])
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="hopper", choices=sorted(envs.ENV_SPECS))
    p.add_argument("--role", default="expert", help="shipped behaviour policy (default: expert)")
    p.add_argument("--physics", default="default,fast",
                   help="comma-separated settings among: " + ", ".join(SETTINGS))
    p.add_argument("--policies", default=None,
                   help="folder of policy files (default: the shipped ones)")
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON file to write (default: print only)")
    a = p.parse_args(argv)
    names = [s for s in a.physics.split(",") if s]
    bad = [s for s in names if s not in SETTINGS]
    if bad or not names:
        p.error(f"--physics: unknown setting(s) {bad}; expected names among {sorted(SETTINGS)}")
    if a.episodes < 2:
        p.error(f"--episodes: expected an integer >= 2 (a standard error), got {a.episodes}")
    rows = []
    for name in names:
        got = measure(a.env, a.role, name, a.episodes, a.seed, a.policies)
        for r in got:
            print(f"{name:8s} {r['policy']:13s} return {r['mean_return']:.1f} ± {r['stderr_return']:.1f}"
                  f"  normalised {r['normalized']:.1f}  length {r['mean_length']:.1f}"
                  f"  {r['env_steps_per_s']:,.0f} env-steps/s", flush=True)
        rows += got
    out = {"command": "python benchmarks/physics_fidelity.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "git_revision": revision.git_revision(), "env": a.env, "role": a.role,
           "policy_step": behaviour.load_behaviour(a.env, a.role, a.policies).info.get("step"),
           "machine": _common.machine_info(), "rows": rows}
    if a.out:
        atomic.write_json(a.out, out, indent=1)
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

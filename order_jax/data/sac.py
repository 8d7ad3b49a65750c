"""Soft actor-critic behaviour-policy training in the MJX environments (resumable, exact).

Why SAC: D4RL's and Minari's locomotion behaviour policies are SAC (TQC for Minari's
halfcheetah), and SAC reaches expert returns in 1-3M env steps where PPO needs tens of millions
(docs/DATASETS.md has the measured costs). The settings are Stable-Baselines3's SAC defaults as
RL Zoo uses them for MuJoCo (256x256 ReLU nets, batch 256, lr 3e-4, gamma 0.99, tau 0.005,
1M replay, 10k random warm-up steps, one gradient step per env step, automatic entropy with
target -act_dim), so the behaviour data come from the same kind of learner as D4RL's.

The env is the evaluation env itself (`order_jax.envs.make_env`, MJX physics), stepped inside
the same `lax.scan` as the updates, so the replay data *are* MJX data: `medium-replay` is the
run's own replay buffer, as D4RL defines it, and no policy has to be transferred between
simulators.

Holds:
  SACSettings                      the trainer's settings (SB3 SAC defaults).
  init_state(env_obj, spec, settings, key) -> TrainState (a dict pytree).
  make_update(settings, act_dim) -> update(state, batch, key) -> (state, metrics)  (pure).
  make_chunk(env_obj, settings, act_dim, n_iters) -> jitted chunk(state) -> (state, out):
                                   n_iters x (act, env step, store, update) in one lax.scan.
  make_act(settings, act_dim, deterministic=False) -> act(actor_params, obs, key) -> action.
  train_sac(env, run_dir, settings, seed, ...)  resumable run; files below.

Run directory (all writes atomic; order within an interval: replay file, actor checkpoint,
progress line, state):
  config.json                      env, seed, settings, physics; a different run is refused.
  replay/chunk_SSSSSSSSSS.npz      the interval's transitions starting at env step S.
  ckpt/step_SSSSSSSSSS.msgpack     actor params after S env steps (the evaluated policy).
  progress.jsonl                   one line per interval: step, eval return (stochastic
                                   policy, full episodes), normalised score, losses, wall time.
  state.npz                        the whole train state but the replay buffer (networks,
                                   optimisers, env states, episode clocks, key, step). The
                                   buffer is rebuilt from replay/ on resume, so a resumed run
                                   continues with the same bytes as an uninterrupted one.
"""

from __future__ import annotations

import dataclasses
import glob
import io
import json
import os
import re
import time
from typing import Any, Callable

import numpy as np

from order_jax import atomic
from order_jax.data.serial import JSONSettings, restore_like

TRAINER = "sac"
_REPLAY_RE = re.compile(r"chunk_(\d{10})\.npz$")
REPLAY_KEYS = ("observations", "actions", "rewards", "next_observations", "terminals",
               "timeouts")


@dataclasses.dataclass(frozen=True)
class SACSettings(JSONSettings):
    """SB3 SAC defaults (RL Zoo MuJoCo hyper-parameters); steps per env in docs/DATASETS.md."""

    total_steps: int = 3_000_000
    hidden: tuple[int, ...] = (256, 256)
    batch_size: int = 256
    learning_rate: float = 3e-4
    discount: float = 0.99
    tau: float = 0.005
    buffer_size: int = 1_000_000
    learning_starts: int = 10_000   # uniform random actions before, as RL Zoo sets for MuJoCo
    num_envs: int = 1               # SB3's single env; one gradient step per env step
    eval_every: int = 10_000        # env steps between eval + checkpoint + replay file
    eval_episodes: int = 10
    episode_length: int = 1000
    init_alpha: float = 1.0
    log_std_min: float = -20.0
    log_std_max: float = 2.0

    def __post_init__(self):
        if self.eval_every % self.num_envs:
            raise ValueError(f"SACSettings.eval_every ({self.eval_every}) must be a multiple "
                             f"of num_envs ({self.num_envs})")
        if self.total_steps % self.eval_every:
            raise ValueError(f"SACSettings.total_steps ({self.total_steps}) must be a "
                             f"multiple of eval_every ({self.eval_every})")



def default_sac_settings(env: str) -> SACSettings:
    """Env steps: SAC's published curves reach expert level by about 1M (hopper) and 2-3M
    (walker2d, halfcheetah) steps; the runs are resumable, so a longer run continues."""
    from order_jax.envs import get_spec

    get_spec(env)  # unknown env -> ValueError naming the known ones
    steps = {"hopper": 1_000_000, "walker2d": 3_000_000, "halfcheetah": 3_000_000}[env]
    return SACSettings(total_steps=steps)


# ---------------------------------------------------------------------------------------------
# networks


def _actor_module(settings: SACSettings, act_dim: int):
    import flax.linen as nn
    import jax.numpy as jnp

    from order_jax.nets import MLP

    class SquashedGaussianActor(nn.Module):
        """SB3's SAC actor: ReLU trunk, linear mean and (clipped) log-std heads; the sampled
        Gaussian action is squashed by tanh."""

        @nn.compact
        def __call__(self, x):
            h = MLP(tuple(settings.hidden), activate_final=True)(x)
            mean = nn.Dense(act_dim)(h)
            log_std = jnp.clip(nn.Dense(act_dim)(h), settings.log_std_min,
                               settings.log_std_max)
            return mean, log_std

    return SquashedGaussianActor()


def squashed_sample(mean, log_std, key):
    """(tanh(u), log pi(tanh(u))) for u ~ N(mean, exp(log_std)); the tanh correction uses
    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), exact and stable for large |u|."""
    import jax
    import jax.numpy as jnp

    from order_jax.nets import gaussian_log_prob

    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    logp = gaussian_log_prob(mean, log_std, u)
    logp = logp - jnp.sum(2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
    return jnp.tanh(u), logp


def make_act(settings: SACSettings, act_dim: int, deterministic: bool = False):
    """act(actor_params, obs [..., M], key) -> action [..., A] in [-1, 1]."""
    import jax.numpy as jnp

    actor = _actor_module(settings, act_dim)

    def act(params, obs, key):
        mean, log_std = actor.apply(params, obs)
        if deterministic:
            return jnp.tanh(mean)
        return squashed_sample(mean, log_std, key)[0]

    return act


# ---------------------------------------------------------------------------------------------
# state and update


def _optimizer(settings: SACSettings):
    import optax

    return optax.adam(settings.learning_rate)


def init_state(env_obj, obs_dim: int, act_dim: int, settings: SACSettings, key) -> dict:
    """The whole train state as a dict pytree; `buffer` holds the replay ring buffer."""
    import jax
    import jax.numpy as jnp

    from order_jax.nets import TwinQ

    k_actor, k_critic, k_env, key = jax.random.split(key, 4)
    actor = _actor_module(settings, act_dim)
    critic = TwinQ(tuple(settings.hidden))
    obs0 = jnp.zeros((1, obs_dim))
    actor_p = actor.init(k_actor, obs0)
    critic_p = critic.init(k_critic, obs0, jnp.zeros((1, act_dim)))
    log_alpha = jnp.asarray(np.log(settings.init_alpha), jnp.float32)
    opt = _optimizer(settings)
    env_state = jax.vmap(env_obj.reset)(jax.random.split(k_env, settings.num_envs))
    cap = settings.buffer_size
    buffer = {
        "observations": jnp.zeros((cap, obs_dim), jnp.float32),
        "actions": jnp.zeros((cap, act_dim), jnp.float32),
        "rewards": jnp.zeros((cap,), jnp.float32),
        "next_observations": jnp.zeros((cap, obs_dim), jnp.float32),
        "terminals": jnp.zeros((cap,), jnp.float32),
    }
    return {
        "actor": actor_p, "critic": critic_p,
        # a copy, not the same arrays: the chunk donates its input buffers
        "target": jax.tree_util.tree_map(jnp.copy, critic_p), "log_alpha": log_alpha,
        "opt_actor": opt.init(actor_p), "opt_critic": opt.init(critic_p),
        "opt_alpha": opt.init(log_alpha),
        "env_state": env_state, "ep_t": jnp.zeros((settings.num_envs,), jnp.int32),
        "key": key, "step": jnp.asarray(0, jnp.int32), "buffer": buffer,
    }


def make_update(settings: SACSettings, act_dim: int):
    """update(state, batch, key) -> (state, metrics): one SAC gradient step in SB3's order
    (entropy coefficient, then critics with the old coefficient, then the actor against the
    updated critics, then Polyak averaging of the target critics)."""
    import jax
    import jax.numpy as jnp
    import optax

    from order_jax.nets import TwinQ

    actor = _actor_module(settings, act_dim)
    critic = TwinQ(tuple(settings.hidden))
    opt = _optimizer(settings)
    target_entropy = -float(act_dim)

    def update(state, batch, key):
        k_pi, k_next = jax.random.split(key)
        obs, nobs = batch["observations"], batch["next_observations"]
        mean, log_std = actor.apply(state["actor"], obs)
        _, logp_pi = squashed_sample(mean, log_std, k_pi)

        def alpha_loss(log_alpha):
            return -jnp.mean(log_alpha * jax.lax.stop_gradient(logp_pi + target_entropy))

        g_alpha = jax.grad(alpha_loss)(state["log_alpha"])
        upd, opt_alpha = opt.update(g_alpha, state["opt_alpha"], state["log_alpha"])
        log_alpha_new = optax.apply_updates(state["log_alpha"], upd)
        alpha = jnp.exp(state["log_alpha"])

        nmean, nlog_std = actor.apply(state["actor"], nobs)
        na, nlogp = squashed_sample(nmean, nlog_std, k_next)
        tq1, tq2 = critic.apply(state["target"], nobs, na)
        y = batch["rewards"] + settings.discount * (1.0 - batch["terminals"]) * (
            jnp.minimum(tq1, tq2) - alpha * nlogp)
        y = jax.lax.stop_gradient(y)

        def critic_loss(p):
            q1, q2 = critic.apply(p, obs, batch["actions"])
            return 0.5 * (jnp.mean((q1 - y) ** 2) + jnp.mean((q2 - y) ** 2)), jnp.mean(q1)

        (c_loss, q_mean), g_c = jax.value_and_grad(critic_loss, has_aux=True)(state["critic"])
        upd, opt_critic = opt.update(g_c, state["opt_critic"], state["critic"])
        critic_p = optax.apply_updates(state["critic"], upd)

        def actor_loss(p):
            m, ls = actor.apply(p, obs)
            a, logp = squashed_sample(m, ls, k_pi)  # the same noise as the alpha loss's
            q1, q2 = critic.apply(critic_p, obs, a)
            return jnp.mean(alpha * logp - jnp.minimum(q1, q2))

        a_loss, g_a = jax.value_and_grad(actor_loss)(state["actor"])
        upd, opt_actor = opt.update(g_a, state["opt_actor"], state["actor"])
        actor_p = optax.apply_updates(state["actor"], upd)
        target = jax.tree_util.tree_map(lambda t, c: (1.0 - settings.tau) * t + settings.tau * c,
                                        state["target"], critic_p)
        new = dict(state, actor=actor_p, critic=critic_p, target=target,
                   log_alpha=log_alpha_new, opt_actor=opt_actor, opt_critic=opt_critic,
                   opt_alpha=opt_alpha)
        return new, {"critic_loss": c_loss, "actor_loss": a_loss, "alpha": alpha,
                     "q_mean": q_mean, "entropy": -jnp.mean(logp_pi)}

    return update


def make_chunk(env_obj, settings: SACSettings, act_dim: int, n_iters: int):
    """A jitted chunk(state) -> (state, out): n_iters x (num_envs env steps, store them,
    num_envs gradient steps once `learning_starts` transitions are stored), one lax.scan.
    out holds the chunk's transitions [n_iters * num_envs, ...] (step-major) and mean metrics.
    An env is reset after a terminal or its episode_length-th step (timeouts bootstrap)."""
    import jax
    import jax.numpy as jnp

    act = make_act(settings, act_dim)
    update = make_update(settings, act_dim)
    e, cap, bs = settings.num_envs, settings.buffer_size, settings.batch_size
    reset_b, step_b = jax.vmap(env_obj.reset), jax.vmap(env_obj.step)
    zero_m = {k: jnp.float32(0.0) for k in ("critic_loss", "actor_loss", "alpha", "q_mean",
                                            "entropy")}

    def body(state, _):
        key, k_act, k_rand, k_reset, k_upd = jax.random.split(state["key"], 5)
        obs = state["env_state"].obs
        random_a = jax.random.uniform(k_rand, (e, act_dim), minval=-1.0, maxval=1.0)
        policy_a = act(state["actor"], obs, k_act)
        action = jnp.where(state["step"] < settings.learning_starts, random_a, policy_a)
        nstate = step_b(state["env_state"], action)
        t1 = state["ep_t"] + 1
        terminal = nstate.done > 0
        timeout = jnp.logical_and(t1 >= settings.episode_length, jnp.logical_not(terminal))
        end = jnp.logical_or(terminal, timeout)
        rstate = reset_b(jax.random.split(k_reset, e))
        env_state = jax.tree_util.tree_map(
            lambda r, n: jnp.where(end.reshape((e,) + (1,) * (n.ndim - 1)), r, n),
            rstate, nstate)
        trans = {"observations": obs, "actions": action, "rewards": nstate.reward,
                 "next_observations": nstate.obs, "terminals": terminal, "timeouts": timeout}
        idx = (state["step"] + jnp.arange(e)) % cap
        buffer = {k: v.at[idx].set(trans[k].astype(v.dtype)) for k, v in state["buffer"].items()}
        step = state["step"] + e
        # the buffer stays out of the cond / update-scan carries (read-only there)
        state = {k: v for k, v in state.items() if k != "buffer"}
        state.update(env_state=env_state, ep_t=jnp.where(end, 0, t1), key=key, step=step)

        def learn(s):
            def one(s, k):
                k_idx, k_u = jax.random.split(k)
                i = jax.random.randint(k_idx, (bs,), 0, jnp.minimum(s["step"], cap))
                batch = {kk: vv[i] for kk, vv in buffer.items()}
                return update(s, batch, k_u)

            s, m = jax.lax.scan(one, s, jax.random.split(k_upd, e))
            return s, jax.tree_util.tree_map(jnp.mean, m)

        state, metrics = jax.lax.cond(step >= settings.learning_starts, learn,
                                      lambda s: (s, zero_m), state)
        state["buffer"] = buffer
        return state, (trans, metrics)

    def chunk(state):
        state, (trans, metrics) = jax.lax.scan(body, state, None, length=n_iters)
        flat = jax.tree_util.tree_map(lambda x: x.reshape((n_iters * e,) + x.shape[2:]), trans)
        learned = jnp.sum((metrics["alpha"] > 0).astype(jnp.float32))
        mean_m = jax.tree_util.tree_map(
            lambda x: jnp.sum(x) / jnp.maximum(learned, 1.0), metrics)
        return state, {"transitions": flat, "metrics": mean_m}

    return jax.jit(chunk, donate_argnums=0)


def time_updates(obs_dim: int, act_dim: int, settings: SACSettings, n: int = 500,
                 repeats: int = 2) -> list[dict]:
    """CPU and wall cost of SAC gradient steps alone (a fixed random batch, n updates in one
    scanned program, compile excluded): the part of a SAC run that dominates its cost."""
    import jax
    import jax.numpy as jnp

    from order_jax.nets import TwinQ

    key = jax.random.PRNGKey(0)
    k1, k2, k3 = jax.random.split(key, 3)
    actor = _actor_module(settings, act_dim)
    critic_p = TwinQ(tuple(settings.hidden)).init(k2, jnp.zeros((1, obs_dim)),
                                                  jnp.zeros((1, act_dim)))
    actor_p = actor.init(k1, jnp.zeros((1, obs_dim)))
    opt = _optimizer(settings)
    log_alpha = jnp.float32(0.0)
    state = {"actor": actor_p, "critic": critic_p, "target": critic_p, "log_alpha": log_alpha,
             "opt_actor": opt.init(actor_p), "opt_critic": opt.init(critic_p),
             "opt_alpha": opt.init(log_alpha)}
    rng = np.random.default_rng(0)
    b = settings.batch_size
    batch = {"observations": rng.normal(size=(b, obs_dim)).astype(np.float32),
             "next_observations": rng.normal(size=(b, obs_dim)).astype(np.float32),
             "actions": rng.uniform(-1, 1, (b, act_dim)).astype(np.float32),
             "rewards": rng.normal(size=b).astype(np.float32),
             "terminals": np.zeros(b, np.float32)}
    update = make_update(settings, act_dim)

    @jax.jit
    def many(state, key):
        return jax.lax.scan(lambda s, k: (update(s, batch, k)[0], None), state,
                            jax.random.split(key, n))[0]

    jax.block_until_ready(many(state, k3))  # compile
    out = []
    for i in range(repeats):
        t, c = time.time(), time.process_time()
        jax.block_until_ready(many(state, jax.random.fold_in(k3, i)))
        w, cp = time.time() - t, time.process_time() - c
        out.append({"updates": n, "batch_size": b, "hidden": list(settings.hidden),
                    "obs_dim": obs_dim, "act_dim": act_dim, "wall_s": round(w, 3),
                    "cpu_s": round(cp, 3), "cpu_ms_per_update": round(1000 * cp / n, 3),
                    "wall_ms_per_update": round(1000 * w / n, 3)})
    return out


# ---------------------------------------------------------------------------------------------
# files


def _tree_to_bytes(tree) -> bytes:
    import jax

    leaves = jax.tree_util.tree_leaves(jax.device_get(tree))
    buf = io.BytesIO()
    np.savez(buf, **{f"a{i:05d}": np.asarray(x) for i, x in enumerate(leaves)})
    return buf.getvalue()


def _tree_from_bytes(template, data: bytes, where: str):
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(template)
    with np.load(io.BytesIO(data)) as z:
        got = [z[f"a{i:05d}"] for i in range(len(z.files))]
    if len(got) != len(leaves) or any(np.shape(a) != np.shape(b) for a, b in zip(got, leaves)):
        raise ValueError(f"{where}: saved state does not match this run's networks/envs "
                         f"({len(got)} arrays, expected {len(leaves)})")
    return jax.tree_util.tree_unflatten(treedef, [np.asarray(g, dtype=np.asarray(t).dtype)
                                                  for g, t in zip(got, leaves)])


def actor_to_bytes(actor_params) -> bytes:
    import jax
    from flax import serialization

    return serialization.to_bytes(jax.device_get(actor_params))


def load_actor(path: str, obs_dim: int, act_dim: int, settings: SACSettings):
    """Actor params from a checkpoint or a shipped policy file (shapes checked)."""
    import jax
    import jax.numpy as jnp

    template = _actor_module(settings, act_dim).init(jax.random.PRNGKey(0),
                                                     jnp.zeros((1, obs_dim)))
    with open(path, "rb") as f:
        data = f.read()
    try:
        return restore_like(template, data)
    except ValueError as e:
        raise ValueError(f"{path}: not a SAC actor for obs_dim {obs_dim}, act_dim {act_dim}, "
                         f"hidden {settings.hidden}: {e}") from e


def list_replay(run_dir: str) -> list[tuple[int, str]]:
    """[(first env step, path)] of the run's replay files, by step."""
    out = []
    for p in glob.glob(os.path.join(run_dir, "replay", "chunk_*.npz")):
        m = _REPLAY_RE.search(p)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def read_replay(run_dir: str, upto_step: int, from_step: int = 0) -> dict[str, np.ndarray]:
    """The run's transitions with env step in [from_step, upto_step), concatenated."""
    parts = []
    for start, path in list_replay(run_dir):
        with np.load(path) as z:
            n = z["rewards"].shape[0]
            lo, hi = max(from_step - start, 0), min(upto_step - start, n)
            if hi > lo:
                parts.append({k: z[k][lo:hi] for k in REPLAY_KEYS})
    if not parts:
        raise ValueError(f"{run_dir}: no replay data in env steps [{from_step}, {upto_step})")
    out = {k: np.concatenate([p[k] for p in parts]) for k in REPLAY_KEYS}
    if out["rewards"].shape[0] != upto_step - from_step:
        raise ValueError(f"{run_dir}/replay: holds {out['rewards'].shape[0]} transitions in "
                         f"[{from_step}, {upto_step}), expected {upto_step - from_step}")
    return out


def _rebuild_buffer(run_dir: str, step: int, settings: SACSettings, template: dict) -> dict:
    """The ring buffer as it was after `step` transitions: transition i sits at i % cap."""
    cap = settings.buffer_size
    lo = max(0, step - cap)
    buf = {k: np.zeros(np.shape(v), np.asarray(v).dtype) for k, v in template.items()}
    if step == 0:
        return buf
    data = read_replay(run_dir, step, lo)
    idx = np.arange(lo, step) % cap
    for k in buf:
        buf[k][idx] = data[k].astype(buf[k].dtype)
    return buf


def _read_progress(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, "progress.jsonl")
    out = []
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    pass  # a line cut by a kill: its interval is redone
    return out


# ---------------------------------------------------------------------------------------------
# the run


def run_config(env: str, seed: int, settings: SACSettings, physics: dict) -> dict:
    return {"env": env, "seed": seed, "trainer": TRAINER, "sac": settings.as_dict(),
            "physics": physics}


def train_sac(env: str, run_dir: str, settings: SACSettings | None = None, seed: int = 0, *,
              env_obj=None, obs_dim: int | None = None, act_dim: int | None = None,
              score: Callable[[float], float] | None = None, physics: dict | None = None,
              stop_after: int | None = None, log: Callable[[str], None] = print) -> list[dict]:
    """Trains or resumes a SAC run in run_dir up to settings.total_steps env steps (or until
    `stop_after` steps have been reached in this call). Returns the progress records.

    env_obj/obs_dim/act_dim/score default to the project's MJX env `env` (tests pass a small
    pure-jnp env instead); with the project's env, `physics` (PhysicsOptions, dict or
    'default'; None = the spec's) sets its solver options, recorded in config.json so a resume
    under other physics is refused.
    """
    import jax
    import jax.numpy as jnp

    if env_obj is None:
        from order_jax.envs import PhysicsOptions, get_spec, make_env, normalized_score

        spec = get_spec(env)
        opts = spec.physics if physics is None else PhysicsOptions.from_any(physics)
        env_obj = make_env(env, opts)
        obs_dim, act_dim = spec.obs_dim, spec.act_dim
        physics = opts.as_dict()
        score = score or (lambda r: float(normalized_score(env, r)))
    settings = settings or default_sac_settings(env)
    score = score or (lambda r: float("nan"))
    os.makedirs(os.path.join(run_dir, "ckpt"), exist_ok=True)
    os.makedirs(os.path.join(run_dir, "replay"), exist_ok=True)
    cfg = run_config(env, seed, settings, physics or {})
    cpath = os.path.join(run_dir, "config.json")
    if os.path.exists(cpath):
        with open(cpath) as f:
            old = json.load(f)
        # the run's length may change (a run is extended by asking for more steps)
        if {**old, "sac": {**old.get("sac", {}), "total_steps": None}} != \
                {**cfg, "sac": {**cfg["sac"], "total_steps": None}}:
            raise ValueError(f"{cpath}: run directory holds a different run ({old}); expected "
                             f"{cfg}. Use another --run-dir.")
        if old["sac"]["total_steps"] != settings.total_steps:
            atomic.write_json(cpath, cfg, indent=1)
            if os.path.exists(os.path.join(run_dir, "DONE")):
                os.unlink(os.path.join(run_dir, "DONE"))
    else:
        atomic.write_json(cpath, cfg, indent=1)

    state = init_state(env_obj, obs_dim, act_dim, settings, jax.random.PRNGKey(seed))
    spath = os.path.join(run_dir, "state.npz")
    progress = _read_progress(run_dir)
    if os.path.exists(spath):
        buffer_t = state.pop("buffer")
        with open(spath, "rb") as f:
            state = _tree_from_bytes(state, f.read(), spath)
        step0 = int(state["step"])
        state["buffer"] = _rebuild_buffer(run_dir, step0, settings, buffer_t)
        log(f"[sac] {env}: resuming {run_dir} at env step {step0}")
    else:
        step0 = 0
    # progress lines past the saved state belong to an interval that is redone
    kept = [r for r in progress if r["step"] <= step0]
    if len(kept) != len(progress):
        atomic.write_text(os.path.join(run_dir, "progress.jsonl"),
                          "".join(json.dumps(r) + "\n" for r in kept))
    progress = kept
    wall0 = progress[-1]["wall_s"] if progress else 0.0
    # process CPU seconds (all threads, compiles included): on a shared machine the fair
    # measure of what the run costs, where wall time mostly measures the other jobs
    cpu0 = progress[-1].get("cpu_s", 0.0) if progress else 0.0
    c0 = time.process_time()
    end = settings.total_steps if stop_after is None else min(stop_after, settings.total_steps)
    if step0 >= end:
        return progress

    from order_jax.data.recording import make_evaluator

    chunk = make_chunk(env_obj, settings, act_dim, settings.eval_every // settings.num_envs)
    evaluate = make_evaluator(env_obj, make_act(settings, act_dim), settings.eval_episodes,
                              settings.episode_length)
    t0 = time.time()
    step = step0
    while step < end:
        # the chunk donates its input, and XLA refuses one buffer donated twice: brax envs
        # share one zeros array among several State fields, so give every leaf its own copy
        # (the replay buffer's arrays are distinct already and are not copied)
        state = {**jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True),
                                          {k: v for k, v in state.items() if k != "buffer"}),
                 "buffer": jax.device_put(state["buffer"])}
        state, out = chunk(state)
        out = jax.device_get(out)
        trans = out["transitions"]
        for k in ("observations", "next_observations", "rewards"):
            if not np.all(np.isfinite(trans[k])):
                raise FloatingPointError(f"{env}: non-finite {k} in SAC rollouts at env steps "
                                         f"[{step}, {step + settings.eval_every}) (physics "
                                         f"{physics}): the simulation diverged")
        key_eval = jax.random.fold_in(jax.random.PRNGKey(seed + 1), step)
        rets, lens = jax.device_get(evaluate(state["actor"], key_eval))
        start, step = step, int(state["step"])
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(trans[k]) for k in REPLAY_KEYS})
        atomic.write_bytes(os.path.join(run_dir, "replay", f"chunk_{start:010d}.npz"),
                           buf.getvalue())
        atomic.write_bytes(os.path.join(run_dir, "ckpt", f"step_{step:010d}.msgpack"),
                           actor_to_bytes(state["actor"]))
        m = {k: float(v) for k, v in out["metrics"].items()}
        rec = {"step": step, "eval_return": float(np.mean(rets)),
               "eval_return_std": float(np.std(rets)), "eval_length": float(np.mean(lens)),
               "normalized": score(float(np.mean(rets))),
               "wall_s": round(wall0 + time.time() - t0, 1),
               "cpu_s": round(cpu0 + time.process_time() - c0, 1), **m}
        with open(os.path.join(run_dir, "progress.jsonl"), "a") as f:
            f.write(json.dumps(rec) + "\n")
            f.flush()
            os.fsync(f.fileno())
        atomic.write_bytes(spath, _tree_to_bytes({k: v for k, v in state.items()
                                                  if k != "buffer"}))
        progress.append(rec)
        log(f"[sac] {env} step {step:>8d}  eval return {rec['eval_return']:8.1f} ± "
            f"{rec['eval_return_std']:6.1f} (normalised {rec['normalized']:5.1f})  alpha "
            f"{m['alpha']:.3f}  critic loss {m['critic_loss']:.3g}  wall {rec['wall_s']:.0f} s  "
            f"cpu {rec['cpu_s']:.0f} s")
    if step >= settings.total_steps:
        atomic.write_bytes(os.path.join(run_dir, "DONE"), b"")
    return progress

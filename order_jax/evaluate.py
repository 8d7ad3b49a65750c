"""The evaluation sweep — scenarios × missing ratios η × seeds × episodes — as one jitted program.

Every (scenario, η, seed, episode) cell is one row of a single batch of MJX environments;
`lax.scan` runs the episode's steps, masks for the whole episode are drawn up front from the
row's key (`masks.sample_masks`), and a done flag in the scan carry stops reward from
accumulating after termination (no auto-reset: a terminated row is frozen). The batch axis is
split over all JAX devices (`shard_map` over a 1-D `Mesh`, inputs placed with
`NamedSharding`); rows never talk to each other and every random draw comes from the row's own
key, so sharded and unsharded results are identical.

Keys: row (seed s, episode e) uses k = fold_in(PRNGKey(s), e); its reset state, its mask
uniforms and its policy keys are all derived from k alone, so every (scenario, η) sees the same
start states and masks are nested across η (common random numbers: differences between η are
not sampling noise of the start states).

Public:
  SweepConfig          scenarios, ratios, seeds, episodes, episode_length, masked_value,
                       progress_every, block_rows (rows per block; results depend on it, not
                       on the device count).
  SweepResult          returns / lengths / nonfinite / scores [S, E, N, P], score_mean / score_se
                       [S, E], timings; `.to_dict()` for JSON.
  rollout(env, policy, params, reset_keys [B], policy_keys [B], masks [B, T, M])
                       -> (returns [B], lengths [B], nonfinite [B]); pure, unjitted.
  evaluate(env_name, policy, params, cfg, env=None, full_state=False, log=print) -> SweepResult
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from order_jax import envs as envs_lib
from order_jax import masks as masks_lib
from order_jax.policies import Policy

DEFAULT_RATIOS = tuple(round(0.1 * i, 1) for i in range(10))
# "fixed": one observation function for every step of every episode (SweepConfig.fixed_mask),
# e.g. the one IQL_R-fixed was trained on; its η column is only a label.
SCENARIOS = masks_lib.EVAL_SCENARIOS + ("fixed",)
FIXED = len(masks_lib.EVAL_SCENARIOS)


def scenario_index(name) -> int:
    if name == "fixed":
        return FIXED
    return masks_lib.scenario_index(name)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    scenarios: tuple = masks_lib.SCENARIOS          # names, "dynamic" / "reduction"
    ratios: tuple = DEFAULT_RATIOS                  # missing ratios η in [0, 1]
    seeds: tuple = (0, 1, 2, 3, 4)
    episodes: int = 10                              # episodes per seed
    episode_length: int | None = None               # None: the env spec's (1000)
    masked_value: float = 0.0                       # what masked slots hold when handed over
    progress_every: int = 0                         # print "step t/T" every n steps (0: off)
    block_rows: int = 256                           # rows per block (same on any device count)
    fixed_mask: tuple | None = None                 # [M] of 0/1 for the "fixed" scenario

    def __post_init__(self):
        object.__setattr__(self, "scenarios", tuple(self.scenarios))
        object.__setattr__(self, "ratios", tuple(float(r) for r in self.ratios))
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        for s in self.scenarios:
            if not isinstance(s, str) or s not in SCENARIOS:
                raise ValueError(f"SweepConfig.scenarios: expected names from {SCENARIOS}, got {s!r}")
        if self.fixed_mask is not None:
            object.__setattr__(self, "fixed_mask",
                               masks_lib.as_fixed_mask(self.fixed_mask, "SweepConfig.fixed_mask"))
        if ("fixed" in self.scenarios) != (self.fixed_mask is not None):
            raise ValueError("SweepConfig: the 'fixed' scenario and fixed_mask go together "
                             f"(scenarios {self.scenarios}, fixed_mask {self.fixed_mask})")
        if not self.scenarios or not self.ratios or not self.seeds:
            raise ValueError("SweepConfig: scenarios, ratios and seeds must be non-empty")
        for r in self.ratios:
            if not (0.0 <= r <= 1.0):
                raise ValueError(f"SweepConfig.ratios: missing ratio {r} outside [0, 1]")
        if int(self.block_rows) < 1:
            raise ValueError(f"SweepConfig.block_rows must be >= 1, got {self.block_rows}")
        if int(self.episodes) < 1:
            raise ValueError(f"SweepConfig.episodes must be >= 1, got {self.episodes}")
        if self.episode_length is not None and int(self.episode_length) < 1:
            raise ValueError(f"SweepConfig.episode_length must be >= 1, got {self.episode_length}")

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (len(self.scenarios), len(self.ratios), len(self.seeds), int(self.episodes))


@dataclasses.dataclass
class SweepResult:
    env: str
    config: SweepConfig
    episode_length: int
    returns: np.ndarray        # [S, E, N, P] undiscounted return
    lengths: np.ndarray        # [S, E, N, P] steps until done (or episode_length)
    nonfinite: np.ndarray      # [S, E, N, P] the state went NaN/inf (episode ended there)
    scores: np.ndarray         # [S, E, N, P] D4RL normalised score
    score_mean: np.ndarray     # [S, E]
    score_se: np.ndarray       # [S, E] standard error over the N*P episodes
    timings: dict
    physics: dict              # solver options the env stepped with (envs.physics_of)

    def to_dict(self) -> dict:
        c = self.config
        return {
            "env": self.env, "scenarios": list(c.scenarios), "ratios": list(c.ratios),
            "seeds": list(c.seeds), "episodes": int(c.episodes),
            "episode_length": int(self.episode_length), "masked_value": float(c.masked_value),
            "fixed_mask": None if c.fixed_mask is None else list(c.fixed_mask),
            "returns": self.returns.tolist(), "lengths": self.lengths.tolist(),
            "nonfinite": self.nonfinite.tolist(), "scores": self.scores.tolist(),
            "score_mean": self.score_mean.tolist(), "score_se": self.score_se.tolist(),
            "timings": dict(self.timings), "physics": dict(self.physics),
        }


def _where_rows(pred, new, old):
    """Row-wise select over a batched pytree: pred [B] picks `new`."""
    return jax.tree.map(lambda n, o: jnp.where(pred.reshape((-1,) + (1,) * (n.ndim - 1)), n, o),
                        new, old)


def rollout(env, policy: Policy, params, reset_keys, policy_keys, masks, *,
            masked_value: float = 0.0, progress: Callable | None = None, progress_every: int = 0):
    """Runs one batch of episodes; pure and unjitted (call it inside jit / shard_map).

    reset_keys, policy_keys: [B, 2] PRNG keys; masks: [B, T, M] (1 = observed).
    A policy with `uses_reward` also gets prev_reward=[B]: the previous step's reward (0 first).
    Returns (returns [B] f32, lengths [B] i32, nonfinite [B] bool). The reward of the step
    that terminates is counted (gym convention); nothing after it. A row whose state turns
    non-finite is ended at that step with that step's reward dropped.
    """
    B, T, _ = masks.shape
    state = jax.vmap(env.reset)(reset_keys)
    zeros = jnp.zeros((B,), jnp.float32)
    carry0 = (state, policy.init_carry(params, B), jnp.zeros((B, env.action_size), jnp.float32),
              zeros, jnp.zeros((B,), bool), zeros, jnp.zeros((B,), jnp.int32), jnp.zeros((B,), bool))

    def body(c, xs):
        state, pcarry, prev_a, prev_r, done, ret, length, bad = c
        mask_t, t = xs
        # The only view of the state a policy ever gets: masked slots replaced, not multiplied.
        obs = jnp.where(mask_t > 0, state.obs, masked_value)
        keys_t = jax.vmap(jax.random.fold_in, in_axes=(0, None))(policy_keys, t)
        extra = {"prev_reward": prev_r} if policy.uses_reward else {}
        action, pcarry = policy.act(params, pcarry, obs, mask_t, prev_a, keys_t, **extra)
        nstate = jax.vmap(env.step)(state, action)
        finite = jnp.isfinite(nstate.reward) & jnp.all(jnp.isfinite(nstate.obs), axis=-1)
        reward = jnp.where(finite, nstate.reward, 0.0)
        alive = ~done
        ret = ret + jnp.where(alive & finite, nstate.reward, 0.0)
        length = length + (alive & finite).astype(jnp.int32)
        bad = bad | (alive & ~finite)
        ndone = done | (nstate.done > 0) | ~finite
        # Rows done before this step stay at their terminal state, and a non-finite step is
        # discarded: a finished row's (uncounted) state stays finite and the solver's work on
        # it bounded.
        state = _where_rows(done | ~finite, state, nstate)
        if progress is not None and progress_every > 0:
            jax.lax.cond(((t + 1) % progress_every == 0) | (t + 1 == T),
                         lambda: progress(t + 1), lambda: None)
        return (state, pcarry, action, reward, ndone, ret, length, bad), None

    xs = (jnp.swapaxes(masks, 0, 1), jnp.arange(T, dtype=jnp.int32))
    (_, _, _, _, _, ret, length, bad), _ = jax.lax.scan(body, carry0, xs)
    return ret, length, bad


def episode_keys(seeds: Sequence[int], episodes: int):
    """[N, P, 2] uint32 keys: fold_in(PRNGKey(seed), episode)."""
    base = jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
    return jax.vmap(lambda k: jax.vmap(lambda e: jax.random.fold_in(k, e))(jnp.arange(episodes)))(base)


def _row_keys(k):
    return jax.random.fold_in(k, 0), jax.random.fold_in(k, 1), jax.random.fold_in(k, 2)


def row_inputs(keys, scen, eta, T: int, M: int):
    """What one row's episode is made of, from its episode key: keys [B, 2], scen / eta [B] ->
    (reset keys [B, 2], policy keys [B, 2], masks [B, T, M]). The sweep and the evaluation
    between training chunks both build rows here, so the same key gives the same episode."""
    reset_k, mask_k, pol_k = jax.vmap(_row_keys)(keys)
    m = jax.vmap(lambda k, s, e: masks_lib.sample_masks(k, s, e, 1, T, M)[0])(mask_k, scen, eta)
    return reset_k, pol_k, m


class _Progress:
    """Host callback printing each (block, step) once (every device calls it)."""

    def __init__(self, log: Callable):
        self.log, self.seen, self.t0, self.total, self.blocks = log, set(), 0.0, 0, 0
        self.lock = threading.Lock()   # devices call back from their own threads

    def reset(self, total: int, blocks: int):
        self.seen, self.t0, self.total, self.blocks = set(), time.perf_counter(), total, blocks

    def __call__(self, b, t):
        b, t = int(b), int(t)
        with self.lock:
            if (b, t) in self.seen:
                return
            self.seen.add((b, t))
            self.log(f"  block {b + 1}/{self.blocks} (per device)  step {t}/{self.total}  "
                     f"({time.perf_counter() - self.t0:.1f} s)")


_PROGRAMS: dict = {}


def _program(env, policy, T, M, block, devices, progress_every, log):
    """The jitted sweep for one (env, policy, shapes, devices); cached so repeated calls with
    new params, keys, η or masked value reuse the compiled executable."""
    cache_key = (id(env), policy, T, M, block, tuple(devices), progress_every)
    if cache_key in _PROGRAMS:
        return _PROGRAMS[cache_key]
    mesh = Mesh(np.array(devices), ("batch",))
    rows = NamedSharding(mesh, PartitionSpec("batch"))
    rep = NamedSharding(mesh, PartitionSpec())
    progress = _Progress(log) if progress_every else None

    def one_block(params, masked_value, fixed, b, keys, scen, eta):
        reset_k, pol_k, m = row_inputs(keys, scen, eta, T, M)
        m = jnp.where((scen == FIXED)[:, None, None], jnp.broadcast_to(fixed, m.shape), m)
        cb = None if progress is None else (lambda t: jax.debug.callback(progress, b, t))
        return rollout(env, policy, params, reset_k, pol_k, m, masked_value=masked_value,
                       progress=cb, progress_every=progress_every)

    def per_shard(params, masked_value, fixed, keys, scen, eta):
        # Fixed-size row blocks run one after another: every block has the same shape whatever
        # the device count, so results do not depend on how the batch was split.
        nb = keys.shape[0] // block
        xs = (jnp.arange(nb), keys.reshape(nb, block, -1), scen.reshape(nb, block),
              eta.reshape(nb, block))
        out = jax.lax.map(lambda x: one_block(params, masked_value, fixed, *x), xs)
        return jax.tree.map(lambda a: a.reshape(nb * block), out)

    spec = PartitionSpec("batch")
    # check_vma=False: MJX's solver has lax.cond branches the varying-manual-axes check
    # rejects; rows are independent, so no collective is needed or emitted.
    sharded = jax.shard_map(per_shard, mesh=mesh,
                            in_specs=(PartitionSpec(), PartitionSpec(), PartitionSpec(), spec, spec, spec),
                            out_specs=(spec, spec, spec), check_vma=False)
    program = jax.jit(sharded, in_shardings=(rep, rep, rep, rows, rows, rows),
                      out_shardings=(rows, rows, rows))
    # The env rides along so its id() cannot be reused by another env while cached.
    _PROGRAMS[cache_key] = (program, rows, rep, progress, {}, env)
    return _PROGRAMS[cache_key]


def evaluate(env_name: str, policy: Policy, params, cfg: SweepConfig | None = None, *,
             env=None, full_state: bool = False, devices=None, log: Callable | None = print,
             physics=None) -> SweepResult:
    """Runs the whole sweep for one policy; returns numpy results shaped [S, E, N, P].

    env: a prebuilt env (e.g. shared between calls); default `envs.make_env(env_name, physics)`.
    full_state: the policy is an oracle that sees the full state — mask = 1 everywhere; its
      results cannot depend on (scenario, η) (same keys), so one cell is run and broadcast.
    devices: the devices to shard over (default all `jax.devices()`).
    """
    cfg = cfg or SweepConfig()
    log = log or (lambda *_: None)
    spec = envs_lib.get_spec(env_name)
    env = env if env is not None else envs_lib.make_env(env_name, physics)
    T = int(cfg.episode_length or spec.episode_length)
    M = spec.obs_dim
    S, E, N, P = cfg.shape
    devices = list(devices if devices is not None else jax.devices())

    if cfg.fixed_mask is not None and len(cfg.fixed_mask) != M:
        raise ValueError(f"SweepConfig.fixed_mask: {len(cfg.fixed_mask)} entries, but {env_name} "
                         f"observations have {M} factors")
    fixed = np.asarray(cfg.fixed_mask if cfg.fixed_mask is not None else np.ones(M), np.float32)
    scen_ids = np.array([scenario_index(s) for s in cfg.scenarios], np.int32)
    etas = np.array(cfg.ratios, np.float32)
    # Cells actually run: the oracle's result cannot depend on (scenario, η) and a fixed
    # scenario's on η (same keys), so those run once and are copied (see `source` below).
    if full_state:
        cells = [(0, 0)]
        cell_s, cell_e = np.array([masks_lib.DYNAMIC], np.int32), np.zeros(1, np.float32)  # η = 0
    else:
        cells = [(i, j) for i in range(S) for j in range(E) if not (scen_ids[i] == FIXED and j > 0)]
        cell_s = np.array([scen_ids[i] for i, _ in cells], np.int32)
        cell_e = np.array([etas[j] for _, j in cells], np.float32)
    source = {(i, j): 0 if full_state else cells.index((i, 0) if scen_ids[i] == FIXED else (i, j))
              for i in range(S) for j in range(E)}
    C = len(cells)
    keys = np.asarray(episode_keys(cfg.seeds, P))                       # [N, P, 2]
    grid_k = np.broadcast_to(keys[None], (C, N, P, 2))
    grid_s = np.broadcast_to(cell_s[:, None, None], (C, N, P))
    grid_e = np.broadcast_to(cell_e[:, None, None], (C, N, P))
    n = C * N * P
    # The block size depends on the sweep only, never on the device count (bitwise-identical
    # results on 1 or N devices); rows are padded to whole blocks on every device.
    block = min(int(cfg.block_rows), n)
    pad = (-n) % (block * len(devices))
    flat = [a.reshape((n,) + a.shape[3:]) for a in (grid_k, grid_s, grid_e)]
    # Padding rows repeat row 0 (valid keys); they are dropped after the run.
    flat = [np.concatenate([a, np.repeat(a[:1], pad, axis=0)]) if pad else a for a in flat]

    program, rows, rep, progress, compiled_cache, _ = _program(
        env, policy, T, M, block, devices, int(cfg.progress_every), log)
    args = (jax.device_put(params, rep), jax.device_put(jnp.float32(cfg.masked_value), rep),
            jax.device_put(fixed, rep), *(jax.device_put(a, rows) for a in flat))
    sig = str(jax.tree.map(lambda a: (a.shape, str(a.dtype)), args))
    log(f"[eval] {env_name}: {n} episodes{f' + {pad} padding' if pad else ''} x {T} steps, "
        f"{len(devices)} device(s), blocks of {block}{', full state' if full_state else ''}")
    t0 = time.perf_counter()
    if sig not in compiled_cache:
        log("[eval] compiling sweep program ...")
        compiled_cache[sig] = program.lower(*args).compile()
        log(f"[eval] compiled in {time.perf_counter() - t0:.1f} s")
    compiled = compiled_cache[sig]
    t_compile = time.perf_counter() - t0
    log("[eval] running ...")
    if progress is not None:
        progress.reset(T, (n + pad) // (block * len(devices)))
    t0 = time.perf_counter()
    ret, length, bad = jax.block_until_ready(compiled(*args))
    t_run = time.perf_counter() - t0
    env_steps = (n + pad) * T
    log(f"[eval] ran in {t_run:.1f} s ({env_steps / t_run:,.0f} env-steps/s over "
        f"{env_steps:,} env-steps, padding and steps after done included)")

    def unflat(a):
        a = np.asarray(a)[:n].reshape(C, N, P)
        return np.stack([np.stack([a[source[i, j]] for j in range(E)]) for i in range(S)])

    returns = unflat(ret).astype(np.float64)
    lengths = unflat(length).astype(np.int64)
    nonfinite = unflat(bad).astype(bool)
    scores = np.asarray(envs_lib.normalized_score(env_name, returns), np.float64)
    count = N * P
    mean = scores.reshape(S, E, count).mean(-1)
    se = (scores.reshape(S, E, count).std(-1, ddof=1) / math.sqrt(count)) if count > 1 \
        else np.zeros((S, E))
    timings = {"compile_s": t_compile, "run_s": t_run, "env_steps": int(env_steps),
               "env_steps_per_s": env_steps / t_run, "devices": len(devices),
               "batch": int(n + pad), "block_rows": int(block), "full_state": bool(full_state)}
    try:
        physics = envs_lib.physics_of(env).as_dict()
    except AttributeError:   # not an MJX env (e.g. a test double)
        physics = {}
    return SweepResult(env_name, cfg, T, returns, lengths, nonfinite, scores, mean, se, timings,
                       physics)

"""The evaluation sweep — scenarios × missing ratios η × seeds × episodes — as one jitted program.

Every (scenario, η, seed, episode) cell is one row (one episode). Rows are queued per device;
each device steps `block_rows` episodes side by side (the slots) in a `lax.while_loop`, and a
slot whose episode has ended takes the next queued row (its start state from `env.reset`, its
policy carry fresh), so no work is spent on finished episodes beyond a few steps of idle slots;
the loop ends when the queue is empty and every slot is done. Masks for a row's whole episode
are drawn up front from the row's key (`masks.sample_masks`); a done flag stops reward from
accumulating after termination. The corruption scenarios (noise, bias, stale, delay, stuck:
order_jax.corruptions) keep every factor observed and change the readings instead, step by
step where the observation is formed, from the row's own corruption key; their strength is the
row's η. The queue is split over all JAX devices (`shard_map` over a
1-D `Mesh`, inputs placed with `NamedSharding`); rows never talk to each other and every random
draw comes from the row's own key. Under jax.distributed the mesh spans every process's devices
(order_jax.distributed): each process places and steps only its own devices' queues, and
after each call every queue's results are gathered onto every process (XLA's CPU collectives).

Shapes are fixed (block_rows slots, queue_rows rows per device per call, whatever the sweep's
size), so the compiled program does not depend on the sweep: a larger sweep runs several
calls of the same program, a smaller one leaves queue entries empty (never stepped). Rows
are cut into queues from one fixed order, queue k on device k % D, so a row's slot and step
do not depend on the device count. Each device steps SLOT_PAD rows more than its slots, never
used: XLA:CPU rounds the last rows of a vectorised batch loop differently (its scalar
remainder), and with the pad no slot is among them, so a row's result does not depend on its
slot and a cell's returns are the same alone or inside any sweep (docs/EVAL.md,
"Reproducibility").

Keys: row (seed s, episode e) uses k = fold_in(PRNGKey(s), e); its reset state, its mask
uniforms and its policy keys are all derived from k alone, so every (scenario, η) sees the same
start states and masks are nested across η (common random numbers: differences between η are
not sampling noise of the start states).

Public:
  SweepConfig          scenarios, ratios, seeds, episodes, episode_length, masked_value,
                       block_rows (slots per device), queue_rows (rows per device per call),
                       fixed_mask, corruption_scale (σ per factor for noise / bias).
  SweepResult          returns / lengths / nonfinite / scores [S, E, N, P], score_mean / score_se
                       [S, E], timings; `.to_dict()` for JSON.
  rollout(env, policy, params, reset_keys [B], policy_keys [B], masks [B, T, M], corrupt=None)
                       -> (returns [B], lengths [B], nonfinite [B]); every row from step 0 side
                       by side, ending when all are done; pure, unjitted (chunk_eval, tests).
                       corrupt: (corruptions.Rows [B], scale [M]) or None.
  rollout_queue(env, policy, params, reset_keys [Q], policy_keys [Q], masks [Q, T, M], n_valid,
                slots) -> (returns, lengths, nonfinite [Q], loop steps); the slot-refilling loop.
  row_inputs(keys, scen, eta, T, M) -> (reset keys, policy keys, masks) of each row.
  corruption_rows(keys, scen, eta) -> corruptions.Rows of each row (kind 0 for mask scenarios).
  evaluate(env_name, policy, params, cfg, env=None, full_state=False, log=print) -> SweepResult
  compile_ahead(env_name, [(policy, params, full_state)], cfg, env=None) -> {"programs", "compile_s"}
                       compiles the distinct sweep programs side by side before the sweeps run.
  clear_programs()     drops the compiled sweep programs this module holds.
  SWEEP_COMPILER_OPTIONS, compiler_options()
                       the XLA options the sweep programs compile with (XLA_FLAGS wins).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from order_jax import corruptions, distributed, xla_flags
from order_jax import envs as envs_lib
from order_jax import masks as masks_lib
from order_jax.policies import Policy

DEFAULT_RATIOS = tuple(round(0.1 * i, 1) for i in range(10))
# "fixed": one observation function for every step of every episode (SweepConfig.fixed_mask),
# e.g. the one IQL_R-fixed was trained on; its η column is only a label.
# The corruption scenarios follow: every factor observed, the readings corrupted
# (order_jax.corruptions); scenario index FIXED + kind code.
SCENARIOS = masks_lib.EVAL_SCENARIOS + ("fixed",) + corruptions.NAMES
FIXED = len(masks_lib.EVAL_SCENARIOS)
SCALED = ("noise", "bias")        # the corruptions drawn on the scale of corruption_scale
# Slots per device and queued rows per device per call (docs/EVAL.md has the measurements
# behind them). Results depend on BLOCK_ROWS (the vmapped width), not on QUEUE_ROWS.
BLOCK_ROWS = 64
QUEUE_ROWS = 512
# Rows stepped after the slots and never used. XLA:CPU's vectorised loops over the batch run
# their last rows in a scalar remainder (measured on MJX hopper's vmapped step, 2-core AMD EPYC:
# of B rows, the last B - 8·⌊(B−1)/8⌋ — 1 to 8 — round differently from the rest), so
# a row's float32 result depended on its slot and a cell on the sweep around it (docs/EVAL.md,
# "A finding"). With 8 rows more than the 64 slots, the remainder falls on the pad for
# vector widths up to 8 in either layout of the batch; tests/test_evaluate.py checks that every
# slot computes a row alike under the sweep's compile settings. It costs 8/64 more stepping.
SLOT_PAD = 8


def scenario_index(name) -> int:
    if name == "fixed":
        return FIXED
    if name in corruptions.NAMES:
        return FIXED + corruptions.kind_of(name)
    return masks_lib.scenario_index(name)


def corruption_kind(scen):
    """Scenario indices [B] -> corruptions kind codes [B] (NONE for the mask scenarios)."""
    scen = jnp.asarray(scen, jnp.int32)
    return jnp.where(scen > FIXED, scen - FIXED, corruptions.NONE)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    scenarios: tuple = masks_lib.SCENARIOS          # names, "dynamic" / "reduction"
    ratios: tuple = DEFAULT_RATIOS                  # missing ratios η in [0, 1]
    seeds: tuple = (0, 1, 2, 3, 4)
    episodes: int = 10                              # episodes per seed
    episode_length: int | None = None               # None: the env spec's (1000)
    masked_value: float = 0.0                       # what masked slots hold when handed over
    block_rows: int = BLOCK_ROWS                    # episodes stepped together (slots per device)
    queue_rows: int = QUEUE_ROWS                    # episodes queued per device per program call
    fixed_mask: tuple | None = None                 # [M] of 0/1 for the "fixed" scenario
    corruption_scale: tuple | None = None           # [M] σ per factor (noise, bias): dataset std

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
        if self.corruption_scale is not None:
            scale = tuple(float(v) for v in self.corruption_scale)
            if not scale or not all(math.isfinite(v) and v >= 0 for v in scale):
                raise ValueError("SweepConfig.corruption_scale: expected finite values >= 0 (a "
                                 f"std per factor), got {self.corruption_scale!r}")
            object.__setattr__(self, "corruption_scale", scale)
        scaled = [s for s in self.scenarios if s in SCALED]
        if scaled and self.corruption_scale is None:
            raise ValueError(f"SweepConfig: the {'/'.join(scaled)} scenario needs corruption_scale "
                             "(each factor's dataset std)")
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
        if int(self.queue_rows) < int(self.block_rows):
            raise ValueError(f"SweepConfig.queue_rows must be >= block_rows ({self.block_rows}), "
                             f"got {self.queue_rows}")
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
            "corruption_scale": None if c.corruption_scale is None else list(c.corruption_scale),
            "returns": self.returns.tolist(), "lengths": self.lengths.tolist(),
            "nonfinite": self.nonfinite.tolist(), "scores": self.scores.tolist(),
            "score_mean": self.score_mean.tolist(), "score_se": self.score_se.tolist(),
            "timings": dict(self.timings), "physics": dict(self.physics),
        }


def _where_rows(pred, new, old):
    """Row-wise select over a batched pytree: pred [B] picks `new`."""
    return jax.tree.map(lambda n, o: jnp.where(pred.reshape((-1,) + (1,) * (n.ndim - 1)), n, o),
                        new, old)


def _act_and_step(env, policy, params, state, pcarry, prev_a, prev_r, mask_t, keys, t,
                  masked_value, corrupt=None, ccarry=None):
    """One control step of B rows: the policy sees `where(mask, obs, masked_value)` only,
    with obs the readings `corrupt` = (corruptions.Rows, scale) makes of the state (None: the
    state's own). Returns (action, policy carry, next state, finite, corruption carry)."""
    readings = state.obs
    if corrupt is not None:
        readings, ccarry = corruptions.observe(corrupt[0], corrupt[1], ccarry, readings, t)
    obs = jnp.where(mask_t > 0, readings, masked_value)
    keys_t = jax.vmap(jax.random.fold_in)(keys, t)
    extra = {"prev_reward": prev_r} if policy.uses_reward else {}
    action, pcarry = policy.act(params, pcarry, obs, mask_t, prev_a, keys_t, **extra)
    nstate = jax.vmap(env.step)(state, action)
    finite = jnp.isfinite(nstate.reward) & jnp.all(jnp.isfinite(nstate.obs), axis=-1)
    return action, pcarry, nstate, finite, ccarry


def rollout(env, policy: Policy, params, reset_keys, policy_keys, masks, *,
            masked_value: float = 0.0, corrupt=None):
    """Runs one batch of episodes side by side; pure and unjitted (call it inside jit).

    reset_keys, policy_keys: [B, 2] PRNG keys; masks: [B, T, M] (1 = observed).
    corrupt: (corruptions.Rows [B], scale [M]) — what the rows' sensors show — or None.
    A policy with `uses_reward` also gets prev_reward=[B]: the previous step's reward (0 first).
    Returns (returns [B] f32, lengths [B] i32, nonfinite [B] bool). The reward of the step
    that terminates is counted (gym convention); nothing after it. A row whose state turns
    non-finite is ended at that step with that step's reward dropped. The loop stops as soon
    as every row is done (a `while_loop`), so finished batches cost nothing more.
    """
    B, T, M = masks.shape
    state = jax.vmap(env.reset)(reset_keys)
    zeros = jnp.zeros((B,), jnp.float32)
    cc0 = () if corrupt is None else corruptions.init_carry(B, M)
    c0 = (jnp.int32(0), state, policy.init_carry(params, B),
          jnp.zeros((B, env.action_size), jnp.float32), zeros, jnp.zeros((B,), bool), zeros,
          jnp.zeros((B,), jnp.int32), jnp.zeros((B,), bool), cc0)
    t_all = jnp.zeros((B,), jnp.int32)

    def body(c):
        t, state, pcarry, prev_a, prev_r, done, ret, length, bad, ccarry = c
        mask_t = jax.lax.dynamic_index_in_dim(masks, t, axis=1, keepdims=False)
        action, pcarry, nstate, finite, ccarry = _act_and_step(
            env, policy, params, state, pcarry, prev_a, prev_r, mask_t, policy_keys, t_all + t,
            masked_value, corrupt, ccarry)
        alive = ~done
        ret = ret + jnp.where(alive & finite, nstate.reward, 0.0)
        length = length + (alive & finite).astype(jnp.int32)
        bad = bad | (alive & ~finite)
        ndone = done | (nstate.done > 0) | ~finite
        # Finished rows stay at their last finite state, so their (uncounted) work is bounded.
        state = _where_rows(done | ~finite, state, nstate)
        reward = jnp.where(finite, nstate.reward, 0.0)
        return (t + 1, state, pcarry, action, reward, ndone, ret, length, bad, ccarry)

    def cond(c):
        return (c[0] < T) & ~jnp.all(c[5])

    _, _, _, _, _, _, ret, length, bad, _ = jax.lax.while_loop(cond, body, c0)
    return ret, length, bad


def rollout_queue(env, policy: Policy, params, reset_keys, policy_keys, masks, n_valid, *,
                  slots: int, pad: int = 0, masked_value: float = 0.0,
                  refill_min: int | None = None, corrupt=None):
    """Runs the first `n_valid` of Q queued episodes on `slots` side-by-side slots; pure.

    reset_keys, policy_keys: [Q, 2]; masks: [Q, T, M]; n_valid: int scalar (rows past it are
    never stepped); corrupt: (corruptions.Rows [Q], scale [M]) or None, as in `rollout`. A
    slot whose episode ends (termination, non-finite state, or T steps)
    writes its row's results and, once at least `refill_min` slots (default slots // 8) are
    free — or none is running, or the queue's rest fits — takes the next queued rows: a fresh
    `env.reset` from the row's key and a fresh policy carry, its own step counter from 0. The
    rollout semantics are `rollout`'s, row by row. `pad` more rows are stepped after the slots
    and never take a row (they hold a fresh start state, re-stepped and discarded): XLA:CPU
    runs the last few rows of a vectorised loop over the batch in its scalar remainder,
    which rounds differently, so without them a row's result would depend on its slot
    (`SLOT_PAD`). Returns (returns [Q], lengths [Q], nonfinite [Q], loop steps).
    """
    Q, T, M = masks.shape
    B = int(slots)
    W = B + int(pad)                                  # rows stepped: the slots, then the pad
    real = jnp.arange(W) < B
    refill_min = max(1, B // 8) if refill_min is None else int(refill_min)
    n_valid = jnp.asarray(n_valid, jnp.int32)

    def fresh(row):
        """Start-of-episode slot state for rows `row` [W] (clipped into the queue)."""
        r = jnp.clip(row, 0, Q - 1)
        # The corruption carry is re-initialised at each row's step 0 (corruptions.observe).
        return (jax.vmap(env.reset)(reset_keys[r]), policy.init_carry(params, W),
                jnp.zeros((W, env.action_size), jnp.float32), jnp.zeros((W,), jnp.float32),
                jnp.zeros((W,), jnp.int32), jnp.zeros((W,), jnp.float32),
                jnp.zeros((W,), jnp.int32), jnp.zeros((W,), bool),
                () if corrupt is None else corruptions.init_carry(W, M))

    # The loop starts with every slot empty and fills them in its first step, so env.reset
    # appears once in the program (compile time); empty slots hold zeros and are never read.
    slots0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype),
                          jax.eval_shape(fresh, jnp.zeros((W,), jnp.int32)))
    row0 = jnp.full((W,), -1, jnp.int32)
    out0 = (jnp.zeros((Q,), jnp.float32), jnp.zeros((Q,), jnp.int32), jnp.zeros((Q,), bool))
    c0 = (slots0, row0, jnp.zeros((W,), bool), jnp.int32(0), out0, jnp.int32(0))

    def refill(c):
        slots_c, row, active, nxt, out, it = c
        free = ~active & real
        new_row = nxt + jnp.cumsum(free.astype(jnp.int32)) - 1
        take = free & (new_row < n_valid)
        n_take = jnp.sum(take.astype(jnp.int32))
        go = (n_take > 0) & ((n_take >= refill_min) | ~jnp.any(active)
                             | (nxt + n_take >= n_valid))

        def load(args):
            slots_c, row, active, nxt = args
            new_row_c = jnp.where(take, new_row, row)
            # the pad rows take queue row 0's start state (never active, never written)
            slots_c = _where_rows(take | ~real, fresh(new_row_c), slots_c)
            return slots_c, new_row_c, active | take, nxt + n_take

        slots_c, row, active, nxt = jax.lax.cond(go, load, lambda a: a, (slots_c, row, active, nxt))
        return slots_c, row, active, nxt, out, it

    def body(c):
        slots_c, row, active, nxt, out, it = refill(c)
        state, pcarry, prev_a, prev_r, t, ret, length, bad, ccarry = slots_c
        r = jnp.clip(row, 0, Q - 1)
        mask_t = masks[r, jnp.minimum(t, T - 1)]
        slot_corrupt = None if corrupt is None else (
            jax.tree.map(lambda a: a[r], corrupt[0]), corrupt[1])
        action, pcarry, nstate, finite, ccarry = _act_and_step(
            env, policy, params, state, pcarry, prev_a, prev_r, mask_t, policy_keys[r], t,
            masked_value, slot_corrupt, ccarry)
        ret = ret + jnp.where(active & finite, nstate.reward, 0.0)
        length = length + (active & finite).astype(jnp.int32)
        bad = bad | (active & ~finite)
        t = t + 1
        fin = active & ((nstate.done > 0) | ~finite | (t >= T))
        state = _where_rows(~active | ~finite, state, nstate)
        prev_r = jnp.where(finite, nstate.reward, 0.0)
        # Finished rows write their results; indices past the queue are dropped.
        idx = jnp.where(fin, row, Q)
        out = (out[0].at[idx].set(ret, mode="drop"), out[1].at[idx].set(length, mode="drop"),
               out[2].at[idx].set(bad, mode="drop"))
        return ((state, pcarry, action, prev_r, t, ret, length, bad, ccarry), row, active & ~fin,
                nxt, out, it + 1)

    def cond(c):
        return jnp.any(c[2]) | (c[3] < n_valid)

    *_, out, it = jax.lax.while_loop(cond, body, c0)
    return out[0], out[1], out[2], it


def episode_keys(seeds: Sequence[int], episodes: int):
    """[N, P, 2] uint32 keys: fold_in(PRNGKey(seed), episode)."""
    base = jnp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
    return jax.vmap(lambda k: jax.vmap(lambda e: jax.random.fold_in(k, e))(jnp.arange(episodes)))(base)


def _row_keys(k):
    return jax.random.fold_in(k, 0), jax.random.fold_in(k, 1), jax.random.fold_in(k, 2)


def row_inputs(keys, scen, eta, T: int, M: int):
    """What one row's episode is made of, from its episode key: keys [B, 2], scen / eta [B] ->
    (reset keys [B, 2], policy keys [B, 2], masks [B, T, M]). The sweep and the evaluation
    between training chunks both build rows here, so the same key gives the same episode.
    A corruption scenario's rows observe every factor (mask 1)."""
    reset_k, mask_k, pol_k = jax.vmap(_row_keys)(keys)
    m = jax.vmap(lambda k, s, e: masks_lib.sample_masks(k, s, e, 1, T, M)[0])(mask_k, scen, eta)
    corrupted = corruption_kind(scen) != corruptions.NONE
    return reset_k, pol_k, jnp.where(corrupted[:, None, None], 1.0, m)


def corruption_rows(keys, scen, eta) -> corruptions.Rows:
    """keys [B, 2], scen / eta [B] -> each row's corruptions.Rows: the kind its scenario names
    (NONE for the mask scenarios), strength η, and a key folded from the episode key apart from
    the reset, mask and policy keys (so those draws are the same with or without corruption)."""
    return corruptions.Rows(corruption_kind(scen), jnp.asarray(eta, jnp.float32),
                            jax.vmap(lambda k: jax.random.fold_in(k, 3))(keys))


_PROGRAMS: dict = {}


#: XLA options for compiling the sweep programs (and chunk_eval's rollouts). Measured on the
#: default 5-method eval.py sweep, side by side under one load (docs/EVAL.md, "Compile
#: settings"): XLA's backend optimisation level 1 and no expensive LLVM passes compiled the two
#: programs in 61 % of the time of XLA's defaults and ran the sweeps in 80 %; the returns are
#: not bitwise those of the defaults (other float rounding) but agree in distribution (62
#: cells, |difference| / s.e. median 0.73). The LLVM setting alone kept every return bitwise.
SWEEP_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1, "xla_llvm_disable_expensive_passes": True}


def compiler_options() -> dict | None:
    """SWEEP_COMPILER_OPTIONS less those XLA_FLAGS sets: a caller's flags win (the tests set
    both, to compile everything at backend level 0)."""
    return {k: v for k, v in SWEEP_COMPILER_OPTIONS.items() if xla_flags.get_flag(k) is None} or None


def _program(env, policy, T, M, block, queue, devices):
    """The jitted sweep call for one (env, policy, shapes, devices); cached so repeated calls
    with new params, keys, η, fills or masked value reuse the compiled executable."""
    cache_key = (id(env), policy, T, M, block, queue, tuple(devices))
    if cache_key in _PROGRAMS:
        return _PROGRAMS[cache_key]
    mesh = Mesh(np.array(devices), ("batch",))
    rows = NamedSharding(mesh, PartitionSpec("batch"))
    rep = NamedSharding(mesh, PartitionSpec())

    def per_shard(params, masked_value, fixed, scale, keys, scen, eta, n_valid):
        reset_k, pol_k, m = row_inputs(keys, scen, eta, T, M)
        m = jnp.where((scen == FIXED)[:, None, None], jnp.broadcast_to(fixed, m.shape), m)
        corrupt = (corruption_rows(keys, scen, eta), scale)
        ret, length, bad, it = rollout_queue(env, policy, params, reset_k, pol_k, m, n_valid[0],
                                             slots=block, pad=SLOT_PAD, masked_value=masked_value,
                                             corrupt=corrupt)
        return ret, length, bad, it[None]

    spec = PartitionSpec("batch")
    # check_vma=False: MJX's solver has lax.cond branches the varying-manual-axes check
    # rejects; rows are independent, so no collective is needed or emitted.
    sharded = jax.shard_map(per_shard, mesh=mesh,
                            in_specs=(PartitionSpec(), PartitionSpec(), PartitionSpec(),
                                      PartitionSpec(), spec, spec, spec, spec),
                            out_specs=(spec, spec, spec, spec), check_vma=False)
    program = jax.jit(sharded, in_shardings=(rep, rep, rep, rep, rows, rows, rows, rows),
                      out_shardings=(rows, rows, rows, rows))
    # The env rides along so its id() cannot be reused by another env while cached.
    _PROGRAMS[cache_key] = (program, rows, rep, {}, env)
    return _PROGRAMS[cache_key]


def clear_programs() -> None:
    """Drops the compiled sweep programs held here (a long-lived process that has evaluated
    many policy kinds frees their executables; with `jax.clear_caches()`, everything)."""
    _PROGRAMS.clear()


def _calls(n: int, queue: int, ndev: int):
    """Row order of each program call: [calls, ndev, queue] indices into the n rows (-1 =
    empty). The rows are put in one fixed pseudo-random order (so every queue holds a mix of
    cells, and devices get similar work) and cut into queues of `queue` rows; queue k runs on
    device k % ndev in call k // ndev. Each queue is a fresh loop, so which slot and step a
    row gets depends on its queue only — not on the device count."""
    order = np.random.default_rng(0).permutation(n)
    queues = [order[i:i + queue] for i in range(0, n, queue)]
    plan = []
    for c in range(0, len(queues), ndev):
        shards = np.full((ndev, queue), -1, np.int64)
        for d, q in enumerate(queues[c:c + ndev]):
            shards[d, :len(q)] = q
        plan.append(shards)
    return plan


@dataclasses.dataclass(frozen=True)
class SweepRows:
    """The episodes a sweep runs: C cells (scenario, η) × N seeds × P episodes, flattened."""

    shape: tuple               # (S, E, N, P) of the result
    cells: int                 # C: cells actually run (oracles, "fixed" and η = 0 share cells)
    keys: np.ndarray           # [n, 2] episode keys
    scen: np.ndarray           # [n] scenario index
    eta: np.ndarray            # [n] missing ratio
    fixed: np.ndarray          # [M] the "fixed" scenario's mask (ones if unused)
    scale: np.ndarray          # [M] σ of the noise / bias scenarios (ones if unused)
    source: dict               # (i, j) of the result -> the cell run for it

    @property
    def n(self) -> int:
        return int(self.keys.shape[0])


def sweep_rows(env_name: str, cfg: SweepConfig, full_state: bool) -> SweepRows:
    """The rows of `cfg`'s sweep. An oracle (full_state) sees every factor: its result cannot
    depend on (scenario, η) (same keys), so one cell (dynamic, η = 0) is run and copied; a
    fixed scenario's cannot depend on η, so it runs once per scenario row; dynamic missing and
    factor reduction at η = 0 are the same full-state episodes, run once."""
    M = envs_lib.get_spec(env_name).obs_dim
    S, E, N, P = cfg.shape
    if cfg.fixed_mask is not None and len(cfg.fixed_mask) != M:
        raise ValueError(f"SweepConfig.fixed_mask: {len(cfg.fixed_mask)} entries, but {env_name} "
                         f"observations have {M} factors")
    fixed = np.asarray(cfg.fixed_mask if cfg.fixed_mask is not None else np.ones(M), np.float32)
    if cfg.corruption_scale is not None and len(cfg.corruption_scale) != M:
        raise ValueError(f"SweepConfig.corruption_scale: {len(cfg.corruption_scale)} entries, but "
                         f"{env_name} observations have {M} factors")
    scale = np.asarray(cfg.corruption_scale if cfg.corruption_scale is not None else np.ones(M),
                       np.float32)
    scen_ids = np.array([scenario_index(s) for s in cfg.scenarios], np.int32)
    etas = np.array(cfg.ratios, np.float32)
    if full_state:
        cells = [(0, 0)]
        cell_s, cell_e = np.array([masks_lib.DYNAMIC], np.int32), np.zeros(1, np.float32)  # η = 0
    else:
        # At η = 0 dynamic missing and factor reduction both observe everything: the same
        # episodes, run once (the first such cell) and copied, as the oracle's.
        full = [(i, j) for i in range(S) for j in range(E) if etas[j] == 0
                and scen_ids[i] in (masks_lib.DYNAMIC, masks_lib.REDUCTION)]

        def runs_as(i, j):
            return (i, 0) if scen_ids[i] == FIXED else full[0] if (i, j) in full else (i, j)

        cells = list(dict.fromkeys(runs_as(i, j) for i in range(S) for j in range(E)))
        cell_s = np.array([scen_ids[i] for i, _ in cells], np.int32)
        cell_e = np.array([etas[j] for _, j in cells], np.float32)
    source = {(i, j): 0 if full_state else cells.index(runs_as(i, j))
              for i in range(S) for j in range(E)}
    C = len(cells)
    keys = np.asarray(episode_keys(cfg.seeds, P))                       # [N, P, 2]
    n = C * N * P
    return SweepRows(
        shape=(S, E, N, P), cells=C,
        keys=np.ascontiguousarray(np.broadcast_to(keys[None], (C, N, P, 2)).reshape(n, 2)),
        scen=np.broadcast_to(cell_s[:, None, None], (C, N, P)).reshape(n),
        eta=np.broadcast_to(cell_e[:, None, None], (C, N, P)).reshape(n),
        fixed=fixed, scale=scale, source=source)


def sweep_result(env_name: str, cfg: SweepConfig, rows: SweepRows, T: int, ret, length, bad,
                 timings: dict, physics: dict) -> SweepResult:
    """Per-row results [n] -> the SweepResult ([S, E, N, P] arrays, scores, means, s.e.)."""
    S, E, N, P = rows.shape

    def unflat(a):
        a = np.asarray(a).reshape(rows.cells, N, P)
        return np.stack([np.stack([a[rows.source[i, j]] for j in range(E)]) for i in range(S)])

    returns = unflat(ret).astype(np.float64)
    lengths = unflat(length).astype(np.int64)
    nonfinite = unflat(bad).astype(bool)
    scores = np.asarray(envs_lib.normalized_score(env_name, returns), np.float64)
    count = N * P
    mean = scores.reshape(S, E, count).mean(-1)
    se = (scores.reshape(S, E, count).std(-1, ddof=1) / math.sqrt(count)) if count > 1 \
        else np.zeros((S, E))
    return SweepResult(env_name, cfg, T, returns, lengths, nonfinite, scores, mean, se, timings,
                       physics)


@dataclasses.dataclass(frozen=True)
class _Prepared:
    """One policy's sweep, laid out: its rows, the call plan, its program and first call's
    arguments (whose shapes and dtypes, `sig`, key the compiled executable)."""

    rows: SweepRows
    plan: list
    program: Callable
    compiled: dict              # sig -> executable, shared by every call of this program
    call_args: Callable
    first: tuple
    sig: str
    T: int
    ndev: int
    block: int
    queue: int


def _prepare(env_name: str, policy: Policy, params, cfg: SweepConfig, env, full_state: bool,
             devices) -> _Prepared:
    spec = envs_lib.get_spec(env_name)
    T = int(cfg.episode_length or spec.episode_length)
    M = spec.obs_dim
    ndev, block, queue = len(devices), int(cfg.block_rows), int(cfg.queue_rows)
    rows_ = sweep_rows(env_name, cfg, full_state)
    plan = _calls(rows_.n, queue, ndev)
    program, rows, rep, compiled_cache, _ = _program(env, policy, T, M, block, queue, devices)
    # Under jax.distributed `devices` spans every process: each places (put) and runs only
    # its own devices' queues, and fetch gathers every queue's results onto every process.
    shared = (distributed.put_tree(params, rep), distributed.put(np.float32(cfg.masked_value), rep),
              distributed.put(rows_.fixed, rep), distributed.put(rows_.scale, rep))

    def call_args(shards):
        idx = np.where(shards >= 0, shards, 0).reshape(-1)     # empty entries: any valid key
        n_valid = (shards >= 0).sum(1).astype(np.int32)
        return (*shared, *(distributed.put(a[idx], rows) for a in (rows_.keys, rows_.scen, rows_.eta)),
                distributed.put(n_valid, rows))

    first = call_args(plan[0])
    sig = str(jax.tree.map(lambda a: (a.shape, str(a.dtype)), first))
    return _Prepared(rows_, plan, program, compiled_cache, call_args, first, sig, T, ndev, block,
                     queue)


def _defaults(env_name, cfg, env, devices, physics):
    cfg = cfg or SweepConfig()
    env = env if env is not None else envs_lib.make_env(env_name, physics)
    return cfg, env, list(devices if devices is not None else jax.devices())


def compile_ahead(env_name: str, items: Sequence, cfg: SweepConfig | None = None, *, env=None,
                  devices=None, log: Callable | None = print, physics=None) -> dict:
    """Compiles the sweep programs of `items` — (policy, params, full_state) triples — that
    are not compiled yet, each distinct program once, side by side in threads (XLA releases
    the GIL while compiling; on 2 cores the default sweep's two programs took 80 s together
    against 51 + 52 s one after the other, docs/EVAL.md). A later `evaluate` of
    each item with the same cfg, env and devices finds its program compiled. Tracing and
    lowering stay on the calling thread. Returns {"programs": k, "compile_s": wall seconds}."""
    from concurrent.futures import ThreadPoolExecutor

    cfg, env, devices = _defaults(env_name, cfg, env, devices, physics)
    log = log or (lambda *_: None)
    todo = {}
    for policy, params, full_state in items:
        p = _prepare(env_name, policy, params, cfg, env, full_state, devices)
        if p.sig not in p.compiled:
            todo.setdefault((id(p.compiled), p.sig), p)
    t0 = time.perf_counter()
    if todo:
        k = len(todo)
        log(f"[eval] compiling sweep program{'s' if k > 1 else ''} ({k}{', side by side' if k > 1 else ''}) ...")
        lowered = [(p, p.program.lower(*p.first)) for p in todo.values()]
        with ThreadPoolExecutor(max_workers=len(lowered)) as pool:
            done = list(pool.map(lambda pl: pl[1].compile(compiler_options()), lowered))
        for (p, _), executable in zip(lowered, done, strict=True):
            p.compiled[p.sig] = executable
        log(f"[eval] compiled {k} program{'s' if k > 1 else ''} in {time.perf_counter() - t0:.1f} s")
    return {"programs": len(todo), "compile_s": time.perf_counter() - t0}


def evaluate(env_name: str, policy: Policy, params, cfg: SweepConfig | None = None, *,
             env=None, full_state: bool = False, devices=None, log: Callable | None = print,
             physics=None) -> SweepResult:
    """Runs the whole sweep for one policy; returns numpy results shaped [S, E, N, P].

    env: a prebuilt env (e.g. shared between calls); default `envs.make_env(env_name, physics)`.
    full_state: the policy is an oracle that sees the full state — mask = 1 everywhere; its
      results cannot depend on (scenario, η) (same keys), so one cell is run and broadcast.
    devices: the devices to shard over (default all `jax.devices()`: under jax.distributed,
      every process's; each process must then make the same call, and every one returns the
      whole result).
    """
    cfg, env, devices = _defaults(env_name, cfg, env, devices, physics)
    log = log or (lambda *_: None)
    p = _prepare(env_name, policy, params, cfg, env, full_state, devices)
    rows_, plan, first, sig, T, ndev, block = p.rows, p.plan, p.first, p.sig, p.T, p.ndev, p.block
    n = rows_.n
    log(f"[eval] {env_name}: {n} episodes x ≤{T} steps, {ndev} device(s) x {block} slots, "
        f"{len(plan)} call(s) of ≤{p.queue} episodes per device{', full state' if full_state else ''}")
    t0 = time.perf_counter()
    if sig not in p.compiled:
        log("[eval] compiling sweep program ...")
        p.compiled[sig] = p.program.lower(*first).compile(compiler_options())
        log(f"[eval] compiled in {time.perf_counter() - t0:.1f} s")
    compiled = p.compiled[sig]
    t_compile = time.perf_counter() - t0
    ret, length, bad = (np.zeros(n, np.float32), np.zeros(n, np.int64), np.zeros(n, bool))
    loop_steps = 0
    t0 = time.perf_counter()
    for c, shards in enumerate(plan):
        args = first if c == 0 else p.call_args(shards)
        r, l_, b, it = (distributed.fetch(x) for x in jax.block_until_ready(compiled(*args)))
        flat_idx = shards.reshape(-1)
        ok = flat_idx >= 0
        ret[flat_idx[ok]] = r[ok]
        length[flat_idx[ok]] = l_[ok]
        bad[flat_idx[ok]] = b[ok]
        loop_steps += int(it.max())
        if len(plan) > 1:
            log(f"  call {c + 1}/{len(plan)} done ({time.perf_counter() - t0:.1f} s)")
    t_run = time.perf_counter() - t0
    env_steps = int(length.sum())
    slot_steps = loop_steps * block * ndev
    log(f"[eval] ran in {t_run:.1f} s: {env_steps / t_run:,.0f} env-steps/s, {n / t_run:,.1f} "
        f"episodes/s ({env_steps:,} env-steps; slots busy {env_steps / max(slot_steps, 1):.0%})")
    timings = {"compile_s": t_compile, "run_s": t_run, "env_steps": env_steps,
               "env_steps_per_s": env_steps / t_run, "episodes": int(n),
               "episodes_per_s": n / t_run, "slot_steps": int(slot_steps),
               "slot_use": env_steps / max(slot_steps, 1), "devices": ndev,
               "processes": jax.process_count(), "calls": len(plan),
               "block_rows": block, "queue_rows": p.queue, "full_state": bool(full_state),
               "backend": "mjx"}
    try:
        physics = envs_lib.physics_of(env).as_dict()
    except AttributeError:   # not an MJX env (e.g. a test double)
        physics = {}
    return sweep_result(env_name, cfg, rows_, T, ret, length, bad, timings, physics)

"""The batched evaluator (order_jax.evaluate).

Logic (termination, masking, η = 0, flattening order, NaN handling) is checked on a tiny
pure-JAX test env that compiles in well under a second; agreement with stepping the real MJX
hopper one step at a time is checked once on a short horizon (two compiles, marked slow).
Sharded = unsharded on the real physics is in test_eval_cli.py (it needs a fresh process).
"""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import envs, evaluate, iql, masks, policies, xla_flags

M, A = 11, 3          # the toy env has hopper's sizes so evaluate("hopper", ...) specs fit


class ToyState(NamedTuple):
    obs: jax.Array       # [M]
    reward: jax.Array
    done: jax.Array
    t: jax.Array
    horizon: jax.Array   # the step at which this episode terminates


class ToyEnv:
    """obs = 1 + t + factor index (never 0, so leaks are visible); reward = action[0] + 10·t
    after `horizon` steps it reports done, and from then on the reward is NaN (must not count)."""

    action_size = A

    def __init__(self, nan_at=None):
        self.nan_at = nan_at

    def reset(self, key):
        horizon = jax.random.randint(key, (), 3, 12)
        return ToyState(self._obs(0), jnp.float32(0), jnp.float32(0), jnp.int32(0), horizon)

    def _obs(self, t):
        return 1.0 + t + jnp.arange(M, dtype=jnp.float32)

    def step(self, s, action):
        t = s.t + 1
        after = s.t >= s.horizon          # stepping a terminated episode: poison the reward
        reward = jnp.where(after, jnp.nan, action[0] + 10.0 * t)
        obs = self._obs(t)
        if self.nan_at is not None:
            obs = jnp.where(t == self.nan_at, jnp.nan, obs)
        return ToyState(obs, reward, (t >= s.horizon).astype(jnp.float32), t, s.horizon)


def _constant_policy(value):
    def act(params, carry, obs, mask, prev_action, key):
        return jnp.full((obs.shape[0], A), value, jnp.float32), carry
    return policies.Policy(lambda p, b: (), act)


def _spy_policy(read):
    """action[0] = read(obs, mask): what the policy can see ends up in the return."""
    def act(params, carry, obs, mask, prev_action, key):
        a0 = read(obs, mask)
        return jnp.stack([a0, jnp.zeros_like(a0), jnp.zeros_like(a0)], -1), carry
    return policies.Policy(lambda p, b: (), act)


def _toy_rollout(env, policy, B=16, T=15, eta=0.5, scenario=0, masked_value=0.0, seed=0):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    reset_keys = jax.random.split(k1, B)
    m = masks.sample_masks(k2, scenario, eta, B, T, M)
    fn = jax.jit(lambda rk, mk: evaluate.rollout(env, policy, None, rk, rk, mk, masked_value=masked_value))
    ret, length, bad = fn(reset_keys, m)
    horizon = np.asarray(jax.vmap(env.reset)(reset_keys).horizon)
    return np.asarray(ret), np.asarray(length), np.asarray(bad), horizon, np.asarray(m)


@pytest.mark.slow
def test_early_termination_counts_up_to_done_only():
    env = ToyEnv()
    ret, length, bad, horizon, _ = _toy_rollout(env, _constant_policy(0.5), T=15)
    want_len = np.minimum(horizon, 15)
    np.testing.assert_array_equal(length, want_len)
    # reward of step t (1-based) is 0.5 + 1000 t; the terminal step's reward counts
    want = np.array([sum(0.5 + 10.0 * t for t in range(1, n + 1)) for n in want_len])
    np.testing.assert_allclose(ret, want, rtol=1e-6)
    assert np.isfinite(ret).all() and not bad.any()      # NaN rewards after done never counted
    assert (horizon < 15).any() and (horizon >= 3).all()  # the test really has early ends


def test_masked_values_never_reach_the_policy():
    env = ToyEnv()
    leak = _spy_policy(lambda o, m: jnp.sum(jnp.where(m > 0, 0.0, jnp.abs(o)), -1))
    ret, length, *_ , m = _toy_rollout(env, leak, eta=0.5)
    base = np.array([sum(10.0 * t for t in range(1, n + 1)) for n in length])
    np.testing.assert_array_equal(ret, base)              # the spy saw only 0 in masked slots
    assert (m[:, :3] == 0).any()                          # and there were masked slots
    # positive control: the same spy on the observed slots sees the (non-zero) values
    seen = _spy_policy(lambda o, m: jnp.sum(jnp.where(m > 0, jnp.abs(o), 0.0), -1))
    ret2, *_ = _toy_rollout(env, seen, eta=0.5)
    assert (ret2 > base).all()


def test_a_reward_reading_policy_gets_the_previous_steps_reward():
    """uses_reward: act gets prev_reward = r_{t-1} (0 at t = 0); action[0] = prev_reward, so
    r_t = r_{t-1} + 10 t and the return is known in closed form. A policy without the flag is
    never passed the keyword (it would raise)."""
    def act(params, carry, obs, mask, prev_action, key, prev_reward):
        z = jnp.zeros_like(prev_reward)
        return jnp.stack([prev_reward, z, z], -1), carry
    pol = policies.Policy(lambda p, b: (), act, uses_reward=True)
    ret, length, *_ = _toy_rollout(ToyEnv(), pol, T=15)
    def closed_form(n):
        r, total = 0.0, 0.0
        for t in range(1, n + 1):
            r = r + 10.0 * t
            total += r
        return total
    np.testing.assert_allclose(ret, [closed_form(n) for n in length], rtol=1e-6)
    assert (length > 3).any()
    _toy_rollout(ToyEnv(), _constant_policy(0.0), T=4)   # no prev_reward keyword: no error


def test_nonfinite_state_ends_the_episode_and_is_flagged():
    env = ToyEnv(nan_at=2)
    ret, length, bad, horizon, _ = _toy_rollout(env, _constant_policy(0.0), T=15)
    assert bad.all()                     # every horizon >= 3, so step 2 is always reached alive
    np.testing.assert_array_equal(length, 1)
    np.testing.assert_allclose(ret, 10.0)


@pytest.fixture(scope="module")
def toy_sweep():
    """One evaluate() over the toy env with a spy reporting the observed fraction."""
    env = ToyEnv()
    frac = _spy_policy(lambda o, m: jnp.mean(m, -1))
    cfg = evaluate.SweepConfig(ratios=(0.0, 0.3, 0.8), seeds=(0, 1), episodes=20, episode_length=12,
                               block_rows=32)
    return evaluate.evaluate("hopper", frac, None, cfg, env=env, log=None), env, frac, cfg


def test_sweep_applies_each_rows_scenario_and_ratio(toy_sweep):
    res, env, _, cfg = toy_sweep
    S, E, N, P = cfg.shape
    assert res.returns.shape == res.lengths.shape == res.scores.shape == (S, E, N, P)
    assert res.score_mean.shape == res.score_se.shape == (S, E)
    # return = sum over alive steps of (observed fraction + 1000 t): recover the fraction
    base = np.vectorize(lambda n: sum(10.0 * t for t in range(1, n + 1)))(res.lengths)
    frac = (res.returns - base) / res.lengths
    for j, eta in enumerate(cfg.ratios):
        for i in range(S):
            assert abs(frac[i, j].mean() - (1 - eta)) < 0.08, (i, eta, frac[i, j].mean())
    # factor reduction holds one mask for the episode: fraction is k/11 exactly per row
    red = frac[1].ravel() * M
    np.testing.assert_allclose(red, np.round(red), atol=1e-3)
    dyn = frac[0, 1].ravel() * M          # dynamic at η=0.3 varies within an episode
    assert np.abs(dyn - np.round(dyn)).max() > 1e-3
    # η = 0: everything observed, in both scenarios
    np.testing.assert_allclose(frac[:, 0], 1.0)
    # same (seed, episode) -> same start state in every cell: lengths agree across (s, η)
    assert (res.lengths == res.lengths[:1, :1]).all()
    # normalised scores are D4RL's formula on the returns
    np.testing.assert_allclose(res.scores, envs.normalized_score("hopper", res.returns))
    se = res.scores.reshape(S, E, -1).std(-1, ddof=1) / np.sqrt(N * P)
    np.testing.assert_allclose(res.score_se, se)


def test_eta_zero_equals_the_unmasked_evaluation(toy_sweep):
    res, env, frac, cfg = toy_sweep
    full = evaluate.evaluate("hopper", frac, None, cfg, env=env, log=None, full_state=True)
    assert full.timings["episodes"] < res.timings["episodes"]     # oracle runs one cell only
    np.testing.assert_array_equal(res.returns[:, 0], full.returns[:, 0])
    np.testing.assert_array_equal(full.returns, np.broadcast_to(full.returns[:1, :1], full.returns.shape))


def test_results_do_not_depend_on_the_slot_count_and_a_rerun_reuses_the_program(toy_sweep):
    """Another slot count is another program (other shapes, other row-to-slot assignment):
    the same returns. A rerun of the first configuration compiles nothing (its log says so)."""
    res, env, frac, cfg = toy_sweep
    lines = []
    other = evaluate.evaluate("hopper", frac, None, dataclasses.replace(cfg, block_rows=8),
                              env=env, log=lines.append)
    assert any("compiling" in line for line in lines)
    np.testing.assert_array_equal(res.returns, other.returns)
    lines.clear()
    again = evaluate.evaluate("hopper", frac, None, cfg, env=env, log=lines.append)
    assert lines and not any("compiling" in line for line in lines), lines
    np.testing.assert_array_equal(res.returns, again.returns)


def test_programs_compiled_ahead_side_by_side_are_the_ones_evaluate_runs(toy_sweep):
    """compile_ahead compiles each distinct program once (two policies on one program and one
    on its own: 2 programs), in threads; evaluate then compiles nothing and returns what a
    plain evaluate of a freshly built program returns."""
    res, env, frac, cfg = toy_sweep
    cfg4 = dataclasses.replace(cfg, block_rows=4)              # programs no other test compiled
    other = _spy_policy(lambda o, m: jnp.mean(m, -1) + 1.0)   # +1 per step: another program
    said = []
    info = evaluate.compile_ahead("hopper", [(frac, None, False), (frac, None, True),
                                             (other, None, False)], cfg4, env=env, log=said.append)
    assert info["programs"] == 2
    assert any("compiling sweep programs (2, side by side)" in line for line in said), said
    assert evaluate.compile_ahead("hopper", [(frac, None, False)], cfg4, env=env,
                                  log=None)["programs"] == 0
    lines = []
    ahead = evaluate.evaluate("hopper", frac, None, cfg4, env=env, log=lines.append)
    plus = evaluate.evaluate("hopper", other, None, cfg4, env=env, log=lines.append)
    assert lines and not any("compiling" in line for line in lines), lines
    np.testing.assert_array_equal(ahead.returns, res.returns)      # toy_sweep: 32 slots
    np.testing.assert_allclose(plus.returns, res.returns + res.lengths, rtol=1e-6)


def test_sweep_config_rejects_bad_values():
    with pytest.raises(ValueError, match="outside"):
        evaluate.SweepConfig(ratios=(0.1, 1.5))
    with pytest.raises(ValueError, match="expected names"):
        evaluate.SweepConfig(scenarios=("dynamic", "sideways"))
    with pytest.raises(ValueError, match="episodes"):
        evaluate.SweepConfig(episodes=0)
    with pytest.raises(ValueError, match="go together"):
        evaluate.SweepConfig(scenarios=("fixed",))
    with pytest.raises(ValueError, match="go together"):
        evaluate.SweepConfig(fixed_mask=(1, 0))
    with pytest.raises(ValueError, match="0/1"):
        evaluate.SweepConfig(scenarios=("fixed",), fixed_mask=(1, 0.5))


def test_fixed_scenario_shows_exactly_the_fixed_mask_at_every_step(toy_sweep):
    """Beside the random scenarios in one program: each row's spy sees the fixed mask (observed
    share known exactly; which factors, via a spy reading factor 1 only), whatever its η."""
    _, env, frac, _ = toy_sweep
    fm = (1, 0, 1, 1, 0, 0, 1, 0, 1, 1, 0)
    cfg = evaluate.SweepConfig(scenarios=("dynamic", "fixed"), ratios=(0.0, 0.7), seeds=(0,),
                               episodes=8, episode_length=12, block_rows=32, fixed_mask=fm)
    res = evaluate.evaluate("hopper", frac, None, cfg, env=env, log=None)
    base = np.array([[sum(10.0 * t for t in range(1, n + 1)) for n in row] for row in res.lengths[1].reshape(2, -1)])
    want = base + res.lengths[1].reshape(2, -1) * np.mean(fm)
    np.testing.assert_allclose(res.returns[1].reshape(2, -1), want, rtol=1e-6)    # both η columns
    dyn_full = res.returns[0, 0].ravel() - np.array([sum(10.0 * t for t in range(1, n + 1))
                                                    for n in res.lengths[0, 0].ravel()])
    np.testing.assert_allclose(dyn_full, res.lengths[0, 0].ravel())             # η = 0: all seen
    one = _spy_policy(lambda o, m: m[:, 1] + m[:, 2])                            # factor 1 hidden
    r1 = evaluate.evaluate("hopper", one, None, cfg, env=env, log=None)
    extra = r1.returns[1] - np.vectorize(lambda n: sum(10.0 * t for t in range(1, n + 1)))(r1.lengths[1])
    np.testing.assert_allclose(extra, r1.lengths[1] * 1.0)
    # The fixed scenario's η columns share one run (same keys, same mask): 2 + 1 cells, not 4.
    cells = 3 * cfg.seeds.__len__() * cfg.episodes
    assert res.timings["episodes"] == cells
    # An oracle is shown everything even when the first scenario is the fixed one.
    full = evaluate.evaluate("hopper", frac, None, dataclasses.replace(cfg, scenarios=("fixed", "dynamic")),
                             env=env, log=None, full_state=True)
    seen_all = np.vectorize(lambda n: sum(10.0 * t for t in range(1, n + 1)))(full.lengths) + full.lengths
    np.testing.assert_allclose(full.returns, seen_all, rtol=1e-6)
    with pytest.raises(ValueError, match="3 entries"):
        evaluate.evaluate("hopper", frac, None, dataclasses.replace(cfg, fixed_mask=(1, 0, 1)), env=env, log=None)


# ------------------------------------------------------------ the real MJX hopper


@pytest.mark.slow
def test_scanned_rollout_equals_stepping_hopper_one_step_at_a_time():
    env = envs.make_env("hopper")
    cfg = iql.IQLConfig(hidden=(16, 16))
    actor = iql.init(jax.random.PRNGKey(3), cfg, M, A).actor.params
    policy = policies.iql_raw_policy(cfg, "last", M)
    B, T = 6, 40
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    reset_keys, pol_keys = jax.random.split(k1, B), jax.random.split(k2, B)
    m = masks.sample_masks(k3, "dynamic", 0.3, B, T, M)
    ret, length, bad = jax.jit(lambda rk, pk, mk: evaluate.rollout(env, policy, actor, rk, pk, mk))(
        reset_keys, pol_keys, m)

    # reference: Python loop over steps, the env stepped by a jitted batched step
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    act = jax.jit(policy.act)
    state = reset(reset_keys)
    carry, prev = policy.init_carry(actor, B), jnp.zeros((B, A))
    rewards, dones = [], []
    for t in range(T):
        obs = jnp.where(m[:, t] > 0, state.obs, 0.0)
        keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(pol_keys, t)
        prev, carry = act(actor, carry, obs, m[:, t], prev, keys)
        state = step(state, prev)
        rewards.append(np.asarray(state.reward))
        dones.append(np.asarray(state.done))
    rewards, dones = np.stack(rewards, 1), np.stack(dones, 1) > 0
    first = np.where(dones.any(1), dones.argmax(1) + 1, T)      # steps until the first done
    want_ret = np.array([rewards[b, :first[b]].sum() for b in range(B)])
    np.testing.assert_array_equal(np.asarray(length), first)
    np.testing.assert_allclose(np.asarray(ret), want_ret, rtol=1e-4, atol=1e-4)
    assert not np.asarray(bad).any()
    assert (first < T).any(), "horizon too short to see a termination"


# ------------------------------------------------ the slot-refilling queue (toy env)


class _CountingPolicy(NamedTuple):
    """Reads its carry (steps since reset), the observation, the mask and r_{t-1}: a slot that
    kept a previous episode's carry or reward, or saw another row's mask, changes the return."""

    uses_reward: bool = True

    def init_carry(self, params, batch_size):
        return jnp.zeros((batch_size,), jnp.float32)

    def act(self, params, carry, obs, mask, prev_action, key, prev_reward):
        a0 = 0.25 * carry + 0.01 * jnp.sum(jnp.where(mask > 0, obs, 0.0), -1) + 1e-3 * prev_reward
        return jnp.stack([a0, prev_action[:, 0], jax.vmap(jax.random.uniform)(key)], -1), carry + 1.0


@pytest.mark.slow
def test_queue_with_few_slots_equals_every_row_side_by_side():
    env, policy = ToyEnv(), _CountingPolicy()
    Q, T = 37, 15
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(4), 3)
    reset_keys, pol_keys = jax.random.split(k1, Q), jax.random.split(k2, Q)
    m = masks.sample_masks(k3, "dynamic", 0.4, Q, T, M)
    want = jax.jit(lambda: evaluate.rollout(env, policy, None, reset_keys, pol_keys, m))()
    for slots, n_valid, refill_min in ((5, Q, None), (8, 30, 1), (8, 30, 3), (64, Q, None)):
        ret, length, bad, it = jax.jit(lambda n: evaluate.rollout_queue(
            env, policy, None, reset_keys, pol_keys, m, n, slots=slots, refill_min=refill_min))(n_valid)
        np.testing.assert_array_equal(np.asarray(ret)[:n_valid], np.asarray(want[0])[:n_valid])
        np.testing.assert_array_equal(np.asarray(length)[:n_valid], np.asarray(want[1])[:n_valid])
        assert not np.asarray(bad).any()
        assert (np.asarray(length)[n_valid:] == 0).all()          # never stepped
        # work stops with the episodes: at most ~ total length / slots + one episode of tail
        lengths = np.asarray(want[1])[:n_valid]
        assert int(it) <= lengths.sum() / min(slots, n_valid) + lengths.max() + 1
        assert int(it) >= lengths.max()


@pytest.mark.slow
def test_rollout_stops_when_every_row_is_done():
    env = ToyEnv()
    ret, length, *_ = _toy_rollout(env, _constant_policy(0.5), T=200)
    assert length.max() < 12                    # horizons are < 12; T = 200 was not stepped
    B = 4
    counter = []
    pol = policies.Policy(lambda p, b: (), lambda p, c, o, mk, pa, k: (
        jax.debug.callback(lambda: counter.append(1)) or jnp.zeros((o.shape[0], A)), c))
    k = jax.random.split(jax.random.PRNGKey(0), B)
    jax.block_until_ready(jax.jit(lambda: evaluate.rollout(env, pol, None, k, k, jnp.ones((B, 200, M))))())
    horizons = np.asarray(jax.vmap(env.reset)(k).horizon)
    assert len(counter) == horizons.max()      # one policy call per step until the last row ends


def test_one_cell_alone_equals_the_cell_inside_a_larger_sweep_toy(toy_sweep):
    res, env, frac, cfg = toy_sweep                 # 2 scenarios x 3 η x 2 seeds x 20 episodes
    one = evaluate.evaluate("hopper", frac, None, dataclasses.replace(
        cfg, scenarios=("reduction",), ratios=(0.8,), seeds=(1,), episodes=20), env=env, log=None)
    assert (one.returns[0, 0, 0] == res.returns[1, 2, 1]).all()
    assert (one.lengths[0, 0, 0] == res.lengths[1, 2, 1]).all()


@pytest.mark.slow
def test_runtime_fill_policy_acts_as_each_fixed_fill_policy():
    from order_jax import sweep_programs

    cfg = iql.IQLConfig(hidden=(16, 16))
    actor = iql.init(jax.random.PRNGKey(1), cfg, M, A).actor.params
    shared = sweep_programs.runtime_fill_policy(cfg, M)
    assert shared is sweep_programs.runtime_fill_policy(cfg, M)        # one program per kind
    B, T = 5, 6
    obs = jax.random.normal(jax.random.PRNGKey(2), (T, B, M))
    mk = masks.sample_masks(jax.random.PRNGKey(3), "dynamic", 0.5, B, T, M).swapaxes(0, 1)
    for fill, code in sweep_programs.FILL_CODES.items():
        ref = policies.iql_raw_policy(cfg, fill, M)
        params = {"actor": actor, "fill": jnp.int32(code)}
        c_ref, c_sh = ref.init_carry(actor, B), shared.init_carry(params, B)
        last = np.zeros((B, M))                                          # numpy last-value fill
        for t in range(T):
            o = jnp.where(mk[t] > 0, obs[t], jnp.nan)                    # masked slots poisoned
            a_ref, c_ref = ref.act(actor, c_ref, o, mk[t], None, None)
            a_sh, c_sh = shared.act(params, c_sh, o, mk[t], None, None)
            np.testing.assert_array_equal(np.asarray(a_sh), np.asarray(a_ref))
            last = np.where(np.asarray(mk[t]) > 0, np.asarray(obs[t]), last)
            x = last if fill == "last" else np.where(np.asarray(mk[t]) > 0, np.asarray(obs[t]), 0.0)
            np.testing.assert_allclose(np.asarray(a_sh), np.asarray(iql.act(cfg, actor, jnp.asarray(x, jnp.float32))),
                                       rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_every_slot_steps_a_hopper_episode_alike_under_the_sweep_compile_settings():
    """One episode put in every slot of a sweep block ends with the same return and length in
    each, bit for bit. XLA:CPU runs the last rows of a vectorised loop over the batch in its
    scalar remainder, which rounds differently: without `evaluate.SLOT_PAD` the last 8 of the
    64 slots end this episode with another return (checked on this machine), so a cell's
    returns would depend on the slots its rows got and so on the sweep around them. The
    hopper-medium behaviour policy of the embedded data (kept in `policies/hopper-ppo-3m`, the
    one this was checked with) under dynamic missing keeps the episode going long enough
    through contact for 1e-6 to show; compiled as eval.py compiles it."""
    import os

    from order_jax.data import behaviour

    bp = behaviour.load_behaviour("hopper", "medium", os.path.join(behaviour.POLICY_DIR, "hopper-ppo-3m"))
    act = jax.vmap(bp.act, in_axes=(None, 0, 0))
    policy = policies.Policy(lambda p, b: (), lambda p, c, o, mk, pa, k: (act(p, o, k), c))
    env = envs.make_env("hopper")
    B, T = evaluate.BLOCK_ROWS, 60
    same = lambda k: jnp.broadcast_to(jax.random.PRNGKey(k), (B, 2))
    m = jnp.broadcast_to(masks.sample_masks(jax.random.PRNGKey(7), "dynamic", 0.3, 1, T, M), (B, T, M))
    run = jax.jit(lambda: evaluate.rollout_queue(env, policy, bp.params, same(5), same(6), m, B,
                                                 slots=B, pad=evaluate.SLOT_PAD))
    # eval.py's settings: the sweep's compiler options and single-threaded Eigen (set by flag
    # there, per compile here; the suite's own process runs Eigen multi-threaded)
    opts = {**evaluate.SWEEP_COMPILER_OPTIONS, xla_flags.MULTI_THREAD_EIGEN: False}
    ret, length, bad, _ = run.lower().compile(opts)()
    ret, length = np.asarray(ret), np.asarray(length)
    assert not np.asarray(bad).any() and length[0] >= 20             # long enough to diverge
    assert (ret == ret[0]).all() and (length == length[0]).all()


def test_sweep_compiler_options_give_way_to_xla_flags(monkeypatch):
    """An option XLA_FLAGS sets is left to XLA_FLAGS; the others are passed per compile."""
    opts = dict(evaluate.SWEEP_COMPILER_OPTIONS)
    assert len(opts) >= 2
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    assert evaluate.compiler_options() == opts
    first, *rest = opts
    monkeypatch.setenv("XLA_FLAGS", f"--xla_cpu_multi_thread_eigen=false --{first}=0")
    assert evaluate.compiler_options() == {k: opts[k] for k in rest}
    monkeypatch.setenv("XLA_FLAGS", " ".join(f"--{k}=0" for k in opts))
    assert evaluate.compiler_options() is None


def test_compile_cache_directory_and_switch(monkeypatch, tmp_path):
    from order_jax import compile_cache

    monkeypatch.delenv(compile_cache.ENV_VAR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert compile_cache.default_dir() == tmp_path / "xdg" / "order-jax" / "jax"
    monkeypatch.setenv(compile_cache.ENV_VAR, str(tmp_path / "elsewhere"))
    assert compile_cache.default_dir() == tmp_path / "elsewhere"
    monkeypatch.setenv(compile_cache.ENV_VAR, "OFF")
    assert compile_cache.default_dir() is None
    assert compile_cache.enable(None) is None and compile_cache.enable("off") is None
    # the scripts' option: not given -> default_dir() (off here), "off" -> off
    assert compile_cache.enable_option(None) is None and compile_cache.enable_option("off") is None


def test_queues_do_not_depend_on_the_device_count():
    n, q = 1300, 512
    one, two = evaluate._calls(n, q, 1), evaluate._calls(n, q, 2)
    queues = lambda plan: [tuple(s[s >= 0]) for shards in plan for s in shards if (s >= 0).any()]
    assert queues(one) == queues(two)                     # the same queues, in the same order
    assert len(one) == 3 and len(two) == 2 and two[1][1].max() == -1   # 3 queues, one empty slot
    assert sorted(np.concatenate(queues(one))) == list(range(n))       # every row exactly once


def test_dynamic_and_reduction_at_eta_0_run_once_and_are_copied():
    cfg = evaluate.SweepConfig(scenarios=("dynamic", "reduction", "official"), ratios=(0.5, 0.0),
                               seeds=(0,), episodes=3)
    r = evaluate.sweep_rows("hopper", cfg, full_state=False)
    assert r.cells == 5 and r.n == 15                        # 6 cells, one of them copied
    assert r.source[0, 1] == r.source[1, 1] != r.source[2, 1]  # official at η = 0 masks one factor
    assert len({r.source[i, j] for i in range(3) for j in range(2)}) == 5
    assert (r.eta[r.scen == evaluate.scenario_index("reduction")] == 0.5).all()

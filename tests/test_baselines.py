"""Baselines (IQL_R, Continuous Reprs, Raw States): training on tiny synthetic data lowers the
loss, the recurrent carry resets at episode starts, the Gaussian proxy losses match a NumPy
closed form on masked entries only, NaN in masked slots never reaches an action, and every
Policy runs jitted and through the evaluator's rollout on a toy environment."""

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import evaluate, iql, masks, policy_io, proxy, training
from order_jax.baselines import continuous, raw_proxy
from order_jax.baselines import recurrent_iql as R
from order_jax.data import dataset

M, A, L = 3, 2, 12          # factors, action size, episode length


def _levels(key, shape):
    return jnp.array([-1.5, -0.5, 0.5, 1.5])[jax.random.randint(key, shape, 0, 4)]


def _episodes(key, n_eps=24, length=L):
    """Factor 0: a random level each step; factor 1: factor 0 one step earlier; factor 2: −factor 0.
    Reward −‖a − 0.5·(s0, s2)‖²; episodes end by timeout (no true terminals)."""
    k_x, k_a = jax.random.split(key)
    x = _levels(k_x, (n_eps, length + 2))
    obs_all = jnp.stack([x[:, 1:], x[:, :-1], -x[:, 1:]], axis=-1)           # [E, L+1, M]
    obs, nxt = obs_all[:, :-1], obs_all[:, 1:]
    act = jax.random.uniform(k_a, (n_eps, length, A), minval=-1, maxval=1)
    rew = -jnp.sum((act - 0.5 * obs[..., [0, 2]]) ** 2, axis=-1) + 1.0
    ends = jnp.zeros((n_eps, length)).at[:, -1].set(1.0)
    flat = lambda a: a.reshape(n_eps * length, *a.shape[2:])
    return dataset.Transitions(flat(obs), flat(act), flat(rew), flat(nxt),
                               jnp.zeros(n_eps * length), flat(ends))


def _windows(data, T=8, B=6, key=1):
    return dataset.sample_windows(jax.random.PRNGKey(key), dataset.make_episodes(data, 1), B, T)


# ------------------------------------------------------------------------------------------
# IQL_R

# One config per method for the whole file, so jitted inits and steps compile once.
T_R = 16
RCFG = R.RecurrentIQLConfig(gru_hidden=32, embed=(32,), hidden=(64, 64), batch_size=32, window=T_R,
                            steps=1000, beta=10.0, discount=0.9, actor_lr=1e-3, critic_lr=1e-3,
                            value_lr=1e-3, eta_range=(0.3, 0.9),
                            prev_reward=False)   # the bandit's step loop below has no reward to feed
VCFG = continuous.VAEConfig(latent_dim=2, enc_hidden=(16,), dec_hidden=(32,), batch_size=128, lr=3e-3)
PCFG = proxy.ProxyConfig(hidden=32, embed=(32,), head=(32,), lr=3e-3, batch_size=16, window=8)
ICFG = iql.IQLConfig(hidden=(8,))


def _context_episodes(key, n_eps, length):
    """A context c = ±1 fixed per episode in factor 0 (factors 1, 2 noise); the best action is
    0.8·c·(1, −1), the behaviour acts uniformly at random; reward −‖a − best‖²."""
    k_c, k_n, k_a = jax.random.split(key, 3)
    c = jnp.sign(jax.random.normal(k_c, (n_eps, 1, 1))) * jnp.ones((n_eps, length + 1, 1))
    obs_all = jnp.concatenate([c, jax.random.normal(k_n, (n_eps, length + 1, 2))], -1)
    act = jax.random.uniform(k_a, (n_eps, length, A), minval=-1, maxval=1)
    best = 0.8 * c[:, :length] * jnp.array([1.0, -1.0])
    rew = -jnp.sum((act - best) ** 2, -1)
    ends = jnp.zeros((n_eps, length)).at[:, -1].set(1.0)
    flat = lambda a: a.reshape(n_eps * length, *a.shape[2:])
    data = dataset.Transitions(flat(obs_all[:, :length]), flat(act), flat(rew), flat(obs_all[:, 1:]),
                               jnp.zeros(n_eps * length), flat(ends))
    return data, obs_all[:, :length], best


@pytest.mark.slow  # 1000 recurrent IQL updates; the update's pieces are checked below
def test_recurrent_iql_learns_and_remembers_a_factor_masked_after_the_first_step():
    cfg, T, n = RCFG, T_R, RCFG.steps
    data, _, _ = _context_episodes(jax.random.PRNGKey(0), 300, T)
    state = R.init(jax.random.PRNGKey(1), cfg, M, A)
    state, m = R.make_train(cfg, dataset.make_episodes(data, T))(state, jax.random.PRNGKey(2), n)
    assert m["iql_r/critic_loss"].shape == (n,) and int(state.step) == n
    for name, v in m.items():
        assert bool(jnp.all(jnp.isfinite(v))), name
    first, last = (float(m["iql_r/critic_loss"][s].mean()) for s in (slice(0, 100), slice(-100, None)))
    assert last < 0.6 * first, (first, last)
    assert 0.25 < float(m["iql_r/observed"].mean()) < 0.55      # η ~ U(0.3, 0.9), both scenarios

    _, obs, best = _context_episodes(jax.random.PRNGKey(9), 128, T)
    pol, params = R.policy(cfg, A), R.policy_params(state)

    @jax.jit
    def rewards(mask):
        def body(carry, xs):
            h, prev_a = carry
            a, h = pol.act(params, h, xs[0], xs[1], prev_a, None)
            return (h, a), a
        init = (pol.init_carry(params, 128), jnp.zeros((128, A)))
        _, acts = jax.lax.scan(body, init, (jnp.swapaxes(obs, 0, 1), jnp.swapaxes(mask, 0, 1)))
        return -jnp.sum((jnp.swapaxes(acts, 0, 1) - best) ** 2, -1)          # [B, T]

    full = jnp.ones(obs.shape)
    seen = float(rewards(full)[:, 4:].mean())
    remembered = float(rewards(full.at[:, 1:, 0].set(0.0))[:, 4:].mean())   # c seen at t = 0 only
    never = float(rewards(full.at[:, :, 0].set(0.0))[:, 4:].mean())
    behaviour = float(data.rewards.mean())                                  # ≈ −1.95; best blind −1.28
    assert seen > behaviour + 1.0, (seen, behaviour)
    assert remembered > never + 0.4, (remembered, never)                      # the GRU carries c


def test_recurrent_fixed_mask_is_the_training_mask_and_is_validated():
    cfg = R.RecurrentIQLConfig(fixed_mask=(1, 0, 1))
    got = R._masks(cfg, jax.random.PRNGKey(0), 3, 4, 6, M)
    np.testing.assert_array_equal(got, np.broadcast_to([1.0, 0.0, 1.0], (4, 6, M)))
    mixed = R._masks(RCFG, jax.random.PRNGKey(0), 1, 4, 6, M)           # odd step: reduction
    np.testing.assert_array_equal(mixed, masks.training_masks(jax.random.PRNGKey(0), 1, 4, 6, M))
    with pytest.raises(ValueError, match="fixed_mask"):
        R.RecurrentIQLConfig(fixed_mask=(1, 0.5, 1))
    with pytest.raises(ValueError, match="fixed_mask.*expected 3 entries"):
        R.init(jax.random.PRNGKey(0), R.RecurrentIQLConfig(fixed_mask=(1, 0)), M, A)


def test_sequence_inputs_give_next_step_features_including_past_the_episode_end():
    """x_{t+1} is the input of step t+1 inside an episode and is built from next_observations[t],
    actions[t], rewards[t] at an episode's last step (windows longer than the episode)."""
    cfg = R.RecurrentIQLConfig(prev_reward=True)
    data = _episodes(jax.random.PRNGKey(3), n_eps=6, length=5)
    w = _windows(data, T=8, B=16, key=4)
    assert float(w.valid.min()) == 0.0              # some windows run past their episode's end
    norm = {"mean": jnp.zeros(M), "std": jnp.ones(M), "reward_scale": jnp.ones(())}
    mask = jnp.ones((16, 9, M))
    x, resets = jax.jit(lambda w: R.sequence_inputs(norm, cfg, w, mask))(w)
    assert x.shape == (16, 9, R.input_dim(cfg, M, A)) and resets.shape == (16, 9)
    np.testing.assert_array_equal(resets[:, :8], w.starts)
    ref = R.step_inputs(norm, cfg, w.next_observations, mask[:, 1:], w.actions, w.rewards)
    v = np.asarray(w.valid) > 0
    np.testing.assert_allclose(np.asarray(x[:, 1:])[v], np.asarray(ref)[v], atol=1e-6)
    own = R.step_inputs(norm, cfg, w.observations, mask[:, :8], w.prev_actions, w.prev_rewards)
    both = v[:, 1:] & v[:, :-1]                      # inside the episode the two agree
    np.testing.assert_allclose(np.asarray(x[:, 1:8])[both], np.asarray(own[:, 1:])[both], atol=1e-6)
    np.testing.assert_allclose(x[:, 0], own[:, 0], atol=1e-6)


@pytest.mark.slow
def test_recurrent_carry_resets_at_episode_starts():
    state = R.init(jax.random.PRNGKey(0), RCFG, M, A)
    params = R.policy_params(state)
    T = 10
    obs = jax.random.normal(jax.random.PRNGKey(1), (2, T, M))
    mask = jnp.ones((2, T, M))
    prev_a = jax.random.uniform(jax.random.PRNGKey(2), (2, T, A), minval=-1, maxval=1)
    resets = jnp.zeros((2, T)).at[:, 0].set(1.0).at[:, 4].set(1.0)
    other = obs.at[:, :4].set(jax.random.normal(jax.random.PRNGKey(3), (2, 4, M)))
    run = jax.jit(lambda o, r: R.actor_actions(params["actor"], params["norm"], RCFG, o, mask, prev_a, r))
    a, b = run(obs, resets), run(other, resets)
    np.testing.assert_allclose(a[:, 4:], b[:, 4:], rtol=1e-5, atol=1e-6)     # history before the start is gone
    assert not np.allclose(a[:, :4], b[:, :4])
    no_reset = resets.at[:, 4].set(0.0)
    assert not np.allclose(run(obs, no_reset)[:, 4:], run(other, no_reset)[:, 4:])   # the reset mattered
    # The policy's single step carries the same computation as the scan (from a fresh carry).
    pol = R.policy(RCFG, A)
    step = jax.jit(pol.act)
    carry = pol.init_carry(params, 2)
    acts = []
    for t in range(4, T):
        act, carry = step(params, carry, obs[:, t], mask[:, t], prev_a[:, t], jax.random.PRNGKey(0))
        acts.append(act)
    np.testing.assert_allclose(jnp.stack(acts, 1), a[:, 4:], rtol=1e-5, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("layer_norm", [False, True])
def test_step_with_raw_rewards_equals_scan_with_scaled_rewards(layer_norm):
    """prev_reward=True: act gets the environment's raw r_{t-1} and scales it by
    norm["reward_scale"]; actor_actions (the training form) gets rewards already scaled. With a
    scale != 1 the two agree only if the scaling happens exactly once. With layer_norm (maze2d's
    IQL heads) every head holds a LayerNorm and both forms apply it."""
    cfg = R.RecurrentIQLConfig(**{**vars(RCFG), "prev_reward": True, "layer_norm": layer_norm})
    scale = 0.37
    state = R.init(jax.random.PRNGKey(0), cfg, M, A, reward_scale=scale)
    for net in (state.actor, state.critic, state.value):
        names = {str(getattr(k, "key", k)) for path, _ in jax.tree_util.tree_leaves_with_path(net.params)
                 for k in path}
        assert ("LayerNorm_0" in names) == layer_norm, names
    params = R.policy_params(state)
    T = 6
    obs = jax.random.normal(jax.random.PRNGKey(1), (2, T, M))
    mask = (jax.random.uniform(jax.random.PRNGKey(4), (2, T, M)) > 0.3).astype(jnp.float32)
    prev_a = jax.random.uniform(jax.random.PRNGKey(2), (2, T, A), minval=-1, maxval=1)
    raw_r = 5.0 * jax.random.normal(jax.random.PRNGKey(3), (2, T)).at[:, 0].set(0.0)
    resets = jnp.zeros((2, T)).at[:, 0].set(1.0)
    want = R.actor_actions(params["actor"], params["norm"], cfg, obs, mask, prev_a, resets, raw_r * scale)
    pol = R.policy(cfg, A)
    assert pol.uses_reward
    carry, acts = pol.init_carry(params, 2), []
    for t in range(T):
        a, carry = pol.act(params, carry, obs[:, t], mask[:, t], prev_a[:, t], None, prev_reward=raw_r[:, t])
        acts.append(a)
    np.testing.assert_allclose(jnp.stack(acts, 1), want, rtol=1e-5, atol=1e-6)
    unscaled = R.actor_actions(params["actor"], params["norm"], cfg, obs, mask, prev_a, resets, raw_r)
    assert not np.allclose(unscaled, want, atol=1e-4)          # the reward input matters


# ------------------------------------------------------------------------------------------
# Gaussian proxies: closed form


def _np_nll(mean, log_std, target, mask, valid):
    mean, log_std, target, mask, valid = map(np.asarray, (mean, log_std, target, mask, valid))
    nll = 0.5 * ((target - mean) / np.exp(log_std)) ** 2 + log_std + 0.5 * np.log(2 * np.pi)
    nll = nll.sum(-1).astype(np.float64)
    w = (mask == 0) & (valid[..., None] > 0)
    return nll[w].mean()


def test_gaussian_nll_equals_closed_form_on_masked_entries_only():
    ks = jax.random.split(jax.random.PRNGKey(0), 6)
    shape = (4, 5, M, 2)
    mean, target = jax.random.normal(ks[0], shape), jax.random.normal(ks[1], shape)
    log_std = jax.random.uniform(ks[2], shape, minval=-1, maxval=1)
    mask = (jax.random.uniform(ks[3], shape[:3]) > 0.5).astype(jnp.float32)
    valid = jnp.ones(shape[:2]).at[:, -2:].set(0.0)
    nll = jax.jit(lambda mu, ls: continuous.gaussian_nll(mu, ls, target, mask, valid)[0])
    loss = nll(mean, log_std)
    np.testing.assert_allclose(loss, _np_nll(mean, log_std, target, mask, valid), rtol=1e-5)
    noise = 5 * jax.random.normal(ks[4], shape)
    observed = mask[..., None] > 0
    moved = nll(jnp.where(observed, mean + noise, mean), jnp.where(observed, log_std + 1.0, log_std))
    np.testing.assert_allclose(moved, loss, rtol=1e-6)     # observed predictions change nothing
    assert abs(float(nll(jnp.where(observed, mean, mean + noise), log_std)) - float(loss)) > 1e-2


@pytest.mark.slow
def test_raw_proxy_loss_is_the_nll_of_standardised_masked_factors():
    data = _episodes(jax.random.PRNGKey(0), n_eps=8)
    enc = raw_proxy.encoder_from_data(data.observations)
    cfg = PCFG
    params = raw_proxy.proxy_init(jax.random.PRNGKey(1), cfg, M, A)
    w = _windows(data, T=8, B=4)
    mask = masks.sample_masks(jax.random.PRNGKey(2), 0, 0.5, 4, 8, M)
    loss, mean, log_std = jax.jit(lambda p: (
        raw_proxy.proxy_loss(p, cfg, enc, w, mask)[0],
        *raw_proxy.proxy_outputs(p, cfg, enc, w.observations, mask, w.prev_actions, w.starts)))(params)
    obs = np.asarray(data.observations, np.float64)
    target = ((np.asarray(w.observations) - obs.mean(0)) / obs.std(0))[..., None]
    np.testing.assert_allclose(loss, _np_nll(mean, log_std, target, mask, w.valid), rtol=1e-4)


def test_vae_kl_closed_form():
    mean = jax.random.normal(jax.random.PRNGKey(0), (5, M, 2))
    logvar = jax.random.normal(jax.random.PRNGKey(1), (5, M, 2))
    m, lv = np.asarray(mean, np.float64), np.asarray(logvar, np.float64)
    ref = 0.5 * np.sum(m**2 + np.exp(lv) - 1 - lv, axis=-1)
    np.testing.assert_allclose(continuous.kl_to_standard_normal(mean, logvar), ref, rtol=1e-5)
    np.testing.assert_allclose(continuous.kl_to_standard_normal(jnp.zeros(3), jnp.zeros(3)), 0.0)


def test_continuous_head_inputs_match_a_numpy_standardisation_of_the_posterior_means():
    """"standardized" = (μ − mean) / std per factor and latent dimension, mean/std over the
    training observations (numpy); "latents" = the flattened μ; "decoded" = the decoding."""
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(0), (200, M)) * 3.0 + 1.0)
    vae = continuous.init_from_data(jax.random.PRNGKey(1), VCFG, obs)
    mu = np.asarray(continuous.encode_mean(vae, VCFG, obs))                   # [N, M, D]
    # numpy: per (factor, dim) moments over the N training observations
    ref = ((mu - mu.mean(0)) / mu.std(0)).reshape(len(obs), -1)
    with pytest.raises(ValueError, match="rep_norm"):
        continuous.represent(vae, VCFG, obs)
    fitted = continuous.with_latent_stats(vae, VCFG, obs)
    got = np.asarray(continuous.represent(fitted, VCFG, obs))
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(got.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(got.std(0), 1.0, rtol=1e-3)
    latents = dataclasses.replace(VCFG, head_input="latents")
    np.testing.assert_allclose(np.asarray(continuous.represent(fitted, latents, obs)),
                               mu.reshape(len(obs), -1), rtol=1e-6)
    decoded = dataclasses.replace(VCFG, head_input="decoded")
    np.testing.assert_allclose(np.asarray(continuous.represent(fitted, decoded, obs)),
                               np.asarray(continuous.decode(fitted, VCFG, jnp.asarray(mu))), rtol=1e-5)
    assert continuous.head_dim(decoded, M) == M and continuous.head_dim(VCFG, M) == M * VCFG.latent_dim
    with pytest.raises(ValueError, match="head_input"):
        continuous.VAEConfig(head_input="codes")


# ------------------------------------------------------------------------------------------
# Continuous / raw: training


@pytest.mark.slow  # a training run; the losses and inputs are checked in closed form above
def test_vae_and_continuous_proxy_train():
    data = _episodes(jax.random.PRNGKey(0))
    vcfg = VCFG
    vstate = training.create(continuous.init_from_data(jax.random.PRNGKey(1), vcfg, data.observations),
                             continuous.optimizer(vcfg))
    vstate, vm = continuous.make_train(vcfg, data.observations)(vstate, jax.random.PRNGKey(2), 300)
    assert float(vm["vae/loss"][-30:].mean()) < 0.5 * float(vm["vae/loss"][:30].mean())
    assert float(vm["vae/recon_at_mean"][-30:].mean()) < 0.2      # the means keep the state
    vae = continuous.with_latent_stats(vstate.params, vcfg, data.observations)
    assert continuous.represent(vae, vcfg, data.observations[:7]).shape == (7, M * 2)

    pstate = training.create(continuous.proxy_init(jax.random.PRNGKey(3), PCFG, vae, vcfg, A),
                             proxy.optimizer(PCFG))
    sample = continuous.window_sampler(PCFG)
    run = continuous.make_proxy_train(PCFG, vae, vcfg, sample, dataset.make_episodes(data, PCFG.window))
    pstate, pm = run(pstate, jax.random.PRNGKey(4), 300)
    first, last = (float(pm["proxy/nll"][s].mean()) for s in (slice(0, 30), slice(-30, None)))
    assert last < first - 0.5, (first, last)
    assert float(pm["proxy/masked_mse"][-30:].mean()) < float(pm["proxy/masked_mse"][:30].mean())


@pytest.mark.slow  # a training run; the losses and inputs are checked in closed form above
def test_raw_proxy_trains_and_keeps_observed_values():
    data = _episodes(jax.random.PRNGKey(0))
    enc = raw_proxy.encoder_from_data(data.observations)
    state = training.create(raw_proxy.proxy_init(jax.random.PRNGKey(1), PCFG, M, A), proxy.optimizer(PCFG))
    sample = continuous.window_sampler(PCFG)
    state, m = raw_proxy.make_proxy_train(PCFG, enc, sample, dataset.make_episodes(data, PCFG.window))(
        state, jax.random.PRNGKey(2), 300)
    first, last = (float(m["proxy/masked_mse"][s].mean()) for s in (slice(0, 30), slice(-30, None)))
    assert last < 0.7 * first, (first, last)
    assert float(m["proxy/nll"][-30:].mean()) < float(m["proxy/nll"][:30].mean())
    w = _windows(_episodes(jax.random.PRNGKey(7)), T=8, B=8)
    mask = masks.sample_masks(jax.random.PRNGKey(3), 0, 0.5, 8, 8, M)
    pred = jax.jit(lambda p, o: raw_proxy.proxy_predict(p, PCFG, enc, o, mask, w.prev_actions, w.starts))(
        state.params, jnp.where(mask > 0, w.observations, jnp.nan))
    assert bool(jnp.all(jnp.isfinite(pred)))
    obs_entries = np.asarray(mask) > 0
    np.testing.assert_array_equal(np.asarray(pred)[obs_entries], np.asarray(w.observations)[obs_entries])


# ------------------------------------------------------------------------------------------
# Policies: NaN, shapes, the evaluator's rollout


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _iql_actor(key, cfg, obs_dim, act_dim):
    return iql.init(key, cfg, obs_dim, act_dim).actor.params


def _build_policies(M=M, A=A):
    """(name, policy, params) with random tiny networks for every baseline."""
    icfg, vcfg, pcfg, rcfg = ICFG, VCFG, PCFG, RCFG
    vae = continuous.init(jax.random.PRNGKey(0), vcfg, M)
    vae = continuous.with_latent_stats(vae, vcfg, jax.random.normal(jax.random.PRNGKey(6), (64, M)))
    enc = raw_proxy.encoder_params(jnp.ones(M), 2 * jnp.ones(M))
    return [
        ("iql_r", R.policy(rcfg, A), R.policy_params(R.init(jax.random.PRNGKey(1), rcfg, M, A))),
        ("continuous", continuous.policy(vcfg, pcfg, icfg),
         {"vae": vae, "proxy": continuous.proxy_init(jax.random.PRNGKey(2), pcfg, vae, vcfg, A),
          "actor": _iql_actor(jax.random.PRNGKey(3), icfg, M * 2, A)}),
        ("raw", raw_proxy.policy(pcfg, icfg),
         {"enc": enc, "proxy": raw_proxy.proxy_init(jax.random.PRNGKey(4), pcfg, M, A),
          "actor": _iql_actor(jax.random.PRNGKey(5), icfg, M, A)}),
    ]


_policies = functools.lru_cache(maxsize=None)(_build_policies)


@pytest.mark.parametrize("which", [0, 1, 2], ids=["iql_r", "continuous", "raw"])
@pytest.mark.slow
def test_policy_jitted_step_shapes_and_nan_never_reaches_the_action(which):
    name, pol, params = _policies()[which]
    B = 5
    obs = jax.random.normal(jax.random.PRNGKey(0), (B, M))
    mask = jnp.array([[1, 0, 1], [0, 0, 0], [1, 1, 1], [0, 1, 0], [1, 0, 0]], jnp.float32)
    prev_a = jnp.zeros((B, A))
    step = jax.jit(pol.act)
    carry = pol.init_carry(params, B)
    a_nan, c_nan = step(params, carry, jnp.where(mask > 0, obs, jnp.nan), mask, prev_a, jax.random.PRNGKey(0))
    a_big, c_big = step(params, carry, jnp.where(mask > 0, obs, 1e6), mask, prev_a, jax.random.PRNGKey(0))
    assert a_nan.shape == (B, A) and jax.tree.map(jnp.shape, c_nan) == jax.tree.map(jnp.shape, carry)
    assert bool(jnp.all(jnp.isfinite(a_nan))) and bool(jnp.all(jnp.abs(a_nan) <= 1.0))
    np.testing.assert_array_equal(a_nan, a_big)       # nothing in a masked slot is read
    for x, y in zip(jax.tree.leaves(c_nan), jax.tree.leaves(c_big)):
        np.testing.assert_array_equal(x, y)
    # ... but observed values are.
    a_obs, _ = step(params, carry, obs + 1.0, mask, prev_a, jax.random.PRNGKey(0))
    assert not np.allclose(a_obs[0], a_nan[0])
    assert R.policy(R.RecurrentIQLConfig(**vars(RCFG)), A) is _policies()[0][1]   # memoised


class _ToyState(NamedTuple):
    obs: jax.Array
    reward: jax.Array
    done: jax.Array


class _ToyEnv:
    """Linear toy dynamics with the brax Env surface the evaluator's rollout uses."""

    action_size = A

    def reset(self, key):
        return _ToyState(jax.random.normal(key, (M,)), jnp.zeros(()), jnp.zeros(()))

    def step(self, state, action):
        obs = 0.9 * state.obs + 0.1 * jnp.concatenate([action, action[:1]])
        return _ToyState(obs, -jnp.sum(obs**2), (jnp.abs(obs[0]) > 3.0).astype(jnp.float32))


def test_policies_run_through_the_evaluators_rollout_with_nan_in_masked_slots():
    B, T = 4, 6
    mk = masks.sample_masks(jax.random.PRNGKey(0), 0, 0.5, B, T, M)
    keys = jax.random.split(jax.random.PRNGKey(1), B)
    for name, pol, params in _policies():
        run = jax.jit(lambda p, m, v: evaluate.rollout(_ToyEnv(), pol, p, keys, keys, m, masked_value=v))
        ret, length, bad = run(params, mk, jnp.nan)
        ret0, _, _ = run(params, mk, 0.0)
        assert ret.shape == (B,) and bool(jnp.all(jnp.isfinite(ret))) and not bool(jnp.any(bad)), name
        np.testing.assert_array_equal(ret, ret0)
        assert int(length.min()) >= 1


def test_policies_save_and_load_through_policy_io(tmp_path):
    from order_jax import baselines

    for kind, builder in baselines.policy_kinds().items():
        policy_io.register_kind(kind, builder)
    cfg_dict = policy_io.config_dict
    configs = {"iql_r": {"iql_r": cfg_dict(RCFG)},
               "continuous": {"vae": cfg_dict(VCFG), "proxy": cfg_dict(PCFG), "iql": cfg_dict(ICFG)},
               "raw": {"proxy": cfg_dict(PCFG), "iql": cfg_dict(ICFG)}}
    kinds = {"iql_r": "iql_r", "continuous": "continuous", "raw": "raw_proxy"}
    M_h, A_h = 11, 3                                   # save_policy checks the env's sizes (hopper)
    meta = {"env": "hopper", "obs_dim": M_h, "act_dim": A_h}
    # Random values of the right shapes, without compiling the inits for these sizes.
    shapes = jax.eval_shape(lambda: [p for _, _, p in _build_policies(M_h, A_h)])
    rng = np.random.default_rng(0)
    all_params = jax.tree.map(lambda s: jnp.asarray(rng.standard_normal(s.shape), s.dtype), shapes)
    expected = {"iql_r": R.policy(RCFG, A_h), "continuous": continuous.policy(VCFG, PCFG, ICFG),
                "raw": raw_proxy.policy(PCFG, ICFG)}
    for (name, _, _), params in zip(_policies(), all_params):
        pol = expected[name]
        policy_io.save_policy(tmp_path, name, kinds[name], params, {**meta, "configs": configs[name]})
        loaded, loaded_params, spec = policy_io.load_policies(tmp_path, [name])[name]
        assert loaded is pol and spec["kind"] == kinds[name]       # same configs, same functions
        for x, y in zip(jax.tree.leaves(loaded_params), jax.tree.leaves(params)):
            np.testing.assert_array_equal(x, y)
    # r_{t-1} as an input: one more input column, and the evaluator is asked for the reward.
    rcfg = R.RecurrentIQLConfig(**{**vars(RCFG), "prev_reward": True})
    params_r = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(
        lambda: R.policy_params(R.init(jax.random.PRNGKey(0), rcfg, M_h, A_h))))
    policy_io.save_policy(tmp_path, "with_r", "iql_r", params_r, {**meta, "configs": {"iql_r": cfg_dict(rcfg)}})
    loaded, _, _ = policy_io.load_policies(tmp_path, ["with_r"])["with_r"]
    assert loaded.uses_reward and not expected["iql_r"].uses_reward
    with pytest.raises(policy_io.PolicyFileError, match="params do not fit"):   # 1 column short
        policy_io.save_policy(tmp_path, "bad", "iql_r", all_params[0], {**meta, "configs": {"iql_r": cfg_dict(rcfg)}})

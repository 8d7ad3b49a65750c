"""Proxy encoder: the scanned GRU, the masked cross-entropy, and learning a masked factor."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import masks, proxy, training, vq
from order_jax.nets import gru_scan


@pytest.mark.slow
def test_scanned_gru_equals_python_loop_with_resets():
    cell = nn.GRUCell(features=5)
    params = cell.init(jax.random.PRNGKey(0), jnp.zeros((2, 5)), jnp.zeros((2, 3)))
    xs = jax.random.normal(jax.random.PRNGKey(1), (2, 7, 3))
    resets = jnp.zeros((2, 7)).at[1, 4].set(1.0)
    h0 = jax.random.normal(jax.random.PRNGKey(2), (2, 5))
    h_final, ys = gru_scan(cell, params, h0, xs, resets)
    h, ref = h0, []
    for t in range(7):
        h = jnp.where(resets[:, t, None] > 0, 0.0, h)
        h, y = cell.apply(params, h, xs[:, t])
        ref.append(y)
    np.testing.assert_allclose(ys, jnp.stack(ref, 1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(h_final, h, rtol=1e-5, atol=1e-6)
    _, ys_no_reset = gru_scan(cell, params, h0, xs)
    assert not np.allclose(ys_no_reset[1, 4:], ys[1, 4:])   # the reset mattered


@pytest.mark.slow
def test_cross_entropy_ignores_observed_factors():
    key = jax.random.PRNGKey(0)
    logits = jax.random.normal(key, (3, 4, 5, 6))
    target = jax.random.randint(jax.random.PRNGKey(1), (3, 4, 5), 0, 6)
    mask = (jax.random.uniform(jax.random.PRNGKey(2), (3, 4, 5)) > 0.5).astype(jnp.float32)
    base, _ = proxy.masked_cross_entropy(logits, target, mask)
    noise = 10 * jax.random.normal(jax.random.PRNGKey(3), logits.shape)
    at_observed = jnp.where(mask[..., None] > 0, logits + noise, logits)
    at_masked = jnp.where(mask[..., None] > 0, logits, logits + noise)
    np.testing.assert_allclose(proxy.masked_cross_entropy(at_observed, target, mask)[0], base, rtol=1e-6)
    assert abs(float(proxy.masked_cross_entropy(at_masked, target, mask)[0]) - float(base)) > 1e-2
    # Averaged over masked entries only: all-masked with uniform logits gives log K.
    uniform = jnp.zeros_like(logits)
    np.testing.assert_allclose(proxy.masked_cross_entropy(uniform, target, mask)[0], np.log(6), rtol=1e-6)


def _sequences(key, B, T):
    """Factor 0: random level each step; factor 1: factor 0 one step earlier; factor 2: −factor 0."""
    levels = jnp.array([-1.5, -0.5, 0.5, 1.5])
    x = levels[jax.random.randint(key, (B, T + 1), 0, 4)]
    obs = jnp.stack([x[:, 1:], x[:, :-1], -x[:, 1:]], axis=-1)
    return obs


def _setup():
    vq_cfg = vq.VQConfig(num_codes=8, code_dim=2, enc_hidden=(16,), dec_hidden=(16,))
    obs = _sequences(jax.random.PRNGKey(0), 256, 16)
    vq_params = vq.init_from_data(jax.random.PRNGKey(1), vq_cfg, obs.reshape(-1, 3))
    return vq_cfg, vq_params, obs


@pytest.mark.parametrize("standardize", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_proxy_learns_masked_factor_from_observed_and_previous_step(standardize):
    vq_cfg, vq_params, obs = _setup()
    codes = vq.encode_indices(vq_params, vq_cfg, obs)
    # The frozen Φ separates the four levels of every factor.
    for i in range(3):
        assert len(np.unique(np.asarray(codes[..., i]))) == 4
    cfg = proxy.ProxyConfig(hidden=64, embed=(64,), head=(64,), lr=3e-3, batch_size=32, window=16,
                            standardize_codes=standardize)
    zeros = jnp.zeros(obs.shape[:2] + (1,))

    def sample(key, _):
        i = jax.random.randint(key, (cfg.batch_size,), 0, obs.shape[0])
        return {"observations": obs[i], "prev_actions": zeros[i],
                "valid": jnp.ones(obs.shape[:2])[i], "starts": jnp.zeros(obs.shape[:2]).at[:, 0].set(1)[i]}

    state = training.create(proxy.init(jax.random.PRNGKey(2), cfg, 3, 8, 2, 1), proxy.optimizer(cfg))
    state, metrics = proxy.make_train(cfg, vq_params, vq_cfg, sample)(state, jax.random.PRNGKey(3), 800)
    assert float(metrics["proxy/loss"][-50:].mean()) < float(metrics["proxy/loss"][:50].mean())

    test_obs = _sequences(jax.random.PRNGKey(9), 64, 16)
    mask = jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0]), test_obs.shape)
    lg = proxy.logits(state.params, cfg, vq_params, vq_cfg, test_obs, mask, jnp.zeros(test_obs.shape[:2] + (1,)))
    pred = proxy.predict_indices(lg, proxy.true_indices(vq_params, vq_cfg, test_obs, mask), mask)
    true = vq.encode_indices(vq_params, vq_cfg, test_obs)
    acc_prev = float(jnp.mean(pred[:, 1:, 1] == true[:, 1:, 1]))   # needs memory of the last step
    acc_now = float(jnp.mean(pred[:, :, 2] == true[:, :, 2]))      # a function of the observed factor
    assert acc_prev > 0.8 and acc_now > 0.8, (acc_prev, acc_now)    # chance is 1/4
    np.testing.assert_array_equal(pred[..., 0], true[..., 0])        # observed keep their code

    # The single-step form carries the same computation as the scan.
    carry = proxy.init_carry(cfg, 64)
    step = jax.jit(lambda c, o, m: proxy.step(state.params, cfg, vq_params, vq_cfg, c, o, m, jnp.zeros((64, 1))))
    stepped = []
    for t in range(16):
        idx, carry = step(carry, test_obs[:, t], mask[:, t])
        stepped.append(idx)
    np.testing.assert_array_equal(jnp.stack(stepped, 1), pred)


@pytest.mark.slow
def test_nan_in_masked_slots_does_not_reach_the_prediction():
    vq_cfg, vq_params, obs = _setup()
    cfg = proxy.ProxyConfig(hidden=8, embed=(8,), head=(8,))
    params = proxy.init(jax.random.PRNGKey(0), cfg, 3, 8, 2, 1)
    mask = masks.sample_masks(jax.random.PRNGKey(1), 0, 0.5, 4, 16, 3)
    poisoned = jnp.where(mask > 0, obs[:4], jnp.nan)
    zeros = jnp.where(mask > 0, obs[:4], 0.0)
    a = proxy.logits(params, cfg, vq_params, vq_cfg, poisoned, mask, jnp.zeros((4, 16, 1)))
    b = proxy.logits(params, cfg, vq_params, vq_cfg, zeros, mask, jnp.zeros((4, 16, 1)))
    assert bool(jnp.all(jnp.isfinite(a)))
    np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_eta_zero_prediction_equals_true_codes():
    vq_cfg, vq_params, obs = _setup()
    cfg = proxy.ProxyConfig(hidden=8, embed=(8,), head=(8,))
    params = proxy.init(jax.random.PRNGKey(0), cfg, 3, 8, 2, 1)
    idx, _ = proxy.step(params, cfg, vq_params, vq_cfg, proxy.init_carry(cfg, 5), obs[:5, 0], jnp.ones((5, 3)), jnp.zeros((5, 1)))
    np.testing.assert_array_equal(idx, vq.encode_indices(vq_params, vq_cfg, obs[:5, 0]))


def test_precomputed_codes_give_the_same_loss_and_gradient():
    vq_cfg, vq_params, obs = _setup()
    cfg = proxy.ProxyConfig(hidden=8, embed=(8,), head=(8,))
    params = proxy.init(jax.random.PRNGKey(0), cfg, 3, 8, 2, 1)
    windows = {"observations": obs[:4], "prev_actions": jnp.zeros((4, 16, 1)),
               "valid": jnp.ones((4, 16)), "starts": jnp.zeros((4, 16)).at[:, 0].set(1)}
    mask = masks.sample_masks(jax.random.PRNGKey(1), 0, 0.5, 4, 16, 3)
    codes = vq.encode_indices(vq_params, vq_cfg, obs[:4])
    f = jax.jit(jax.value_and_grad(lambda p, c: proxy.loss(p, cfg, vq_params, vq_cfg, windows, mask, c)[0]))
    (l1, g1), (l2, g2) = f(params, None), f(params, codes)
    np.testing.assert_allclose(l1, l2, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g2)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_standardized_inputs_do_not_see_where_the_codebook_drifted():
    """With standardize_codes the proxy's inputs are the same for a codebook moved by any
    per-factor offset and scale; with raw code vectors they are not."""
    vq_cfg, vq_params, obs = _setup()
    drifted = {**vq_params, "codebook": vq_params["codebook"] * 7.0 + jnp.array([[[40.0, -90.0]], [[3.0, 5.0]], [[0.0, 60.0]]])}
    idx = vq.encode_indices(vq_params, vq_cfg, obs[:4])
    mask = masks.sample_masks(jax.random.PRNGKey(1), 0, 0.5, 4, 16, 3)
    prev = jnp.zeros((4, 16, 1))
    for standardize in (True, False):
        cfg = proxy.ProxyConfig(hidden=8, embed=(8,), head=(8,), standardize_codes=standardize)
        params = proxy.init(jax.random.PRNGKey(0), cfg, 3, 8, 2, 1)
        a, b = (proxy.inputs_from_indices(params, cfg, p, idx, mask, prev) for p in (vq_params, drifted))
        if standardize:
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
            observed = np.asarray(a[..., :6]).reshape(4, 16, 3, 2)[np.asarray(mask) > 0]
            assert np.abs(observed).max() < 10.0
        else:
            assert float(jnp.abs(a - b).max()) > 1.0


def test_sampled_codes_follow_the_heads_categorical_and_are_keyed():
    p = np.array([0.6, 0.25, 0.1, 0.05])
    n = 4000
    logits = jnp.broadcast_to(jnp.log(jnp.asarray(p)), (n, 2, 4))          # [B, M, K]
    true = jnp.full((n, 2), 3, jnp.int32)
    mask = jnp.broadcast_to(jnp.array([1.0, 0.0]), (n, 2))                # factor 0 observed
    keys = jax.random.split(jax.random.PRNGKey(0), n)
    idx = np.asarray(proxy.sample_indices(keys, logits, true, mask))
    assert (idx[:, 0] == 3).all()                                           # observed keep their code
    freq = np.bincount(idx[:, 1], minlength=4) / n
    np.testing.assert_allclose(freq, p, atol=0.03)                          # binomial s.e. <= 0.008
    # A row's draw depends on its own key only, not on which rows share the batch.
    np.testing.assert_array_equal(proxy.sample_indices(keys[7:9], logits[7:9], true[7:9], mask[7:9]), idx[7:9])


@pytest.mark.slow
def test_step_executes_as_configured():
    vq_cfg, vq_params, obs = _setup()
    cfg = proxy.ProxyConfig(hidden=8, embed=(8,), head=(8,))
    params = proxy.init(jax.random.PRNGKey(0), cfg, 3, 8, 2, 1)
    o, m = obs[:, 0], jnp.broadcast_to(jnp.array([1.0, 0.0, 0.0]), (256, 3))
    carry, prev = proxy.init_carry(cfg, 256), jnp.zeros((256, 1))
    keys = jax.random.split(jax.random.PRNGKey(5), 256)
    lg, _ = proxy.step_logits(params, cfg, vq_params, vq_cfg, carry, o, m, prev)
    argmax = proxy.predict_indices(lg, vq.encode_indices(vq_params, vq_cfg, o), m)
    sampled, _ = proxy.step(params, cfg, vq_params, vq_cfg, carry, o, m, prev, keys)
    hard = proxy.ProxyConfig(hidden=8, embed=(8,), head=(8,), execution="argmax")
    np.testing.assert_array_equal(proxy.step(params, hard, vq_params, vq_cfg, carry, o, m, prev, keys)[0], argmax)
    np.testing.assert_array_equal(sampled, proxy.sample_indices(keys, lg, argmax, m))
    assert bool(jnp.any(sampled != argmax))
    with pytest.raises(ValueError, match="execution"):
        proxy.ProxyConfig(execution="mode")
    with pytest.raises(ValueError, match="sequences"):
        proxy.ProxyConfig(sequences="chunks")


def test_accuracy_by_position_matches_a_loop():
    rng = np.random.default_rng(0)
    lg = rng.normal(size=(3, 10, 2, 4)).astype(np.float32)
    target = rng.integers(0, 4, size=(3, 10, 2))
    mask = (rng.uniform(size=(3, 10, 2)) > 0.5).astype(np.float32)
    valid = np.ones((3, 10), np.float32)
    valid[2, 7:] = 0
    c, n = proxy.accuracy_by_position(jnp.asarray(lg), jnp.asarray(target), jnp.asarray(mask), jnp.asarray(valid), (0, 3, 10))
    want_c, want_n = np.zeros(2), np.zeros(2)
    for b in range(3):
        for t in range(10):
            for i in range(2):
                if mask[b, t, i] == 0 and valid[b, t]:
                    j = 0 if t < 3 else 1
                    want_n[j] += 1
                    want_c[j] += lg[b, t, i].argmax() == target[b, t, i]
    np.testing.assert_array_equal(c, want_c)
    np.testing.assert_array_equal(n, want_n)


def _episodes_data(lengths=(9, 5, 14), M=3, A=1):
    from order_jax.data import dataset as ds

    n = sum(lengths)
    obs = _sequences(jax.random.PRNGKey(3), 1, n)[0]
    ends = np.zeros(n, np.float32)
    ends[np.cumsum(lengths) - 1] = 1
    acts = jax.random.uniform(jax.random.PRNGKey(4), (n, A), minval=-1, maxval=1)
    return ds.Transitions(obs, acts, jnp.zeros(n), obs, jnp.zeros(n), jnp.asarray(ends))


@pytest.mark.slow
def test_episode_sequences_start_at_episode_starts():
    cfg = proxy.ProxyConfig(hidden=8, embed=(8,), head=(8,), batch_size=64)
    data = _episodes_data()
    episodes = proxy.sequence_index(cfg, data)
    np.testing.assert_array_equal(episodes.window_starts, [0, 9, 14])
    stream = proxy.draw_episodes(jax.random.PRNGKey(0), cfg, episodes, 64, 3)
    assert set(np.asarray(stream["row"]).tolist()) == {0, 9, 14}
    assert float(jnp.abs(stream["carry"]).max()) == 0.0
    eta = np.asarray(stream["eta"])
    assert ((eta >= 0.1) & (eta <= 0.9)).all() and 0 < np.asarray(stream["scenario"]).mean() < 1
    masks_ = np.asarray(proxy.stream_masks(jax.random.PRNGKey(1), stream, 6, 3))
    red = np.asarray(stream["scenario"]) == masks.REDUCTION
    np.testing.assert_array_equal(masks_[red], np.broadcast_to(np.asarray(stream["keep"])[red][:, None], (red.sum(), 6, 3)))
    assert (masks_[~red].std(1) > 0).any()                    # dynamic rows vary over time
    windows_cfg = proxy.ProxyConfig(hidden=8, embed=(8,), head=(8,), sequences="windows")
    assert len(proxy.sequence_index(windows_cfg, data).window_starts) == 28


@pytest.mark.slow
def test_stream_carry_is_the_policys_carry_from_the_episode_start():
    """With the parameters frozen (lr = 0), the carry the stream stores after any number of
    updates equals the one the acting form (proxy.step) reaches from the episode's first step
    at that row's position; rows that ran past their episode restart one from a zero carry."""
    vq_cfg, vq_params, _ = _setup()
    cfg = proxy.ProxyConfig(hidden=8, embed=(8,), head=(8,), lr=0.0, batch_size=6, window=4, eta_range=(0.0, 0.0))
    data = _episodes_data()
    episodes = proxy.sequence_index(cfg, data)
    params = proxy.init(jax.random.PRNGKey(0), cfg, 3, 8, 2, 1)
    state = proxy.create_state(jax.random.PRNGKey(1), params, cfg, episodes, 3)
    train = proxy.make_stream_train(cfg, vq_params, vq_cfg, episodes)
    first = np.repeat([0, 9, 14], [9, 5, 14])
    positions = set()
    for k in range(5):
        state, metrics = train(state, jax.random.PRNGKey(10 + k), 1)
        rows = np.asarray(state.stream["row"])
        for b, r in enumerate(rows):
            carry = proxy.init_carry(cfg, 1)
            for t in range(first[r], r):
                prev = data.actions[t - 1][None] if t > first[r] else jnp.zeros((1, 1))
                _, carry = proxy.step(params, cfg, vq_params, vq_cfg, carry, data.observations[t][None],
                                      jnp.ones((1, 3)), prev)
            np.testing.assert_allclose(state.stream["carry"][b], carry[0], rtol=1e-5, atol=1e-6)
            positions.add(int(r - first[r]))
    assert {0, 4, 8} <= positions and max(positions) >= 12     # restarted rows and deep ones

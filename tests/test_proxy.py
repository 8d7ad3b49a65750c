"""Proxy encoder: the scanned GRU, the masked cross-entropy, and learning a masked factor."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import masks, proxy, training, vq
from order_jax.nets import gru_scan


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


@pytest.mark.parametrize("standardize", [False, True])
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

"""Every preset's ORDER policy reads the paper's z: the per-factor code vectors, standardised
per factor by their own codebook. Checked on the preset's own configs, against numpy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import config, iql, policies, proxy, vq

M, A, B = 11, 3, 5


def _np_standardized(codebook, idx):
    cb = np.asarray(codebook, np.float64)                       # [M, K, D]
    idx = np.asarray(idx)                                       # [B, M]
    return np.stack([(cb[i, idx[:, i]] - cb[i].mean(0)) / cb[i].std(0) for i in range(cb.shape[0])], 1)


@pytest.fixture(scope="module", params=config.PRESETS)
def built(request):
    """(preset cfg, ORDER params) with a codebook drifted far from the origin, as long VQ
    training leaves it (the paper preset's hopper run: offsets ≈ 13, |e| up to 94)."""
    cfg = config.preset(request.param)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(0), 3)
    vq_params = vq.init(k1, cfg.vq, M)
    vq_params = {**vq_params, "codebook": vq_params["codebook"] * 5.0 + 13.0 * jnp.arange(M)[:, None, None] / M}
    params = {"vq": vq_params,
              "proxy": proxy.init(k2, cfg.proxy, M, cfg.vq.num_codes, cfg.vq.code_dim, A),
              "actor": iql.init(k3, cfg.head, vq.head_dim(cfg.vq, M), A).actor.params}
    return cfg, params


def test_every_preset_follows_the_paper(built):
    cfg, _ = built
    assert cfg.vq.head_input == "standardized" and cfg.vq.recon == "sum"
    assert cfg.proxy.sequences == "episode" and cfg.proxy.execution == "sample"
    assert vq.head_dim(cfg.vq, M) == M * cfg.vq.code_dim


@pytest.mark.slow
def test_head_training_input_is_the_standardised_codes(built):
    """What the head phase trains on (pipeline: vq.represent of the dataset's states)."""
    cfg, params = built
    obs = jax.random.normal(jax.random.PRNGKey(1), (B, M)) * 2.0
    idx = vq.encode_indices(params["vq"], cfg.vq, obs)
    want = _np_standardized(params["vq"]["codebook"], idx).reshape(B, -1)
    np.testing.assert_allclose(vq.represent(params["vq"], cfg.vq, obs), want, rtol=1e-4, atol=1e-4)
    assert np.abs(want).max() < 10.0 < float(jnp.abs(params["vq"]["codebook"]).max())


@pytest.mark.slow
def test_order_policy_feeds_the_head_the_standardised_codes(built):
    """ORDER's deployed policy: on a full mask its action is the head's action on the numpy
    standardised codes of Φ(s); with factors masked, every factor's slice of the head's input
    is one of that factor's standardised codes, and observed factors keep their own."""
    cfg, params = built
    pol = policies.order_policy(cfg.vq, cfg.proxy, cfg.head)
    obs = jax.random.normal(jax.random.PRNGKey(2), (B, M)) * 2.0
    keys = jax.random.split(jax.random.PRNGKey(3), B)
    prev = jnp.zeros((B, A))
    idx = vq.encode_indices(params["vq"], cfg.vq, obs)
    z_np = _np_standardized(params["vq"]["codebook"], idx).reshape(B, -1).astype(np.float32)
    a, _ = pol.act(params, pol.init_carry(params, B), obs, jnp.ones((B, M)), prev, keys)
    np.testing.assert_allclose(a, iql.act(cfg.head, params["actor"], jnp.asarray(z_np)), rtol=1e-4, atol=1e-5)
    # Masked factors: the proxy's code, standardised the same way.
    mask = jnp.ones((B, M)).at[:, ::2].set(0.0)
    z, _ = proxy.represent(params["proxy"], cfg.proxy, params["vq"], cfg.vq, pol.init_carry(params, B),
                           jnp.where(mask > 0, obs, 0.0), mask, prev, keys)
    z = np.asarray(z).reshape(B, M, -1)
    every = _np_standardized(params["vq"]["codebook"],
                             np.broadcast_to(np.arange(cfg.vq.num_codes)[:, None], (cfg.vq.num_codes, M)))
    for b in range(B):
        for i in range(M):
            d = np.abs(every[:, i] - z[b, i]).max(-1)
            assert d.min() < 1e-4
            if mask[b, i] > 0:
                np.testing.assert_allclose(z[b, i], z_np.reshape(B, M, -1)[b, i], rtol=1e-4, atol=1e-4)


def test_proxy_reads_codes_as_the_preset_says(built):
    """paper: the proxy's observed-factor inputs are the standardised codes; quick/tiny: the
    raw code vectors. Masked factors read the mask token either way."""
    cfg, params = built
    obs = jax.random.normal(jax.random.PRNGKey(4), (B, M))
    mask = jnp.ones((B, M)).at[:, 1].set(0.0)
    idx = vq.encode_indices(params["vq"], cfg.vq, obs)
    x = np.asarray(proxy.inputs_from_indices(params["proxy"], cfg.proxy, params["vq"], idx, mask,
                                             jnp.zeros((B, A))))[:, :M * cfg.vq.code_dim].reshape(B, M, -1)
    if cfg.proxy.standardize_codes:
        want = _np_standardized(params["vq"]["codebook"], idx)
    else:
        want = np.asarray(params["vq"]["codebook"])[np.arange(M), np.asarray(idx)]
    np.testing.assert_allclose(x[:, 0], want[:, 0], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(x[:, 1], np.broadcast_to(params["proxy"]["mask_token"], (B, cfg.vq.code_dim)))
    assert cfg.proxy.standardize_codes == (cfg.preset == "paper")

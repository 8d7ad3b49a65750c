"""Per-factor VQ-VAE: quantisation, straight-through gradients, loss terms, training."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import training, vq


def test_quantize_matches_bruteforce_numpy():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(7, 5, 3)).astype(np.float32)
    cb = rng.normal(size=(11, 3)).astype(np.float32)
    z_q, idx = vq.quantize(jnp.asarray(z), jnp.asarray(cb))
    ref = np.array([[np.argmin([np.sum((v - c) ** 2) for c in cb]) for v in row] for row in z])
    np.testing.assert_array_equal(np.asarray(idx), ref)
    np.testing.assert_allclose(np.asarray(z_q), cb[ref], rtol=1e-6, atol=1e-6)


def test_straight_through_gradient_is_identity():
    key = jax.random.PRNGKey(1)
    z_e = jax.random.normal(key, (6, 2))
    cb = jax.random.normal(jax.random.PRNGKey(2), (5, 2))
    w = jnp.arange(12.0).reshape(6, 2)

    def f(z):
        return jnp.sum(w * z**2)

    g_through = jax.grad(lambda z: f(vq.quantize(z, cb)[0]))(z_e)
    code = cb[vq.quantize(z_e, cb)[1]]
    np.testing.assert_allclose(g_through, jax.grad(f)(code), rtol=1e-6)
    assert not np.allclose(g_through, jax.grad(f)(z_e))  # the gradient is taken at the code


def _small():
    cfg = vq.VQConfig(num_codes=6, code_dim=2, enc_hidden=(8,), dec_hidden=(16,))
    obs = jax.random.normal(jax.random.PRNGKey(3), (64, 4))
    return cfg, vq.init(jax.random.PRNGKey(4), cfg, 4), obs


def _norm(tree):
    return float(sum(jnp.sum(jnp.abs(x)) for x in jax.tree.leaves(tree)))


@pytest.mark.slow
def test_codebook_term_moves_only_codebook_and_commitment_only_encoder():
    cfg, params, obs = _small()
    g_cb = jax.grad(lambda p: vq.loss_terms(p, cfg, obs)[1])(params)
    g_commit = jax.grad(lambda p: vq.loss_terms(p, cfg, obs)[2])(params)
    assert _norm(g_cb["codebook"]) > 0 and _norm(g_cb["enc"]) == 0 and _norm(g_cb["dec"]) == 0
    assert _norm(g_commit["enc"]) > 0 and _norm(g_commit["codebook"]) == 0 and _norm(g_commit["dec"]) == 0
    g_recon = jax.grad(lambda p: vq.loss_terms(p, cfg, obs)[0])(params)
    # Reconstruction reaches the encoder only through the straight-through estimator.
    assert _norm(g_recon["enc"]) > 0 and _norm(g_recon["dec"]) > 0 and _norm(g_recon["codebook"]) == 0
    assert _norm(g_recon["norm"]) == 0 and _norm(g_recon["usage"]) == 0


@pytest.mark.slow
def test_vqvae_learns_low_dim_data_with_most_codes_used():
    key = jax.random.PRNGKey(0)
    u = jax.random.uniform(key, (4096, 2), minval=-1, maxval=1)
    obs = jnp.concatenate([u, jnp.sin(3 * u[:, :1]), u[:, 1:] ** 2 * 2.0], axis=1) * jnp.array([1.0, 5.0, 0.3, 2.0])
    cfg = vq.VQConfig(num_codes=16, code_dim=2, enc_hidden=(32,), dec_hidden=(64, 64), batch_size=256, lr=3e-3)
    params = vq.init_from_data(jax.random.PRNGKey(1), cfg, obs)
    state = training.create(params, vq.optimizer(cfg))
    state, metrics = vq.make_train(cfg, obs)(state, jax.random.PRNGKey(2), 600)
    _, m = vq.loss(state.params, cfg, obs)
    # Data are standardised, so the per-factor variance is 1.
    assert float(m["vq/recon"]) < 0.05, m
    assert float(m["vq/dead_codes"]) < 0.25, m
    assert float(m["vq/perplexity"]) > 8.0, m
    assert float(metrics["vq/loss"][-1]) < float(metrics["vq/loss"][0])
    # Decoding the codes gives back the state in original units.
    err = jnp.mean((vq.decode(state.params, cfg, vq.lookup(state.params, vq.encode_indices(state.params, cfg, obs))) - obs) ** 2, axis=0)
    assert bool(jnp.all(err < 0.05 * jnp.var(obs, axis=0))), err


@pytest.mark.slow
def test_kmeans_init_uses_every_code_on_spread_data():
    cfg = vq.VQConfig(num_codes=8, code_dim=2, enc_hidden=(16,), dec_hidden=(16,))
    obs = jax.random.uniform(jax.random.PRNGKey(5), (2048, 3))
    params = vq.init_from_data(jax.random.PRNGKey(6), cfg, obs)
    _, m = vq.loss(params, cfg, obs)
    rand = vq.init(jax.random.PRNGKey(6), cfg, 3, obs.mean(0), obs.std(0))
    _, m_rand = vq.loss(rand, cfg, obs)
    assert float(m["vq/dead_codes"]) <= 0.125
    assert float(m["vq/perplexity"]) > float(m_rand["vq/perplexity"])


def _np_lloyd(z, centers, iters):
    """Plain Lloyd iterations in float64; a code left without points keeps its place."""
    z, c = np.asarray(z, np.float64), np.array(centers, np.float64)
    for _ in range(iters):
        assign = np.argmin(((z[:, None, :] - c[None]) ** 2).sum(-1), axis=1)
        for k in range(len(c)):
            if np.any(assign == k):
                c[k] = z[assign == k].mean(0)
    return c


def test_kmeans_codebook_equals_a_numpy_lloyd_loop():
    """From the same starting points (0 iterations returns them), vq.kmeans_codebook's Lloyd
    steps land where a numpy loop does, on clustered data with more codes than clusters."""
    key = jax.random.PRNGKey(12)
    centres = np.array([[-3.0, 0.0], [2.0, 2.0], [2.5, -2.0]])
    z = np.concatenate([c + 0.4 * np.random.default_rng(i).normal(size=(60, 2))
                        for i, c in enumerate(centres)]).astype(np.float32)
    start = np.asarray(vq.kmeans_codebook(key, jnp.asarray(z), 5, 0))
    assert len({tuple(np.round(c, 3)) for c in start}) == 5                  # distinct points
    for iters in (1, 3, 12):
        got = np.asarray(vq.kmeans_codebook(key, jnp.asarray(z), 5, iters))
        np.testing.assert_allclose(got, _np_lloyd(z, start, iters), rtol=1e-4, atol=1e-4)
    # at convergence every true cluster centre has a code near it
    near = np.min(np.linalg.norm(got[:, None] - centres[None], axis=-1), axis=0)
    assert np.all(near < 0.5), near


def test_lookup_and_represent_shapes():
    cfg, params, obs = _small()
    idx = vq.encode_indices(params, cfg, obs)
    assert idx.shape == (64, 4) and idx.dtype == jnp.int32
    z = vq.lookup(params, idx)
    assert z.shape == (64, 4, 2)
    np.testing.assert_allclose(z[:, 2], params["codebook"][2][idx[:, 2]])
    assert vq.represent(params, cfg, obs).shape == (64, 8)


@pytest.mark.slow  # two 600-update trainings
def test_dead_code_restart_keeps_codes_alive():
    obs = jax.random.normal(jax.random.PRNGKey(0), (8000, 5)) * jnp.arange(1.0, 6.0)
    result = {}
    for restart in (False, True):
        cfg = vq.VQConfig(num_codes=24, code_dim=2, enc_hidden=(16,), dec_hidden=(32,), batch_size=256,
                          restart_dead=restart)
        state = training.create(vq.init_from_data(jax.random.PRNGKey(1), cfg, obs), vq.optimizer(cfg))
        state, metrics = vq.make_train(cfg, obs)(state, jax.random.PRNGKey(2), 600)
        result[restart] = vq.loss(state.params, cfg, obs)[1]
        assert ("vq/restarted" in metrics) == restart
    assert float(result[True]["vq/dead_codes"]) < 0.1
    assert float(result[True]["vq/dead_codes"]) < float(result[False]["vq/dead_codes"])
    assert float(result[True]["vq/perplexity"]) > float(result[False]["vq/perplexity"])


def test_head_features_codes_or_decoded():
    cfg, params, obs = _small()
    idx = vq.encode_indices(params, cfg, obs)
    np.testing.assert_allclose(vq.represent(params, cfg, obs), vq.flatten(vq.lookup(params, idx)))
    dec_cfg = vq.VQConfig(**{**cfg.__dict__, "head_input": "decoded"})
    feats = vq.represent(params, dec_cfg, obs)
    assert feats.shape == (64, 4) and vq.head_dim(dec_cfg, 4) == 4 and vq.head_dim(cfg, 4) == 8
    np.testing.assert_allclose(feats, vq.decode(params, dec_cfg, vq.lookup(params, idx)), rtol=1e-6)
    with pytest.raises(ValueError, match="head_input"):
        vq.VQConfig(head_input="raw")


@pytest.mark.slow
def test_standardized_codes_have_zero_mean_unit_std_over_each_factors_codebook():
    cfg = vq.VQConfig(num_codes=6, code_dim=2, enc_hidden=(8,), dec_hidden=(8,))
    params = vq.init(jax.random.PRNGKey(0), cfg, 4)
    params = {**params, "codebook": params["codebook"] * 30.0 + 55.0}
    every = jnp.broadcast_to(jnp.arange(6)[:, None], (6, 4))     # each code of each factor once
    z = vq.standardized_codes(params, every)                       # [K, M, D]
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(z.std(0), 1.0, rtol=1e-4)
    np.testing.assert_allclose(vq.standardized_codes(params, every[:2]), z[:2], rtol=1e-6)


def test_head_features_standardized_match_numpy():
    cfg, params, obs = _small()
    params = {**params, "codebook": params["codebook"] * 9.0 - 4.0}
    std_cfg = vq.VQConfig(**{**cfg.__dict__, "head_input": "standardized"})
    idx = np.asarray(vq.encode_indices(params, cfg, obs))                 # [N, M]
    cb = np.asarray(params["codebook"], np.float64)                        # [M, K, D]
    want = np.stack([(cb[i, idx[:, i]] - cb[i].mean(0)) / cb[i].std(0) for i in range(cb.shape[0])], 1)
    got = vq.represent(params, std_cfg, obs)
    np.testing.assert_allclose(got, want.reshape(len(obs), -1), rtol=1e-4, atol=1e-5)
    assert vq.head_dim(std_cfg, 4) == 8


def test_reconstruction_is_summed_over_factors_by_default():
    cfg, params, obs = _small()
    assert cfg.recon == "sum"
    z_q, _ = vq.quantize_factors(params, vq.encode(params, cfg, obs))
    norm = params["norm"]
    x_hat = (np.asarray(vq.decode(params, cfg, z_q)) - np.asarray(norm["mean"])) / np.asarray(norm["std"])
    err = (x_hat - (np.asarray(obs) - np.asarray(norm["mean"])) / np.asarray(norm["std"])) ** 2
    recon_sum = vq.loss_terms(params, cfg, obs)[0]
    recon_mean = vq.loss_terms(params, vq.VQConfig(**{**cfg.__dict__, "recon": "mean"}), obs)[0]
    np.testing.assert_allclose(recon_sum, err.sum(-1).mean(), rtol=1e-4)
    np.testing.assert_allclose(recon_mean, err.mean(), rtol=1e-4)
    with pytest.raises(ValueError, match="recon"):
        vq.VQConfig(recon="max")

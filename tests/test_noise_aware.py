"""The noise-aware proxy (ProxyConfig.corruption="train", past the paper): its stream draws,
the corrupted readings it reads (against readings built by hand from the definitions and
encoded by Φ), the loss over every factor (against a numpy log-softmax) and execution from
the heads for every factor; the paper's proxy is unchanged (same stream draws, true codes for
observed factors)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import corruptions, proxy, vq
from order_jax.data import dataset as ds
from test_proxy import _episodes_data, _setup  # noqa: E402  (the small VQ and episodes)

SMALL = dict(hidden=8, embed=(8,), head=(8,))


def test_config_checks():
    with pytest.raises(ValueError, match="sequences='episode'"):
        proxy.ProxyConfig(corruption="train", sequences="windows")
    with pytest.raises(ValueError, match="corruption_share"):
        proxy.ProxyConfig(corruption="train", corruption_share=1.5)
    with pytest.raises(ValueError, match="corruption_range"):
        proxy.ProxyConfig(corruption="train", corruption_range=(0.5, 0.2))
    with pytest.raises(ValueError, match="corruption"):
        proxy.ProxyConfig(corruption="sometimes")


def test_the_variants_stream_keeps_the_papers_draws_and_adds_a_corruption_per_row():
    episodes = proxy.sequence_index(proxy.ProxyConfig(**SMALL), _episodes_data())
    B = 400
    plain = proxy.draw_episodes(jax.random.PRNGKey(0), proxy.ProxyConfig(**SMALL), episodes, B, 3)
    noisy = proxy.draw_episodes(jax.random.PRNGKey(0), proxy.ProxyConfig(**SMALL, corruption="train",
                                corruption_range=(0.2, 0.6)), episodes, B, 3)
    assert set(plain) == {"row", "carry", "eta", "scenario", "keep"}
    for k in plain:
        np.testing.assert_array_equal(noisy[k], plain[k])
    kind, s = np.asarray(noisy["ckind"]), np.asarray(noisy["cstrength"])
    on = kind != corruptions.NONE
    assert abs(on.mean() - 0.5) < 5 * np.sqrt(0.25 / B)                      # corruption_share
    assert set(kind[on].tolist()) == set(range(1, len(corruptions.NAMES) + 1))
    assert ((s >= 0.2) & (s <= 0.6)).all()


@pytest.mark.slow
def test_corrupted_codes_are_the_codes_of_each_rows_corrupted_readings():
    """Rows at the three episodes' starts: clean, stuck at s = 1 (every factor frozen) and
    delayed at s = 0.3 (k = 3); the reference readings are built with numpy loops."""
    vq_cfg, vq_params, _ = _setup()
    data = _episodes_data()                                  # episodes of 9, 5 and 14 steps
    episodes = proxy.sequence_index(proxy.ProxyConfig(**SMALL), data)
    starts = jnp.array([0, 9, 14])
    T = 8
    windows = ds.windows_at(episodes, starts, T)
    stream = {"ckind": jnp.array([corruptions.NONE, corruptions.STUCK, corruptions.DELAY], jnp.int32),
              "cstrength": jnp.array([0.7, 1.0, 0.3], jnp.float32),
              "ckey": jax.random.split(jax.random.PRNGKey(5), 3),
              "ccarry": corruptions.init_carry(3, 3)}
    idx, _ = proxy.corrupted_codes(vq_params, vq_cfg, episodes, windows, stream)
    obs = np.asarray(windows.observations)
    valid = np.asarray(windows.valid) > 0
    want = obs.copy()
    want[1] = obs[1, :1]                                     # stuck: the first reading throughout
    want[2] = [obs[2, max(t - 3, 0)] for t in range(T)]      # delay k = 3
    ref = np.asarray(vq.encode_indices(vq_params, vq_cfg, jnp.asarray(want)))
    np.testing.assert_array_equal(np.asarray(idx)[valid], ref[valid])
    assert valid[1].sum() == 5 and not (ref[1, :5] == np.asarray(vq.encode_indices(
        vq_params, vq_cfg, windows.observations))[1, :5]).all()             # stuck changed codes


def _log_softmax(x):
    x = x - x.max(-1, keepdims=True)
    return x - np.log(np.exp(x).sum(-1, keepdims=True))


@pytest.mark.slow
def test_the_variants_loss_covers_every_factor_and_it_acts_from_the_heads():
    vq_cfg, vq_params, _ = _setup()
    data = _episodes_data()
    cfg_n = proxy.ProxyConfig(**SMALL, window=6)
    cfg_t = proxy.ProxyConfig(**SMALL, window=6, corruption="train")
    params = proxy.init(jax.random.PRNGKey(0), cfg_n, 3, 8, 2, 1)
    episodes = proxy.sequence_index(cfg_n, data)
    windows = ds.windows_at(episodes, jnp.array([0, 9, 14]), 6)
    codes = vq.encode_indices(vq_params, vq_cfg, windows.observations)
    mask = jnp.asarray((np.arange(3 * 6 * 3).reshape(3, 6, 3) % 3 != 0).astype(np.float32))
    h0 = jnp.zeros((3, 8))
    loss_t, (m_t, _) = proxy.stream_loss(params, cfg_t, vq_params, windows, codes, mask, h0)
    loss_n, _ = proxy.stream_loss(params, cfg_n, vq_params, windows, codes, mask, h0)
    _, lg = proxy.run_from_indices(params, cfg_n, vq_params, codes, mask, windows.prev_actions,
                                   windows.starts, h0)
    lp = _log_softmax(np.asarray(lg, np.float64))
    nll = -np.take_along_axis(lp, np.asarray(codes)[..., None], -1)[..., 0]   # [B, T, M]
    w = np.asarray(windows.valid)[..., None] * np.ones((1, 1, 3))
    np.testing.assert_allclose(float(loss_t), (nll * w).sum() / w.sum(), rtol=1e-5)
    wm = w * (1 - np.asarray(mask))
    np.testing.assert_allclose(float(loss_n), (nll * wm).sum() / wm.sum(), rtol=1e-5)
    assert "proxy/acc_all" in m_t and "proxy/masked_acc" in m_t
    # acting with everything observed: the paper's proxy passes the true codes through, the
    # variant takes every factor's head argmax
    obs, ones, prev = data.observations[:4], jnp.ones((4, 3)), jnp.zeros((4, 1))
    carry = proxy.init_carry(cfg_n, 4)
    lg1, _ = proxy.step_logits(params, cfg_n, vq_params, vq_cfg, carry, obs, ones, prev)
    idx_n, _ = proxy.step(params, cfg_n, vq_params, vq_cfg, carry, obs, ones, prev)
    idx_t, _ = proxy.step(params, cfg_t, vq_params, vq_cfg, carry, obs, ones, prev)
    np.testing.assert_array_equal(idx_n, vq.encode_indices(vq_params, vq_cfg, obs))
    np.testing.assert_array_equal(idx_t, np.asarray(lg1).argmax(-1))
    assert not np.array_equal(idx_t, idx_n)


@pytest.mark.slow
def test_the_variant_trains_on_the_stream():
    vq_cfg, vq_params, _ = _setup()
    data = _episodes_data()
    cfg = proxy.ProxyConfig(**SMALL, batch_size=6, window=4, corruption="train", corruption_share=1.0)
    episodes = proxy.sequence_index(cfg, data)
    params = proxy.init(jax.random.PRNGKey(0), cfg, 3, 8, 2, 1)
    state = proxy.create_state(jax.random.PRNGKey(1), params, cfg, episodes, 3)
    train = proxy.make_stream_train(cfg, vq_params, vq_cfg, episodes)
    state, metrics = train(state, jax.random.PRNGKey(2), 6)
    assert np.isfinite(np.asarray(metrics["proxy/loss"])).all()
    first = [float(np.asarray(metrics["proxy/loss"])[0])]
    state, metrics = train(state, jax.random.PRNGKey(3), 60)
    assert float(np.asarray(metrics["proxy/loss"])[-10:].mean()) < first[0]
    assert float(jnp.abs(state.stream["ccarry"].first).max()) > 0         # readings were held


def test_the_noise_aware_deviation_variant_can_reuse_the_faithful_vq_and_head(tmp_path):
    from order_jax.experiments import deviations

    base = deviations.variant_config("faithful", (1, 2))
    cfg = deviations.variant_config("noise_aware", (1, 2))
    assert cfg.proxy.corruption == "train" and base.proxy.corruption == "none"
    assert cfg.vq == base.vq and cfg.head == base.head and cfg.raw == base.raw
    src = tmp_path / "src"
    for p in ("vq", "head"):
        (src / "checkpoints" / p / "1").mkdir(parents=True)
    (src / "config.json").write_text(json.dumps(base.to_dict()))
    deviations.reuse_phases(cfg, tmp_path / "new", src, ("vq", "head"))     # no ValueError
    with pytest.raises(ValueError, match="--reuse proxy"):
        deviations.reuse_phases(cfg, tmp_path / "new2", src, ("proxy",))


def test_the_gate_keeps_a_reading_unless_its_head_is_confident():
    # softmax maxima by hand: [0, 0] -> 0.5; [log 9, 0] -> 0.9; [log 99, 0] -> 0.99
    lg = jnp.asarray([[[0.0, 0.0], [np.log(9.0), 0.0], [np.log(99.0), 0.0]]])      # [B=1, M=3, K=2]
    mask = jnp.asarray([[1.0, 1.0, 0.0]])                                           # factor 2 masked
    keep = lambda **kw: np.asarray(proxy.keep_reading(proxy.ProxyConfig(**kw), lg, mask))  # noqa: E731
    np.testing.assert_array_equal(keep(), [[1, 1, 0]])                               # the paper's
    np.testing.assert_array_equal(keep(corruption="train"), [[0, 0, 0]])            # all from heads
    np.testing.assert_array_equal(keep(corruption="train", corruption_gate=0.8), [[1, 0, 0]])
    np.testing.assert_array_equal(keep(corruption="train", corruption_gate=0.95), [[1, 1, 0]])
    np.testing.assert_array_equal(keep(corruption="train", corruption_gate=1.5), [[1, 1, 0]])
    with pytest.raises(ValueError, match="corruption_gate.*corruption='train'"):
        proxy.ProxyConfig(corruption_gate=0.5)
    with pytest.raises(ValueError, match="corruption_gate"):
        proxy.ProxyConfig(corruption="train", corruption_gate=-0.1)


def test_gated_acting_takes_the_head_only_where_it_is_confident():
    vq_cfg, vq_params, _ = _setup()
    data = _episodes_data()
    cfg_t = proxy.ProxyConfig(**SMALL, window=6, corruption="train")
    params = proxy.init(jax.random.PRNGKey(0), cfg_t, 3, 8, 2, 1)
    obs, ones, prev = data.observations[:6], jnp.ones((6, 3)), jnp.zeros((6, 1))
    carry = proxy.init_carry(cfg_t, 6)
    lg, _ = proxy.step_logits(params, cfg_t, vq_params, vq_cfg, carry, obs, ones, prev)
    p_max = np.asarray(jax.nn.softmax(lg, -1)).max(-1)                               # [6, 3]
    gate = float(np.median(p_max))            # some factors above it, some below
    cfg_g = proxy.ProxyConfig(**SMALL, window=6, corruption="train", corruption_gate=gate)
    idx, _ = proxy.step(params, cfg_g, vq_params, vq_cfg, carry, obs, ones, prev)
    own, head = np.asarray(vq.encode_indices(vq_params, vq_cfg, obs)), np.asarray(lg).argmax(-1)
    want = np.where(p_max >= gate, head, own)
    np.testing.assert_array_equal(idx, want)
    assert (p_max >= gate).any() and (p_max < gate).any()
    assert not np.array_equal(want, own) and not np.array_equal(want, head)   # the test can tell


def test_gated_sampling_draws_masked_codes_and_takes_the_confident_code_of_a_reading():
    vq_cfg, vq_params, _ = _setup()
    data = _episodes_data()
    cfg_t = proxy.ProxyConfig(**SMALL, window=6, corruption="train")
    params = proxy.init(jax.random.PRNGKey(0), cfg_t, 3, 8, 2, 1)
    obs, prev = data.observations[:6], jnp.zeros((6, 1))
    mask = jnp.asarray(np.tile([1.0, 1.0, 0.0], (6, 1)))                       # factor 2 masked
    carry = proxy.init_carry(cfg_t, 6)
    keys = jax.random.split(jax.random.PRNGKey(5), 6)
    lg, _ = proxy.step_logits(params, cfg_t, vq_params, vq_cfg, carry, obs, mask, prev)
    p_max = np.asarray(jax.nn.softmax(lg, -1)).max(-1)
    gate = float(np.median(p_max[:, :2]))
    cfg_g = proxy.ProxyConfig(**SMALL, window=6, corruption="train", corruption_gate=gate)
    idx, _ = proxy.step(params, cfg_g, vq_params, vq_cfg, carry, obs, mask, prev, keys)
    own, head = np.asarray(vq.encode_indices(vq_params, vq_cfg, obs)), np.asarray(lg).argmax(-1)
    drawn = np.asarray(jax.vmap(lambda k, l: jax.random.categorical(k, l, axis=-1))(keys, lg))
    idx = np.asarray(idx)
    observed = np.asarray(mask) > 0
    confident = p_max >= gate
    np.testing.assert_array_equal(idx[observed & confident], head[observed & confident])
    np.testing.assert_array_equal(idx[observed & ~confident], own[observed & ~confident])
    np.testing.assert_array_equal(idx[~observed], drawn[~observed])            # Eq. (5) draws
    assert (observed & confident).any() and (observed & ~confident).any()

"""The "Raw States" ablation: identity state encoder; the proxy predicts a Gaussian over the
missing raw factors.

The "encoder" is standardisation only: factor i's representation is the scalar
(s_i − mean_i) / std_i (D = 1), from the dataset's statistics. The proxy is the Gaussian proxy
core of continuous.py on these representations (same GRU / mask-token structure as proxy.py):
observed factors enter as their standardised value, masked ones as a learnable scalar mask
token, plus a_{t−1}; the head gives a mean and log-std per factor; Gaussian NLL on masked
factors only (in standardised units).

Prediction (`proxy_step`, `proxy_predict`): an observation in original units with observed
factors kept exactly and masked ones set to the predicted mean (de-standardised). The
decision head is therefore an IQL actor on raw states — the same one the IQL_FZ / IQL_FA
baselines use — so this ablation differs from them only in how missing factors are filled.

Encoder params: {'norm': {'mean', 'std'} [M]} (the layout vq.standardize reads).
"""

from __future__ import annotations

import jax.numpy as jnp

from order_jax import iql, proxy, training, vq
from order_jax import masks as masks_lib
from order_jax.baselines import continuous
from order_jax.policies import Policy, memo


def encoder_from_data(obs):
    """Identity-encoder params from the dataset's observations [N, M]."""
    obs = jnp.asarray(obs, jnp.float32)
    return encoder_params(obs.mean(axis=0), obs.std(axis=0))


def encoder_params(mean, std):
    return {"norm": {"mean": jnp.asarray(mean, jnp.float32),
                     "std": jnp.maximum(jnp.asarray(std, jnp.float32), 1e-6)}}


def represent(enc_params, obs):
    """obs [..., M] -> standardised factors as representations [..., M, 1]."""
    return vq.standardize(enc_params, obs)[..., None]


def unrepresent(enc_params, reps):
    """reps [..., M, 1] -> observation in original units [..., M]."""
    norm = enc_params["norm"]
    return reps[..., 0] * norm["std"] + norm["mean"]


def proxy_init(key, cfg: proxy.ProxyConfig, num_factors: int, act_dim: int):
    return continuous.gaussian_proxy_init(key, cfg, num_factors, 1, act_dim)


def proxy_loss(params, cfg: proxy.ProxyConfig, enc_params, windows, mask):
    return continuous.gaussian_proxy_loss(params, cfg, represent, enc_params, windows, mask)


def make_proxy_update(cfg: proxy.ProxyConfig):
    """update(state, (windows, enc_params), key) -> (state, metrics), as proxy.make_update."""
    return continuous.make_gaussian_proxy_update(cfg, represent)


def make_proxy_run(cfg: proxy.ProxyConfig):
    """Unjitted run(state, (episodes, enc_params), key, n) (training.scan_fn; vmappable)."""
    return training.scan_fn(make_proxy_update(cfg), proxy.make_sampler(continuous.window_sampler(cfg)))


def make_proxy_train(cfg: proxy.ProxyConfig, enc_params, sample_windows, source=None):
    """Jitted train(state, key, n); `sample_windows(key, source) -> windows` (as proxy.make_train)."""
    return training.scan_updates(make_proxy_update(cfg), proxy.make_sampler(sample_windows),
                                 (source, enc_params))


def proxy_outputs(params, cfg: proxy.ProxyConfig, enc_params, obs, mask, prev_actions, resets=None):
    """(mean, log_std) [B, T, M, 1] in standardised units; masked slots of obs may hold anything."""
    reps = represent(enc_params, masks_lib.fill_zeros(obs, mask))
    return continuous.gaussian_outputs(params, cfg, reps, mask, prev_actions, resets)


def _fill(enc_params, obs, mask, mean):
    # Observed factors are copied from obs itself (not round-tripped through standardisation).
    return jnp.where(mask > 0, masks_lib.fill_zeros(obs, mask), unrepresent(enc_params, mean))


def proxy_predict(params, cfg: proxy.ProxyConfig, enc_params, obs, mask, prev_actions, resets=None):
    """Filled observations [B, T, M] in original units: observed kept, masked = predicted mean."""
    mean, _ = proxy_outputs(params, cfg, enc_params, obs, mask, prev_actions, resets)
    return _fill(enc_params, obs, mask, mean)


def proxy_step(params, cfg: proxy.ProxyConfig, enc_params, carry, obs, mask, prev_action):
    """Acting form: obs/mask [B, M], prev_action [B, A] -> (filled obs [B, M], carry)."""
    reps = represent(enc_params, masks_lib.fill_zeros(obs, mask))
    (mean, _), carry = continuous.gaussian_step(params, cfg, carry, reps, mask, prev_action)
    return _fill(enc_params, obs, mask, mean), carry


@memo
def policy(proxy_cfg: proxy.ProxyConfig, iql_cfg: iql.IQLConfig) -> Policy:
    """a(t) = h(ŝ_t): the raw-state IQL actor on the proxy-filled observation.

    params {"enc": encoder params, "proxy", "actor"}; carry = proxy GRU state [B, hidden]."""

    def init_carry(params, batch_size):
        return proxy.init_carry(proxy_cfg, batch_size)

    def act(params, carry, obs, mask, prev_action, key):
        filled, carry = proxy_step(params["proxy"], proxy_cfg, params["enc"], carry, obs, mask,
                                   prev_action)
        return iql.act(iql_cfg, params["actor"], filled), carry

    return Policy(init_carry, act)

"""The "Continuous Reprs" ablation: a per-factor Gaussian VAE instead of the VQ-VAE (phase 1)
and a proxy that predicts a Gaussian over the masked factors' representations (phase 3).

Phase 1 (`VAEConfig`, `init`, `loss`, `make_update`, `make_train`): every factor i has its own
encoder MLP on the standardised scalar s_i (stacked parameters, `vmap` over factors — the
layout of vq.py) giving a posterior N(μ^i, diag σ^i²) of dimension D; z^i = μ^i + σ^i ε
(reparameterised); the shared decoder maps the concatenated z back to the standardised state.
Loss = mean squared reconstruction error (over batch and factors) + kl_weight · KL(q ‖ N(0, I))
(summed over D, averaged over batch and factors). Params: {'norm': {'mean','std'} [M],
'enc': stacked MLP params (leading axis M), 'dec': decoder params}.

The representation the decision head reads (`represent`, `head_features`) is chosen by
VAEConfig.head_input, mirroring ORDER's head (vq.standardized_codes):
  "standardized" (default) the per-factor posterior means standardised per factor and
                 dimension by their mean and std over the training observations — a fixed
                 affine map fitted once after phase 1 (`with_latent_stats`, stored as
                 params["rep_norm"]), as ORDER's head reads its codes standardised per factor;
  "latents"      the raw posterior means, flattened [..., M·D];
  "decoded"      the decoder's reconstruction of the state [..., M] (as VQConfig "decoded").

Phase 3, the Gaussian proxy core (`gaussian_*`, shared with raw_proxy.py): the structure of
proxy.py (its `ProxyConfig`, `init`, `Nets`, `head_logits`, `make_sampler`, `optimizer` and
`init_carry` are reused): observed factors enter as their frozen representation, masked ones
as a learnable mask token, concatenated with a_{t−1}; embed MLP, scanned GRU, and a head that
gives per factor a mean and a log-std over the D representation dimensions (log-std clipped
to [LOG_STD_MIN, LOG_STD_MAX]). Loss (`gaussian_nll`): Gaussian negative log-likelihood summed
over D, averaged over the masked (factor, step) pairs at valid steps — observed factors do not
enter. Prediction: observed factors keep their true representation, masked ones take the
predicted mean.

`policy(vae_cfg, proxy_cfg, iql_cfg)`: proxy single step → representation → IQL actor.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import optax

from order_jax import iql, proxy, training, vq
from order_jax import masks as masks_lib
from order_jax.policies import Policy, memo
from order_jax.data import dataset
from order_jax.nets import MLP, gru_scan

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
HEAD_INPUTS = ("standardized", "latents", "decoded")


# ---------------------------------------------------------------------------------------------
# phase 1: per-factor VAE


@dataclass(frozen=True)
class VAEConfig:
    latent_dim: int = 2                 # D per factor (as VQConfig.code_dim)
    enc_hidden: Sequence[int] = (64, 64)
    dec_hidden: Sequence[int] = (256, 256)
    kl_weight: float = 1e-2             # β of the β-VAE, relative to the mean squared error
    lr: float = 1e-3
    batch_size: int = 1024
    steps: int = 20_000
    head_input: str = "standardized"    # or "latents" / "decoded" (see the module docstring)

    def __post_init__(self):
        if self.head_input not in HEAD_INPUTS:
            raise ValueError(f"VAEConfig.head_input: expected one of {HEAD_INPUTS}, got {self.head_input!r}")
        object.__setattr__(self, "enc_hidden", tuple(self.enc_hidden))
        object.__setattr__(self, "dec_hidden", tuple(self.dec_hidden))
        if self.latent_dim < 1:
            raise ValueError(f"VAEConfig.latent_dim must be >= 1, got {self.latent_dim}")
        if self.kl_weight < 0:
            raise ValueError(f"VAEConfig.kl_weight must be >= 0, got {self.kl_weight}")


def _encoder(cfg: VAEConfig) -> MLP:
    return MLP((*cfg.enc_hidden, 2 * cfg.latent_dim))


def _decoder(cfg: VAEConfig, obs_dim: int) -> MLP:
    return MLP((*cfg.dec_hidden, obs_dim))


@partial(jax.jit, static_argnums=(1, 2))
def _init_nets(key, cfg: VAEConfig, obs_dim: int):
    # Jitted: Flax init op by op is slow on a loaded CPU.
    k_enc, k_dec = jax.random.split(key)
    enc = _encoder(cfg)
    enc_params = jax.vmap(lambda k: enc.init(k, jnp.zeros((1, 1))))(jax.random.split(k_enc, obs_dim))
    dec_params = _decoder(cfg, obs_dim).init(k_dec, jnp.zeros((1, obs_dim * cfg.latent_dim)))
    return enc_params, dec_params


def init(key, cfg: VAEConfig, obs_dim: int, mean=None, std=None):
    """Random params for M = obs_dim factors; `mean`/`std` [M] standardise the state."""
    enc_params, dec_params = _init_nets(key, cfg, obs_dim)
    mean = jnp.zeros(obs_dim) if mean is None else jnp.asarray(mean, jnp.float32)
    std = jnp.ones(obs_dim) if std is None else jnp.maximum(jnp.asarray(std, jnp.float32), 1e-6)
    return {"norm": {"mean": mean, "std": std}, "enc": enc_params, "dec": dec_params}


def init_from_data(key, cfg: VAEConfig, obs):
    """Params standardised on the dataset's observations [N, M]."""
    obs = jnp.asarray(obs, jnp.float32)
    return init(key, cfg, obs.shape[-1], obs.mean(axis=0), obs.std(axis=0))


def num_factors(params) -> int:
    return params["norm"]["mean"].shape[0]


def encode(params, cfg: VAEConfig, obs):
    """obs [..., M] -> posterior (mean, log-variance), each [..., M, D]."""
    x = jnp.moveaxis(vq.standardize(params, obs)[..., None], -2, 0)    # [M, ..., 1]
    out = jnp.moveaxis(jax.vmap(_encoder(cfg).apply)(params["enc"], x), 0, -2)
    return out[..., : cfg.latent_dim], out[..., cfg.latent_dim:]


def encode_mean(params, cfg: VAEConfig, obs):
    """Per-factor posterior means [..., M, D]: the continuous representation of each factor."""
    return encode(params, cfg, obs)[0]


def latent_stats(params, cfg: VAEConfig, obs):
    """{"mean", "std"} [M, D] of the posterior means over observations obs [N, M] (std >= 1e-6)."""
    mu = encode_mean(params, cfg, jnp.asarray(obs, jnp.float32))
    return {"mean": mu.mean(0), "std": jnp.maximum(mu.std(0), 1e-6)}


def with_latent_stats(params, cfg: VAEConfig, obs):
    """The trained VAE's params with params["rep_norm"] = latent_stats on the training data:
    the fixed affine map the "standardized" head input applies."""
    return {**params, "rep_norm": latent_stats(params, cfg, obs)}


def head_features(params, cfg: VAEConfig, z):
    """What the decision head reads for per-factor representations z [..., M, D]."""
    if cfg.head_input == "latents":
        return vq.flatten(z)
    if cfg.head_input == "decoded":
        return decode(params, cfg, z)
    if "rep_norm" not in params:
        raise ValueError('VAEConfig.head_input "standardized" needs params["rep_norm"] '
                         "(continuous.with_latent_stats after phase 1)")
    return vq.flatten((z - params["rep_norm"]["mean"]) / params["rep_norm"]["std"])


def head_dim(cfg: VAEConfig, num_factors: int) -> int:
    return num_factors if cfg.head_input == "decoded" else num_factors * cfg.latent_dim


def represent(params, cfg: VAEConfig, obs):
    """z = Φ(s) as the decision head reads it (`head_features` of the posterior means)."""
    return head_features(params, cfg, encode_mean(params, cfg, obs))


def decode(params, cfg: VAEConfig, z):
    """z [..., M, D] -> reconstructed state in original units [..., M]."""
    x = _decoder(cfg, num_factors(params)).apply(params["dec"], vq.flatten(z))
    return x * params["norm"]["std"] + params["norm"]["mean"]


def kl_to_standard_normal(mean, logvar):
    """KL(N(mean, exp(logvar)) ‖ N(0, 1)) summed over the last axis."""
    return 0.5 * jnp.sum(mean**2 + jnp.exp(logvar) - 1.0 - logvar, axis=-1)


def loss(params, cfg: VAEConfig, obs, key):
    """β-VAE loss on a batch obs [B, M] with one reparameterised sample per factor."""
    mean, logvar = encode(params, cfg, obs)
    z = mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape)
    dec = _decoder(cfg, num_factors(params))
    target = vq.standardize(params, obs)
    recon = jnp.mean((dec.apply(params["dec"], vq.flatten(z)) - target) ** 2)
    kl = jnp.mean(kl_to_standard_normal(mean, logvar))
    recon_mean = jnp.mean((dec.apply(params["dec"], vq.flatten(mean)) - target) ** 2)
    total = recon + cfg.kl_weight * kl
    return total, {"vae/loss": total, "vae/recon": recon, "vae/kl": kl,
                   "vae/recon_at_mean": jax.lax.stop_gradient(recon_mean),
                   "vae/posterior_std": jnp.mean(jnp.exp(0.5 * logvar))}


def optimizer(cfg: VAEConfig):
    return optax.adam(cfg.lr)


def make_update(cfg: VAEConfig):
    """update(state: TrainState, obs [B, M], key) -> (state, metrics); the key draws ε."""
    opt = optimizer(cfg)

    def update(state: training.TrainState, obs, key):
        grads, metrics = jax.grad(loss, has_aux=True)(state.params, cfg, obs, key)
        return training.apply_gradients(state, grads, opt), metrics

    return update


def make_run(cfg: VAEConfig):
    """Unjitted run(state, observations [N, M], key, n) (training.scan_fn; vmappable over seeds)."""
    return training.scan_fn(make_update(cfg), vq.make_sampler(cfg))


def make_train(cfg: VAEConfig, observations):
    """Jitted train(state, key, n) -> (state, metrics[n]) over fixed on-device observations."""
    return training.scan_updates(make_update(cfg), vq.make_sampler(cfg), jnp.asarray(observations))


# ---------------------------------------------------------------------------------------------
# phase 3: the Gaussian proxy core (also used by raw_proxy.py)


def gaussian_proxy_init(key, cfg: proxy.ProxyConfig, num_factors: int, rep_dim: int, act_dim: int):
    """proxy.init's params with a head of 2·rep_dim outputs per factor (mean, log-std) and a
    mask token of rep_dim: {'mask_token' [D], 'embed', 'gru', 'head'}."""
    try:
        hash(cfg)
    except TypeError:  # a config with list fields cannot be a static jit argument
        return proxy.init(key, cfg, num_factors, 2 * rep_dim, rep_dim, act_dim)
    return _jit_proxy_init(key, cfg, num_factors, 2 * rep_dim, rep_dim, act_dim)


# Jitted: Flax init op by op is slow on a loaded CPU.
_jit_proxy_init = jax.jit(proxy.init, static_argnums=(1, 2, 3, 4, 5))


def _nets(cfg: proxy.ProxyConfig, params, num_factors: int):
    return proxy.Nets(cfg, num_factors, 2 * params["mask_token"].shape[-1])


def gaussian_inputs(params, reps, mask, prev_action):
    """x_t: representations of observed factors, the mask token for masked ones, then a_{t−1}.

    reps [..., M, D] must already be free of NaN (computed on zero-filled observations)."""
    tokens = jnp.where(mask[..., None] > 0, jax.lax.stop_gradient(reps), params["mask_token"])
    return jnp.concatenate([vq.flatten(tokens), prev_action], axis=-1)


def _split(out, rep_dim: int):
    mean, log_std = out[..., :rep_dim], out[..., rep_dim:]
    return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def gaussian_outputs(params, cfg: proxy.ProxyConfig, reps, mask, prev_actions, resets=None):
    """Predicted (mean, log-std) [B, T, M, D] over windows reps [B, T, M, D], mask [B, T, M]."""
    M, D = reps.shape[-2], reps.shape[-1]
    nets = _nets(cfg, params, M)
    x = nets.embed.apply(params["embed"], gaussian_inputs(params, reps, mask, prev_actions))
    h0 = jnp.zeros((reps.shape[0], cfg.hidden), x.dtype)
    _, hs = gru_scan(nets.gru, params["gru"], h0, x, resets)
    return _split(proxy.head_logits(nets, params, hs), D)


def gaussian_step(params, cfg: proxy.ProxyConfig, carry, reps, mask, prev_action):
    """Single step: reps [B, M, D], mask [B, M], prev_action [B, A] -> ((mean, log_std), carry)."""
    M, D = reps.shape[-2], reps.shape[-1]
    nets = _nets(cfg, params, M)
    x = nets.embed.apply(params["embed"], gaussian_inputs(params, reps, mask, prev_action))
    carry, h = nets.gru.apply(params["gru"], carry, x)
    return _split(proxy.head_logits(nets, params, h), D), carry


def gaussian_nll(mean, log_std, target, mask, valid=None):
    """Gaussian NLL summed over D, averaged over masked (mask == 0) factors at valid steps.

    mean, log_std, target [..., M, D]; mask [..., M]; valid [...] or None.
    Returns (loss, masked mean squared error of the mean)."""
    z = (target - mean) * jnp.exp(-log_std)
    nll = jnp.sum(0.5 * z * z + log_std + 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)    # [..., M]
    sq = jnp.sum((target - mean) ** 2, axis=-1)
    w = 1.0 - mask
    if valid is not None:
        w = w * valid[..., None]
    n = jnp.maximum(w.sum(), 1.0)
    return (nll * w).sum() / n, (sq * w).sum() / n


def gaussian_predict(mean, true_reps, mask):
    """Observed factors keep their true representation; masked ones take the predicted mean."""
    return jnp.where(mask[..., None] > 0, true_reps, mean)


def gaussian_proxy_loss(params, cfg: proxy.ProxyConfig, represent_fn: Callable, enc_params,
                        windows, mask):
    """NLL on a window batch; `represent_fn(enc_params, obs [..., M]) -> reps [..., M, D]` is the
    frozen per-factor encoder (a factor's representation depends on that factor alone, so the
    inputs of observed factors are the targets themselves)."""
    get = proxy.batch_field
    target = jax.lax.stop_gradient(represent_fn(enc_params, get(windows, "observations")))
    mean, log_std = gaussian_outputs(params, cfg, target, mask, get(windows, "prev_actions"),
                                     get(windows, "starts"))
    nll, mse = gaussian_nll(mean, log_std, target, mask, get(windows, "valid"))
    return nll, {"proxy/nll": nll, "proxy/masked_mse": mse, "proxy/observed": mask.mean(),
                 "proxy/std": jnp.mean(jnp.exp(log_std))}


def make_gaussian_proxy_update(cfg: proxy.ProxyConfig, represent_fn: Callable):
    """update(state, (windows, enc_params), key) -> (state, metrics); masks as proxy.make_update
    (scenario alternating with the step, η ~ U(cfg.eta_range) per window)."""
    opt = proxy.optimizer(cfg)

    def update(state: training.TrainState, batch, key):
        windows, enc_params = batch
        B, T, M = proxy.batch_field(windows, "observations").shape
        mask = masks_lib.training_masks(key, state.step, B, T, M, cfg.eta_range)
        grads, metrics = jax.grad(gaussian_proxy_loss, has_aux=True)(
            state.params, cfg, represent_fn, enc_params, windows, mask)
        return training.apply_gradients(state, grads, opt), metrics

    return update


def window_sampler(cfg: proxy.ProxyConfig):
    """sample_windows(key, episodes) -> Windows [cfg.batch_size, cfg.window] (for proxy.make_sampler)."""
    return lambda key, episodes: dataset.sample_windows(key, episodes, cfg.batch_size, cfg.window)


# ---------------------------------------------------------------------------------------------
# phase 3 on the VAE


@memo
def _vae_represent_fn(vae_cfg: VAEConfig):
    return lambda vae_params, obs: encode_mean(vae_params, vae_cfg, obs)


def proxy_init(key, cfg: proxy.ProxyConfig, vae_params, vae_cfg: VAEConfig, act_dim: int):
    return gaussian_proxy_init(key, cfg, num_factors(vae_params), vae_cfg.latent_dim, act_dim)


def proxy_loss(params, cfg: proxy.ProxyConfig, vae_params, vae_cfg: VAEConfig, windows, mask):
    return gaussian_proxy_loss(params, cfg, _vae_represent_fn(vae_cfg), vae_params, windows, mask)


def make_proxy_update(cfg: proxy.ProxyConfig, vae_cfg: VAEConfig):
    """update(state, (windows, vae_params), key) -> (state, metrics), as proxy.make_update."""
    return make_gaussian_proxy_update(cfg, _vae_represent_fn(vae_cfg))


def make_proxy_run(cfg: proxy.ProxyConfig, vae_cfg: VAEConfig):
    """Unjitted run(state, (episodes, vae_params), key, n) (training.scan_fn; vmappable)."""
    return training.scan_fn(make_proxy_update(cfg, vae_cfg), proxy.make_sampler(window_sampler(cfg)))


def make_proxy_train(cfg: proxy.ProxyConfig, vae_params, vae_cfg: VAEConfig, sample_windows,
                     source=None):
    """Jitted train(state, key, n); `sample_windows(key, source) -> windows` (as proxy.make_train)."""
    return training.scan_updates(make_proxy_update(cfg, vae_cfg), proxy.make_sampler(sample_windows),
                                 (source, vae_params))


def proxy_outputs(params, cfg: proxy.ProxyConfig, vae_params, vae_cfg: VAEConfig, obs, mask,
                  prev_actions, resets=None):
    """(mean, log_std) [B, T, M, D] over windows; masked slots of obs may hold anything."""
    reps = encode_mean(vae_params, vae_cfg, masks_lib.fill_zeros(obs, mask))
    return gaussian_outputs(params, cfg, reps, mask, prev_actions, resets)


def proxy_predict(params, cfg: proxy.ProxyConfig, vae_params, vae_cfg: VAEConfig, obs, mask,
                  prev_actions, resets=None):
    """Predicted representations [B, T, M, D]: true means where observed, proxy means where masked."""
    reps = encode_mean(vae_params, vae_cfg, masks_lib.fill_zeros(obs, mask))
    mean, _ = gaussian_outputs(params, cfg, reps, mask, prev_actions, resets)
    return gaussian_predict(mean, reps, mask)


def proxy_step(params, cfg: proxy.ProxyConfig, vae_params, vae_cfg: VAEConfig, carry, obs, mask,
               prev_action):
    """Acting form: obs/mask [B, M], prev_action [B, A] -> (representations [B, M, D], carry)."""
    reps = encode_mean(vae_params, vae_cfg, masks_lib.fill_zeros(obs, mask))
    (mean, _), carry = gaussian_step(params, cfg, carry, reps, mask, prev_action)
    return gaussian_predict(mean, reps, mask), carry


@memo
def policy(vae_cfg: VAEConfig, proxy_cfg: proxy.ProxyConfig, iql_cfg: iql.IQLConfig) -> Policy:
    """a(t) = h(flatten(Φ̃_cont(τ))); params {"vae", "proxy", "actor"}; carry = GRU state [B, hidden].

    The IQL actor must have been trained on `represent(vae_params, vae_cfg, obs)`."""

    def init_carry(params, batch_size):
        return proxy.init_carry(proxy_cfg, batch_size)

    def act(params, carry, obs, mask, prev_action, key):
        reps, carry = proxy_step(params["proxy"], proxy_cfg, params["vae"], vae_cfg, carry, obs,
                                 mask, prev_action)
        return iql.act(iql_cfg, params["actor"], head_features(params["vae"], vae_cfg, reps)), carry

    return Policy(init_carry, act)

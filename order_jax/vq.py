"""Phase 1: the per-factor VQ-VAE state encoder Φ of ORDER (paper Eq. (1)–(3)).

Every observation dimension is a factor i with its own encoder φ^i (a small MLP on the
scalar s_i) and its own codebook e^i of K codes of dimension D. The factor encoders are one
set of stacked parameters applied with `vmap` over the factor axis. A shared decoder Σ maps
the concatenated codes back to the (standardised) state.

Loss (Eq. (3)), averaged over the batch:
    ‖Σ(z_q) − s‖² + ‖sg(z_e) − e‖² + β‖z_e − sg(e)‖²,   β = 0.25,
with nearest-neighbour quantisation and straight-through gradients. The reconstruction term
is the squared norm of the M-dimensional state error, i.e. summed over factors, as Eq. (3)
writes it (`VQConfig.recon="sum"`); the codebook and commitment terms are means over factors
of the squared norm over the code dimension. `recon="mean"` (the earlier default) averages
the reconstruction over factors instead, which weighs the two VQ terms M× more.

Params: {'norm': {'mean','std'} [M], 'enc': stacked MLP params (leading axis M),
'codebook': [M, K, D], 'dec': decoder MLP params, 'usage': [M, K]}. 'norm' (data
statistics) and 'usage' (an EMA of how often each code is chosen) are not trained: no loss
reads them, so their gradient is zero and Adam leaves them unchanged. The update restarts
codes whose usage has decayed (dead codes) on encoder outputs of the current batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import jax
import jax.numpy as jnp
import optax

from order_jax import training
from order_jax.choices import check_choice
from order_jax.nets import MLP


HEAD_INPUTS = ("codes", "standardized", "state_scaled", "decoded")
RECONS = ("sum", "mean")


@dataclass(frozen=True)
class VQConfig:
    num_codes: int = 50          # K per factor (paper code: 50; Fig. 6d: no gain past ~40)
    code_dim: int = 2            # D
    enc_hidden: Sequence[int] = (64, 64)
    dec_hidden: Sequence[int] = (256, 256)
    beta: float = 0.25
    lr: float = 1e-3
    batch_size: int = 1024
    steps: int = 20_000
    kmeans_iters: int = 10
    # Dead-code restart: a code whose usage (EMA over batches) falls below
    # `restart_threshold` / K is moved onto a random encoder output of the batch.
    restart_dead: bool = True
    usage_decay: float = 0.99
    restart_threshold: float = 0.05
    # What the decision head reads for a code assignment:
    #   "codes"         the flattened code vectors [M*D] (the paper's z, Eq. (2));
    #   "standardized"  the same vectors standardised per factor by the mean and std of that
    #                   factor's own K codes (`standardized_codes`): a fixed affine map of z,
    #                   so the head sees O(1) inputs however far the codebook drifted (hopper
    #                   at 200k VQ steps: offsets ≈ 13, |e| up to 94, where an IQL head on the
    #                   raw vectors saturated its tanh actor). The presets use it.
    #   "state_scaled"  the standardised vectors times the data std of the factor's state
    #                   value (params["norm"]["std"]): still a fixed per-factor affine map of
    #                   z, giving each factor the scale it has in the raw state (and in Σ(z)).
    #   "decoded"       the decoder's reconstruction Σ(z) [M] (an ablation: Σ mixes factors,
    #                   so the head's view of an observed factor depends on the masked ones).
    head_input: str = "codes"
    # Eq. (3)'s reconstruction term: "sum" over factors (as written) or "mean" over factors.
    recon: str = "sum"

    def __post_init__(self):
        check_choice("VQConfig", "head_input", self.head_input, HEAD_INPUTS)
        check_choice("VQConfig", "recon", self.recon, RECONS)


def quantize(z_e, codebook):
    """Nearest code by squared L2. z_e [..., D], codebook [K, D] -> (z_q [..., D], idx [...]).

    z_q equals the chosen code in the forward pass; its gradient w.r.t. z_e is the identity.
    """
    # Summed over the (small) code dimension explicitly, so the [..., K] distance arrays keep
    # K as the last axis and vectorise (2.7-3x faster than reducing a [..., K, D] array).
    d2 = sum((z_e[..., d, None] - codebook[:, d]) ** 2 for d in range(codebook.shape[-1]))
    idx = jnp.argmin(d2, axis=-1).astype(jnp.int32)
    code = codebook[idx]
    z_q = z_e + jax.lax.stop_gradient(code - z_e)
    return z_q, idx


def _encoder(cfg: VQConfig) -> MLP:
    return MLP((*cfg.enc_hidden, cfg.code_dim))


def _decoder(cfg: VQConfig, obs_dim: int) -> MLP:
    return MLP((*cfg.dec_hidden, obs_dim))


def init(key, cfg: VQConfig, obs_dim: int, mean=None, std=None):
    """Random params for M = obs_dim factors; `mean`/`std` standardise the state."""
    k_enc, k_cb, k_dec = jax.random.split(key, 3)
    enc = _encoder(cfg)
    enc_params = jax.vmap(lambda k: enc.init(k, jnp.zeros((1, 1))))(jax.random.split(k_enc, obs_dim))
    codebook = jax.random.uniform(k_cb, (obs_dim, cfg.num_codes, cfg.code_dim), minval=-1.0, maxval=1.0)
    dec_params = _decoder(cfg, obs_dim).init(k_dec, jnp.zeros((1, obs_dim * cfg.code_dim)))
    mean = jnp.zeros(obs_dim) if mean is None else jnp.asarray(mean, jnp.float32)
    std = jnp.ones(obs_dim) if std is None else jnp.maximum(jnp.asarray(std, jnp.float32), 1e-6)
    usage = jnp.full((obs_dim, cfg.num_codes), 1.0 / cfg.num_codes, jnp.float32)  # not weak-typed:
    # a weak-typed leaf makes the first chunk's program differ from the next ones' (two compiles)
    return {"norm": {"mean": mean, "std": std}, "enc": enc_params, "codebook": codebook,
            "dec": dec_params, "usage": usage}


def num_factors(params) -> int:
    return params["codebook"].shape[0]


def standardize(params, obs):
    norm = jax.lax.stop_gradient(params["norm"])
    return (obs - norm["mean"]) / norm["std"]


def encode(params, cfg: VQConfig, obs):
    """obs [..., M] -> continuous factor embeddings z_e [..., M, D]."""
    x = standardize(params, obs)[..., None]              # [..., M, 1]
    x = jnp.moveaxis(x, -2, 0)                           # [M, ..., 1]
    z = jax.vmap(_encoder(cfg).apply)(params["enc"], x)  # [M, ..., D]
    return jnp.moveaxis(z, 0, -2)


def quantize_factors(params, z_e):
    """Per-factor quantisation: z_e [..., M, D] with codebook [M, K, D]."""
    z_t = jnp.moveaxis(z_e, -2, 0)
    z_q, idx = jax.vmap(quantize)(z_t, params["codebook"])
    return jnp.moveaxis(z_q, 0, -2), jnp.moveaxis(idx, 0, -1)


def encode_indices(params, cfg: VQConfig, obs):
    """obs [..., M] -> code index per factor [..., M] (int32)."""
    return quantize_factors(params, encode(params, cfg, obs))[1]


def lookup(params, idx):
    """Code vectors of indices idx [..., M] -> [..., M, D]."""
    cb = params["codebook"]                               # [M, K, D]
    m = jnp.arange(cb.shape[0])
    return cb[m, idx]


def flatten(z):
    """[..., M, D] -> [..., M*D]: the representation the decision head reads."""
    return z.reshape(*z.shape[:-2], -1)


def standardized_codes(params, idx):
    """Code vectors of idx [..., M], standardised per factor by the mean and std of that
    factor's own K codes: a fixed affine map of the codes, so a network reading them sees
    O(1) inputs however far the codebook drifted in training (at the paper preset's 200k
    steps hopper's codes reach |e| ≈ 94)."""
    cb = jax.lax.stop_gradient(params["codebook"])          # [M, K, D]
    return (lookup(params, idx) - cb.mean(-2)) / jnp.maximum(cb.std(-2), 1e-6)


def head_features(params, cfg: VQConfig, idx):
    """What the decision head reads for code indices idx [..., M]: the flattened code vectors
    [..., M*D] (head_input "codes"), the same standardised per factor ("standardized"), or
    their decoding Σ(z) [..., M] ("decoded"); "state_scaled" multiplies the standardised
    vectors of factor i by the data std of s_i."""
    if cfg.head_input == "standardized":
        return flatten(standardized_codes(params, idx))
    if cfg.head_input == "state_scaled":
        std = jax.lax.stop_gradient(params["norm"]["std"])
        return flatten(standardized_codes(params, idx) * std[:, None])
    z = lookup(params, idx)
    return flatten(z) if cfg.head_input == "codes" else decode(params, cfg, z)


def head_dim(cfg: VQConfig, num_factors: int) -> int:
    return num_factors if cfg.head_input == "decoded" else num_factors * cfg.code_dim


def represent(params, cfg: VQConfig, obs):
    """z = Φ(s) as the decision head sees it (see `head_features`)."""
    return head_features(params, cfg, encode_indices(params, cfg, obs))


def decode(params, cfg: VQConfig, z_q):
    """z_q [..., M, D] -> reconstructed state in original units [..., M]."""
    x = _decoder(cfg, num_factors(params)).apply(params["dec"], flatten(z_q))
    norm = params["norm"]
    return x * norm["std"] + norm["mean"]


def code_usage(idx, num_codes: int):
    """Perplexity (mean over factors) and share of codes unused in this batch. idx [N, M]."""
    onehot = jax.nn.one_hot(idx, num_codes)              # [N, M, K]
    p = onehot.mean(axis=0)                              # [M, K]
    entropy = -jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0), axis=-1)
    return jnp.exp(entropy).mean(), jnp.mean(p == 0)


def _terms(params, cfg: VQConfig, obs):
    z_e = encode(params, cfg, obs)
    z_q, idx = quantize_factors(params, z_e)
    code = lookup(params, idx)
    x_hat = _decoder(cfg, num_factors(params)).apply(params["dec"], flatten(z_q))
    err = (x_hat - standardize(params, obs)) ** 2              # [..., M]
    recon = jnp.mean(jnp.sum(err, axis=-1)) if cfg.recon == "sum" else jnp.mean(err)
    # Mean over batch and factors of the squared norm over the code dimension.
    codebook = jnp.mean(jnp.sum((jax.lax.stop_gradient(z_e) - code) ** 2, axis=-1))
    commit = jnp.mean(jnp.sum((z_e - jax.lax.stop_gradient(code)) ** 2, axis=-1))
    return recon, codebook, commit, idx, z_e


def loss_terms(params, cfg: VQConfig, obs):
    """The three terms of Eq. (3) separately: (recon, codebook, commitment, idx)."""
    return _terms(params, cfg, obs)[:4]


def _loss(params, cfg: VQConfig, obs):
    recon, codebook, commit, idx, z_e = _terms(params, cfg, obs)
    total = recon + codebook + cfg.beta * commit
    flat_idx = idx.reshape(-1, idx.shape[-1])
    perplexity, dead = code_usage(flat_idx, cfg.num_codes)
    metrics = {"vq/loss": total, "vq/recon": recon, "vq/codebook": codebook,
               "vq/commit": commit, "vq/perplexity": perplexity, "vq/dead_codes": dead}
    return total, (metrics, flat_idx, z_e.reshape(-1, *z_e.shape[-2:]))


def loss(params, cfg: VQConfig, obs):
    """Eq. (3) averaged over the batch -> (loss, metrics incl. perplexity and dead-code share)."""
    total, (metrics, _, _) = _loss(params, cfg, obs)
    return total, metrics


def restart_dead_codes(key, params, cfg: VQConfig, idx, z_e):
    """EMA code usage from this batch's indices idx [B, M]; codes below the threshold move
    onto random encoder outputs z_e [B, M, D] of the batch. Returns (params, restarted share)."""
    k = cfg.num_codes
    freq = jax.nn.one_hot(idx, k).mean(axis=0)                               # [M, K]
    usage = cfg.usage_decay * params["usage"] + (1 - cfg.usage_decay) * freq
    dead = usage < cfg.restart_threshold / k
    pick = jax.random.randint(key, dead.shape, 0, z_e.shape[0])              # [M, K]
    cand = jax.lax.stop_gradient(z_e)[pick, jnp.arange(dead.shape[0])[:, None]]  # [M, K, D]
    codebook = jnp.where(dead[..., None], cand, params["codebook"])
    usage = jnp.where(dead, 1.0 / k, usage)
    return {**params, "codebook": codebook, "usage": usage}, dead.mean()


def optimizer(cfg: VQConfig) -> optax.GradientTransformation:
    return optax.adam(cfg.lr)


def make_update(cfg: VQConfig, opt: optax.GradientTransformation | None = None):
    """update(state: TrainState, obs [B, M], key) -> (state, metrics); pure, jittable."""
    opt = opt or optimizer(cfg)

    def update(state: training.TrainState, obs, key):
        grads, (metrics, idx, z_e) = jax.grad(_loss, has_aux=True)(state.params, cfg, obs)
        state = training.apply_gradients(state, grads, opt)
        if cfg.restart_dead:
            params, restarted = restart_dead_codes(key, state.params, cfg, idx, z_e)
            state = state._replace(params=params)
            metrics = {**metrics, "vq/restarted": restarted}
        return state, metrics

    return update


def make_train(cfg: VQConfig, observations):
    """train(state, key, n) -> (state, metrics[n]): n updates on batches drawn on device."""
    return training.scan_updates(make_update(cfg), make_sampler(cfg), jnp.asarray(observations))


def make_sampler(cfg: VQConfig):
    """sample(key, observations [N, M]) -> a uniform batch [batch_size, M]."""

    def sample(key, observations):
        return observations[jax.random.randint(key, (cfg.batch_size,), 0, observations.shape[0])]

    return sample


def kmeans_codebook(key, z, num_codes: int, iters: int):
    """K-means (k-means++-free: random distinct points, then Lloyd steps) on z [N, D] -> [K, D]."""
    n = z.shape[0]
    init_idx = jax.random.choice(key, n, (num_codes,), replace=n < num_codes)
    # Small jitter separates duplicate starting points (discrete-valued factors).
    centers = z[init_idx] + 1e-4 * jax.random.normal(key, (num_codes, z.shape[1]))

    def lloyd(centers, _):
        d2 = jnp.sum((z[:, None, :] - centers) ** 2, axis=-1)
        assign = jax.nn.one_hot(jnp.argmin(d2, axis=-1), num_codes)          # [N, K]
        counts = assign.sum(axis=0)
        means = (assign.T @ z) / jnp.maximum(counts, 1.0)[:, None]
        # A code that lost all its points keeps its place instead of collapsing to 0.
        return jnp.where(counts[:, None] > 0, means, centers), None

    centers, _ = jax.lax.scan(lloyd, centers, None, length=iters)
    return centers


def init_codebook_from_data(key, params, cfg: VQConfig, obs):
    """Data-driven codebook init: per-factor k-means on encoder outputs of obs [N, M]."""
    z_e = encode(params, cfg, obs)                        # [N, M, D]
    keys = jax.random.split(key, z_e.shape[-2])
    cb = jax.vmap(kmeans_codebook, in_axes=(0, 1, None, None))(keys, z_e, cfg.num_codes, cfg.kmeans_iters)
    return {**params, "codebook": cb}


def init_from_data(key, cfg: VQConfig, obs, init_samples: int = 4096):
    """Params standardised on `obs` [N, M] with the codebook initialised by k-means."""
    obs = jnp.asarray(obs, jnp.float32)
    k_init, k_sub, k_km = jax.random.split(key, 3)
    params = init(k_init, cfg, obs.shape[-1], obs.mean(axis=0), obs.std(axis=0))
    sub = obs[jax.random.choice(k_sub, obs.shape[0], (min(init_samples, obs.shape[0]),), replace=False)]
    return init_codebook_from_data(k_km, params, cfg, sub)

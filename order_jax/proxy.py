"""Phase 3: the proxy state encoder Φ̃ of ORDER (paper Eq. (4)–(6)).

At step t each observed factor i enters as its frozen code e^i = Φ^i(s_t^i); each masked
factor enters as one learnable mask token (init N(0, 0.02)). The per-step input is the
concatenation over factors plus the previous action a_{t−1}; a GRU runs over the trajectory
(`lax.scan`), and one categorical head per factor gives K logits. The loss is cross-entropy
on masked factors only (Eq. (6)), averaged over the masked (factor, step) pairs.

Prediction keeps the true code of observed factors and takes the argmax of the head for
masked ones, so with nothing masked Φ̃(τ) = Φ(s) exactly. `step` is the single-step form
(carry in, carry out) used when acting in an environment.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from order_jax import masks as masks_lib
from order_jax import training, vq
from order_jax.nets import MLP, gru_scan


@dataclass(frozen=True)
class ProxyConfig:
    hidden: int = 128               # GRU width (authors' code: 128)
    embed: Sequence[int] = (128,)   # per-step input MLP before the GRU
    head: Sequence[int] = (256,)    # MLP head to M×K logits (authors' code: [256])
    lr: float = 1e-3
    batch_size: int = 64            # windows per batch
    window: int = 64                # steps per window
    steps: int = 20_000
    eta_range: tuple = (0.1, 0.9)
    # Read the observed factors' codes standardised per factor (vq.standardized_codes), not
    # as raw code vectors: on the paper preset's drifted codebook this lowered the masked CE
    # after 3000 updates from 2.54 to 2.32.
    standardize_codes: bool = False


class _Nets:
    """The proxy's three Flax modules, built from the config and the data sizes."""

    def __init__(self, cfg: ProxyConfig, num_factors: int, num_codes: int):
        self.embed = MLP((*cfg.embed,), activate_final=True)
        self.gru = nn.GRUCell(features=cfg.hidden)
        self.head = MLP((*cfg.head, num_factors * num_codes))
        self.num_factors, self.num_codes = num_factors, num_codes


def _sizes(vq_params):
    """(M, K) from the frozen codebook [M, K, D]."""
    m, k, _ = vq_params["codebook"].shape
    return m, k


def init(key, cfg: ProxyConfig, num_factors: int, num_codes: int, code_dim: int, act_dim: int):
    nets = _Nets(cfg, num_factors, num_codes)
    k_tok, k_emb, k_gru, k_head = jax.random.split(key, 4)
    in_dim = num_factors * code_dim + act_dim
    emb_params = nets.embed.init(k_emb, jnp.zeros((1, in_dim)))
    e = cfg.embed[-1]
    gru_params = nets.gru.init(k_gru, jnp.zeros((1, cfg.hidden)), jnp.zeros((1, e)))
    head_params = nets.head.init(k_head, jnp.zeros((1, cfg.hidden)))
    return {
        "mask_token": 0.02 * jax.random.normal(k_tok, (code_dim,)),
        "embed": emb_params, "gru": gru_params, "head": head_params,
    }


def true_indices(vq_params, vq_cfg: vq.VQConfig, obs, mask):
    """Frozen Φ codes of obs [..., M]; masked slots are zeroed first so NaN cannot leak."""
    clean = masks_lib.fill_zeros(obs, mask)
    return jax.lax.stop_gradient(vq.encode_indices(vq_params, vq_cfg, clean))


def inputs_from_indices(params, cfg: ProxyConfig, vq_params, idx, mask, prev_action):
    """x_t from code indices idx [..., M]: observed factors' codes, the mask token for
    masked ones, then a_{t−1}. Only observed entries of idx are read."""
    read = vq.standardized_codes if cfg.standardize_codes else vq.lookup
    codes = jax.lax.stop_gradient(read(vq_params, idx))
    tokens = jnp.where(mask[..., None] > 0, codes, params["mask_token"])
    return jnp.concatenate([vq.flatten(tokens), prev_action], axis=-1)


def step_inputs(params, cfg: ProxyConfig, vq_params, vq_cfg, obs, mask, prev_action):
    """x_t from (masked) observations: codes of observed factors, mask token, a_{t−1}."""
    idx = true_indices(vq_params, vq_cfg, obs, mask)
    return inputs_from_indices(params, cfg, vq_params, idx, mask, prev_action)


def _head_logits(nets: _Nets, params, h):
    out = nets.head.apply(params["head"], h)
    return out.reshape(*out.shape[:-1], nets.num_factors, nets.num_codes)


def logits_from_indices(params, cfg: ProxyConfig, vq_params, idx, mask, prev_actions, resets=None):
    """Per-factor code logits [B, T, M, K] from code indices idx [B, T, M] (observed read only)."""
    nets = _Nets(cfg, *_sizes(vq_params))
    x = nets.embed.apply(params["embed"], inputs_from_indices(params, cfg, vq_params, idx, mask, prev_actions))
    h0 = jnp.zeros((idx.shape[0], cfg.hidden))
    _, hs = gru_scan(nets.gru, params["gru"], h0, x, resets)
    return _head_logits(nets, params, hs)


def logits(params, cfg: ProxyConfig, vq_params, vq_cfg, obs, mask, prev_actions, resets=None):
    """Per-factor code logits [B, T, M, K] over windows obs/mask [B, T, M], prev_actions [B, T, A]."""
    idx = true_indices(vq_params, vq_cfg, obs, mask)
    return logits_from_indices(params, cfg, vq_params, idx, mask, prev_actions, resets)


def masked_cross_entropy(logits_, target_idx, mask, valid=None):
    """Eq. (6): CE averaged over masked factors (mask == 0) at valid steps; observed ignored."""
    ce = optax.softmax_cross_entropy_with_integer_labels(logits_, target_idx)
    w = 1.0 - mask
    if valid is not None:
        w = w * valid[..., None]
    n = jnp.maximum(w.sum(), 1.0)
    correct = (jnp.argmax(logits_, -1) == target_idx).astype(jnp.float32)
    return (ce * w).sum() / n, (correct * w).sum() / n


def predict_indices(logits_, true_idx, mask):
    """Observed factors keep their true code; masked factors take the head's argmax."""
    return jnp.where(mask > 0, true_idx, jnp.argmax(logits_, axis=-1).astype(jnp.int32))


def _field(batch, name):
    return batch[name] if isinstance(batch, dict) else getattr(batch, name)


def loss(params, cfg: ProxyConfig, vq_params, vq_cfg, batch, mask, codes=None):
    """Masked CE on a window batch (observations, prev_actions, valid, starts) with masks [B,T,M].

    codes [B, T, M]: the frozen Φ codes of the windows' full states, when precomputed; the
    codes of observed factors are the same whether computed from full or masked states,
    since every factor has its own encoder.
    """
    if codes is None:
        codes = vq.encode_indices(vq_params, vq_cfg, _field(batch, "observations"))
    codes = jax.lax.stop_gradient(codes)
    lg = logits_from_indices(params, cfg, vq_params, codes, mask, _field(batch, "prev_actions"),
                             _field(batch, "starts"))
    ce, acc = masked_cross_entropy(lg, codes, mask, _field(batch, "valid"))
    return ce, {"proxy/loss": ce, "proxy/masked_acc": acc, "proxy/observed": mask.mean()}


def optimizer(cfg: ProxyConfig):
    return optax.adam(cfg.lr)


def make_update(cfg: ProxyConfig, vq_cfg):
    """update(state, (windows, vq_params[, codes [B, T, M]]), key) -> (state, metrics).

    The frozen encoder travels with the batch so one jitted update serves every seed under
    vmap. Masks are drawn in the update: the scenario alternates with the step (dynamic,
    reduction, ...), η ~ U(cfg.eta_range) per window.
    """
    opt = optimizer(cfg)

    def update(state: training.TrainState, batch, key):
        windows, vq_params, *codes = batch
        obs = _field(windows, "observations")
        B, T, M = obs.shape
        mask = masks_lib.training_masks(key, state.step, B, T, M, cfg.eta_range)
        codes = codes[0] if codes else None
        grads, metrics = jax.grad(loss, has_aux=True)(state.params, cfg, vq_params, vq_cfg, windows, mask, codes)
        return training.apply_gradients(state, grads, opt), metrics

    return update


def make_sampler(sample_windows):
    """sample(key, (source, vq_params[, codes [N, M]])) -> (windows, vq_params[, codes [B, T, M]]).

    With precomputed dataset codes, the windows' codes are gathered by their `rows`, so the
    frozen encoder does not run in the update at all.
    """

    def sample(key, data):
        source, vq_params, *codes = data
        windows = sample_windows(key, source)
        if not codes:
            return windows, vq_params
        return windows, vq_params, codes[0][_field(windows, "rows")]

    return sample


def make_train(cfg: ProxyConfig, vq_params, vq_cfg, sample_windows, source=None):
    """train(state, key, n) -> (state, metrics[n]); `sample_windows(key, source) -> windows`."""
    return training.scan_updates(make_update(cfg, vq_cfg), make_sampler(sample_windows), (source, vq_params))


def init_carry(cfg: ProxyConfig, batch_size: int):
    return jnp.zeros((batch_size, cfg.hidden))


def step(params, cfg: ProxyConfig, vq_params, vq_cfg, carry, obs, mask, prev_action):
    """Single step for acting: obs/mask [B, M], prev_action [B, A] -> (idx [B, M], carry)."""
    nets = _Nets(cfg, *_sizes(vq_params))
    x = nets.embed.apply(params["embed"], step_inputs(params, cfg, vq_params, vq_cfg, obs, mask, prev_action))
    carry, h = nets.gru.apply(params["gru"], carry, x)
    idx = predict_indices(_head_logits(nets, params, h), true_indices(vq_params, vq_cfg, obs, mask), mask)
    return idx, carry


def represent(params, cfg, vq_params, vq_cfg, carry, obs, mask, prev_action):
    """Φ̃(τ) for the decision head (`vq.head_features` of the predicted codes), and the new carry."""
    idx, carry = step(params, cfg, vq_params, vq_cfg, carry, obs, mask, prev_action)
    return vq.head_features(vq_params, vq_cfg, idx), carry

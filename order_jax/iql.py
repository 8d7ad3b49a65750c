"""Implicit Q-learning (Kostrikov, Nair, Levine 2022) on any input representation.

Used twice by ORDER: as the decision head h(a|z) on z = Φ(s), and on raw states for the
zero-fill / last-value-fill baselines. Defaults are the reference locomotion settings
(expectile 0.7, inverse temperature 3, γ 0.99, τ 0.005, Adam 3e-4, (256, 256) ReLU MLPs,
cosine-decayed actor learning rate, exp-advantage clipped at 100).

One update, in the reference's order: V by expectile regression on min(target Q1, Q2);
the actor by advantage-weighted regression with the new V; the twin Q by TD on r + γ(1−d)V(s');
then Polyak averaging of the target Q. `make_train` fuses n updates into one `lax.scan` with
batches drawn on device from a dataset held on device.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import optax

from order_jax import training
from order_jax.data import dataset
from order_jax.nets import GaussianActor, TwinQ, ValueNet, gaussian_log_prob


@dataclass(frozen=True)
class IQLConfig:
    hidden: Sequence[int] = (256, 256)
    expectile: float = 0.7
    beta: float = 3.0              # inverse temperature of the advantage weights
    discount: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    value_lr: float = 3e-4
    batch_size: int = 256
    steps: int = 1_000_000         # length of the actor's cosine schedule
    exp_adv_max: float = 100.0
    # LayerNorm on the first hidden layer of the actor, critics and value (nets.MLP); off in
    # the reference IQL. An option for the decision head on z (experiments.deviations
    # variant head_layernorm).
    layer_norm: bool = False


class Batch(NamedTuple):
    observations: Any
    actions: Any
    rewards: Any
    next_observations: Any
    dones: Any                     # 1.0 where the transition ends in a true terminal


class IQLState(NamedTuple):
    actor: training.TrainState
    critic: training.TrainState
    target_critic: Any
    value: training.TrainState
    step: Any


def as_batch(data) -> Batch:
    """Any object or mapping with the five transition fields -> Batch."""
    get = (lambda k: data[k]) if isinstance(data, dict) else (lambda k: getattr(data, k))
    return Batch(*(jnp.asarray(get(k)) for k in Batch._fields))


def _nets(cfg: IQLConfig, act_dim: int):
    h, ln = tuple(cfg.hidden), cfg.layer_norm
    return GaussianActor(h, act_dim, layer_norm=ln), TwinQ(h, layer_norm=ln), ValueNet(h, layer_norm=ln)


def optimizers(cfg) -> tuple:
    """(actor, critic, value) optimisers: Adam, the actor's learning rate on a cosine decay over
    cfg.steps (any config with IQLConfig's *_lr and steps fields)."""
    actor_opt = optax.adam(optax.cosine_decay_schedule(cfg.actor_lr, max(cfg.steps, 1)))
    return actor_opt, optax.adam(cfg.critic_lr), optax.adam(cfg.value_lr)


def init(key, cfg: IQLConfig, obs_dim: int, act_dim: int) -> IQLState:
    actor, critic, value = _nets(cfg, act_dim)
    actor_opt, critic_opt, value_opt = optimizers(cfg)
    k_a, k_q, k_v = jax.random.split(key, 3)
    x, a = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    q_params = critic.init(k_q, x, a)
    return IQLState(
        actor=training.create(actor.init(k_a, x), actor_opt),
        critic=training.create(q_params, critic_opt),
        target_critic=q_params,
        value=training.create(value.init(k_v, x), value_opt),
        step=jnp.zeros((), jnp.int32),
    )


def expectile_loss(diff, expectile: float):
    """|τ − 1(diff < 0)| · diff², with diff = Q − V: over-estimates of V cost (1 − τ)."""
    weight = jnp.where(diff > 0, expectile, 1.0 - expectile)
    return weight * diff**2


# The four steps of an IQL update as functions of arrays, shared with recurrent IQL
# (order_jax.baselines.recurrent_iql), which reduces their per-element terms over valid steps.
# `cfg` is any config with IQLConfig's beta, exp_adv_max, discount and tau fields.


def awr_weights(cfg, target_q, v):
    """Advantage weights exp(β (Q − V)), clipped at exp_adv_max."""
    return jnp.minimum(jnp.exp(cfg.beta * (target_q - v)), cfg.exp_adv_max)


def awr_terms(weights, mean, log_std, actions):
    """Per-element weighted log-likelihoods of the data actions (the actor loss is minus their mean)."""
    return weights * gaussian_log_prob(mean, log_std, actions)


def td_target(cfg, rewards, dones, next_v):
    """r + γ (1 − done) V(s'): no bootstrap past a true terminal."""
    return rewards + cfg.discount * (1.0 - dones) * next_v


def td_terms(q1, q2, target):
    """Per-element squared TD errors of both critics."""
    return (q1 - target) ** 2 + (q2 - target) ** 2


def polyak(cfg, params, target_params):
    """The target critic moved a step τ towards the critic."""
    return optax.incremental_update(params, target_params, cfg.tau)


def act(cfg: IQLConfig, actor_params, x, act_dim: int | None = None):
    """Deterministic action tanh(mean) for inputs x [..., obs_dim]."""
    if act_dim is None:
        act_dim = actor_params["params"]["Dense_0"]["bias"].shape[0]
    mean, _ = GaussianActor(tuple(cfg.hidden), act_dim, layer_norm=cfg.layer_norm).apply(actor_params, x)
    return mean


def update(cfg: IQLConfig, state: IQLState, batch: Batch, key=None):
    """One IQL update. Pure; returns (state, metrics)."""
    del key  # the deterministic AWR update needs no randomness
    act_dim = batch.actions.shape[-1]
    actor, critic, value = _nets(cfg, act_dim)
    actor_opt, critic_opt, value_opt = optimizers(cfg)

    tq1, tq2 = critic.apply(state.target_critic, batch.observations, batch.actions)
    target_q = jnp.minimum(tq1, tq2)

    def value_loss(p):
        v = value.apply(p, batch.observations)
        return expectile_loss(target_q - v, cfg.expectile).mean(), v

    (v_loss, v), v_grads = jax.value_and_grad(value_loss, has_aux=True)(state.value.params)
    new_value = training.apply_gradients(state.value, v_grads, value_opt)

    v_new = value.apply(new_value.params, batch.observations)
    weights = awr_weights(cfg, target_q, v_new)

    def actor_loss(p):
        mean, log_std = actor.apply(p, batch.observations)
        return -awr_terms(weights, mean, log_std, batch.actions).mean()

    a_loss, a_grads = jax.value_and_grad(actor_loss)(state.actor.params)
    new_actor = training.apply_gradients(state.actor, a_grads, actor_opt)

    next_v = value.apply(new_value.params, batch.next_observations)
    target = td_target(cfg, batch.rewards, batch.dones, next_v)

    def critic_loss(p):
        q1, q2 = critic.apply(p, batch.observations, batch.actions)
        return td_terms(q1, q2, target).mean(), q1

    (q_loss, q1), q_grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic.params)
    new_critic = training.apply_gradients(state.critic, q_grads, critic_opt)
    new_target = polyak(cfg, new_critic.params, state.target_critic)

    metrics = {"iql/value_loss": v_loss, "iql/actor_loss": a_loss, "iql/critic_loss": q_loss,
               "iql/v": v.mean(), "iql/q": q1.mean(), "iql/adv_weight": weights.mean()}
    return IQLState(new_actor, new_critic, new_target, new_value, state.step + 1), metrics


def make_train(cfg: IQLConfig, data):
    """train(state, key, n) -> (state, metrics[n]): n updates in one scan; `data` stays on device."""
    return training.scan_updates(lambda s, b, k: update(cfg, s, b, k),
                                 lambda k, d: dataset.sample_batch(k, d, cfg.batch_size), as_batch(data))

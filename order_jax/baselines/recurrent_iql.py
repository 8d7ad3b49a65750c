"""IQL_R: recurrent implicit Q-learning in the style of Ni et al. 2022 ("Recurrent model-free
RL can be a strong baseline for many POMDPs"), the paper's recurrent baseline.

Per step the networks read x_t = [õ_t, m_t, a_{t−1}(, r_{t−1})]: õ_t is the standardised
observation with masked factors set to 0 (by `jnp.where`, so NaN in a masked slot never
enters), m_t the mask (1 = observed), a_{t−1} the previous action (0 at an episode's first
step) and, with `prev_reward=True`, the previous (scaled) reward.

Encoders: *separate* GRU encoders for the actor, the twin critic and the value net, each
trained end to end by its own IQL loss. Ni et al. found separate actor/critic encoders the
key to stable recurrent off-policy RL (a shared one is pulled by the actor's and critic's
gradients at once); IQL's three losses (expectile V, AWR actor, TD Q) are applied one after
the other with their own optimisers, so one encoder per network keeps each update exactly
the reference IQL update with a recurrent input. The twin Q heads share one critic GRU (as in
Ni et al.'s code); the target critic is a Polyak copy of that GRU and both heads.

Training data: `dataset.sample_windows` windows of T steps. The GRUs run over T+1 inputs:
x_0..x_{T−1} from the window and x_T from the last step's next observation, so h_{t+1} for
the TD target V(h_{t+1}) comes from the same scan, including at the last step of a window
and at an episode's last (timeout) step, where x_{t+1} is built from next_observations[t],
actions[t], rewards[t] rather than the zero padding. The carry is zeroed at `starts`.
Losses are averaged over valid steps only. Masks come from `masks.training_masks` (scenario
alternating with the update step, η ~ U(eta_range) per window), or from `fixed_mask` [M]
for the variant trained on one fixed observation function.

Public: `RecurrentIQLConfig`, `init`, `update`, `make_update`, `window_sampler`, `make_run`
(unjitted, data as argument, for vmap over seeds), `make_train` (jitted over fixed data),
`features`, `sequence_inputs`, `actor_actions`, `policy_params`, `policy`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from order_jax import iql
from order_jax import masks as masks_lib
from order_jax import training
from order_jax.policies import Policy, memo
from order_jax.data import dataset
from order_jax.nets import MLP, GaussianActor, TwinQ, ValueNet, gru_scan


@dataclass(frozen=True)
class RecurrentIQLConfig:
    gru_hidden: int = 128             # Ni et al.: GRU 128
    embed: Sequence[int] = (128,)     # per-step input MLP before each GRU
    hidden: Sequence[int] = (256, 256)  # actor / Q / V heads on the GRU features
    expectile: float = 0.7
    beta: float = 3.0
    discount: float = 0.99
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    value_lr: float = 3e-4
    batch_size: int = 32              # windows per update
    window: int = 64                  # steps per window (Ni et al.: 64 for long horizons)
    steps: int = 1_000_000            # length of the actor's cosine schedule
    exp_adv_max: float = 100.0
    eta_range: tuple = (0.1, 0.9)     # as the proxy encoder's training masks
    fixed_mask: tuple | None = None   # [M] of 0/1: train on this one observation function
    prev_reward: bool = True          # feed r_{t−1} (Ni et al.'s (o_t, a_{t−1}, r_{t−1}) inputs)
    unroll: int = 1                   # GRU steps per scan iteration (speed only, see nets.gru_scan)
    layer_norm: bool = False          # LayerNorm on the heads' first hidden layer (IQLConfig's)

    def __post_init__(self):
        for name in ("embed", "hidden", "eta_range"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        if self.fixed_mask is not None:
            object.__setattr__(self, "fixed_mask",
                               masks_lib.as_fixed_mask(self.fixed_mask, "RecurrentIQLConfig.fixed_mask"))
        if self.unroll < 1:
            raise ValueError(f"RecurrentIQLConfig: unroll must be >= 1, got {self.unroll}")
        if self.window < 1 or self.batch_size < 1:
            raise ValueError(f"RecurrentIQLConfig: window and batch_size must be >= 1, got "
                             f"{self.window}, {self.batch_size}")


class RecurrentIQLState(NamedTuple):
    actor: training.TrainState        # params {"embed", "gru", "head"}
    critic: training.TrainState
    target_critic: Any
    value: training.TrainState
    norm: Any                         # {"mean" [M], "std" [M], "reward_scale" []}: data, not trained
    step: Any


class _Nets:
    """Flax modules from the config: shared encoder shape, one head per network."""

    def __init__(self, cfg: RecurrentIQLConfig, act_dim: int):
        self.embed = MLP(tuple(cfg.embed), activate_final=True)
        self.gru = nn.GRUCell(features=cfg.gru_hidden)
        ln = cfg.layer_norm
        self.actor = GaussianActor(tuple(cfg.hidden), act_dim, layer_norm=ln)
        self.critic = TwinQ(tuple(cfg.hidden), layer_norm=ln)
        self.value = ValueNet(tuple(cfg.hidden), layer_norm=ln)


def input_dim(cfg: RecurrentIQLConfig, obs_dim: int, act_dim: int) -> int:
    return 2 * obs_dim + act_dim + int(cfg.prev_reward)


def _check_obs_dim(cfg: RecurrentIQLConfig, obs_dim: int) -> None:
    if cfg.fixed_mask is not None and len(cfg.fixed_mask) != obs_dim:
        raise ValueError(f"RecurrentIQLConfig.fixed_mask: expected {obs_dim} entries (one per "
                         f"factor), got {len(cfg.fixed_mask)}")


@partial(jax.jit, static_argnums=(1, 2, 3))
def _init_params(key, cfg: RecurrentIQLConfig, obs_dim: int, act_dim: int):
    """(actor, critic, value) params, each {"embed", "gru", "head"}; jitted because Flax init
    op by op is slow (seconds per network on a loaded 2-core machine)."""
    nets = _Nets(cfg, act_dim)
    keys = jax.random.split(key, 6)
    x = jnp.zeros((1, input_dim(cfg, obs_dim, act_dim)))
    h = jnp.zeros((1, cfg.gru_hidden))
    e = jnp.zeros((1, cfg.embed[-1]))

    def encoder(k):
        k_e, k_g = jax.random.split(k)
        return {"embed": nets.embed.init(k_e, x), "gru": nets.gru.init(k_g, h, e)}

    actor = {**encoder(keys[0]), "head": nets.actor.init(keys[1], h)}
    critic = {**encoder(keys[2]), "head": nets.critic.init(keys[3], h, jnp.zeros((1, act_dim)))}
    value = {**encoder(keys[4]), "head": nets.value.init(keys[5], h)}
    return actor, critic, value


def init(key, cfg: RecurrentIQLConfig, obs_dim: int, act_dim: int, obs_mean=None, obs_std=None,
         reward_scale: float = 1.0) -> RecurrentIQLState:
    """Random networks; `obs_mean`/`obs_std` [M] standardise observations (defaults 0 / 1);
    `reward_scale` is what the dataset's rewards were multiplied by (used only when acting with
    `prev_reward=True`, to put environment rewards on the training scale)."""
    _check_obs_dim(cfg, obs_dim)
    actor, critic, value = _init_params(key, cfg, obs_dim, act_dim)
    actor_opt, critic_opt, value_opt = iql.optimizers(cfg)
    mean = jnp.zeros(obs_dim) if obs_mean is None else jnp.asarray(obs_mean, jnp.float32)
    std = jnp.ones(obs_dim) if obs_std is None else jnp.maximum(jnp.asarray(obs_std, jnp.float32), 1e-6)
    norm = {"mean": mean, "std": std, "reward_scale": jnp.asarray(reward_scale, jnp.float32)}
    return RecurrentIQLState(
        actor=training.create(actor, actor_opt),
        critic=training.create(critic, critic_opt),
        target_critic=critic,
        value=training.create(value, value_opt),
        norm=norm,
        step=jnp.zeros((), jnp.int32),
    )


def step_inputs(norm, cfg: RecurrentIQLConfig, obs, mask, prev_action, prev_reward=None):
    """x_t [..., 2M + A (+1)]: standardised obs with masked factors 0, the mask, a_{t−1}(, r_{t−1})."""
    observed = mask > 0
    clean = jnp.where(observed, obs, 0.0)              # NaN in a masked slot stops here
    x = jnp.where(observed, (clean - norm["mean"]) / norm["std"], 0.0)
    parts = [x, mask.astype(x.dtype), prev_action]
    if cfg.prev_reward:
        if prev_reward is None:
            raise ValueError("RecurrentIQLConfig.prev_reward=True needs prev_reward")
        parts.append(prev_reward[..., None])
    return jnp.concatenate(parts, axis=-1)


def _field(w, name):
    return w[name] if isinstance(w, dict) else getattr(w, name)


def sequence_inputs(norm, cfg: RecurrentIQLConfig, windows, mask):
    """The T+1 GRU inputs of a window batch and their resets.

    windows: `dataset.Windows`-like [B, T, ...]; mask [B, T+1, M]. Input t+1 is built from
    (next_observations[t], actions[t], rewards[t]), i.e. the step that follows step t, unless a
    new episode starts at t+1 (then from that step's own fields). Returns
    (x [B, T+1, F], resets [B, T+1]).
    """
    obs, nxt = _field(windows, "observations"), _field(windows, "next_observations")
    acts, prev_a = _field(windows, "actions"), _field(windows, "prev_actions")
    rews, prev_r = _field(windows, "rewards"), _field(windows, "prev_rewards")
    starts = _field(windows, "starts")
    new_ep = starts[:, 1:] > 0                         # [B, T-1]: step t+1 starts an episode

    def shifted(own, following):
        """[own_0, (own_{t+1} if a new episode starts at t+1 else following_t)_t, following_{T-1}]."""
        ne = new_ep.reshape(new_ep.shape + (1,) * (own.ndim - 2))
        mid = jnp.where(ne, own[:, 1:], following[:, :-1])
        return jnp.concatenate([own[:, :1], mid, following[:, -1:]], axis=1)

    obs_seq = shifted(obs, nxt)
    act_seq = shifted(prev_a, acts)
    rew_seq = shifted(prev_r, rews)
    x = step_inputs(norm, cfg, obs_seq, mask, act_seq, rew_seq)
    resets = jnp.concatenate([starts, jnp.zeros_like(starts[:, :1])], axis=1)
    return x, resets


def features(enc_params, cfg: RecurrentIQLConfig, x, resets=None):
    """GRU features [B, T, H] of inputs x [B, T, F]; the carry starts at 0 and is zeroed at resets."""
    embed = MLP(tuple(cfg.embed), activate_final=True)
    gru = nn.GRUCell(features=cfg.gru_hidden)
    e = embed.apply(enc_params["embed"], x)
    _, hs = gru_scan(gru, enc_params["gru"], jnp.zeros((x.shape[0], cfg.gru_hidden), e.dtype), e,
                     resets, unroll=cfg.unroll)
    return hs


def stacked_features(enc_params_list, cfg: RecurrentIQLConfig, x, resets=None):
    """features() of several encoders of one shape over the same inputs, as one scan
    (vmapped over the stacked parameters): [n, B, T, H]. The update runs its four encoders
    in two such scans instead of five scans one after the other, which on a CPU costs
    about one scan each."""
    enc = [{"embed": p["embed"], "gru": p["gru"]} for p in enc_params_list]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *enc)
    return jax.vmap(lambda p: features(p, cfg, x, resets))(stacked)


def _masks(cfg: RecurrentIQLConfig, key, step, B: int, T: int, M: int):
    if cfg.fixed_mask is not None:
        return jnp.broadcast_to(jnp.asarray(cfg.fixed_mask, jnp.float32), (B, T, M))
    return masks_lib.training_masks(key, step, B, T, M, cfg.eta_range)


def _wmean(x, w):
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def update(cfg: RecurrentIQLConfig, state: RecurrentIQLState, windows, key):
    """One IQL_R update on a window batch (order as iql.update: V, actor, Q, Polyak).

    Two GRU scans: (target critic, value) for the value step, then (actor, critic, new value)
    for the actor and critic steps. The target's and the new value's features are constants
    there (stop_gradient), and the actor and critic losses touch disjoint parameters, so the
    gradient of their sum is each network's own IQL gradient."""
    obs = _field(windows, "observations")
    B, T, M = obs.shape
    actions = _field(windows, "actions")
    nets = _Nets(cfg, actions.shape[-1])
    actor_opt, critic_opt, value_opt = iql.optimizers(cfg)
    mask = _masks(cfg, key, state.step, B, T + 1, M)
    x, resets = sequence_inputs(state.norm, cfg, windows, mask)
    valid = _field(windows, "valid")
    starts = _field(windows, "starts")
    # A transition whose next step starts a new episode inside the window has no h_{t+1} of its
    # own in this scan: it is left out of the TD loss (sample_windows never builds such windows).
    next_new = jnp.concatenate([starts[:, 1:], jnp.zeros_like(starts[:, :1])], axis=1)
    td_w = valid * (1.0 - next_new)
    const = lambda tree: jax.tree.map(jax.lax.stop_gradient, tree)  # noqa: E731

    def value_loss(p):
        h_target, h_value = stacked_features([const(state.target_critic), p], cfg, x, resets)
        tq1, tq2 = nets.critic.apply(state.target_critic["head"], h_target[:, :T], actions)
        target_q = jax.lax.stop_gradient(jnp.minimum(tq1, tq2))
        v = nets.value.apply(p["head"], h_value)[:, :T]
        return _wmean(iql.expectile_loss(target_q - v, cfg.expectile), valid), (v, target_q)

    (v_loss, (v, target_q)), v_grads = jax.value_and_grad(value_loss, has_aux=True)(state.value.params)
    new_value = training.apply_gradients(state.value, v_grads, value_opt)
    rewards, dones = _field(windows, "rewards"), _field(windows, "dones")

    def actor_critic_loss(pa, pc):
        h_actor, h_critic, h_value = stacked_features([pa, pc, const(new_value.params)], cfg, x, resets)
        v_new = jax.lax.stop_gradient(nets.value.apply(new_value.params["head"], h_value))  # [B, T+1]
        weights = iql.awr_weights(cfg, target_q, v_new[:, :T])
        mean, log_std = nets.actor.apply(pa["head"], h_actor[:, :T])
        a_loss = -_wmean(iql.awr_terms(weights, mean, log_std, actions), valid)
        td_target = iql.td_target(cfg, rewards, dones, v_new[:, 1:])
        q1, q2 = nets.critic.apply(pc["head"], h_critic[:, :T], actions)
        q_loss = _wmean(iql.td_terms(q1, q2, td_target), td_w)
        return a_loss + q_loss, (a_loss, q_loss, q1, weights)

    (_, (a_loss, q_loss, q1, weights)), (a_grads, q_grads) = jax.value_and_grad(
        actor_critic_loss, argnums=(0, 1), has_aux=True)(state.actor.params, state.critic.params)
    new_actor = training.apply_gradients(state.actor, a_grads, actor_opt)
    new_critic = training.apply_gradients(state.critic, q_grads, critic_opt)
    new_target = iql.polyak(cfg, new_critic.params, state.target_critic)

    metrics = {"iql_r/value_loss": v_loss, "iql_r/actor_loss": a_loss, "iql_r/critic_loss": q_loss,
               "iql_r/v": _wmean(v, valid), "iql_r/q": _wmean(q1, td_w),
               "iql_r/adv_weight": _wmean(weights, valid), "iql_r/observed": mask.mean()}
    return state._replace(actor=new_actor, critic=new_critic, target_critic=new_target,
                          value=new_value, step=state.step + 1), metrics


def make_update(cfg: RecurrentIQLConfig):
    """update(state, windows, key) -> (state, metrics); pure, jittable, vmappable."""
    return lambda state, windows, key: update(cfg, state, windows, key)


def window_sampler(cfg: RecurrentIQLConfig):
    """sample(key, episodes: dataset.Episodes) -> Windows [batch_size, window]."""
    return lambda key, episodes: dataset.sample_windows(key, episodes, cfg.batch_size, cfg.window)


def make_run(cfg: RecurrentIQLConfig):
    """Unjitted run(state, episodes, key, n) -> (state, metrics[n]) (training.scan_fn): data is an
    argument, so `jax.jit(jax.vmap(run, (0, None, 0, None)), static_argnums=3)` trains seeds at once."""
    return training.scan_fn(make_update(cfg), window_sampler(cfg))


def make_train(cfg: RecurrentIQLConfig, episodes):
    """Jitted train(state, key, n) -> (state, metrics[n]) over fixed on-device `episodes`."""
    return training.scan_updates(make_update(cfg), window_sampler(cfg), episodes)


def actor_actions(actor_params, norm, cfg: RecurrentIQLConfig, obs, mask, prev_actions,
                  resets=None, prev_rewards=None):
    """Deterministic actions [B, T, A] over windows obs/mask [B, T, M] (the scanned form of act).
    `prev_rewards` are on the training scale (already multiplied by the reward scale), whereas
    the policy's `act` takes the environment's raw reward and scales it itself."""
    act_dim = prev_actions.shape[-1]
    x = step_inputs(norm, cfg, obs, mask, prev_actions, prev_rewards)
    mean, _ = GaussianActor(tuple(cfg.hidden), act_dim, layer_norm=cfg.layer_norm).apply(
        actor_params["head"], features(actor_params, cfg, x, resets))
    return mean


def policy_params(state: RecurrentIQLState):
    """What `policy(...)`'s functions take as params: {"actor", "norm"}."""
    return {"actor": state.actor.params, "norm": state.norm}


@memo
def policy(cfg: RecurrentIQLConfig, act_dim: int) -> Policy:
    """IQL_R as a Policy; params = policy_params(state); carry = the actor GRU state [B, H].

    act(params, carry, obs [B, M], mask [B, M], prev_action [B, A], key, prev_reward=None):
    deterministic tanh(mean). With cfg.prev_reward the policy has `uses_reward`, and the
    evaluator passes `prev_reward` [B] (the raw environment reward of the previous step; 0 at an
    episode's first step), put on the training scale here with norm["reward_scale"].
    """
    nets = _Nets(cfg, act_dim)

    def init_carry(params, batch_size):
        return jnp.zeros((batch_size, cfg.gru_hidden), jnp.float32)

    def act(params, carry, obs, mask, prev_action, key, prev_reward=None):
        del key  # deterministic at evaluation, as IQL
        norm = params["norm"]
        if prev_reward is not None:
            prev_reward = prev_reward * norm["reward_scale"]
        x = step_inputs(norm, cfg, obs, mask, prev_action, prev_reward)
        e = nets.embed.apply(params["actor"]["embed"], x)
        carry, h = nets.gru.apply(params["actor"]["gru"], carry, e)
        mean, _ = nets.actor.apply(params["actor"]["head"], h)
        return mean, carry

    return Policy(init_carry, act, uses_reward=bool(cfg.prev_reward))

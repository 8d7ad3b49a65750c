"""IQL: the expectile loss and its fixed point, one update against a numpy reference (value,
AWR with its clip, TD with the terminal mask, Polyak), the actor's cosine schedule, and
learning on a contextual bandit from noisy behaviour data."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import iql


def test_expectile_loss_is_asymmetric():
    d = jnp.array([1.0, -1.0, 2.0, -2.0])
    np.testing.assert_allclose(iql.expectile_loss(d, 0.7), [0.7, 0.3, 2.8, 1.2], rtol=1e-6)
    np.testing.assert_allclose(iql.expectile_loss(d, 0.5), [0.5, 0.5, 2.0, 2.0], rtol=1e-6)


def _bandit(n, key):
    """Best action a* = 0.8·sign(s0)·(1, -1); behaviour acts uniformly at random."""
    k_s, k_a = jax.random.split(key)
    s = jax.random.uniform(k_s, (n, 3), minval=-1, maxval=1)
    best = 0.8 * jnp.sign(s[:, :1]) * jnp.array([1.0, -1.0])
    a = jax.random.uniform(k_a, (n, 2), minval=-1, maxval=1)
    r = -jnp.sum((a - best) ** 2, axis=-1)
    return s, a, r, best


@pytest.mark.slow  # 3000 updates; one update's arithmetic is checked in the fast tier above
def test_iql_beats_behaviour_on_contextual_bandit():
    s, a, r, _ = _bandit(20_000, jax.random.PRNGKey(0))
    data = {"observations": s, "actions": a, "rewards": r, "next_observations": s,
            "dones": jnp.ones_like(r)}
    cfg = iql.IQLConfig(hidden=(64, 64), beta=10.0, steps=3000, actor_lr=1e-3, critic_lr=1e-3, value_lr=1e-3)
    state = iql.init(jax.random.PRNGKey(1), cfg, 3, 2)
    state, metrics = iql.make_train(cfg, data)(state, jax.random.PRNGKey(2), 3000)
    assert metrics["iql/critic_loss"].shape == (3000,)
    assert float(metrics["iql/critic_loss"][-200:].mean()) < float(metrics["iql/critic_loss"][:200].mean())

    s_test, _, _, best = _bandit(2000, jax.random.PRNGKey(3))
    policy_reward = -jnp.sum((iql.act(cfg, state.actor.params, s_test) - best) ** 2, axis=-1).mean()
    behaviour_reward = float(r.mean())
    assert float(policy_reward) > 0.4 * behaviour_reward, (float(policy_reward), behaviour_reward)
    # The expectile value sits above the mean reward of the behaviour (a soft max over actions).
    assert float(metrics["iql/v"][-100:].mean()) > behaviour_reward


# --- one update against a numpy reference --------------------------------------------------
# The reference re-does the forward passes in float64 numpy from the parameter pytrees, so
# nothing of iql.update (nor of the flax modules) is reused to compute the expected values.

def _np_mlp(layers, x, final_relu=False):
    n = len(layers)
    for i in range(n):
        d = layers[f"Dense_{i}"]
        x = x @ np.asarray(d["kernel"], np.float64) + np.asarray(d["bias"], np.float64)
        if i < n - 1 or final_relu:
            x = np.maximum(x, 0.0)
    return x


def _np_v(params, s):
    return _np_mlp(params["params"]["MLP_0"], s)[:, 0]


def _np_q(params, s, a):
    sa = np.concatenate([s, a], -1)
    return tuple(_np_mlp(params["params"][h], sa)[:, 0] for h in ("q1", "q2"))


def _np_actor(params, s):
    p = params["params"]
    h = _np_mlp(p["MLP_0"], s, final_relu=True)
    mean = np.tanh(h @ np.asarray(p["Dense_0"]["kernel"], np.float64) + np.asarray(p["Dense_0"]["bias"]))
    return mean, np.clip(np.asarray(p["log_std"], np.float64), -5.0, 2.0)


@pytest.fixture(scope="module")
def one_update():
    """A batch where a quarter of the transitions are terminal, and a config whose AWR clip
    binds."""
    s, a, r, _ = _bandit(256, jax.random.PRNGKey(4))
    s2 = jax.random.normal(jax.random.PRNGKey(6), s.shape)
    done = (jnp.arange(256) % 4 == 0).astype(jnp.float32)
    batch = iql.Batch(s, a, r, s2, done)
    cfg = iql.IQLConfig(hidden=(16,), beta=30.0, exp_adv_max=1.7, discount=0.9, steps=10)
    state = iql.init(jax.random.PRNGKey(5), cfg, 3, 2)
    # Make V and Q large alike (output biases + 5), so a missing or inverted (1 - done) mask
    # moves the TD target visibly while the advantages Q - V keep their small spread.
    vp = jax.tree.map(lambda x: x, state.value.params)                 # copies to edit
    qp = jax.tree.map(lambda x: x, state.critic.params)
    vp["params"]["MLP_0"]["Dense_1"]["bias"] = vp["params"]["MLP_0"]["Dense_1"]["bias"] + 5.0
    for h in ("q1", "q2"):
        qp["params"][h]["Dense_1"]["bias"] = qp["params"][h]["Dense_1"]["bias"] + 5.0
    state = state._replace(value=state.value._replace(params=vp),
                           critic=state.critic._replace(params=qp), target_critic=qp)
    new, m = jax.jit(lambda st, b: iql.update(cfg, st, b))(state, batch)
    to64 = lambda x: np.asarray(x, np.float64)
    return cfg, state, jax.tree.map(to64, batch), new, jax.device_get(m)


def test_td_target_masks_the_bootstrap_on_terminals(one_update):
    """Critic loss = mean((q1 - y)^2 + (q2 - y)^2), y = r + γ (1 - done) V_new(s')."""
    cfg, state, b, new, m = one_update
    q1, q2 = _np_q(state.critic.params, b.observations, b.actions)
    v_next = _np_v(new.value.params, b.next_observations)
    y = b.rewards + cfg.discount * (1.0 - b.dones) * v_next
    np.testing.assert_allclose(m["iql/critic_loss"], np.mean((q1 - y) ** 2 + (q2 - y) ** 2), rtol=1e-4)
    # The mask matters here: without it (or inverted) the loss is far from the one computed.
    for wrong in (b.rewards + cfg.discount * v_next, b.rewards + cfg.discount * b.dones * v_next):
        assert abs(np.mean((q1 - wrong) ** 2 + (q2 - wrong) ** 2) - m["iql/critic_loss"]) > \
            0.1 * m["iql/critic_loss"]


def test_value_step_is_the_expectile_loss_on_the_target_min(one_update):
    cfg, state, b, _, m = one_update
    tq = np.minimum(*_np_q(state.target_critic, b.observations, b.actions))
    diff = tq - _np_v(state.value.params, b.observations)
    want = np.mean(np.where(diff > 0, cfg.expectile, 1 - cfg.expectile) * diff ** 2)
    np.testing.assert_allclose(m["iql/value_loss"], want, rtol=1e-4)


def test_awr_weights_are_clipped_at_exp_adv_max(one_update):
    """weights = min(exp(β (min target Q - V_new(s))), exp_adv_max); the actor loss is their
    weighted negative Gaussian log-likelihood of the batch's actions."""
    cfg, state, b, new, m = one_update
    tq = np.minimum(*_np_q(state.target_critic, b.observations, b.actions))
    raw = np.exp(cfg.beta * (tq - _np_v(new.value.params, b.observations)))
    w = np.minimum(raw, cfg.exp_adv_max)
    assert 0.1 < np.mean(raw > cfg.exp_adv_max) < 0.9      # the clip binds for some rows only
    np.testing.assert_allclose(m["iql/adv_weight"], w.mean(), rtol=1e-4)
    mean, log_std = _np_actor(state.actor.params, b.observations)
    z = (b.actions - mean) * np.exp(-log_std)
    logp = np.sum(-0.5 * z ** 2 - log_std - 0.5 * np.log(2 * np.pi), -1)
    np.testing.assert_allclose(m["iql/actor_loss"], -np.mean(w * logp), rtol=1e-4)


def test_target_critic_is_polyak_averaged(one_update):
    cfg, state, _, new, _ = one_update
    want = jax.tree.map(lambda t0, c: (1 - cfg.tau) * np.asarray(t0) + cfg.tau * np.asarray(c),
                        state.target_critic, new.critic.params)
    for x, y in zip(jax.tree.leaves(new.target_critic), jax.tree.leaves(want)):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)
    assert int(new.step) == 1 and int(state.step) == 0


def _np_expectile(x, tau):
    """Root of τ Σ_{x>v} (x - v) = (1 - τ) Σ_{x<v} (v - x): a piecewise-linear, increasing
    function of v, solved exactly on the segment between two sorted samples."""
    xs = np.sort(np.asarray(x, np.float64))
    n = len(xs)
    csum = np.concatenate([[0.0], np.cumsum(xs)])
    for k in range(1, n):                  # v in [xs[k-1], xs[k]]: k samples below v
        below, above = csum[k], csum[n] - csum[k]
        # g(v) = (1-τ)(k v - below) - τ(above - (n-k) v) = 0
        v = (tau * above + (1 - tau) * below) / ((1 - tau) * k + tau * (n - k))
        if xs[k - 1] <= v <= xs[k]:
            return v
    raise AssertionError("no root")


def test_value_regression_converges_to_the_expectile_of_the_targets():
    """V on a constant state, trained by iql.update against a frozen critic whose target Q
    varies with the action only, settles at the τ-expectile of the batch's target Q values."""
    n = 64
    a = jax.random.uniform(jax.random.PRNGKey(7), (n, 2), minval=-1, maxval=1)
    s = jnp.zeros((n, 3))
    cfg = iql.IQLConfig(hidden=(8,), expectile=0.8, critic_lr=0.0, actor_lr=0.0, value_lr=3e-2)
    state = iql.init(jax.random.PRNGKey(8), cfg, 3, 2)
    batch = iql.Batch(s, a, jnp.zeros(n), s, jnp.ones(n))

    @jax.jit
    def run(state):
        return jax.lax.scan(lambda st, _: (iql.update(cfg, st, batch)[0], None), state, None, 3000)[0]

    out = run(state)
    tq = np.minimum(*_np_q(state.target_critic, np.zeros((n, 3)), np.asarray(a, np.float64)))
    assert np.ptp(tq) > 0.1                               # a spread the expectile must pick from
    want = _np_expectile(tq, 0.8)
    v = _np_v(out.value.params, np.zeros((1, 3)))[0]
    np.testing.assert_allclose(v, want, atol=2e-3 * np.ptp(tq))
    assert abs(want - np.mean(tq)) > 0.05 * np.ptp(tq)    # and it is not just the mean


def test_actor_learning_rate_follows_a_cosine_decay():
    """With critic and value frozen and a tiny actor step, every Adam step has
    m̂/√v̂ = sign(g) (the gradient is unchanged), so the output bias (initialised at 0, hence
    measured exactly) moves by lr_t = actor_lr · ½(1 + cos(π t / steps)) at step t, and not
    at all once t ≥ steps."""
    s, a, r, _ = _bandit(128, jax.random.PRNGKey(9))
    lr, T = 1e-6, 6
    cfg = iql.IQLConfig(hidden=(8,), steps=T, actor_lr=lr, critic_lr=0.0, value_lr=0.0)
    state = iql.init(jax.random.PRNGKey(10), cfg, 3, 2)
    batch = iql.Batch(s, a, r, s, jnp.ones_like(r))
    upd = jax.jit(lambda st: iql.update(cfg, st, batch)[0])
    bias = [np.asarray(state.actor.params["params"]["Dense_0"]["bias"], np.float64)]
    for _ in range(T + 2):
        state = upd(state)
        bias.append(np.asarray(state.actor.params["params"]["Dense_0"]["bias"], np.float64))
    steps = np.abs(np.diff(np.stack(bias), axis=0))                   # [T + 2, act_dim]
    want = lr * 0.5 * (1 + np.cos(np.pi * np.minimum(np.arange(T + 2), T) / T))
    np.testing.assert_allclose(steps, np.broadcast_to(want[:, None], steps.shape), rtol=2e-3, atol=1e-12)

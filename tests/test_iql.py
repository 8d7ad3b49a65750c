"""IQL: the expectile loss, and learning on a contextual bandit from noisy behaviour data."""

import jax
import jax.numpy as jnp
import numpy as np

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


def test_update_is_pure_and_reproducible():
    s, a, r, _ = _bandit(512, jax.random.PRNGKey(4))
    batch = iql.Batch(s, a, r, s, jnp.zeros_like(r))
    cfg = iql.IQLConfig(hidden=(16,), steps=10)
    state = iql.init(jax.random.PRNGKey(5), cfg, 3, 2)
    upd = jax.jit(lambda st, b, k: iql.update(cfg, st, b, k))
    s1, m1 = upd(state, batch, jax.random.PRNGKey(0))
    s2, m2 = upd(state, batch, jax.random.PRNGKey(0))
    assert int(s1.step) == 1 and int(state.step) == 0
    for x, y in zip(jax.tree.leaves(s1), jax.tree.leaves(s2)):
        np.testing.assert_array_equal(x, y)
    # The target critic moves by τ towards the critic.
    diff = jax.tree.map(lambda t, c, t0: float(jnp.max(jnp.abs(t - ((1 - cfg.tau) * t0 + cfg.tau * c)))),
                        s1.target_critic, s1.critic.params, state.target_critic)
    assert max(jax.tree.leaves(diff)) < 1e-6

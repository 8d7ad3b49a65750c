"""The native backend (order_jax.native_eval, mujoco.batch in float64) against the MJX sweep.

Both run the same rows (start states from MJX's reset, the same masks and policy keys, the
same Policy); float64 vs float32 physics let single episodes drift apart over time, so the
check is: one step from the same state gives the same observation and reward as brax's
env.step (to float32 precision), and a sweep's returns and lengths agree closely episode by
episode on short horizons and in their means (within 3 standard errors of the difference).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from order_jax import envs, evaluate, iql, native_eval, sweep_programs

M, A = 11, 3


def test_unsupported_env_is_refused():
    with pytest.raises(ValueError, match="halfcheetah.*supported: hopper, walker2d"):
        native_eval.evaluate("halfcheetah", None, None, env=object(), log=None)


@pytest.fixture(scope="module")
def hopper():
    return envs.make_env("hopper")


@pytest.mark.slow
def test_one_native_step_is_brax_env_step(hopper):
    env = hopper
    task = native_eval._Task(env)
    state = jax.jit(env.reset)(jax.random.PRNGKey(5))
    q, qd = native_eval.start_states(env, jax.random.PRNGKey(5)[None])     # no MJX forward
    np.testing.assert_array_equal(np.asarray(q[0]), np.asarray(state.pipeline_state.qpos))
    np.testing.assert_array_equal(np.asarray(qd[0]), np.asarray(state.pipeline_state.qvel))
    action = jnp.array([0.3, -0.5, 0.8], jnp.float32)
    nxt = jax.jit(env.step)(state, action)
    m = native_eval.native_model(env)
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = np.asarray(state.pipeline_state.qpos), np.asarray(state.pipeline_state.qvel)
    mujoco.mj_forward(m, d)
    x0 = d.xpos[1, 0]
    d.ctrl[:] = np.asarray(action)
    mujoco.mj_step(m, d, envs.frame_skip(env))
    obs = task.obs(d.xpos[None], d.qpos[None], d.qvel[None])[0]
    reward, unhealthy = task.reward_done(np.array([x0]), d.xpos[None], d.qpos[None], d.qvel[None],
                                         np.asarray(action, np.float64)[None])
    np.testing.assert_allclose(obs, np.asarray(nxt.obs), atol=2e-5)
    np.testing.assert_allclose(reward[0], float(nxt.reward), atol=2e-3)
    assert bool(unhealthy[0]) == bool(nxt.done)


@pytest.mark.slow
def test_native_sweep_agrees_with_the_mjx_sweep(hopper, monkeypatch):
    # The MJX sweep compiled as eval.py compiles it (evaluate.SWEEP_COMPILER_OPTIONS), not at the
    # tests' XLA level 0 (conftest), where running its 2,880 hopper steps took longer than any
    # compile: the test took 129 s so and 36 s this way, alone on 2 cores.
    monkeypatch.setattr(evaluate, "compiler_options", lambda: dict(evaluate.SWEEP_COMPILER_OPTIONS))
    cfg = iql.IQLConfig(hidden=(16, 16))
    actor = iql.init(jax.random.PRNGKey(3), cfg, M, A).actor.params
    policy = sweep_programs.runtime_fill_policy(cfg, M)
    params = {"actor": actor, "fill": jnp.int32(sweep_programs.FILL_CODES["last"])}
    sweep = evaluate.SweepConfig(scenarios=("dynamic", "reduction"), ratios=(0.0, 0.5),
                                 seeds=(0, 1), episodes=8, episode_length=60, block_rows=8,
                                 queue_rows=16)
    mjx_r = evaluate.evaluate("hopper", policy, params, sweep, env=hopper, log=None)
    nat_r = native_eval.evaluate("hopper", policy, params, sweep, env=hopper, log=None)
    assert nat_r.timings["backend"] == "native" and nat_r.physics["precision"] == "float64"
    a, b = mjx_r.returns.ravel(), nat_r.returns.ravel()
    assert len(np.unique(a)) > 10                                   # the episodes differ
    assert np.mean(mjx_r.lengths.ravel() == nat_r.lengths.ravel()) >= 0.8
    close = np.abs(a - b) <= 0.02 * np.abs(a) + 0.5
    assert close.mean() >= 0.8, (a, b)
    diff = a - b
    assert abs(diff.mean()) <= 3 * diff.std(ddof=1) / np.sqrt(diff.size) + 1e-3
    # and the same structure: η = 0 is the same cell in both scenarios, in both backends
    np.testing.assert_array_equal(nat_r.returns[0, 0], nat_r.returns[1, 0])


@pytest.mark.slow
def test_native_sweep_corrupts_the_readings_and_strength_zero_is_the_clean_run(hopper):
    """The corruption scenarios on the native backend: s = 0 rows `==` the clean (dynamic,
    η = 0) rows of the same sweep (every row steps in one batch, so no slot effect), s = 1 rows
    differ in every scenario."""
    cfg = iql.IQLConfig(hidden=(16, 16))
    actor = iql.init(jax.random.PRNGKey(3), cfg, M, A).actor.params
    policy = sweep_programs.runtime_fill_policy(cfg, M)
    params = {"actor": actor, "fill": jnp.int32(sweep_programs.FILL_CODES["zero"])}
    sweep = evaluate.SweepConfig(scenarios=("dynamic", "noise", "stale", "delay", "stuck"),
                                 ratios=(0.0, 1.0), seeds=(0,), episodes=6, episode_length=60,
                                 corruption_scale=(0.5,) * M)
    r = native_eval.evaluate("hopper", policy, params, sweep, env=hopper, log=None)
    for i in range(1, 5):
        np.testing.assert_array_equal(r.returns[i, 0], r.returns[0, 0])
        assert not np.array_equal(r.returns[i, 1], r.returns[0, 0]), sweep.scenarios[i]

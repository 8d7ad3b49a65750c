"""Tests for order_jax.envs: specs vs the real brax envs, physics options, scores, errors.

Kept fast: envs are loaded once per module, shapes come from jax.eval_shape (tracing only),
and a single jitted 5-step hopper rollout checks the factor layout against the physics state.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import envs


@pytest.fixture(scope="module")
def hopper():
    return envs.make_env("hopper")


@pytest.mark.parametrize("name", sorted(n for n in envs.ENV_SPECS if not n.startswith("maze2d")))
def test_spec_matches_brax_env(name):
    spec = envs.get_spec(name)
    env = envs.make_env(name)
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    assert state.obs.shape == (spec.obs_dim,)
    assert env.action_size == spec.act_dim
    assert len(spec.factor_names) == spec.obs_dim == spec.num_factors
    assert len(set(spec.factor_names)) == spec.obs_dim
    assert float(env.dt) == pytest.approx(spec.dt)
    # obs = qpos[1:] ++ qvel: the names must say so, in order
    nq, nv = env.sys.nq, env.sys.nv
    assert spec.factor_names[0] == "qpos[1]" and spec.factor_names[nq - 1] == "qvel[0]"
    assert spec.obs_dim == (nq - 1) + nv
    # joint labels come from the model itself
    mj = env.sys.mj_model
    model_joints = [mj.joint(i).name for i in range(mj.njnt)]
    assert list(spec.joint_names) == model_joints[1:] + model_joints
    assert envs.physics_of(env) == spec.physics
    assert spec.episode_length == 1000


def test_physics_options_applied(hopper):
    spec = envs.get_spec("hopper")
    assert envs.physics_of(hopper) == spec.physics
    custom = envs.make_env("hopper", {"iterations": 2, "ls_iterations": 3})
    assert envs.physics_of(custom) == envs.PhysicsOptions(2, 3)
    assert custom.sys.opt.iterations == 2 and custom.sys.opt.ls_iterations == 3
    default = envs.make_env("hopper", "default")
    assert envs.physics_of(default) == envs.MJX_DEFAULT
    # the fast and default settings really differ for hopper, so the choice is not a no-op
    assert envs.physics_of(default) != envs.physics_of(hopper)


def test_bad_physics_options():
    with pytest.raises(ValueError, match="iterations"):
        envs.PhysicsOptions(iterations=0)
    with pytest.raises(ValueError, match="unknown physics option"):
        envs.PhysicsOptions.from_any({"iters": 3})
    with pytest.raises(ValueError, match="unknown physics preset"):
        envs.PhysicsOptions.from_any("turbo")


@pytest.mark.slow
def test_rollout_obs_follow_factor_layout(hopper):
    """obs[0] is torso z, obs[1:5] = qpos[2:6], obs[5:] = clip(qvel, -10, 10)."""
    reset, step = envs.reset_step_fns(hopper)

    @jax.jit
    def roll(key):
        s = reset(jax.random.split(key, 3))

        def body(s, a):
            s = step(s, a)
            ps = s.pipeline_state
            return s, (s.obs, ps.q, ps.qd, ps.x.pos[:, 0, 2], s.reward, s.done)

        acts = jnp.tile(jnp.array([0.3, -0.2, 0.1]), (5, 3, 1))
        return jax.lax.scan(body, s, acts)[1]

    obs, q, qd, torso_z, rew, done = jax.device_get(roll(jax.random.PRNGKey(1)))
    assert obs.shape == (5, 3, 11)
    assert np.all(np.isfinite(obs))
    names = envs.get_spec("hopper").factor_names
    np.testing.assert_allclose(obs[..., names.index("qpos[1]")], torso_z, rtol=1e-6)
    np.testing.assert_allclose(obs[..., 1:5], q[..., 2:6], rtol=1e-6)
    np.testing.assert_allclose(obs[..., 5:], np.clip(qd, -10, 10), rtol=1e-6)
    # standing start, 5 steps: healthy, reward ~ 1 (healthy) + forward - ctrl cost
    assert np.all(done == 0)
    assert np.all(np.abs(rew - 1.0) < 0.5)


@pytest.mark.parametrize("name,ret,score", [
    # Scores of D4RL's formula with the reference returns of its infos.py (REF_MIN_SCORE /
    # REF_MAX_SCORE, the same for every dataset of an env), worked out by hand:
    # hopper (-20.272305, 3234.3), walker2d (1.629008, 4592.3), halfcheetah (-280.178953, 12135.0).
    ("hopper", 1500.0, 46.711892), ("walker2d", 1000.0, 21.747823), ("halfcheetah", 5000.0, 42.530027)])
def test_normalized_score_matches_hand_computed_d4rl_scores(name, ret, score):
    assert float(envs.normalized_score(name, ret)) == pytest.approx(score, abs=1e-5)
    # any array shape, and it stays a jax array under jit
    r = np.full((2, 3), ret)
    assert envs.normalized_score(name, r).shape == (2, 3)
    j = jax.jit(lambda x: envs.normalized_score(name, x))(jnp.asarray(r, jnp.float32))
    np.testing.assert_allclose(np.asarray(j), score, rtol=1e-5)


def test_unknown_env_error():
    with pytest.raises(ValueError) as err:
        envs.get_spec("ant")
    msg = str(err.value)
    assert "ant" in msg
    for name in ("hopper", "walker2d", "halfcheetah"):
        assert name in msg
    with pytest.raises(ValueError, match="known environments"):
        envs.make_env("humanoid")


def test_benchmark_env_without_termination():
    env = envs.make_env("hopper", terminate=False)
    assert env.unwrapped._terminate_when_unhealthy is False
    assert envs.physics_of(env) == envs.get_spec("hopper").physics
    with pytest.raises(ValueError, match="halfcheetah"):
        envs.make_env("halfcheetah", terminate=False)

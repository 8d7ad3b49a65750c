"""maze2d env (order_jax.maze): layouts, geometry, reward, walls in the simulator, the spec.

The layout and reward tests are numpy/hand-checked and fast; the simulator tests (walls over
10k random steps, the step reward) share one compiled rollout and are marked slow.
"""

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import config, envs, maze

RESULTS = pathlib.Path(__file__).resolve().parents[1] / "docs" / "results"


def test_layouts_hand_checked():
    u = maze.parse_layout("umaze")
    assert u.shape == (5, 5) and u.goal == (1, 1)
    assert [tuple(c) for c in u.free] == [(1, 1), (1, 2), (1, 3), (2, 3), (3, 1), (3, 2), (3, 3)]
    assert maze.parse_layout("medium").goal == (6, 6)
    assert maze.parse_layout("large").goal == (7, 9)
    assert maze.parse_layout("large").shape == (9, 12)
    with pytest.raises(ValueError, match="unknown maze layout 'tiny'.*umaze"):
        maze.parse_layout("tiny")


def test_geometry_hand_checked():
    u = maze.parse_layout("umaze")
    # walls sit 0.2 below the integer grid: cell (1, 1) spans [0.3, 1.3) x [0.3, 1.3)
    assert maze.cell_of(u, [[0.31, 1.29], [1.31, 1.0], [0.29, 1.0]]).tolist() == [[1, 1], [2, 1], [0, 1]]
    assert maze.in_wall(u, np.array([[1.0, 1.0], [2.0, 1.0], [2.0, 3.0], [0.29, 2.0]])).tolist() == \
        [False, True, False, True]
    # a disc of radius 0.1 at x = 0.35 overlaps the wall row 0 (which ends at x = 0.3)
    assert maze.in_wall(u, np.array([[0.35, 2.0], [0.45, 2.0]]), radius=0.1).tolist() == [True, False]


def test_reward_hand_checked():
    goal = (1.0, 1.0)
    xy = jnp.array([[1.0, 1.0], [1.5, 1.0], [1.0, 1.51], [0.5, 1.0], [3.0, 3.0]])
    sparse = np.asarray(maze.reward_of(xy, goal, "sparse"))
    assert sparse.tolist() == [1.0, 1.0, 0.0, 1.0, 0.0]   # 0.5 away counts (<=), 0.51 not
    dense = np.asarray(maze.reward_of(xy, goal, "dense"))
    np.testing.assert_allclose(dense, np.exp(-np.array([0.0, 0.5, 0.51, 0.5, np.sqrt(8.0)])),
                               rtol=1e-6)
    with pytest.raises(ValueError, match="unknown maze reward 'shaped'"):
        maze.reward_of(xy, goal, "shaped")


def test_env_names():
    assert maze.env_name_parts("maze2d-umaze") == ("umaze", "sparse")
    assert maze.env_name_parts("maze2d-large-dense") == ("large", "dense")
    assert maze.env_name_parts("maze2d-huge") is None and maze.env_name_parts("hopper") is None


@pytest.mark.parametrize("name", ["maze2d-umaze", "maze2d-medium", "maze2d-large",
                                  "maze2d-umaze-dense", "maze2d-medium-dense", "maze2d-large-dense"])
def test_specs(name):
    spec = envs.get_spec(name)
    assert (spec.obs_dim, spec.act_dim) == (4, 2)
    assert spec.factor_names == ("x", "y", "vx", "vy")
    assert spec.episode_length == {"umaze": 300, "medium": 600, "large": 800}[name.split("-")[1]]
    assert spec.reference == "measured" and len(spec.d4rl_published) == 2
    assert spec.d4rl_expert > spec.d4rl_random


def test_references_match_committed_measurement():
    """The normalisation constants in envs.py are the ones in the committed result file."""
    data = json.loads((RESULTS / "maze-references.json").read_text())
    for row in data["rows"]:
        for reward in ("sparse", "dense"):
            name = f"maze2d-{row['layout']}" + ("-dense" if reward == "dense" else "")
            spec = envs.get_spec(name)
            assert spec.d4rl_random == pytest.approx(row[f"random_{reward}"]["mean"], abs=1e-3)
            assert spec.d4rl_expert == pytest.approx(row[f"expert_{reward}"]["mean"], abs=1e-3)


def test_env_defaults_in_presets():
    m = config.preset("quick", env="maze2d-umaze")
    h = config.preset("quick", env="hopper")
    assert m.scale_rewards is False and h.scale_rewards is True
    assert (m.head.expectile, m.head.beta) == (m.raw.expectile, m.raw.beta) == (0.9, 10.0)
    assert (h.head.expectile, h.head.beta) == (0.7, 3.0)
    assert config.preset("quick", env="maze2d-medium", scale_rewards=True).scale_rewards is True


def test_env_iql_settings_reach_every_iql_of_a_run(monkeypatch):
    """The baselines' IQL heads (IQL_R, the continuous head) take the env's IQL settings as
    the decision head and raw IQL do (values no preset has, so none is there by chance); a
    locomotion env keeps the preset's."""
    from order_jax.experiments import phases

    monkeypatch.setitem(config.ENV_DEFAULTS, "maze2d", {"scale_rewards": False, "expectile": 0.85, "beta": 7.0,
                                                        "layer_norm": True})
    for name in config.PRESETS:
        m, t = phases.preset(name, env="maze2d-umaze"), config.preset(name, env="maze2d-umaze")
        for c in (m.iql_r, m.cont_head, t.head, t.raw):
            assert (c.expectile, c.beta, c.layer_norm) == (0.85, 7.0, True)
        h = phases.preset(name, env="hopper")
        assert (h.iql_r.expectile, h.iql_r.beta) == (phases.preset(name).iql_r.expectile,
                                                     phases.preset(name).iql_r.beta) != (0.85, 7.0)
        assert not (h.iql_r.layer_norm or config.preset(name, env="hopper").head.layer_norm)


def test_make_env_sizes():
    env = envs.make_env("maze2d-medium")
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    assert state.obs.shape == (4,) and env.action_size == 2
    assert envs.physics_of(env) == envs.get_spec("maze2d-medium").physics
    assert float(env.dt) == pytest.approx(0.01)
    mj = env.sys.mj_model
    assert mj.body_mass[1] == pytest.approx(1000 * 4 / 3 * np.pi * 0.1 ** 3)
    assert list(mj.actuator_gear[:, 0]) == [100.0, 100.0]


@pytest.fixture(scope="module")
def random_rollout():
    """20 balls x 500 uniform-random steps in umaze (10k steps)."""
    env = envs.make_env("maze2d-umaze")
    B, T = 20, 500

    @jax.jit
    def roll(key):
        k0, k1 = jax.random.split(key)
        s = jax.vmap(env.reset)(jax.random.split(k0, B))
        acts = jax.random.uniform(k1, (T, B, 2), minval=-1.0, maxval=1.0)

        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, (s.obs, s.reward, s.done)

        return s.obs, jax.lax.scan(body, s, acts)[1]

    obs0, (obs, rew, done) = jax.device_get(roll(jax.random.PRNGKey(3)))
    return env, np.asarray(obs0), np.asarray(obs), np.asarray(rew), np.asarray(done)


@pytest.mark.slow
def test_ball_never_passes_a_wall(random_rollout):
    env, obs0, obs, _, _ = random_rollout
    lay = maze.parse_layout("umaze")
    xy = np.concatenate([obs0[None], obs])[..., :2].astype(np.float64)
    assert xy.shape[0] * xy.shape[1] >= 10_000
    # the cell holding the ball's centre (from the layout geometry) is free at every step
    cells = maze.cell_of(lay, xy)
    assert not lay.walls[cells[..., 0], cells[..., 1]].any()
    assert not maze.in_wall(lay, xy).any()
    # contacts are soft: the ball may sink a little into a wall, never deeply
    assert not maze.in_wall(lay, xy, radius=maze.BALL_RADIUS - 0.05).any()
    # and the test is not vacuous: the ball does reach the walls
    assert maze.in_wall(lay, xy, radius=maze.BALL_RADIUS + 0.01).mean() > 0.01
    # velocities stay near the clip (D4RL clips qvel to 5 before each step)
    assert np.abs(obs[..., 2:]).max() < 6.0


@pytest.mark.slow
def test_step_reward_and_no_termination(random_rollout):
    env, _, obs, rew, done = random_rollout
    d = np.linalg.norm(obs[..., :2].astype(np.float64) - np.array([1.0, 1.0]), axis=-1)
    np.testing.assert_array_equal(rew, (d <= 0.5).astype(np.float32))
    assert rew.sum() > 0 and (rew == 0).any()
    assert not done.any()

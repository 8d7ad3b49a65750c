"""maze2d planner and dataset generator (order_jax.data.maze_planner).

Fast: BFS paths against hand-checked layout paths and against an independent all-pairs
distance computation, episode cutting of parallel streams on a synthetic case, CLI errors.
Slow (one MJX compile each): the controller reaching its goals, the generated dataset through
`collect`'s CLI (episode semantics, rewards, stream continuity), `collect score`.
"""

import numpy as np
import pytest

from order_jax import maze
from order_jax.data import collect, formats
from order_jax.data import maze_planner as mp


def _path_cells(tables, start, goal):
    g, s = tables.index[goal], tables.index[start]
    return [tuple(tables.cells[i]) for i in tables.path[g, s, :tables.length[g, s]]]


def test_umaze_path_hand_checked():
    t = mp.path_tables(maze.parse_layout("umaze"))
    # the U: down the right column and back along the top row (the only path)
    assert _path_cells(t, (3, 1), (1, 1)) == [(3, 2), (3, 3), (2, 3), (1, 3), (1, 2), (1, 1)]
    assert _path_cells(t, (1, 1), (3, 1)) == [(1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
    assert _path_cells(t, (2, 3), (2, 3)) == [(2, 3)]     # start at the target: one waypoint


def test_medium_path_hand_checked():
    t = mp.path_tables(maze.parse_layout("medium"))
    p = _path_cells(t, (1, 1), (6, 6))
    # counted by hand on the layout: 10 moves, and every one of them goes through the
    # corridor (3, 2)-(3, 3)-(3, 4) and then (4, 4)-(4, 5)-(4, 6)-(5, 6)
    assert len(p) == 10 and p[-1] == (6, 6)
    for cell in [(3, 2), (3, 3), (3, 4), (4, 4), (4, 5), (4, 6), (5, 6)]:
        assert cell in p


@pytest.mark.parametrize("layout", list(maze.LAYOUTS))
def test_paths_are_shortest_valid_paths(layout):
    """Every path steps between 4-adjacent free cells and is as long as the all-pairs
    shortest distance computed independently (Floyd-Warshall on the adjacency matrix)."""
    lay = maze.parse_layout(layout)
    t = mp.path_tables(lay)
    C = len(t.cells)
    adj = np.abs(t.cells[:, None, :] - t.cells[None, :, :]).sum(-1) == 1
    dist = np.where(adj, 1.0, np.inf)
    np.fill_diagonal(dist, 0.0)
    for k in range(C):
        dist = np.minimum(dist, dist[:, k:k + 1] + dist[k:k + 1, :])
    for g in range(C):
        for s in range(C):
            n = t.length[g, s]
            seq = [s] + list(t.path[g, s, :n]) if g != s else [s]
            assert seq[-1] == g
            for a, b in zip(seq[:-1], seq[1:]):
                assert adj[a, b]
            assert len(seq) - 1 == dist[g, s]


def test_cut_streams_hand_checked():
    """2 streams x 5 steps, goal re-draws at (0, 1) and (1, 3): episodes end there and at each
    stream's end; n = 8 keeps stream 0 and the first 3 rows of stream 1."""
    B, T = 2, 5
    ends = np.zeros((B, T), bool)
    ends[0, 1] = ends[1, 3] = True
    out = {"observations": np.arange(B * T * 4, dtype=np.float32).reshape(B, T, 4),
           "actions": np.zeros((B, T, 2)), "rewards": np.arange(B * T, dtype=np.float32).reshape(B, T),
           "next_observations": np.zeros((B, T, 4)), "ends": ends, "goals": np.zeros((B, T, 2))}
    a = mp.cut_streams(out, 8)
    assert a["timeouts"].tolist() == [False, True, False, False, True, False, False, True]
    assert not a["terminals"].any()
    assert a["rewards"].tolist() == [0, 1, 2, 3, 4, 5, 6, 7]
    np.testing.assert_array_equal(a["observations"][5], out["observations"][1, 0])
    assert a["infos/goal"].shape == (8, 2)


def test_dataset_stats_hand_checked(tmp_path):
    ends = np.zeros((2, 5), bool)
    ends[0, 1] = ends[1, 3] = True
    out = {"observations": np.zeros((2, 5, 4)), "actions": np.zeros((2, 5, 2)),
           "rewards": np.arange(10, dtype=np.float32).reshape(2, 5),
           "next_observations": np.zeros((2, 5, 4)), "ends": ends, "goals": np.zeros((2, 5, 2))}
    path = tmp_path / "d.hdf5"
    formats.write_dataset(path, mp.cut_streams(out, 8), {"env": "maze2d-umaze", "episode_length": 2,
                                                         "collection": {"num_envs": 2}})
    s = collect.dataset_stats(str(path))
    # episodes rows [0, 1], [2, 4], [5, 7]: lengths 2, 3, 3; returns 1, 9, 18
    assert (s["transitions"], s["episodes"], s["episodes_at_limit"]) == (8, 3, 2)
    assert s["mean_length"] == pytest.approx(8 / 3) and s["mean_return"] == pytest.approx(28 / 3)
    assert s["reward_mean"] == pytest.approx(3.5) and s["num_envs"] == 2


def test_wants_and_cli_errors(tmp_path, capsys):
    assert mp.wants(["--env", "maze2d-umaze", "--out", "x"])
    assert mp.wants(["score", "--env=maze2d-large"])
    assert not mp.wants(["--env", "hopper", "--level", "medium"])
    with pytest.raises(SystemExit) as e:
        collect.main(["--env", "maze2d-huge", "--out", str(tmp_path / "x.hdf5")])
    assert e.value.code == 2
    assert "unknown maze2d environment 'maze2d-huge'" in capsys.readouterr().err
    assert collect.main(["--env", "maze2d-umaze", "--out", str(tmp_path / "x.hdf5"),
                         "--transitions", "1"]) == 2
    assert "--transitions must be >= 2" in capsys.readouterr().err
    assert not (tmp_path / "x.hdf5").exists()


@pytest.mark.slow
@pytest.mark.parametrize("layout", ["medium"])   # umaze's planner: test_score_cli_...
def test_controller_reaches_the_goal(layout):
    """The noise-free planner from random starts reaches the layout's goal in every episode
    and stays there (the last 20 steps all within 0.5 of the goal)."""
    from order_jax import envs

    name = f"maze2d-{layout}"
    spec = envs.get_spec(name)
    env = envs.make_env(name)
    f = mp.make_scorer(env, 12, spec.episode_length, "expert")
    import jax

    rets, _, pos = jax.device_get(f(jax.random.PRNGKey(5)))
    d = np.linalg.norm(np.asarray(pos, np.float64) - np.array(maze.parse_layout(layout).goal), axis=-1)
    assert (d.min(1) < 0.1).all()
    assert (d[:, -20:] <= 0.5).all()
    np.testing.assert_allclose(rets, (d <= 0.5).sum(1))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("maze") / "umaze.hdf5"
    assert collect.main(["--env", "maze2d-umaze", "--out", str(path), "--transitions", "6000",
                         "--num-envs", "4", "--seed", "1"]) == 0
    return formats.read_dataset(str(path), env="maze2d-umaze")


@pytest.mark.slow
def test_generated_dataset_semantics(dataset):
    a, meta = dataset
    n = 6000
    assert a["observations"].shape == (n, 4) and a["actions"].shape == (n, 2)
    assert meta["level"] == "planner" and meta["collection"]["num_envs"] == 4
    assert not a["terminals"].any() and a["timeouts"][-1]
    assert np.abs(a["actions"]).max() <= 1.0
    ends = np.flatnonzero(a["timeouts"])
    starts = np.concatenate([[0], ends[:-1] + 1])
    lengths = ends - starts + 1
    stream_ends = {1499, 2999, 4499, 5999}    # 4 streams of 1500 steps
    goal = a["infos/goal"]
    for s, e in zip(starts, ends):
        # one goal per episode, a new one after it (D4RL re-draws at every cut)
        assert np.all(goal[s:e + 1] == goal[s])
        assert e - s + 1 <= 301                   # ts >= 300 ends a segment: at most 301 rows
        if e not in stream_ends and e - s + 1 < 301:
            # cut because the controller solved: within 0.1 of the goal's cell
            assert np.linalg.norm(a["observations"][e, :2] - np.round(goal[e])) < 0.1
    assert lengths.mean() < 301 and len(ends) > 20
    # one physical stream: next_observations[t] is observations[t + 1] inside every stream
    inner = np.setdiff1d(np.arange(n - 1), list(stream_ends))
    np.testing.assert_array_equal(a["next_observations"][inner], a["observations"][inner + 1])
    # D4RL's relabelling: sparse reward of the observation w.r.t. the layout's goal (1, 1)
    d = np.linalg.norm(a["observations"][:, :2].astype(np.float64) - 1.0, axis=-1)
    np.testing.assert_array_equal(a["rewards"], (d <= 0.5).astype(np.float32))
    assert a["rewards"].sum() > 0
    # the ball stays out of the walls under noisy control too
    assert not maze.in_wall(maze.parse_layout("umaze"), a["observations"][:, :2]).any()


@pytest.mark.slow
def test_score_cli_prints_the_locomotion_line(capsys, tmp_path):
    out = tmp_path / "s.json"
    assert collect.main(["score", "--env", "maze2d-umaze", "--level", "expert", "--episodes", "8",
                         "--json", str(out)]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("normalised score ") and "over 8 episodes" in last
    import json

    s = json.loads(out.read_text())
    assert s["normalized"] > 80 and s["normalized_d4rl"] > 80 and len(s["returns"]) == 8
    # the planner reaches the goal in every episode: >= 50 of its 300 steps within 0.5 of it
    assert min(s["returns"]) >= 50

"""Tests for order_jax.data.dataset: episode boundaries, returns, reward scaling, statistics
and on-device batch/window sampling, each checked against a plain NumPy reference."""

import os

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax.data import dataset as ds
from order_jax.data.formats import read_dataset


def synthetic(lengths=(5, 3, 8, 1, 6), ending=("terminal", "timeout", "mismatch", "terminal", "none"),
              m=4, a=2, seed=0):
    """Episodes laid end to end. Within an episode next_obs[i] == obs[i+1]; an episode ends by a
    terminal flag, a timeout flag, or silently ('mismatch': next row starts elsewhere)."""
    rng = np.random.default_rng(seed)
    obs, nxt, term, tout = [], [], [], []
    for length, how in zip(lengths, ending):
        states = rng.normal(size=(length + 1, m)).astype(np.float32)
        obs.append(states[:-1])
        nxt.append(states[1:])
        t = np.zeros(length, bool)
        o = np.zeros(length, bool)
        if how == "terminal":
            t[-1] = True
        elif how == "timeout":
            o[-1] = True
        term.append(t)
        tout.append(o)
    n = sum(lengths)
    obs = np.concatenate(obs)
    obs[:, 0] = np.arange(n)  # row id, to check sampled fields come from one row
    nxt = np.concatenate(nxt)
    nxt[:-1, 0] = np.arange(1, n)  # keep within-episode continuity after writing ids
    nxt[-1, 0] = n
    arrays = {
        "observations": obs,
        "actions": rng.uniform(-1, 1, size=(n, a)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "next_observations": nxt,
        "terminals": np.concatenate(term),
        "timeouts": np.concatenate(tout),
    }
    # Flagged endings: make next_obs equal the next row's obs, so only the flag splits there;
    # 'mismatch' endings: make them differ (and no flag is set).
    first = np.cumsum((0,) + tuple(lengths))
    for k, how in enumerate(ending[:-1]):
        i = first[k + 1] - 1
        arrays["next_observations"][i] = arrays["observations"][i + 1]
        if how == "mismatch":
            arrays["next_observations"][i, 1] += 1.0
    return arrays, list(lengths)


def reference_split(arrays):
    """The IQL reference's split_into_trajectories (dones_float from obs mismatch or
    terminals; plus timeouts, which it drops rows for instead), as lists of row indices."""
    obs, nxt = arrays["observations"], arrays["next_observations"]
    n = len(obs)
    dones = np.zeros(n)
    for i in range(n - 1):
        if (np.linalg.norm(obs[i + 1] - nxt[i]) > 1e-6 or arrays["terminals"][i] == 1.0
                or arrays["timeouts"][i]):
            dones[i] = 1
    dones[-1] = 1
    trajs = [[]]
    for i in range(n):
        trajs[-1].append(i)
        if dones[i] == 1.0 and i + 1 < n:
            trajs.append([])
    return trajs


def test_episode_ends_match_reference_split():
    arrays, lengths = synthetic()
    trajs = reference_split(arrays)
    assert [len(t) for t in trajs] == lengths
    first, lens = ds.episode_bounds(ds.episode_ends(arrays))
    assert lens.tolist() == lengths
    assert first.tolist() == [t[0] for t in trajs]


def test_episode_returns_and_reward_scaling_match_numpy():
    arrays, _ = synthetic(lengths=(7, 4, 9, 2, 5, 3), ending=("terminal", "timeout", "mismatch") * 2)
    trajs = reference_split(arrays)
    rets = np.array([sum(float(arrays["rewards"][i]) for i in t) for t in trajs])
    data = ds.from_arrays(arrays)
    np.testing.assert_allclose(ds.episode_returns(data.rewards, data.episode_ends), rets, rtol=1e-5)
    # Reference IQL normalize(): rewards /= (max_return - min_return); rewards *= 1000.
    want = arrays["rewards"] / (rets.max() - rets.min()) * 1000.0
    scaled, factor = ds.scale_rewards(data)
    np.testing.assert_allclose(np.asarray(scaled.rewards), want, rtol=1e-5)
    assert factor == pytest.approx(1000.0 / (rets.max() - rets.min()))
    new_rets = ds.episode_returns(scaled.rewards, scaled.episode_ends)
    assert new_rets.max() - new_rets.min() == pytest.approx(1000.0, rel=1e-5)
    np.testing.assert_array_equal(np.asarray(scaled.observations), np.asarray(data.observations))


def test_scale_rewards_refuses_equal_returns():
    arrays, _ = synthetic(lengths=(4,), ending=("terminal",))
    with pytest.raises(ValueError, match="different returns"):
        ds.scale_rewards(ds.from_arrays(arrays))


def test_from_arrays_dones_are_true_terminals_only():
    arrays, _ = synthetic()
    data = ds.from_arrays(arrays)
    assert all(x.dtype == jnp.float32 for x in data)
    np.testing.assert_array_equal(np.asarray(data.dones), arrays["terminals"].astype(np.float32))
    # timeout and mismatch endings are episode ends but not dones (value is bootstrapped there)
    ends = np.asarray(data.episode_ends)
    assert ends.sum() == 5 and np.asarray(data.dones).sum() == 2


def test_from_arrays_action_clip():
    arrays, _ = synthetic()
    arrays["actions"][0] = [1.0, -1.0]
    data = ds.from_arrays(arrays, action_clip=1 - 1e-5)
    assert float(jnp.abs(data.actions).max()) <= 1 - 1e-5 + 1e-7


def test_dataset_stats_match_numpy():
    arrays, lengths = synthetic()
    rets = np.array([arrays["rewards"][t].astype(np.float64).sum() for t in reference_split(arrays)])
    for src in (arrays, ds.from_arrays(arrays)):
        s = ds.dataset_stats(src)
        assert s["num_transitions"] == sum(lengths) and s["num_episodes"] == len(lengths)
        assert s["num_terminals"] == 2
        assert s["length_min"] == 1 and s["length_max"] == 8
        assert s["return_mean"] == pytest.approx(rets.mean(), rel=1e-5)
        assert s["return_std"] == pytest.approx(rets.std(), rel=1e-5)
        assert s["return_min"] == pytest.approx(rets.min(), rel=1e-5)
        assert s["return_max"] == pytest.approx(rets.max(), rel=1e-5)


def test_d4rl_and_minari_files_split_where_flags_say(tmp_path):
    """Through the readers: a D4RL file and a Minari folder give the episodes their flags say."""
    arrays, lengths = synthetic(ending=("terminal", "timeout", "timeout", "terminal", "none"))
    path = tmp_path / "d4rl.hdf5"
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f.create_dataset(k, data=v)
    back, _ = read_dataset(path)
    assert ds.episode_bounds(ds.episode_ends(back))[1].tolist() == lengths

    os.makedirs(tmp_path / "mn" / "data")
    rng = np.random.default_rng(1)
    with h5py.File(tmp_path / "mn" / "data" / "main_data.hdf5", "w") as f:
        for i, t in enumerate([6, 2, 9]):
            g = f.create_group(f"episode_{i}")
            g["observations"] = rng.normal(size=(t + 1, 4)).astype(np.float32)
            g["actions"] = rng.normal(size=(t, 2)).astype(np.float32)
            g["rewards"] = rng.normal(size=t)
            g["terminations"] = np.arange(t) == t - 1 if i != 1 else np.zeros(t, bool)
            g["truncations"] = np.arange(t) == t - 1 if i == 1 else np.zeros(t, bool)
    back, _ = read_dataset(tmp_path / "mn")
    data = ds.from_arrays(back)
    assert ds.episode_bounds(data.episode_ends)[1].tolist() == [6, 2, 9]
    assert np.flatnonzero(np.asarray(data.dones)).tolist() == [5, 16]


def test_sample_batch_rows_are_consistent():
    arrays, _ = synthetic()
    data = ds.from_arrays(arrays)
    key = jax.random.key(0)
    b = ds.sample_batch(key, data, 512)
    assert b.observations.shape == (512, 4) and b.actions.shape == (512, 2) and b.dones.shape == (512,)
    rows = np.asarray(b.observations[:, 0]).astype(int)  # column 0 holds the row id
    for name in ds.Transitions._fields:
        np.testing.assert_array_equal(np.asarray(getattr(b, name)), np.asarray(getattr(data, name))[rows])
    assert set(rows) == set(range(23))  # uniform over all rows: 512 draws cover 23 rows
    b3 = ds.sample_batch(jax.random.key(1), data, 512)
    assert not np.array_equal(b.observations, b3.observations)


def test_sample_batch_inside_scan():
    data = ds.from_arrays(synthetic()[0])

    @jax.jit
    def run(key):
        def body(c, k):
            return c + ds.sample_batch(k, data, 8).rewards.sum(), None

        return jax.lax.scan(body, 0.0, jax.random.split(key, 5))[0]

    assert np.isfinite(float(run(jax.random.key(0))))


def reference_window(arrays, first, last, s, length):
    """NumPy reference for one window starting at row s of the episode [first, last]."""
    m, a = arrays["observations"].shape[1], arrays["actions"].shape[1]
    out = {
        "observations": np.zeros((length, m)), "actions": np.zeros((length, a)),
        "prev_actions": np.zeros((length, a)), "rewards": np.zeros(length),
        "prev_rewards": np.zeros(length), "next_observations": np.zeros((length, m)),
        "dones": np.zeros(length), "valid": np.zeros(length), "starts": np.zeros(length),
    }
    for j in range(length):
        t = s + j
        if t > last:
            break
        out["observations"][j] = arrays["observations"][t]
        out["actions"][j] = arrays["actions"][t]
        out["rewards"][j] = arrays["rewards"][t]
        out["next_observations"][j] = arrays["next_observations"][t]
        out["dones"][j] = arrays["terminals"][t]
        out["valid"][j] = 1
        out["starts"][j] = float(t == first)
        if t > first:
            out["prev_actions"][j] = arrays["actions"][t - 1]
            out["prev_rewards"][j] = arrays["rewards"][t - 1]
    return out


@pytest.mark.parametrize("min_len", [1, 4])
def test_sample_windows_match_numpy_reference(min_len):
    arrays, lengths = synthetic()
    data = ds.from_arrays(arrays)
    eps = ds.make_episodes(data, min_len=min_len)
    length = 4
    w = ds.sample_windows(jax.random.key(3), eps, 256, length)
    assert w.observations.shape == (256, length, 4) and w.prev_actions.shape == (256, length, 2)
    assert w.valid.shape == w.starts.shape == w.dones.shape == (256, length)
    first_of = np.repeat(np.cumsum([0] + lengths[:-1]), lengths)
    last_of = np.repeat(np.cumsum(lengths) - 1, lengths)
    starts = np.asarray(w.rows[:, 0])
    for b in range(256):
        s = int(starts[b])
        ref = reference_window(arrays, first_of[s], last_of[s], s, length)
        for name, want in ref.items():
            np.testing.assert_allclose(np.asarray(getattr(w, name)[b]), want, rtol=0, atol=0,
                                       err_msg=f"{name} window {b} start {s}")
    # which rows may start a window: all rows, or those with >= min_len steps left (plus the
    # first row of episodes shorter than min_len)
    len_of = np.repeat(lengths, lengths)
    allowed = {i for i in range(sum(lengths))
               if last_of[i] - i + 1 >= min_len or (i == first_of[i] and len_of[i] < min_len)}
    assert set(starts.tolist()) == allowed
    if min_len == 1:
        assert (np.asarray(w.valid) == 0).any()  # windows near episode ends are padded
        assert (np.asarray(w.starts)[:, 0] == 0).any()  # windows start mid-episode too


def test_sample_windows_differ_across_keys():
    eps = ds.make_episodes(ds.from_arrays(synthetic()[0]))
    w1 = ds.sample_windows(jax.random.key(7), eps, 16, 5)
    w3 = ds.sample_windows(jax.random.key(8), eps, 16, 5)
    assert not np.array_equal(w1.rows, w3.rows)

"""formats.write_minari: a Minari dataset folder that the existing reader (read_dataset /
read_minari) gives back array for array, laid out as Minari's own reader expects."""

import json
import os

import h5py
import numpy as np
import pytest

from order_jax.data.formats import DatasetError, read_dataset, write_minari

ASSET = os.path.join(os.path.dirname(__file__), "..", "order_jax", "assets", "hopper-medium.hdf5")


def _episodes(rng, lengths, ends, m=3, a=2):
    """Flat D4RL arrays built episode by episode from a random walk (so next_obs[t] ==
    obs[t+1] inside an episode by construction), each episode ending as `ends` says."""
    parts = {k: [] for k in ("observations", "next_observations", "actions", "rewards",
                             "terminals", "timeouts")}
    for t, end in zip(lengths, ends):
        walk = rng.normal(size=(t + 1, m)).astype(np.float32).cumsum(0)
        parts["observations"].append(walk[:-1])
        parts["next_observations"].append(walk[1:])
        parts["actions"].append(rng.uniform(-1, 1, (t, a)).astype(np.float32))
        parts["rewards"].append(rng.normal(size=t).astype(np.float32))
        term, tout = np.zeros(t, bool), np.zeros(t, bool)
        (term if end == "terminal" else tout)[-1] = True
        parts["terminals"].append(term)
        parts["timeouts"].append(tout)
    return {k: np.concatenate(v) for k, v in parts.items()}


def test_round_trip_synthetic(tmp_path):
    rng = np.random.default_rng(0)
    arrays = _episodes(rng, [5, 1, 7, 3], ["terminal", "timeout", "timeout", "terminal"])
    out = tmp_path / "toy-medium-v0"
    write_minari(out, arrays, {"level": "medium", "note": np.float32(1.5)},
                 dataset_id="toy-medium-v0")
    back, meta = read_dataset(str(out))
    assert meta["format"]["name"] == "minari"
    for k, v in arrays.items():
        assert back[k].dtype == v.dtype, k
        np.testing.assert_array_equal(back[k], v, err_msg=k)
    # the layout Minari's reader wants, checked with h5py and json directly
    with open(out / "data" / "metadata.json") as f:
        mj = json.load(f)
    assert mj["total_episodes"] == 4 and mj["total_steps"] == 16
    assert mj["data_format"] == "hdf5" and mj["dataset_id"] == "toy-medium-v0"
    box = json.loads(mj["observation_space"])
    assert box["type"] == "Box" and box["shape"] == [3] and box["dtype"] == "float32"
    assert json.loads(mj["action_space"])["low"] == [-1.0, -1.0]
    assert mj["order_jax"] == {"level": "medium", "note": 1.5}
    with h5py.File(out / "data" / "main_data.hdf5", "r") as f:
        assert sorted(f.keys()) == ["episode_0", "episode_1", "episode_2", "episode_3"]
        ep = f["episode_2"]
        assert ep.attrs["total_steps"] == 7 and ep.attrs["id"] == 2
        assert ep["observations"].shape == (8, 3) and ep["actions"].shape == (7, 2)
        np.testing.assert_array_equal(ep["observations"][-1], arrays["next_observations"][12])
        assert list(ep["truncations"][()]) == [False] * 6 + [True]
        assert not ep["terminations"][()].any()
    assert [p for p in os.listdir(tmp_path) if p.startswith(".")] == []  # no temporaries left


def test_round_trip_embedded_dataset(tmp_path):
    arrays, meta = read_dataset(ASSET, env="hopper")
    out = tmp_path / "hopper-medium-v0"
    write_minari(out, arrays, meta, dataset_id="hopper-medium-v0")
    back, _ = read_dataset(str(out), env="hopper")
    for k, v in arrays.items():
        np.testing.assert_array_equal(back[k], v, err_msg=k)
    n_ep = int(np.sum(arrays["terminals"] | arrays["timeouts"]))
    with open(out / "data" / "metadata.json") as f:
        assert json.load(f)["total_episodes"] == n_ep


def test_refuses_what_minari_cannot_hold(tmp_path):
    rng = np.random.default_rng(1)
    arrays = _episodes(rng, [4, 4], ["terminal", "timeout"])
    cut = {k: v[:-1] for k, v in arrays.items()}  # ends mid-episode
    with pytest.raises(DatasetError, match="cut mid-way"):
        write_minari(tmp_path / "a", cut, {}, dataset_id="x-a-v0")
    jumpy = {k: v.copy() for k, v in arrays.items()}
    jumpy["next_observations"][1] += 1.0  # next obs no longer the following obs
    with pytest.raises(DatasetError, match="mismatch at t=1"):
        write_minari(tmp_path / "b", jumpy, {}, dataset_id="x-b-v0")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    write_minari(tmp_path / "c", arrays, {}, dataset_id="x-c-v0")
    with pytest.raises(DatasetError, match="exists"):
        write_minari(tmp_path / "c", arrays, {}, dataset_id="x-c-v0")
    short = _episodes(rng, [2], ["terminal"])
    write_minari(tmp_path / "c", short, {}, dataset_id="x-c-v0", overwrite=True)
    assert read_dataset(str(tmp_path / "c"))[0]["rewards"].shape == (2,)
    assert [p for p in os.listdir(tmp_path) if p.startswith(".")] == []

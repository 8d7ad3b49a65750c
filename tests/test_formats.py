"""Tests for order_jax.data.formats: own-format roundtrip, D4RL and Minari readers, and that
every bad input raises a DatasetError naming file and field while writing nothing."""

import json
import os

import h5py
import numpy as np
import pytest

from order_jax.data import formats
from order_jax.data.formats import (
    DatasetError,
    read_d4rl,
    read_dataset,
    read_minari,
    read_own,
    write_dataset,
)


def make_arrays(n=50, m=11, a=3, seed=0, episode_len=20):
    """Synthetic D4RL-style dict: episodes of `episode_len` steps ending in a timeout."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, m)).astype(np.float32)
    nxt = np.roll(obs, -1, axis=0).copy()
    timeouts = np.zeros(n, bool)
    timeouts[episode_len - 1 :: episode_len] = True
    return {
        "observations": obs,
        "actions": rng.uniform(-1, 1, size=(n, a)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "next_observations": nxt,
        "terminals": np.zeros(n, bool),
        "timeouts": timeouts,
    }


def write_d4rl(path, arrays, with_next=True):
    """A file with D4RL's exact layout: top-level float32 arrays, bool flags, infos/, metadata/."""
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            if k == "next_observations" and not with_next:
                continue
            f.create_dataset(k, data=v)
        n = arrays["observations"].shape[0]
        f.create_dataset("infos/qpos", data=np.zeros((n, 6), np.float32))
        f.create_dataset("infos/action_log_probs", data=np.zeros(n, np.float32))
        f.create_dataset("metadata/algorithm", data=np.bytes_(b"SAC"))
        f.create_dataset("metadata/policy/fc0/weight", data=np.ones((4, 2), np.float32))


def write_minari(root, episodes, m=11, a=3, seed=0):
    """A Minari dataset folder: data/main_data.hdf5 with episode_<i> groups (obs len T+1)."""
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.join(root, "data"), exist_ok=True)
    eps = []
    with h5py.File(os.path.join(root, "data", "main_data.hdf5"), "w") as f:
        f.attrs["dataset_id"] = "synthetic/hopper-v0"
        f.attrs["total_episodes"] = len(episodes)
        for i, (t, terminated) in enumerate(episodes):
            g = f.create_group(f"episode_{i}")
            ep = {
                "observations": rng.normal(size=(t + 1, m)),
                "actions": rng.uniform(-1, 1, size=(t, a)).astype(np.float32),
                "rewards": rng.normal(size=t),
                "terminations": np.zeros(t, bool),
                "truncations": np.zeros(t, bool),
            }
            ep["terminations"][-1] = terminated
            ep["truncations"][-1] = not terminated
            for k, v in ep.items():
                g.create_dataset(k, data=v)
            g.attrs["id"] = i
            eps.append(ep)
    with open(os.path.join(root, "data", "metadata.json"), "w") as fh:
        json.dump({"dataset_id": "synthetic/hopper-v0"}, fh)
    return eps


def test_roundtrip_identical_arrays_and_metadata(tmp_path):
    arrays = make_arrays()
    arrays["infos/qpos"] = np.arange(50 * 6, dtype=np.float64).reshape(50, 6)
    meta = {
        "env": "hopper",
        "physics": {"solver_iterations": 1, "ls_iterations": 4, "backend": "mjx"},
        "collection": {"level": "medium", "seed": 3, "steps": [100, 200]},
        "behaviour_return_mean": 1234.5,
        "none": None,
    }
    path = tmp_path / "d.h5"
    write_dataset(path, arrays, meta)
    assert os.listdir(tmp_path) == ["d.h5"]  # no temporary left behind
    back, meta_back = read_dataset(path)
    assert set(back) == set(arrays)
    for k in arrays:
        assert back[k].dtype == arrays[k].dtype, k
        np.testing.assert_array_equal(back[k], arrays[k])
    assert meta_back.pop("format") == {"name": "order-jax", "version": 1, "path": str(path)}
    assert meta_back.pop("format_version") == formats.FORMAT_VERSION
    assert meta_back == meta
    with h5py.File(path) as f:  # really compressed
        assert f["observations"].compression == "gzip"
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's private 0600


def test_roundtrip_numpy_metadata_becomes_plain(tmp_path):
    path = tmp_path / "d.h5"
    write_dataset(path, make_arrays(), {"r": np.float32(2.5), "v": np.arange(3), "t": (1, 2)})
    _, meta = read_dataset(path)
    assert meta["r"] == 2.5 and meta["v"] == [0, 1, 2] and meta["t"] == [1, 2]


def test_write_replaces_existing_atomically(tmp_path):
    path = tmp_path / "d.h5"
    write_dataset(path, make_arrays(seed=0), {"v": 1})
    write_dataset(path, make_arrays(seed=1), {"v": 2})
    back, meta = read_dataset(path)
    np.testing.assert_array_equal(back["observations"], make_arrays(seed=1)["observations"])
    assert meta["v"] == 2 and os.listdir(tmp_path) == ["d.h5"]


def test_write_failure_leaves_nothing(tmp_path, monkeypatch):
    path = tmp_path / "d.h5"

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(formats.os, "fsync", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        write_dataset(path, make_arrays(), {})
    assert os.listdir(tmp_path) == []


def test_write_unserialisable_metadata_writes_nothing(tmp_path):
    with pytest.raises(TypeError, match="JSON"):
        write_dataset(tmp_path / "d.h5", make_arrays(), {"f": object()})
    assert os.listdir(tmp_path) == []


def test_d4rl_exact_layout_loads(tmp_path):
    arrays = make_arrays(n=60)
    arrays["terminals"][9] = True  # an early fall inside the first episode
    path = tmp_path / "hopper-medium-v2.hdf5"
    write_d4rl(path, arrays)
    assert formats.detect_format(path) == "d4rl"
    back, meta = read_dataset(path, expected_obs_dim=11, expected_act_dim=3)
    for k in formats.SCHEMA_KEYS:
        np.testing.assert_array_equal(back[k], arrays[k])
    assert back["observations"].dtype == np.float32 and back["terminals"].dtype == np.bool_
    assert meta["format"]["name"] == "d4rl"
    assert meta["infos"]["qpos"].shape == (60, 6)
    assert meta["d4rl_metadata"]["algorithm"] == "SAC"
    assert meta["d4rl_metadata"]["policy"]["fc0"]["weight"].shape == (4, 2)


def test_d4rl_without_next_observations_like_qlearning_dataset(tmp_path):
    arrays = make_arrays(n=60, episode_len=20)
    path = tmp_path / "old.hdf5"
    write_d4rl(path, arrays, with_next=False)
    back, meta = read_d4rl(path)
    # d4rl.qlearning_dataset: rows at timeouts (19, 39, 59) have no known successor -> dropped.
    keep = np.array([i for i in range(59) if not arrays["timeouts"][i]])
    assert meta["rows_dropped"] == 60 - len(keep) == 3
    np.testing.assert_array_equal(back["observations"], arrays["observations"][keep])
    np.testing.assert_array_equal(back["next_observations"], arrays["observations"][keep + 1])
    np.testing.assert_array_equal(back["rewards"], arrays["rewards"][keep])



def test_minari_folder_loads(tmp_path):
    eps = write_minari(tmp_path / "ds", [(7, True), (5, False), (9, True)])
    assert formats.detect_format(tmp_path / "ds") == "minari"
    back, meta = read_dataset(tmp_path / "ds", expected_obs_dim=11)
    np.testing.assert_array_equal(
        back["observations"], np.concatenate([e["observations"][:-1] for e in eps])
    )
    np.testing.assert_array_equal(
        back["next_observations"], np.concatenate([e["observations"][1:] for e in eps])
    )
    np.testing.assert_array_equal(back["terminals"], np.concatenate([e["terminations"] for e in eps]))
    np.testing.assert_array_equal(back["timeouts"], np.concatenate([e["truncations"] for e in eps]))
    assert meta["minari"]["episode_lengths"] == [7, 5, 9]
    assert meta["minari"]["attrs"]["dataset_id"] == "synthetic/hopper-v0"
    assert meta["minari"]["metadata_json"]["dataset_id"] == "synthetic/hopper-v0"


def test_minari_episodes_in_numeric_order(tmp_path):
    eps = write_minari(tmp_path / "ds", [(2, True)] * 12)
    back, meta = read_minari(tmp_path / "ds")
    assert meta["minari"]["episode_names"][-3:] == ["episode_9", "episode_10", "episode_11"]
    np.testing.assert_array_equal(back["actions"][-2:], eps[11]["actions"])



# ---- bad inputs: a DatasetError naming file and field; nothing written ----------------------


def _bad(arrays_fn):
    a = make_arrays()
    arrays_fn(a)
    return a


BAD_CASES = {
    "missing key": (lambda a: a.pop("timeouts"), "timeouts", "required key"),
    "unequal lengths": (lambda a: a.update(rewards=a["rewards"][:-1]), "rewards", "length 50"),
    "nan": (lambda a: a["observations"].__setitem__((3, 2), np.nan), "observations", "finite"),
    "inf": (lambda a: a["rewards"].__setitem__(7, np.inf), "rewards", "finite"),
    "inf next": (
        lambda a: a["next_observations"].__setitem__((1, 1), -np.inf), "next_observations", "finite"
    ),
    "int obs": (lambda a: a.update(observations=a["observations"].astype(np.int32)), "observations", "floating"),
    "1-D actions": (lambda a: a.update(actions=a["actions"][:, 0]), "actions", "2-D"),
    "flag not 0/1": (lambda a: a.update(terminals=np.full(50, 2.0)), "terminals", "0/1"),
    "next shape": (
        lambda a: a.update(next_observations=a["next_observations"][:, :5]), "next_observations", "shape"
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_arrays_rejected_by_writer_and_nothing_written(tmp_path, case):
    fn, field, expected = BAD_CASES[case]
    path = tmp_path / "d.h5"
    with pytest.raises(DatasetError) as e:
        write_dataset(path, _bad(fn), {})
    assert e.value.field == field
    assert str(path) in str(e.value) and field in str(e.value) and expected in str(e.value)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_arrays_rejected_by_d4rl_reader(tmp_path, case):
    fn, field, expected = BAD_CASES[case]
    path = tmp_path / "bad.hdf5"
    write_d4rl(path, _bad(fn))
    with pytest.raises(DatasetError) as e:
        read_dataset(path)
    assert e.value.field == field and str(path) in str(e.value) and expected in str(e.value)


def test_obs_size_differs_from_env(tmp_path):
    path = tmp_path / "d.h5"
    write_dataset(path, make_arrays(m=17), {})
    with pytest.raises(DatasetError, match=r"observations.*observation size 11.*got size 17"):
        read_dataset(path, expected_obs_dim=11)
    with pytest.raises(DatasetError, match=r"'actions'.*action size 6"):
        read_dataset(path, expected_act_dim=6)


def test_obs_size_checked_against_env_spec(tmp_path, monkeypatch):
    """With env=..., sizes come from order_jax.envs.get_spec (stubbed here: envs loads brax)."""
    import sys
    import types
    from collections import namedtuple

    Spec = namedtuple("Spec", "obs_dim act_dim")
    fake = types.ModuleType("order_jax.envs")
    fake.get_spec = lambda name: {"hopper": Spec(11, 3), "walker2d": Spec(17, 6)}[name]
    monkeypatch.setitem(sys.modules, "order_jax.envs", fake)
    path = tmp_path / "d.h5"
    write_dataset(path, make_arrays(m=11), {"env": "hopper"})
    read_dataset(path, env="hopper")
    with pytest.raises(DatasetError, match=r"observation size 17 \(environment 'walker2d'\)"):
        read_dataset(path, env="walker2d")


def test_env_name_mismatch_in_own_metadata(tmp_path):
    path = tmp_path / "d.h5"
    write_dataset(path, make_arrays(), {"env": "walker2d"})
    with pytest.raises(DatasetError, match="metadata/env"):
        read_own(path, env="hopper", expected_obs_dim=11, expected_act_dim=3)



def test_truncated_file(tmp_path):
    path = tmp_path / "d.h5"
    write_dataset(path, make_arrays(n=2000), {})
    data = path.read_bytes()
    cut = tmp_path / "cut.h5"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError) as e:
        read_dataset(cut)
    assert str(cut) in str(e.value) and "HDF5" in str(e.value)


def test_not_hdf5_and_missing_file(tmp_path):
    junk = tmp_path / "junk.hdf5"
    junk.write_text("not an hdf5 file")
    with pytest.raises(DatasetError, match="readable HDF5"):
        read_dataset(junk)
    with pytest.raises(DatasetError, match="no such file"):
        read_dataset(tmp_path / "absent.hdf5")


def test_directory_that_is_not_minari(tmp_path):
    (tmp_path / "stuff").mkdir()
    (tmp_path / "stuff" / "readme.txt").write_text("hi")
    with pytest.raises(DatasetError) as e:
        read_dataset(tmp_path / "stuff")
    assert e.value.field == "data/main_data.hdf5" and str(tmp_path / "stuff") in str(e.value)


def test_minari_bad_episode(tmp_path):
    write_minari(tmp_path / "ds", [(4, True), (3, True)])
    with h5py.File(tmp_path / "ds" / "data" / "main_data.hdf5", "a") as f:
        del f["episode_1/observations"]
        f["episode_1/observations"] = np.zeros((3, 11))  # should be T+1 = 4
    with pytest.raises(DatasetError, match=r"episode_1/observations.*length 4"):
        read_minari(tmp_path / "ds")
    with h5py.File(tmp_path / "ds" / "data" / "main_data.hdf5", "a") as f:
        del f["episode_0/truncations"]
    with pytest.raises(DatasetError, match=r"episode_0/truncations.*required key"):
        read_minari(tmp_path / "ds")


def test_minari_nan_rejected(tmp_path):
    write_minari(tmp_path / "ds", [(4, True)])
    with h5py.File(tmp_path / "ds" / "data" / "main_data.hdf5", "a") as f:
        f["episode_0/rewards"][2] = np.nan
    with pytest.raises(DatasetError, match=r"'rewards'.*finite"):
        read_minari(tmp_path / "ds")


def test_obs_size_checked_against_real_env_specs(tmp_path):
    """The real order_jax.envs.get_spec: hopper 11/3, walker2d 17/6."""
    path = tmp_path / "d.h5"
    write_dataset(path, make_arrays(m=11, a=3), {"env": "hopper"})
    arrays, _ = read_dataset(path, env="hopper")
    assert arrays["observations"].shape[1] == 11
    with pytest.raises(DatasetError, match=r"'observations'.*observation size 17 \(environment 'walker2d'\).*got size 11"):
        read_d4rl(path, env="walker2d")


def test_corrupt_data_chunk(tmp_path):
    """Header intact but compressed array bytes damaged: the read itself fails, cleanly."""
    path = tmp_path / "d.h5"
    write_dataset(path, make_arrays(n=2000), {})
    with h5py.File(path) as f:
        info = f["observations"].id.get_chunk_info(0)
    raw = bytearray(path.read_bytes())
    raw[info.byte_offset : info.byte_offset + 64] = b"\xff" * 64
    path.write_bytes(bytes(raw))
    with pytest.raises(DatasetError) as e:
        read_dataset(path)
    assert e.value.field == "observations" and "read failed" in str(e.value)

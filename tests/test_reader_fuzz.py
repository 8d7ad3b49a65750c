"""Property tests of the dataset readers (order_jax.data.formats) on seeded random files.

A seeded NumPy generator writes random valid files of each format (D4RL with and without
next_observations, our own format, Minari): random sizes, float dtypes, bool / integer /
float flags, extra groups and arrays. Every one must load with the counts and values the
generator knows independently (a plain loop rebuilds D4RL's derived next_observations).
Then each is broken in one random way (a key missing, a wrong shape or dtype, a flag of 2,
lengths that differ, NaN/inf, no rows, sizes that do not fit the env, a group for an array,
a truncated file, ...): the reader must raise its own DatasetError naming the broken field,
never another exception.
"""

import os

import h5py
import numpy as np
import pytest

from order_jax.data.formats import FORMAT_NAME, DatasetError, read_dataset

FORMATS = ("d4rl", "d4rl_nonext", "own", "minari")
FLOATS = (np.float16, np.float32, np.float64)
FLAGS = (np.bool_, np.uint8, np.int32, np.float32)
N_CASES = 48
READER_NAMES = {"d4rl": "d4rl", "d4rl_nonext": "d4rl", "own": FORMAT_NAME, "minari": "minari"}


def _episodes(rng, fmt):
    """Episode lengths (>= 2 without next_observations, so a row survives each episode)."""
    low = 2 if fmt == "d4rl_nonext" else 1
    return [int(t) for t in rng.integers(low, 9, size=rng.integers(1, 5))]


def make_case(rng, fmt):
    """A random valid dataset as plain arrays: flat D4RL schema plus per-episode lists."""
    lengths, m, a = _episodes(rng, fmt), int(rng.integers(1, 7)), int(rng.integers(1, 4))
    fdt, flag = FLOATS[rng.integers(3)], FLAGS[rng.integers(4)]
    eps = []
    for t in lengths:
        obs = rng.normal(size=(t + 1, m)) * rng.choice([1e-3, 1.0, 1e3])
        term = rng.random() < 0.5
        eps.append({"obs": obs.astype(fdt), "act": rng.uniform(-1, 1, (t, a)).astype(fdt),
                    "rew": rng.normal(size=t).astype(fdt),
                    "term": np.eye(t)[-1].astype(bool) & term, "trunc": np.eye(t)[-1].astype(bool) & ~term})
    flat = {
        "observations": np.concatenate([e["obs"][:-1] for e in eps]),
        "next_observations": np.concatenate([e["obs"][1:] for e in eps]),
        "actions": np.concatenate([e["act"] for e in eps]),
        "rewards": np.concatenate([e["rew"] for e in eps]),
        "terminals": np.concatenate([e["term"] for e in eps]).astype(flag),
        "timeouts": np.concatenate([e["trunc"] for e in eps]).astype(flag),
    }
    return {"fmt": fmt, "m": m, "a": a, "lengths": lengths, "eps": eps, "flat": flat, "flag": flag}


def write_case(case, path, rng):
    """Writes the case in its format with random extras; returns the path to read."""
    fmt, flat = case["fmt"], case["flat"]
    n = flat["rewards"].shape[0]
    if fmt == "minari":
        root = str(path)
        os.makedirs(os.path.join(root, "data"))
        with h5py.File(os.path.join(root, "data", "main_data.hdf5"), "w") as f:
            f.attrs["total_episodes"] = len(case["eps"])
            f.create_group("unrelated").create_dataset("x", data=np.arange(3))
            for i, e in enumerate(case["eps"]):
                g = f.create_group(f"episode_{i}")
                for k, key in (("obs", "observations"), ("act", "actions"), ("rew", "rewards"),
                               ("term", "terminations"), ("trunc", "truncations")):
                    g.create_dataset(key, data=e[k].astype(case["flag"]) if k in ("term", "trunc") else e[k])
                g.create_group("infos").create_dataset("qpos", data=rng.normal(size=(len(e["act"]), 2)))
        return root
    with h5py.File(path, "w") as f:
        for k, v in flat.items():
            if k == "next_observations" and fmt == "d4rl_nonext":
                continue
            f.create_dataset(k, data=v)
        f.create_dataset("infos/qpos", data=rng.normal(size=(n, 2)))
        f.create_dataset("extra_top", data=np.arange(n))
        if fmt == "own":
            f.attrs["format"], f.attrs["format_version"] = FORMAT_NAME, 1
            f.create_group("metadata").attrs["json"] = '{"env": "synthetic", "format_version": 1}'
        else:
            f.create_dataset("metadata/algorithm", data=np.bytes_(b"SAC"))
    return str(path)


def expected(case):
    """What the reader must return, built without the reader: for D4RL files without
    next_observations, a loop keeps row i with observation i+1 unless row i is a timeout
    or the last row."""
    flat = case["flat"]
    if case["fmt"] != "d4rl_nonext":
        return flat
    n, keep, nxt = flat["rewards"].shape[0], [], []
    for i in range(n - 1):
        if not bool(flat["timeouts"][i]):
            keep.append(i)
            nxt.append(flat["observations"][i + 1])
    out = {k: v[keep] for k, v in flat.items() if k != "next_observations"}
    out["next_observations"] = np.array(nxt)
    return out


@pytest.mark.parametrize("i", range(N_CASES))
def test_random_valid_file_loads_with_the_right_counts(i, tmp_path):
    rng = np.random.default_rng(1000 + i)
    case = make_case(rng, FORMATS[i % len(FORMATS)])
    path = write_case(case, tmp_path / "data.hdf5", rng)
    arrays, meta = read_dataset(path, expected_obs_dim=case["m"], expected_act_dim=case["a"])
    want = expected(case)
    assert meta["format"]["name"] == READER_NAMES[case["fmt"]]
    for k, v in want.items():
        np.testing.assert_array_equal(arrays[k], v, err_msg=k)
    if case["fmt"] == "minari":
        assert meta["minari"]["episode_lengths"] == case["lengths"]
    if case["fmt"] == "d4rl_nonext":
        assert meta["rows_dropped"] == case["flat"]["rewards"].shape[0] - want["rewards"].shape[0]
        # One row per episode cut by a timeout (a terminal's successor is kept, as D4RL does), and
        # the last row: counted from the episodes, not the flat flags.
        cut = sum(bool(e["trunc"][-1]) for e in case["eps"][:-1])
        assert meta["rows_dropped"] == cut + 1


# --- one random fault per case: (name, applies to formats, mutate(case, rng) -> expected field)


def _drop(case, rng):
    k = rng.choice(["observations", "actions", "rewards", "terminals", "timeouts"]
                   + (["next_observations"] if case["fmt"] in ("d4rl_nonext", "own") else []))
    if case["fmt"] == "d4rl_nonext" and k == "next_observations":
        k = "rewards"
    case["drop"] = k
    return k


def _float_key(case, rng):
    return str(rng.choice(["observations", "actions", "rewards"]))


def _bad_ndim(case, rng):
    k = _float_key(case, rng)
    case["flat"][k] = case["flat"][k][..., None] if k == "rewards" else case["flat"][k][:, 0]
    return k


def _int_dtype(case, rng):
    k = _float_key(case, rng)
    case["flat"][k] = np.round(case["flat"][k]).astype(np.int64)
    return k


def _flag_two(case, rng):
    k = str(rng.choice(["terminals", "timeouts"]))
    if case["flat"][k].dtype == np.bool_:
        case["flat"][k] = case["flat"][k].astype(np.int32)
    case["flat"][k][rng.integers(len(case["flat"][k]))] = 2
    return k


def _flag_strings(case, rng):
    k = str(rng.choice(["terminals", "timeouts"]))
    case["flat"][k] = np.array([b"y" if v else b"n" for v in case["flat"][k]])
    return k


def _short(case, rng):
    k = str(rng.choice(["actions", "rewards", "terminals", "timeouts"]))
    case["flat"][k] = case["flat"][k][:-1]
    return k


def _nonfinite(case, rng):
    k = _float_key(case, rng)
    v = case["flat"][k].astype(np.float64 if case["flat"][k].dtype == np.float16 else case["flat"][k].dtype)
    v.reshape(-1)[rng.integers(v.size)] = rng.choice([np.nan, np.inf, -np.inf])
    case["flat"][k] = v
    return k


def _no_rows(case, rng):
    for k in case["flat"]:
        case["flat"][k] = case["flat"][k][:0]
    return "observations"


def _wrong_size(case, rng):
    k = str(rng.choice(["m", "a"]))
    case[k] += 1       # the file is as before; the reader is told another size
    return "observations" if k == "m" else "actions"


def _group(case, rng):
    case["group"] = str(rng.choice(["observations", "actions", "rewards"]))
    return case["group"]


def _truncate(case, rng):
    case["truncate"] = float(rng.uniform(0.05, 0.9))
    return None


def _minari_obs_len(case, rng):
    i = int(rng.integers(len(case["eps"])))
    case["eps"][i]["obs"] = case["eps"][i]["obs"][:-1]
    return f"episode_{i}/observations"


def _minari_drop(case, rng):
    i = int(rng.integers(len(case["eps"])))
    key = str(rng.choice(["observations", "actions", "rewards", "terminations", "truncations"]))
    case["minari_drop"] = (i, key)
    return f"episode_{i}/{key}"


def _minari_nonfinite(case, rng):
    i = int(rng.integers(len(case["eps"])))
    obs = case["eps"][i]["obs"].astype(np.float64)
    t = int(rng.integers(len(obs)))
    obs[t, int(rng.integers(obs.shape[1]))] = np.nan
    case["eps"][i]["obs"] = obs
    return "observations" if t < len(obs) - 1 else "next_observations"


FLAT_FAULTS = [_drop, _bad_ndim, _int_dtype, _flag_two, _flag_strings, _short, _nonfinite, _no_rows,
               _wrong_size, _group, _truncate]
MINARI_FAULTS = [_minari_obs_len, _minari_drop, _minari_nonfinite, _wrong_size, _truncate]


def write_broken(case, path, rng):
    """write_case with the mutation's structural parts applied (a dropped key, a group)."""
    if case["fmt"] == "minari":
        if "minari_drop" in case:
            i, key = case["minari_drop"]
            src = {"observations": "obs", "actions": "act", "rewards": "rew", "terminations": "term",
                   "truncations": "trunc"}[key]
            case["eps"][i][src] = None
        eps = case["eps"]
        root = str(path)
        os.makedirs(os.path.join(root, "data"))
        with h5py.File(os.path.join(root, "data", "main_data.hdf5"), "w") as f:
            for i, e in enumerate(eps):
                g = f.create_group(f"episode_{i}")
                for k, key in (("obs", "observations"), ("act", "actions"), ("rew", "rewards"),
                               ("term", "terminations"), ("trunc", "truncations")):
                    if e[k] is not None:
                        g.create_dataset(key, data=e[k])
        return root
    flat = {k: v for k, v in case["flat"].items() if k != case.get("drop")}
    if case["fmt"] == "d4rl_nonext":
        flat.pop("next_observations", None)
    with h5py.File(path, "w") as f:
        for k, v in flat.items():
            if k == case.get("group"):
                f.create_group(k).create_dataset("inner", data=v)
            else:
                f.create_dataset(k, data=v)
        f.create_dataset("infos/qpos", data=np.zeros((3, 2)))
        if case["fmt"] == "own":
            f.attrs["format"], f.attrs["format_version"] = FORMAT_NAME, 1
            f.create_group("metadata").attrs["json"] = "{}"
    return str(path)


def _truncate_file(path, fraction):
    target = os.path.join(path, "data", "main_data.hdf5") if os.path.isdir(path) else path
    size = os.path.getsize(target)
    with open(target, "r+b") as f:
        f.truncate(max(int(size * fraction), 1))


@pytest.mark.parametrize("i", range(N_CASES * 2))
def test_random_broken_file_raises_dataset_error_naming_the_field(i, tmp_path):
    rng = np.random.default_rng(5000 + i)
    fmt = FORMATS[i % len(FORMATS)]
    case = make_case(rng, fmt)
    faults = MINARI_FAULTS if fmt == "minari" else FLAT_FAULTS
    fault = faults[int(rng.integers(len(faults)))]
    field = fault(case, rng)
    if fault is _group and fmt == "own":
        field = case["group"]          # our reader reads only arrays: the key is then missing
    path = write_broken(case, tmp_path / "data.hdf5", rng)
    if "truncate" in case:
        _truncate_file(path, case["truncate"])
    with pytest.raises(DatasetError) as info:
        read_dataset(path, expected_obs_dim=case["m"], expected_act_dim=case["a"])
    err = info.value
    if field is None:   # a truncated file: the file itself, or the array whose data are cut
        assert err.field == "<file>" or err.field in case["flat"] or err.field.startswith("episode_"), err
    else:
        assert err.field == field, (fault.__name__, str(err))
    assert str(path).rstrip("/") in str(err) or err.path.startswith(str(path)), str(err)

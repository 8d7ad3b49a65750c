"""Dataset files: readers for D4RL HDF5 and Minari, our own format (reader and atomic writer).

Every reader returns ``(arrays, metadata)`` where ``arrays`` is a dict of NumPy arrays in the
D4RL schema -- ``observations [N, M]``, ``actions [N, A]``, ``rewards [N]``,
``next_observations [N, M]``, ``terminals [N]``, ``timeouts [N]`` -- and ``metadata`` is a dict
that always holds ``metadata["format"] = {"name", "version", "path"}`` plus what the file
carried (D4RL ``infos/*`` and ``metadata/*``, Minari attributes, or the metadata we wrote).

Every read is validated (required keys, equal lengths, dtypes, finite values, 2-D
observations/actions, sizes against the environment); a bad file raises ``DatasetError`` whose
message names the file, the field and what was expected. See docs/DATA_FORMATS.md.
"""

from __future__ import annotations

import json
import os
import re
from typing import Any, Mapping

import h5py
import numpy as np

from order_jax import atomic

FORMAT_NAME = "order-jax"
FORMAT_VERSION = 1

#: Keys every dataset must provide (``next_observations`` may be derived for D4RL files).
REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")
SCHEMA_KEYS = REQUIRED_KEYS + ("next_observations",)
_FLOAT_KEYS = ("observations", "actions", "rewards", "next_observations")
_FLAG_KEYS = ("terminals", "timeouts")
_MINARI_FILE = os.path.join("data", "main_data.hdf5")
_MINARI_KEYS = ("observations", "actions", "rewards", "terminations", "truncations")


class DatasetError(ValueError):
    """A dataset file or folder that cannot be used; names the file, the field, the expectation."""

    def __init__(self, path: str | os.PathLike, field: str, expected: str, got: str | None = None):
        self.path = str(path)
        self.field = field
        self.expected = expected
        self.got = got
        msg = f"{self.path}: field '{field}': expected {expected}"
        if got is not None:
            msg += f", got {got}"
        super().__init__(msg)


# ---------------------------------------------------------------------------------------------
# validation


def _env_sizes(env: str | None, expected_obs_dim: int | None, expected_act_dim: int | None):
    """Observation/action sizes to check against: explicit values win, else the env's spec."""
    if env is not None and (expected_obs_dim is None or expected_act_dim is None):
        # Imported lazily: envs pulls in brax/MJX, which a plain file read should not need.
        from order_jax.envs import get_spec

        spec = get_spec(env)
        expected_obs_dim = spec.obs_dim if expected_obs_dim is None else expected_obs_dim
        expected_act_dim = spec.act_dim if expected_act_dim is None else expected_act_dim
    return expected_obs_dim, expected_act_dim


def validate_arrays(
    arrays: Mapping[str, np.ndarray],
    path: str | os.PathLike,
    *,
    env: str | None = None,
    expected_obs_dim: int | None = None,
    expected_act_dim: int | None = None,
    require_next: bool = True,
) -> None:
    """Check a D4RL-schema dict; raise ``DatasetError(path, field, expected)`` on the first fault.

    Checks: required keys present; ``observations``/``next_observations`` [N, M] and
    ``actions`` [N, A] 2-D floats, ``rewards`` [N] float; ``terminals``/``timeouts`` [N] bool or
    numeric holding only 0/1; all lengths equal (N >= 1); every float value finite; M and A equal
    the environment's sizes (``expected_*_dim`` if given, else ``order_jax.envs.get_spec(env)``).
    """
    keys = REQUIRED_KEYS + (("next_observations",) if require_next else ())
    for k in keys:
        if k not in arrays:
            raise DatasetError(path, k, "a dataset of that name (required key)", "missing")
    present = [k for k in SCHEMA_KEYS if k in arrays]
    arrs = {k: np.asarray(arrays[k]) for k in present}

    n = arrs["observations"].shape[0] if arrs["observations"].ndim >= 1 else None
    for k in present:
        a = arrs[k]
        want_ndim = 2 if k in ("observations", "next_observations", "actions") else 1
        if a.ndim != want_ndim:
            shape = "[N, M]" if "obs" in k else "[N, A]" if k == "actions" else "[N]"
            raise DatasetError(path, k, f"a {want_ndim}-D array shaped {shape}", f"shape {a.shape}")
        if k in _FLOAT_KEYS and not np.issubdtype(a.dtype, np.floating):
            raise DatasetError(path, k, "a floating-point dtype", f"dtype {a.dtype}")
        if k in _FLAG_KEYS:
            if not (a.dtype == np.bool_ or np.issubdtype(a.dtype, np.number)):
                raise DatasetError(path, k, "a bool or numeric dtype", f"dtype {a.dtype}")
            if a.dtype != np.bool_ and not np.isin(a, (0, 1)).all():
                bad = np.flatnonzero(~np.isin(a, (0, 1)))
                raise DatasetError(path, k, "only 0/1 values", f"{a[bad[0]]!r} at index {bad[0]}")
    for k in present:
        if arrs[k].shape[0] != n:
            raise DatasetError(
                path, k, f"length {n} (the length of 'observations')", f"length {arrs[k].shape[0]}"
            )
    if n == 0:
        raise DatasetError(path, "observations", "at least one transition", "0 rows")
    if "next_observations" in arrs and arrs["next_observations"].shape != arrs["observations"].shape:
        raise DatasetError(
            path,
            "next_observations",
            f"shape {arrs['observations'].shape} (same as 'observations')",
            f"shape {arrs['next_observations'].shape}",
        )
    for k in present:
        if k in _FLOAT_KEYS:
            finite = np.isfinite(arrs[k])
            if not finite.all():
                bad = np.argwhere(~finite)
                first = tuple(int(i) for i in bad[0])
                raise DatasetError(
                    path,
                    k,
                    "finite values",
                    f"{len(bad)} non-finite value(s), first {arrs[k][first]} at index {first}",
                )
    obs_dim, act_dim = _env_sizes(env, expected_obs_dim, expected_act_dim)
    where = f" (environment {env!r})" if env is not None else ""
    if obs_dim is not None and arrs["observations"].shape[1] != obs_dim:
        raise DatasetError(
            path, "observations", f"observation size {obs_dim}{where}",
            f"size {arrs['observations'].shape[1]}",
        )
    if act_dim is not None and arrs["actions"].shape[1] != act_dim:
        raise DatasetError(
            path, "actions", f"action size {act_dim}{where}", f"size {arrs['actions'].shape[1]}"
        )


# ---------------------------------------------------------------------------------------------
# our own format: writer


def _jsonable(x: Any) -> Any:
    """Turn NumPy scalars/arrays and tuples into plain JSON types (metadata stored as JSON)."""
    if isinstance(x, Mapping):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, bytes):
        return x.decode("utf-8", "replace")
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    raise TypeError(f"metadata value {x!r} of type {type(x).__name__} is not JSON-serialisable")


def write_dataset(
    path: str | os.PathLike,
    arrays: Mapping[str, np.ndarray],
    metadata: Mapping[str, Any],
    *,
    compression_level: int = 4,
) -> None:
    """Write ``arrays`` (D4RL schema, ``next_observations`` required) and ``metadata`` to ``path``.

    The file is HDF5: one gzip-compressed dataset per array (extra arrays of length N are kept
    under their own names, '/' making subgroups), root attributes ``format``/``format_version``,
    and a ``metadata`` group whose attribute ``json`` holds ``metadata`` (nested dicts/lists of
    plain values; NumPy values become Python numbers/lists) with ``format_version`` added.
    The arrays are validated first; writing goes to a temporary file in the same folder, is
    fsync'ed and then renamed over ``path``, so a failure leaves nothing behind.
    """
    path = os.fspath(path)
    validate_arrays(arrays, path)
    n = np.asarray(arrays["observations"]).shape[0]
    for k, v in arrays.items():
        if k not in SCHEMA_KEYS:
            v = np.asarray(v)
            if v.ndim == 0 or v.shape[0] != n:
                raise DatasetError(path, k, f"an extra array of length {n}", f"shape {v.shape}")
            if k == "metadata" or k.startswith("metadata/"):
                raise DatasetError(path, k, "an array name outside the reserved 'metadata' group")
    if "format" in metadata:
        raise DatasetError(path, "metadata/format", "no 'format' key (reserved for the reader)")
    meta = _jsonable(dict(metadata))
    meta["format_version"] = FORMAT_VERSION
    meta_json = json.dumps(meta, sort_keys=True)

    with atomic.replacing(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = FORMAT_NAME
            f.attrs["format_version"] = FORMAT_VERSION
            for k, v in arrays.items():
                v = np.asarray(v)
                kw = {}
                if v.size > 0 and v.ndim >= 1:
                    kw = dict(compression="gzip", compression_opts=compression_level, shuffle=True)
                f.create_dataset(k, data=v, **kw)
            g = f.create_group("metadata")
            g.attrs["json"] = meta_json


# ---------------------------------------------------------------------------------------------
# readers


def _open_h5(path: str) -> h5py.File:
    if not os.path.exists(path):
        raise DatasetError(path, "<file>", "an existing HDF5 file", "no such file")
    if os.path.isdir(path):
        raise DatasetError(path, "<file>", "an HDF5 file", "a directory")
    try:
        return h5py.File(path, "r")
    except OSError as e:  # truncated, corrupt or not HDF5 at all
        raise DatasetError(path, "<file>", "a readable HDF5 file", f"unreadable ({e})") from None


def _read(path: str, f: h5py.File | h5py.Group, name: str) -> np.ndarray:
    """Read one dataset fully, turning HDF5 read failures (e.g. truncated chunks) into errors."""
    obj = f[name]
    if not isinstance(obj, h5py.Dataset):
        raise DatasetError(path, name, "an array dataset", f"a {type(obj).__name__}")
    try:
        return obj[()]
    except (OSError, RuntimeError, ValueError) as e:
        raise DatasetError(path, name, "readable array data", f"read failed ({e})") from None


def _attr(v: Any) -> Any:
    """HDF5 attribute value -> plain Python (strings decoded, JSON strings left as strings)."""
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray):
        return [_attr(x) for x in v.tolist()] if v.dtype.kind in "OSU" else v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _read_tree(path: str, g: h5py.Group) -> dict:
    """All datasets under a group as a nested dict of arrays (D4RL infos/metadata)."""
    out: dict[str, Any] = {}
    for k, v in g.items():
        if isinstance(v, h5py.Group):
            out[k] = _read_tree(path, v)
        else:
            val = _read(path, g, k)
            out[k] = _attr(val) if isinstance(val, (bytes, np.generic)) else val
    return out


def _check_env_name(path: str, meta: Mapping[str, Any], env: str | None) -> None:
    want = meta.get("env")
    if env is not None and isinstance(want, str) and want.lower() != env.lower():
        raise DatasetError(path, "metadata/env", f"environment {env!r}", f"{want!r}")


def _derive_next_observations(arrays: dict, info: dict) -> dict:
    """D4RL files without next_observations: as ``d4rl.qlearning_dataset`` does, pair row i with
    observation i+1 and drop rows whose successor is unknown (timeouts and the last row)."""
    obs = arrays["observations"]
    n = obs.shape[0]
    keep = np.zeros(n, dtype=bool)
    keep[: n - 1] = ~np.asarray(arrays["timeouts"][: n - 1], dtype=bool)
    nxt = np.empty_like(obs)
    nxt[: n - 1] = obs[1:]
    nxt[n - 1] = obs[n - 1]
    out = {k: np.asarray(v)[keep] for k, v in arrays.items()}
    out["next_observations"] = nxt[keep]
    info["next_observations_derived"] = True
    info["rows_dropped"] = int(n - keep.sum())
    return out


def read_d4rl(
    path: str | os.PathLike,
    env: str | None = None,
    *,
    expected_obs_dim: int | None = None,
    expected_act_dim: int | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a D4RL HDF5 file: top-level ``observations``, ``actions``, ``rewards``,
    ``terminals``, ``timeouts`` and (when present) ``next_observations``.

    ``infos/*`` and ``metadata/*`` are not used but are returned in ``metadata["infos"]`` and
    ``metadata["d4rl_metadata"]`` (nested dicts of arrays), other top-level datasets in
    ``metadata["extra"]``, file attributes in ``metadata["attrs"]``. Files without
    ``next_observations`` get them as ``d4rl.qlearning_dataset`` builds them (rows at timeouts
    and the last row dropped; ``metadata["rows_dropped"]`` says how many).
    """
    path = os.fspath(path)
    with _open_h5(path) as f:
        try:
            arrays = {k: _read(path, f, k) for k in SCHEMA_KEYS if k in f}
            meta: dict[str, Any] = {"format": {"name": "d4rl", "version": None, "path": path}}
            meta["attrs"] = {k: _attr(v) for k, v in f.attrs.items()}
            meta["infos"] = _read_tree(path, f["infos"]) if isinstance(f.get("infos"), h5py.Group) else {}
            md = f.get("metadata")
            meta["d4rl_metadata"] = _read_tree(path, md) if isinstance(md, h5py.Group) else {}
            meta["extra"] = {
                k: _read(path, f, k)
                for k in f.keys()
                if k not in SCHEMA_KEYS and isinstance(f[k], h5py.Dataset)
            }
        except (OSError, KeyError, RuntimeError) as e:
            raise DatasetError(path, "<file>", "a readable HDF5 file", f"read failed ({e})") from None
    validate_arrays(arrays, path, require_next=False)
    if "next_observations" not in arrays:
        arrays = _derive_next_observations(arrays, meta)
    validate_arrays(
        arrays, path, env=env, expected_obs_dim=expected_obs_dim, expected_act_dim=expected_act_dim
    )
    return arrays, meta


def read_own(
    path: str | os.PathLike,
    env: str | None = None,
    *,
    expected_obs_dim: int | None = None,
    expected_act_dim: int | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a file written by :func:`write_dataset`: every array back under its name, and the
    metadata as written plus ``format_version`` and ``format``. If ``env`` is given and the
    metadata names another environment, that is an error."""
    path = os.fspath(path)
    with _open_h5(path) as f:
        try:
            if f.attrs.get("format") not in (FORMAT_NAME, FORMAT_NAME.encode()):
                raise DatasetError(path, "<attrs>/format", f"{FORMAT_NAME!r}", repr(f.attrs.get("format")))
            version = int(f.attrs.get("format_version", -1))
            if version > FORMAT_VERSION:
                raise DatasetError(
                    path, "<attrs>/format_version", f"version <= {FORMAT_VERSION}", str(version)
                )
            g = f.get("metadata")
            if not isinstance(g, h5py.Group) or "json" not in g.attrs:
                raise DatasetError(path, "metadata", "a group with a 'json' attribute", "missing")
            try:
                meta = json.loads(_attr(g.attrs["json"]))
            except json.JSONDecodeError as e:
                raise DatasetError(path, "metadata/json", "valid JSON", str(e)) from None
            arrays: dict[str, np.ndarray] = {}

            def visit(name: str, obj: Any) -> None:
                if isinstance(obj, h5py.Dataset) and not (name == "metadata" or name.startswith("metadata/")):
                    arrays[name] = _read(path, f, name)

            f.visititems(visit)
        except (OSError, KeyError, RuntimeError) as e:
            raise DatasetError(path, "<file>", "a readable HDF5 file", f"read failed ({e})") from None
    validate_arrays(
        arrays, path, env=env, expected_obs_dim=expected_obs_dim, expected_act_dim=expected_act_dim
    )
    _check_env_name(path, meta, env)
    meta["format"] = {"name": FORMAT_NAME, "version": version, "path": path}
    return arrays, meta


def _episode_number(name: str) -> int:
    m = re.fullmatch(r"episode_(\d+)", name)
    return int(m.group(1)) if m else -1


def _read_minari_file(path: str, f: h5py.File) -> tuple[dict, dict]:
    names = sorted((k for k in f.keys() if _episode_number(k) >= 0), key=_episode_number)
    if not names:
        raise DatasetError(path, "episode_0", "episode groups 'episode_0', 'episode_1', ...", "none")
    parts: dict[str, list] = {k: [] for k in SCHEMA_KEYS}
    lengths = []
    for name in names:
        ep = f[name]
        if not isinstance(ep, h5py.Group):
            raise DatasetError(path, name, "an episode group", "a dataset")
        for k in _MINARI_KEYS:
            if k not in ep:
                raise DatasetError(path, f"{name}/{k}", "a dataset of that name (required key)", "missing")
            if not isinstance(ep[k], h5py.Dataset):
                raise DatasetError(
                    path, f"{name}/{k}", "an array (Box spaces only; Dict/Tuple spaces unsupported)",
                    f"a {type(ep[k]).__name__}",
                )
        d = {k: _read(path, ep, k) for k in _MINARI_KEYS}
        t = d["actions"].shape[0] if d["actions"].ndim >= 1 else 0
        if d["observations"].ndim < 1 or d["observations"].shape[0] != t + 1:
            raise DatasetError(
                path, f"{name}/observations", f"length {t + 1} (len(actions) + 1)",
                f"shape {d['observations'].shape}",
            )
        for k in ("rewards", "terminations", "truncations"):
            if d[k].shape[:1] != (t,):
                raise DatasetError(path, f"{name}/{k}", f"length {t} (len(actions))", f"shape {d[k].shape}")
        obs = d["observations"]
        parts["observations"].append(obs[:-1])
        parts["next_observations"].append(obs[1:])
        parts["actions"].append(d["actions"])
        parts["rewards"].append(d["rewards"])
        parts["terminals"].append(d["terminations"])
        parts["timeouts"].append(d["truncations"])
        lengths.append(t)
    try:
        arrays = {k: np.concatenate(v, axis=0) for k, v in parts.items()}
    except ValueError as e:  # episodes with different observation/action sizes
        raise DatasetError(path, "episode_*", "the same observation and action sizes in every episode", str(e)) from None
    info = {
        "attrs": {k: _attr(v) for k, v in f.attrs.items()},
        "episode_names": names,
        "episode_lengths": lengths,
    }
    return arrays, info


def read_minari(
    dataset_dir: str | os.PathLike,
    env: str | None = None,
    *,
    expected_obs_dim: int | None = None,
    expected_act_dim: int | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read a Minari dataset folder (``<dir>/data/main_data.hdf5`` of groups ``episode_<i>``,
    each with ``observations`` [T+1, M], ``actions`` [T, A], ``rewards``, ``terminations``,
    ``truncations`` [T]) into flat D4RL-style arrays; episodes in id order, ``next_observations``
    from the shifted observations, ``terminals`` = terminations, ``timeouts`` = truncations.

    ``metadata["minari"]`` holds the file attributes, ``data/metadata.json`` if present, episode
    names and lengths. A ``main_data.hdf5`` path itself is accepted too.
    """
    dataset_dir = os.fspath(dataset_dir)
    if os.path.isdir(dataset_dir):
        path = os.path.join(dataset_dir, _MINARI_FILE)
        if not os.path.isfile(path):
            raise DatasetError(
                dataset_dir, _MINARI_FILE, "a Minari dataset folder containing data/main_data.hdf5",
                "no such file",
            )
    else:
        path = dataset_dir
    with _open_h5(path) as f:
        try:
            arrays, info = _read_minari_file(path, f)
        except (OSError, KeyError, RuntimeError) as e:
            raise DatasetError(path, "<file>", "a readable HDF5 file", f"read failed ({e})") from None
    json_path = os.path.join(os.path.dirname(path), "metadata.json")
    if os.path.isfile(json_path):
        try:
            with open(json_path) as fh:
                info["metadata_json"] = json.load(fh)
        except (OSError, json.JSONDecodeError) as e:
            raise DatasetError(json_path, "<file>", "valid JSON", str(e)) from None
    validate_arrays(
        arrays, path, env=env, expected_obs_dim=expected_obs_dim, expected_act_dim=expected_act_dim
    )
    meta = {"format": {"name": "minari", "version": None, "path": path}, "minari": info}
    return arrays, meta


def detect_format(path: str | os.PathLike) -> str:
    """'minari' (a folder, or an HDF5 file of episode groups), 'order-jax' (our root attribute)
    or 'd4rl' (any other HDF5 file)."""
    path = os.fspath(path)
    if os.path.isdir(path):
        return "minari"
    with _open_h5(path) as f:
        fmt = _attr(f.attrs.get("format", ""))
        if fmt == FORMAT_NAME:
            return FORMAT_NAME
        if "observations" not in f and any(_episode_number(k) >= 0 for k in f.keys()):
            return "minari"
    return "d4rl"


def read_dataset(
    path: str | os.PathLike,
    env: str | None = None,
    *,
    expected_obs_dim: int | None = None,
    expected_act_dim: int | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Read any supported dataset (format from :func:`detect_format`), validated; returns
    ``(arrays, metadata)``. With ``env`` the observation/action sizes are checked against
    ``order_jax.envs.get_spec(env)``; ``expected_obs_dim``/``expected_act_dim`` override that."""
    kw = dict(env=env, expected_obs_dim=expected_obs_dim, expected_act_dim=expected_act_dim)
    fmt = detect_format(path)
    if fmt == "minari":
        return read_minari(path, **kw)
    if fmt == FORMAT_NAME:
        return read_own(path, **kw)
    return read_d4rl(path, **kw)


# ---------------------------------------------------------------------------------------------
# Minari writer


MINARI_VERSION_SPEC = ">=0.4"  # the readers' check: the installed Minari must satisfy it


def _minari_box(shape: tuple, low: float, high: float) -> str:
    """Minari's serialised gymnasium Box (minari.serialization.serialize_space)."""
    return json.dumps({"type": "Box", "dtype": "float32", "shape": list(shape),
                       "low": np.full(shape, low, np.float32).tolist(),
                       "high": np.full(shape, high, np.float32).tolist()})


def write_minari(
    dataset_dir: str | os.PathLike,
    arrays: Mapping[str, np.ndarray],
    metadata: Mapping[str, Any],
    *,
    dataset_id: str,
    overwrite: bool = False,
    action_bounds: tuple[float, float] = (-1.0, 1.0),
) -> None:
    """Write D4RL-schema ``arrays`` as a Minari dataset folder: ``data/main_data.hdf5`` with
    one group ``episode_<i>`` per episode (``observations`` [T+1, M] with the final next
    observation appended, ``actions`` [T, A], ``rewards``, ``terminations``, ``truncations``
    [T]; attributes ``id``, ``total_steps``) and ``data/metadata.json`` with the keys Minari's
    reader needs (``dataset_id``, ``total_episodes``, ``total_steps``, ``data_format``,
    ``observation_space``, ``action_space``, ``minari_version``) plus ours under
    ``order_jax``.

    Episodes end at ``terminals | timeouts``; the last transition must end one (a dataset cut
    mid-episode has no final observation Minari can store). Inside an episode
    ``next_observations[t]`` must equal ``observations[t + 1]``, which Minari's layout assumes.
    The folder is built beside ``dataset_dir`` and moved into place whole.
    """
    import shutil
    import tempfile

    dataset_dir = os.path.abspath(os.fspath(dataset_dir))
    validate_arrays(arrays, dataset_dir)
    if "next_observations" not in arrays:
        raise DatasetError(dataset_dir, "next_observations", "an array (Minari stores each "
                           "episode's final observation)")
    obs = np.asarray(arrays["observations"], np.float32)
    nobs = np.asarray(arrays["next_observations"], np.float32)
    ends = np.logical_or(np.asarray(arrays["terminals"], bool), np.asarray(arrays["timeouts"], bool))
    n = obs.shape[0]
    if n == 0 or not ends[-1]:
        raise DatasetError(dataset_dir, "terminals/timeouts", "the last transition to end an "
                           "episode (terminal or timeout)", "an episode cut mid-way")
    inside = ~ends[:-1]
    if not np.array_equal(nobs[:-1][inside], obs[1:][inside]):
        bad = int(np.flatnonzero(inside & np.any(nobs[:-1] != obs[1:], axis=1))[0])
        raise DatasetError(dataset_dir, "next_observations", "next_observations[t] == "
                           "observations[t + 1] inside an episode", f"a mismatch at t={bad}")
    if os.path.exists(dataset_dir) and not overwrite:
        raise DatasetError(dataset_dir, "<folder>", "a folder that does not exist yet (or "
                           "overwrite=True)", "it exists")
    stops = np.flatnonzero(ends) + 1
    starts = np.concatenate([[0], stops[:-1]])
    parent = os.path.dirname(dataset_dir)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=parent, prefix=f".{os.path.basename(dataset_dir)}.")
    try:
        os.makedirs(os.path.join(tmp, "data"))
        with h5py.File(os.path.join(tmp, _MINARI_FILE), "w", track_order=True) as f:
            for i, (a, b) in enumerate(zip(starts, stops)):
                g = f.create_group(f"episode_{i}")
                g.attrs["id"] = i
                g.attrs["total_steps"] = int(b - a)
                g.create_dataset("observations", data=np.concatenate([obs[a:b], nobs[b - 1:b]]))
                g.create_dataset("actions", data=np.asarray(arrays["actions"][a:b], np.float32))
                g.create_dataset("rewards", data=np.asarray(arrays["rewards"][a:b], np.float32))
                g.create_dataset("terminations", data=np.asarray(arrays["terminals"][a:b], bool))
                g.create_dataset("truncations", data=np.asarray(arrays["timeouts"][a:b], bool))
        meta = {
            "dataset_id": dataset_id, "total_episodes": int(len(starts)), "total_steps": int(n),
            "data_format": "hdf5", "minari_version": MINARI_VERSION_SPEC,
            "observation_space": _minari_box((obs.shape[1],), -np.inf, np.inf),
            "action_space": _minari_box((np.asarray(arrays["actions"]).shape[1],),
                                        *action_bounds),
            "algorithm_name": str(metadata.get("level", "")), "author": ["order-jax"],
            "order_jax": _jsonable(dict(metadata)),
        }
        atomic.write_text(os.path.join(tmp, "data", "metadata.json"), json.dumps(meta))
        old = None
        if os.path.exists(dataset_dir):
            old = tempfile.mkdtemp(dir=parent, prefix=f".{os.path.basename(dataset_dir)}.old.")
            os.rmdir(old)
            os.replace(dataset_dir, old)
        os.replace(tmp, dataset_dir)
        if old is not None:
            shutil.rmtree(old)
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp)

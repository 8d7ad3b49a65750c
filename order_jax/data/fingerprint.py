"""A dataset's fingerprint: what a run directory records about the data it was trained on.

`of_arrays(arrays, path)` takes what a reader returned (order_jax.data.formats) and gives
a JSON-ready dict:

  sha256        hash of the arrays themselves (name, dtype, shape and bytes of each key of
                the D4RL schema), so the same data under another path or file name match
  transitions   rows, after the reader's own processing (e.g. rows dropped at timeouts)
  episodes      episodes as the training code splits them (order_jax.data.dataset.episode_ends)
  obs_dim, act_dim
  file_bytes    size of the file the reader opened (for Minari: data/main_data.hdf5)

`differences(recorded, now)` names the fields that decide whether two fingerprints are the
same data: all but `file_bytes`, because re-packing a file (other compression, metadata) changes
its size but not what training reads. `describe(fp)` is a one-line rendering for messages.
"""

from __future__ import annotations

import hashlib
import os
from typing import Any, Mapping

import numpy as np

from order_jax.data import dataset as ds
from order_jax.data.formats import SCHEMA_KEYS

#: Fields compared between a run's recorded fingerprint and the data given now.
COMPARED = ("sha256", "transitions", "episodes", "obs_dim", "act_dim")


def array_hash(arrays: Mapping[str, np.ndarray]) -> str:
    """sha256 over the D4RL-schema arrays: key, dtype, shape, then the C-order bytes."""
    h = hashlib.sha256()
    for k in sorted(SCHEMA_KEYS):
        a = np.ascontiguousarray(np.asarray(arrays[k]))
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def of_arrays(arrays: Mapping[str, np.ndarray], path: str | os.PathLike) -> dict[str, Any]:
    """The fingerprint of validated reader output `arrays`, read from `path`."""
    obs, act = np.asarray(arrays["observations"]), np.asarray(arrays["actions"])
    return {
        "sha256": array_hash(arrays),
        "transitions": int(obs.shape[0]),
        "episodes": int(ds.episode_ends(arrays).sum()),
        "obs_dim": int(obs.shape[1]),
        "act_dim": int(act.shape[1]),
        "file_bytes": int(os.path.getsize(path)),
    }


def differences(recorded: Mapping[str, Any], now: Mapping[str, Any]) -> list[str]:
    """The compared fields (COMPARED) whose values differ."""
    return [k for k in COMPARED if recorded.get(k) != now.get(k)]


def describe(fp: Mapping[str, Any]) -> str:
    sha = str(fp.get("sha256", "?"))
    return (f"sha256 {sha[:16]}…, {fp.get('transitions')} transitions, {fp.get('episodes')} episodes, "
            f"obs {fp.get('obs_dim')}, act {fp.get('act_dim')}, {fp.get('file_bytes')} bytes")

"""A phase's checkpoints as plain files, for a process of a jax.distributed job.

orbax cannot hold one process's own state in a multi-process job: it writes numpy leaves
from process 0 only, and refuses arrays on one process's device. Each process's seeds are
its own (order_jax.pipeline, checkpoints/process-<i>-of-<n>/), so each writes them itself:
one folder per step, `<folder>/<step>/state.msgpack` (the state's leaves in tree order,
written atomically), the `keep` newest kept — the layout and the calls of orbax's
CheckpointManager that the pipeline uses, so its fallback from an unreadable checkpoint
works the same.

  HostCheckpoints(folder, keep=2): all_steps(), latest_step(), save(step, state),
                                   restore(step, like) -> state shaped like `like`, delete(step), close()
"""

from __future__ import annotations

import shutil
from pathlib import Path

import jax
import numpy as np
from flax import serialization

from order_jax import atomic

STATE_FILE = "state.msgpack"


class HostCheckpoints:
    def __init__(self, folder: Path, keep: int = 2):
        self.folder, self.keep = Path(folder), int(keep)
        self.folder.mkdir(parents=True, exist_ok=True)

    def all_steps(self) -> list[int]:
        return sorted(int(p.name) for p in self.folder.iterdir()
                      if p.name.isdigit() and (p / STATE_FILE).is_file())

    def latest_step(self) -> int | None:
        steps = self.all_steps()
        return steps[-1] if steps else None

    def save(self, step: int, state) -> None:
        leaves = {str(i): np.asarray(x) for i, x in enumerate(jax.tree.leaves(state))}
        atomic.write_bytes(self.folder / str(step) / STATE_FILE, serialization.msgpack_serialize(leaves))
        for old in self.all_steps()[:-self.keep]:
            self.delete(old)

    def restore(self, step: int, like):
        """The state saved at `step`, in `like`'s tree structure; a ValueError when the file
        is unreadable or its leaves do not match `like`'s shapes and dtypes."""
        blob = (self.folder / str(step) / STATE_FILE).read_bytes()
        saved = serialization.msgpack_restore(blob)
        want, treedef = jax.tree.flatten(like)
        if not isinstance(saved, dict) or len(saved) != len(want):
            raise ValueError(f"{len(saved) if isinstance(saved, dict) else '?'} arrays, expected {len(want)}")
        leaves = [np.asarray(saved[str(i)]) for i in range(len(want))]
        for i, (got, w) in enumerate(zip(leaves, want)):
            if got.shape != tuple(w.shape) or got.dtype != w.dtype:
                raise ValueError(f"array {i}: {got.dtype}{list(got.shape)}, expected "
                                 f"{w.dtype}{list(w.shape)}")
        return jax.tree.unflatten(treedef, leaves)

    def delete(self, step: int) -> None:
        shutil.rmtree(self.folder / str(step), ignore_errors=True)

    def close(self) -> None:
        """Nothing held open (orbax's managers must be closed)."""

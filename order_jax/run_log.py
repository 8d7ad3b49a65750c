"""A run directory's JSONL logs (metrics.jsonl, eval.jsonl) and its per-phase locks.

Two processes may train different phases of one run directory at once (`train.py --phases`),
so every change to a log holds an exclusive `flock` on a lock file beside it, and a rewrite
starts from the file as it is at that moment rather than from what this process read when it
started: one process's truncation cannot drop rows another process appended since. A phase
being trained holds `checkpoints/<phase>.lock`, so a second process asked to train the same
phase stops at once instead of racing the first on its checkpoints.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
from pathlib import Path
from typing import Iterator

from order_jax import atomic


class CheckpointError(RuntimeError):
    """A run directory cannot be used as asked: a checkpoint missing, corrupt or from another
    config, a corrupt log, a phase another process is training (`pipeline.CheckpointError`)."""


class PhaseBusy(CheckpointError):
    """Another process holds the lock of the phase this one was asked to train."""


@contextlib.contextmanager
def _flock(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:  # closing the file releases the lock, also on errors
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


def read(path: Path) -> list[dict]:
    """The log's rows; a last line cut short by a kill is dropped (its chunk is redone)."""
    if not path.exists():
        return []
    lines = [line for line in path.read_text().splitlines() if line.strip()]
    rows = []
    for i, line in enumerate(lines):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:
                break
            raise CheckpointError(f"{path}: line {i + 1} is not valid JSON ({e})") from e
    return rows


class Log:
    """One JSONL log of a run directory, safe to share between processes. writer=False: a
    reader only, whose changes are dropped (under jax.distributed process 0 writes the rows
    gathered from every process; the others hold such a log)."""

    def __init__(self, path: Path, writer: bool = True):
        self.path, self.writer = Path(path), writer
        self._lock = self.path.with_name(f".{self.path.name}.lock")

    def rows(self) -> list[dict]:
        return read(self.path)

    def append(self, row: dict) -> None:
        if not self.writer:
            return
        with _flock(self._lock):
            with open(self.path, "a") as f:
                f.write(json.dumps(row, sort_keys=True) + "\n")

    def keep_chunks_before(self, phase: str, chunk: int) -> None:
        """Drops `phase`'s rows of chunks >= `chunk` (to be redone) and any cut last line."""
        if not self.writer or not self.path.exists():
            return
        with _flock(self._lock):
            rows = [r for r in read(self.path) if r["phase"] != phase or r["chunk"] < chunk]
            atomic.write_text(self.path, "".join(json.dumps(r, sort_keys=True) + "\n" for r in rows))


@contextlib.contextmanager
def phase_lock(run_dir: Path, phase: str, checkpoints: Path | None = None) -> Iterator[None]:
    """Held while this process trains `phase` of the run in `run_dir`; the lock file lies in
    `checkpoints` (default RUN_DIR/checkpoints), beside the phase's checkpoints."""
    path = Path(checkpoints if checkpoints is not None else Path(run_dir) / "checkpoints") / f"{phase}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise PhaseBusy(f"{run_dir}: another process is training the {phase} phase of this "
                            f"run (it holds {path}); let it finish, or train other phases with "
                            "--phases") from None
        yield

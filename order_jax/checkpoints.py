"""Checkpoints of one training phase's vmapped state: the one store every phase saves into and
resumes from, the pipeline's (`checkpoints/<phase>/`) and the extra methods'
(`checkpoints/extras-<phase>/`) alike.

A phase's folder holds one orbax step folder per save (the newest two kept), named by the
phase's update step. A resume restores the newest one that reads back; unreadable newer ones
are moved aside to `<phase>.corrupt/` beside it, so the chunks after the intact one can be
redone and saved under their steps again (the caller holds the phase's lock,
run_log.phase_lock). Under jax.distributed each process keeps its own block of the seeds in its
own folder, `checkpoints/process-<i>-of-<n>/<phase>/`, as plain files
(order_jax.host_checkpoints: orbax cannot save one process's own arrays there).

  checkpoint_dir(run_dir, processes=None) -> RUN_DIR/checkpoints, or the process's folder
  PhaseCheckpoints(run_dir, phase, processes=None)
    .save(chunks_done, step, state)            chunk_loop's Checkpoints
    .latest_step() -> int | None ; .all_steps()
    .restore(step, like) -> state              CheckpointError when it cannot be restored
    .restore_newest_intact(like, log) -> (step | None, state)
    .delete(step)                              removes one checkpoint
    .discard()                                 removes every checkpoint of the phase
    .close()
  short_error(e) -> "Type: first line" of an exception, cut short
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import jax

from order_jax.host_checkpoints import HostCheckpoints
from order_jax.run_log import CheckpointError


def checkpoint_dir(run_dir, processes=None) -> Path:
    """Where the phases' checkpoints live: RUN_DIR/checkpoints for one process; under
    jax.distributed (`processes`, an order_jax.distributed.Processes with count > 1) each
    process's own folder checkpoints/process-<i>-of-<n>/, so a resume needs the same count."""
    root = Path(run_dir) / "checkpoints"
    if processes is None or processes.count == 1:
        return root
    return root / f"process-{processes.index}-of-{processes.count}"


def short_error(e: BaseException, limit: int = 160) -> str:
    """`Type: first line` of an exception, cut to `limit` characters (orbax and TensorStore
    errors carry a multi-line spec dump that says nothing to a user)."""
    first = (str(e).strip().splitlines() or [""])[0]
    text = f"{type(e).__name__}: {first}"
    return text if len(text) <= limit else text[: limit - 1] + "…"


class PhaseCheckpoints:
    """The checkpoints of phase `phase` under checkpoint_dir(run_dir, processes)/<phase>/."""

    def __init__(self, run_dir, phase: str, processes=None):
        self.run_dir, self.phase = Path(run_dir), phase
        self.root = checkpoint_dir(run_dir, processes)
        self.folder = self.root / phase
        self.host_files = processes is not None and processes.count > 1
        self.mngr = self._manager()

    def _manager(self):
        if self.host_files:
            return HostCheckpoints(self.folder, keep=2)
        import orbax.checkpoint as ocp

        return ocp.CheckpointManager(
            self.folder.absolute(),
            options=ocp.CheckpointManagerOptions(max_to_keep=2, enable_async_checkpointing=False,
                                                 create=True))

    def latest_step(self) -> int | None:
        return self.mngr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self.mngr.all_steps())

    def save(self, chunks_done: int, step: int, state) -> None:
        if self.host_files:
            self.mngr.save(step, state)
            return
        import orbax.checkpoint as ocp

        self.mngr.save(step, args=ocp.args.StandardSave(state), force=True)
        self.mngr.wait_until_finished()

    def restore(self, step: int, like):
        """The state saved at `step`, shaped like `like`; CheckpointError naming the folder."""
        import orbax.checkpoint as ocp

        try:
            if self.host_files:
                return self.mngr.restore(step, like)
            abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
            return self.mngr.restore(step, args=ocp.args.StandardRestore(abstract))
        except Exception as e:  # orbax raises many kinds; all mean "this checkpoint cannot be used"
            raise CheckpointError(
                f"{self.folder}/{step}: cannot restore the {self.phase} "
                f"checkpoint (corrupt, or written by another config): {short_error(e)}") from e

    def restore_newest_intact(self, like, log):
        """(step, state) from the newest checkpoint that restores; (None, like) when there is
        none. Unreadable newer ones are moved aside to checkpoints/<phase>.corrupt/. None
        intact: a CheckpointError naming the folder."""
        phase = self.phase
        bad: list[tuple[int, CheckpointError]] = []
        for step in sorted(self.mngr.all_steps(), reverse=True):
            try:
                state = self.restore(step, like)
            except CheckpointError as e:
                bad.append((step, e))
                log(f"[{phase}] checkpoint at step {step} cannot be restored ({short_error(e.__cause__ or e)})")
                continue
            if bad:
                self.mngr.close()
                aside = self.root / f"{phase}.corrupt"
                for s, _ in bad:
                    aside.mkdir(parents=True, exist_ok=True)
                    dest, i = aside / str(s), 1
                    while dest.exists():
                        dest, i = aside / f"{s}-{i}", i + 1
                    os.replace(self.folder / str(s), dest)
                log(f"[{phase}] falling back to the intact checkpoint at step {step}; moved the unreadable "
                    f"one(s) to {aside}")
                self.mngr = self._manager()  # a fresh manager: the old one still lists the moved steps
            return step, state
        if bad:
            first = bad[0][1]
            raise CheckpointError(
                f"{self.folder}: no intact {phase} checkpoint (steps "
                f"{', '.join(str(s) for s, _ in bad)} cannot be restored: {short_error(first.__cause__ or first)}); "
                f"delete that folder to train the {phase} phase again from its start (the same seeds "
                "give the same numbers, so the phases trained on it stay valid)")
        return None, like

    def delete(self, step: int) -> None:
        self.mngr.delete(step)

    def discard(self) -> None:
        """Removes every checkpoint of the phase (a kill half-way leaves some, which the next
        call discards again), then starts an empty folder."""
        self.mngr.close()
        shutil.rmtree(self.folder, ignore_errors=True)
        self.mngr = self._manager()

    def close(self) -> None:
        self.mngr.close()

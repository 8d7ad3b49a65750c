"""The git revision of the code that runs, for the provenance every result file records.

  git_revision() -> "<commit>[+dirty]" or None outside a git checkout
  command_line(prog, argv) -> the shell line that repeats a call, for a file's "command"

One helper for the collect command, the maze2d generator and the experiments, so every
result file names its revision the same way ('+dirty' when tracked files differ from it).
"""

from __future__ import annotations

import os
import shlex
import subprocess
from typing import Sequence


def command_line(prog: str, argv: Sequence[str]) -> str:
    """`prog` (e.g. "python -m order_jax.experiments.reproduce") and its arguments,
    shell-quoted, so an empty argument (`--methods ''`) or one with spaces stays one argument
    and the line can be pasted back."""
    return " ".join([prog, *map(shlex.quote, argv)])


def git_revision() -> str | None:
    """The checkout's commit (with '+dirty' for uncommitted changes), None outside git."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=here, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    return rev + ("+dirty" if dirty.strip() else "")

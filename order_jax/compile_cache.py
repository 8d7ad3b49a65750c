"""JAX's persistent compilation cache for eval.py and train.py: on by default, in a user cache dir.

A sweep program of MJX hopper takes tens of seconds to compile; with the cache a later run
with the same shapes (any run directory, any η, seeds or params of the same shapes) reads it
back instead; so does a resumed or repeated training run its phases' programs. Default
location `$XDG_CACHE_HOME/order-jax/jax` (`~/.cache/order-jax/jax`); the environment
variable ORDER_JAX_COMPILE_CACHE moves it (a directory) or turns it off ("off"); the
scripts' --compile-cache does the same for one run. A cached program is the executable XLA
would compile again (the cache key covers the program, the compile options and XLA_FLAGS).

  default_dir() -> Path | None
  enable(path) -> Path | None       path None or "off": leaves the cache off; ValueError when
                                    the directory cannot be made
  enable_option(value) -> Path | None   the scripts' --compile-cache: enable(value), or
                                    enable(default_dir()) when the option was not given
"""

from __future__ import annotations

import os
from pathlib import Path

ENV_VAR = "ORDER_JAX_COMPILE_CACHE"
OFF = "off"


def default_dir() -> Path | None:
    value = os.environ.get(ENV_VAR)
    if value is not None:
        return None if value.strip().lower() == OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "order-jax" / "jax"


def enable(path) -> Path | None:
    """Points JAX's persistent cache at `path` (created); programs compiling in under a
    second are not stored (unless JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS says otherwise).
    Returns the directory, or None when off."""
    if path is None or str(path).strip().lower() == OFF:
        return None
    import jax

    path = Path(path).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"{path}: cannot hold the compilation cache ({e.strerror or e}); "
                         "expected a directory that can be created, or 'off'") from e
    jax.config.update("jax_compilation_cache_dir", str(path))
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path


def enable_option(value) -> Path | None:
    """train.py's and eval.py's --compile-cache DIR|off: `value` None (not given) means
    default_dir(). Raises ValueError as `enable` does."""
    return enable(default_dir() if value is None else value)

"""XLA_FLAGS, set in one place before JAX starts (XLA reads the variable when its CPU backend
starts, so every setter here must run before the first computation; this module imports no JAX).

  disable_concurrency_scheduler()   run by `import order_jax`: XLA:CPU's concurrency-optimised
                                    scheduler deadlocks on some of our programs (below)
  set_flag(name, value, override)   one `--name=value` in XLA_FLAGS; an existing value is kept
                                    unless override
  set_host_devices(n, override)     --xla_force_host_platform_device_count: n CPU devices
  single_thread_eigen()             --xla_cpu_multi_thread_eigen=false: the same bits whatever
                                    the device count (multi-threaded kernels change summation order)
"""

from __future__ import annotations

import os
import re

CONCURRENCY_SCHEDULER = "xla_cpu_enable_concurrency_optimized_scheduler"
HOST_DEVICES = "xla_force_host_platform_device_count"
MULTI_THREAD_EIGEN = "xla_cpu_multi_thread_eigen"


def _pattern(name: str) -> re.Pattern:
    return re.compile(rf"--{re.escape(name)}(=\S*)?(?=\s|$)")


def get_flag(name: str) -> str | None:
    """The value XLA_FLAGS gives `name` (the last one, as XLA reads it), or None."""
    found = _pattern(name).findall(os.environ.get("XLA_FLAGS", ""))
    return found[-1].lstrip("=") if found else None


def set_flag(name: str, value, override: bool = False) -> None:
    """Puts `--name=value` in XLA_FLAGS; a value already there is kept unless `override`
    (then every earlier occurrence is replaced by this one)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if get_flag(name) is not None:
        if not override:
            return
        flags = _pattern(name).sub("", flags)
    os.environ["XLA_FLAGS"] = " ".join(flags.split() + [f"--{name}={value}"])


def disable_concurrency_scheduler() -> None:
    # XLA:CPU's concurrency-optimised scheduler deadlocks on some of our programs (measured with
    # jax 0.10.2 on 2 cores: the recurrent IQL update vmapped over 2+ seeds at GRU width 64 hangs
    # in its first call, every thread in a futex wait, 0 % CPU; with the flag off it runs).
    # tests/test_xla_flags.py runs the program that used to hang.
    set_flag(CONCURRENCY_SCHEDULER, "false")


def set_host_devices(n: int, override: bool = True) -> None:
    """n CPU devices for XLA; `override=False` keeps a count already in XLA_FLAGS."""
    set_flag(HOST_DEVICES, int(n), override)


def single_thread_eigen() -> None:
    set_flag(MULTI_THREAD_EIGEN, "false")

"""Shared test settings: CPU JAX, XLA compiling without its expensive optimisations, and one
persistent compilation cache for the whole test session.

Most of the suite's time is XLA compiling many small programs, not running them. The tests
check values, not speed, so they compile with LLVM's optimisation level 0 and without XLA's
expensive passes (about a third less CPU per compile here). The setting goes through
XLA_FLAGS (order_jax.xla_flags, which imports no JAX) before JAX starts, so the subprocesses
the tests launch (train.py, eval.py, the fault-injection children) get it too. A test that
needs other XLA flags passes its own environment; one that clears XLA_FLAGS for a child
(which then sets its own device count) puts ORDER_JAX_TEST_XLA_FLAGS there instead.
ORDER_JAX_TEST_FULL_OPT=1 keeps XLA's defaults.

Level 0's price is paid when MJX runs: 8 hopper envs x 50 steps compiled in 11.2 s at level 0
and 12.6 s at the sweep's level 1 (evaluate.SWEEP_COMPILER_OPTIONS), but ran in 7.0 s against
0.06 s. Letting every rollout program keep level 1 (JAX_DISABLE_MOST_OPTIMIZATIONS in place of
XLA_FLAGS, so per-program options win) made the eval.py / train.py-with-evaluation modules
slower, 284 s against 267 s: their rollouts are a few dozen steps. So the tests that need no
particular env step maze2d-umaze-dense (a point mass: half hopper's compile, ~400x its run at
level 0), and the one test with thousands of in-process hopper steps compiles its sweep at
the sweep's options (tests/test_native_eval.py).

The compilation cache: the same programs (an MJX rollout, a tiny preset's phases) are compiled
by the test process and by the train.py / eval.py / collect processes it launches; a cache
directory made fresh for each session (never the user's, so every session starts cold and no
earlier run decides what compiles) serves them all: this process reads it from
JAX_COMPILATION_CACHE_DIR (set here, before JAX starts), the children from
ORDER_JAX_COMPILE_CACHE (order_jax.compile_cache, read by the command-line entry points). A
program two tests compile alike is then compiled once per worker. A test that runs eval.py's
or train.py's main in-process may point the process at another cache, so after every test it
is set back (`_session_compile_cache_in_the_test_process`). A cached program is the same
executable XLA would build again; what the tests check (values, files, messages) does not
depend on whether it came from the cache. A test that must see a compile (a kill during one)
turns the cache off in its child's environment (`without_compile_cache`).
ORDER_JAX_TEST_COMPILE_CACHE=off runs without it (train.py and eval.py then get "off" too,
never the user's directory). The full suite (fresh clone, `.ci/run`, 2 cores, nothing else
running) took 2,215 s with only the children on the cache and 1,774 s with this process on
it too, an hour apart; the PPO toy test, which shares no program with another test, was 19 %
faster in the second run as well, so part of that gap is the machine, not the cache. (With
the maze2d and sweep-option changes below, a later revision's suite took 1,077 s alone.)

Compiled code: every XLA:CPU executable holds about three memory mappings of its own, and the
suite compiles thousands of programs in this one process; unreleased, they head for Linux's
per-process limit (vm.max_map_count, 65,530 by default), and a compile that cannot map its code
crashes the process (a segfault, not a test failure). Twice the full suite died so inside XLA
at about 89 % of its tests, where the count, growing about 3 per program compiled, would pass
the limit; the fast tier alone ends at about 24,000 mappings. So after a test module, once the
process holds more than a third of the limit, it drops its compiled programs
(`_release_compiled_programs`): JAX's caches and the evaluator's, which frees their code; the
next module compiles what it needs. (Dropping them after every module instead cost the fast
tier 9 % more time. With the check at half the limit, a full run peaked at 42,691 mappings: one
module added about 13,000.)

Two worker processes (`-n 2`, pytest-xdist, the README's and CI's command): each runs whole
modules (`--dist loadfile --no-loadscope-reorder`, pyproject.toml; xdist would otherwise send
the modules with the most tests first), the heaviest first (HEAVY_FIRST below), and has
its own compilation cache directory and its own mapping count; nothing above changes.
"""

import atexit
import gc
import os
import shutil
import sys
import tempfile

import pytest

from order_jax import compile_cache, xla_flags  # neither imports JAX

os.environ.setdefault("JAX_PLATFORMS", "cpu")

FAST_COMPILE = {"xla_backend_optimization_level": "0", "xla_llvm_disable_expensive_passes": "true"}
CACHE_VARS = ("JAX_COMPILATION_CACHE_DIR", compile_cache.ENV_VAR)

if os.environ.get("ORDER_JAX_TEST_FULL_OPT") != "1":
    for _name, _value in FAST_COMPILE.items():
        xla_flags.set_flag(_name, _value)          # a value the caller set is kept
    # what a test's subprocess gets in place of XLA_FLAGS when it clears the parent's flags
    os.environ["ORDER_JAX_TEST_XLA_FLAGS"] = " ".join(f"--{k}={v}" for k, v in FAST_COMPILE.items())

_CACHE = None
if os.environ.get("ORDER_JAX_TEST_COMPILE_CACHE", "").lower() != "off":
    _CACHE = tempfile.mkdtemp(prefix="order-jax-test-jax-cache-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
    os.environ[compile_cache.ENV_VAR] = _CACHE
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE   # this process too (read when JAX starts)
    # Programs that compile in under a second are not worth a disk round trip (JAX's default).
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
else:
    os.environ[compile_cache.ENV_VAR] = compile_cache.OFF   # not the user's cache either


def without_compile_cache(env: dict) -> dict:
    """`env` for a child that must compile everything itself (the scripts' default, the
    user's cache directory, turned off too)."""
    return {**{k: v for k, v in env.items() if k not in CACHE_VARS}, compile_cache.ENV_VAR: compile_cache.OFF}


@pytest.fixture(autouse=True)
def _session_compile_cache_in_the_test_process():
    """After each test: the persistent cache is the session's again (or off), whatever a test's
    in-process train.py / eval.py main switched it to."""
    yield
    jax = sys.modules.get("jax")
    if jax is not None and jax.config.jax_compilation_cache_dir != _CACHE:
        from jax.experimental.compilation_cache import compilation_cache

        jax.config.update("jax_compilation_cache_dir", _CACHE)
        compilation_cache.reset_cache()


def _memory_mappings() -> tuple[int, int] | None:
    """(mappings this process holds, the per-process limit), or None where /proc lacks them."""
    try:
        with open("/proc/self/maps") as f:
            held = sum(1 for _ in f)
        with open("/proc/sys/vm/max_map_count") as f:
            return held, int(f.read())
    except (OSError, ValueError):
        return None


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """After a test module, past a third of the mapping limit: JAX's compiled programs (and
    the evaluator's) are dropped, so their code mappings are freed (see above)."""
    yield
    maps = _memory_mappings()
    if "jax" in sys.modules and (maps is None or maps[0] > maps[1] // 3):
        import jax

        from order_jax import evaluate

        jax.clear_caches()
        evaluate.clear_programs()
        gc.collect()


# The modules that take minutes each in the slow tier (measured on 2 cores: from the training
# CLI with evaluation between chunks, ~3-7 min, down to the evaluator benchmark, ~1-2 min).
# Under `-n 2` a worker takes whole modules (`--dist loadfile`) in collection order, so these
# go first: a long module started last would leave the other worker idle at the end.
HEAVY_FIRST = ("test_chunk_eval.py", "test_collect.py", "test_distributed.py",
               "test_fault_injection.py", "test_experiments.py", "test_evaluate.py",
               "test_eval_cli.py", "test_benchmarks.py", "test_native_eval.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))   # stable: same order within

"""Shared test settings: CPU JAX, and XLA compiling without its expensive optimisations.

Most of the suite's time is XLA compiling many small programs, not running them. The tests
check values, not speed, so they compile with LLVM's optimisation level 0 and without XLA's
expensive passes (about a third less CPU per compile here). The setting goes through
XLA_FLAGS before JAX starts, so the subprocesses the tests launch (train.py, eval.py, the
fault-injection children) get it too. A test that needs other XLA flags passes its own
environment; one that clears XLA_FLAGS for a child (which then sets its own device count)
puts ORDER_JAX_TEST_XLA_FLAGS there instead. ORDER_JAX_TEST_FULL_OPT=1 keeps XLA's defaults.
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

FAST_COMPILE = ("--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true")

if os.environ.get("ORDER_JAX_TEST_FULL_OPT") != "1":
    _flags = os.environ.get("XLA_FLAGS", "").split()
    _names = {f.split("=")[0] for f in _flags}
    _flags += [f for f in FAST_COMPILE if f.split("=")[0] not in _names]
    os.environ["XLA_FLAGS"] = " ".join(_flags)
    # what a test's subprocess gets in place of XLA_FLAGS when it clears the parent's flags
    os.environ["ORDER_JAX_TEST_XLA_FLAGS"] = " ".join(FAST_COMPILE)

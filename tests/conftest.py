"""Shared test settings: float32 CPU JAX, few threads so tests behave on a 2-core CI box."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

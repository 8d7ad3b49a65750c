"""chunk_loop's progress line and its loop on a toy chunk, against hand-computed values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import chunk_loop, run_log


def test_eta_extrapolates_the_chunks_after_the_first(monkeypatch):
    clock = iter([100.0, 130.0, 140.0, 150.0])          # start; chunk 2 ends (compile) at 130, ...
    monkeypatch.setattr(chunk_loop.time, "time", lambda: next(clock))
    p = chunk_loop.Progress(total_chunks=6, done=2)      # resumed after 2 chunks: 4 to run
    assert p.tick(2) == "elapsed 30s, ETA ?"
    assert p.tick(3) == "elapsed 40s, ETA 20s"           # 10 s per chunk, chunks 4 and 5 left
    assert p.tick(4) == "elapsed 50s, ETA 10s"


def test_format_seconds():
    assert [chunk_loop.format_seconds(s) for s in (9.4, 61, 3725)] == ["9s", "1m01s", "1h02m"]


def test_run_chunks_against_a_numpy_loop(tmp_path):
    # chunk: x <- 2x + u(key_c); metrics one value per update. Resumed at chunk 1 of 3.
    def chunk_fn(state, data, keys):
        u = jax.vmap(jax.random.uniform)(keys)
        return state * 2.0 + u, {"toy/m": jnp.stack([u, 2 * u], 1)}

    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2))
    saved = []

    class Store:
        def save(self, chunks_done, step, state):
            saved.append((chunks_done, step))

    rows = run_log.Log(tmp_path / "m.jsonl")
    lines = []
    state, stopped = chunk_loop.run_chunks(
        "toy", chunk_fn, jnp.ones(2), None, keys, total=30, chunk=10, n_seeds=2, start=1, rows=rows,
        log=lines.append, on_nonfinite=lambda c, bad: None, checkpoints=Store(), checkpoint_every=5)
    x = np.ones(2)
    for c in (1, 2):
        u = np.array([float(jax.random.uniform(jax.random.fold_in(k, c))) for k in keys])
        x = 2 * x + u
        assert rows.rows()[c - 1]["metrics"]["toy/m"] == pytest.approx(list(1.5 * u))
    np.testing.assert_allclose(np.asarray(state), x, rtol=1e-6)
    assert not stopped and saved == [(3, 30)]            # only the phase's end is due
    assert [r["step"] for r in rows.rows()] == [20, 30] and len(lines) == 2


def test_non_finite_metrics_stop_the_phase(tmp_path):
    def chunk_fn(state, data, keys):
        return state, {"toy/m": jnp.full((2, 1), jnp.nan)}

    seen = []
    with pytest.raises(FloatingPointError, match="toy/m"):
        chunk_loop.run_chunks("toy", chunk_fn, jnp.ones(2), None, jax.vmap(jax.random.PRNGKey)(jnp.arange(2)),
                              total=10, chunk=10, n_seeds=2, start=0, rows=run_log.Log(tmp_path / "m.jsonl"),
                              log=print, on_nonfinite=lambda c, bad: seen.append((c, bad)))
    assert seen == [(0, ["toy/m"])] and not (tmp_path / "m.jsonl").exists()

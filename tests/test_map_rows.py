"""training.map_rows: a row-wise function over a dataset in row blocks.

Checked against the same function applied to all rows at once (the reference), and, for the
pipeline's use (the frozen VQ encoder over every row, vmapped over seeds), against XLA's own
accounting of the compiled program's temporary memory: it must not grow with the rows.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import config, training, vq


def _vq_params(seeds: int):
    cfg = config.preset("quick", env="maze2d-umaze").vq
    obs = jax.random.normal(jax.random.PRNGKey(1), (512, 4)) * jnp.array([1.0, 1.0, 2.0, 2.0])
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    return cfg, jax.vmap(lambda k: vq.init_from_data(k, cfg, obs))(keys)


@pytest.mark.slow   # 7-10 s of compiling: the full suite runs it
def test_blocks_equal_the_whole_map_with_a_ragged_last_block():
    cfg, params = _vq_params(2)
    rows = 3 * jax.random.normal(jax.random.PRNGKey(2), (1000, 4))   # 1000 = 7 * 128 + 104

    def both(p, x):                              # a pytree output: (features, indices)
        return vq.represent(p, cfg, x), vq.encode_indices(p, cfg, x)

    whole = jax.vmap(both, in_axes=(0, None))(params, rows)
    blocked = jax.jit(lambda p, x: training.map_rows(jax.vmap(both, in_axes=(0, None)), p, x,
                                                     block=128, row_axis=1))(params, rows)
    assert blocked[0].shape == whole[0].shape == (2, 1000, 8)
    np.testing.assert_array_equal(np.asarray(blocked[1]), np.asarray(whole[1]))
    np.testing.assert_allclose(np.asarray(blocked[0]), np.asarray(whole[0]), rtol=1e-6, atol=1e-6)
    # rows on axis 0 of the output, and a block larger than the data
    sq = training.map_rows(lambda p, x: (x * p) ** 2, 3.0, rows, block=4096)
    np.testing.assert_allclose(np.asarray(sq), np.asarray((3.0 * rows) ** 2), rtol=1e-6)


@pytest.mark.slow   # 7-10 s of compiling: the full suite runs it
def test_encoder_memory_over_the_dataset_does_not_grow_with_its_rows():
    """The head's representation of a dataset at 3 seeds: XLA's temp buffers at 4x the rows
    stay within 1.25x (mapped over all rows at once they grow 4x: 6 KB per row)."""
    cfg, params = _vq_params(3)
    f = training.map_rows_per_seed(lambda p, x: vq.represent(p, cfg, x))
    n = training.ROW_BLOCK

    def temp_bytes(rows):
        return f.lower(params, jnp.zeros((rows, 4))).compile().memory_analysis().temp_size_in_bytes

    small, large = temp_bytes(n), temp_bytes(4 * n)
    assert small > 0 and large <= 1.25 * small, (small, large)

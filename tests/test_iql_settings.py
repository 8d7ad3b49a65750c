"""experiments.iql_settings: settings traced through the vmapped IQL update give the numbers of
the same settings as static configs (iql.make_train); the value table's cells and distances
against the hand-counted umaze; option errors."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import iql
from order_jax.experiments import iql_settings as S


def _batch(n=64):
    k = jax.random.split(jax.random.PRNGKey(3), 4)
    return iql.Batch(jax.random.normal(k[0], (n, 3)), jnp.tanh(jax.random.normal(k[1], (n, 2))),
                     jax.random.bernoulli(k[2], 0.3, (n,)).astype(jnp.float32),
                     jax.random.normal(k[3], (n, 3)), jnp.zeros((n,)))


def test_traced_settings_equal_static_configs():
    cfg = iql.IQLConfig(hidden=(16, 16), batch_size=8, steps=20)
    batch = _batch()
    settings = [(0.7, 3.0), (0.9, 10.0)]
    key = jax.random.PRNGKey(5)
    state = iql.init(key, cfg, 3, 2)
    both = jax.tree.map(lambda x: jnp.stack([x, x]), state)
    out, _ = S.make_chunk(cfg, batch, 6)(both, jnp.asarray([0.7, 0.9]), jnp.asarray([3.0, 10.0]),
                                         jnp.stack([key, key]))
    for i, (e, b) in enumerate(settings):
        ref, _ = iql.make_train(dataclasses.replace(cfg, expectile=e, beta=b), batch)(state, key, 6)
        for x, y in zip(jax.tree.leaves(ref), jax.tree.leaves(jax.tree.map(lambda t: t[i], out))):
            np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=2e-5, atol=1e-6)
    # the two settings really differ after 6 updates (the test could tell them apart)
    a, b = (jax.tree.leaves(jax.tree.map(lambda t, i=i: t[i], out)) for i in (0, 1))
    assert any(not np.allclose(np.asarray(x), np.asarray(y)) for x, y in zip(a, b))


def test_value_table_cells_and_distances_hand_counted():
    cfg = iql.IQLConfig(hidden=(8,))
    params = jax.vmap(lambda k: iql.init(k, cfg, 4, 2).value.params)(jax.random.split(jax.random.PRNGKey(0), 2))
    t = S.value_at_rest(cfg, params, "maze2d-umaze")
    dist = dict(zip(map(tuple, t["cells"]), t["distance"]))
    # umaze: goal (1, 1), the U runs (1,1)-(1,2)-(1,3)-(2,3)-(3,3)-(3,2)-(3,1)
    assert dist == {(1, 1): 0, (1, 2): 1, (1, 3): 2, (2, 3): 3, (3, 3): 4, (3, 2): 5, (3, 1): 6}
    assert np.asarray(t["v"]).shape == (2, 7)


def test_settings_errors():
    assert S.parse_settings("0.7:3,0.9:10") == [(0.7, 3.0), (0.9, 10.0)]
    for bad in ("0.7", "0.7:x", "1.0:3", "0.7:0"):
        with pytest.raises(ValueError, match="--settings"):
            S.parse_settings(bad)


def test_study_config_options():
    base = iql.IQLConfig(hidden=(16, 16), steps=7)
    c = S.study_config(base, 40, actor_lr=1e-4, layer_norm=True)
    assert (c.steps, c.actor_lr, c.layer_norm, c.hidden) == (40, 1e-4, True, (16, 16))
    assert S.study_config(base, 40, hidden=(8,)) == dataclasses.replace(base, steps=40, hidden=(8,))
    with pytest.raises(SystemExit) as e:
        S.main(["--env", "maze2d-umaze", "--dataset", "x.hdf5", "--settings", "0.7:3", "--steps", "10",
                "--chunk", "10", "--actor-lr", "0", "--out", "o", "--json", "j"])
    assert e.value.code == 2

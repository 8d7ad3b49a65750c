"""Policy interface (order_jax.policies) and run-directory storage (order_jax.policy_io).

No environment is built here: everything runs on random observations, so the file is fast.
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import iql, masks, policies, policy_io, proxy, vq

M, A, B = 11, 3, 4
IQL_CFG = iql.IQLConfig(hidden=(16, 16))
VQ_CFG = vq.VQConfig(num_codes=8, code_dim=2, enc_hidden=(8,), dec_hidden=(16,))
PROXY_CFG = proxy.ProxyConfig(hidden=16, embed=(16,), head=(16,))


@pytest.fixture(scope="module")
def actor():
    return iql.init(jax.random.PRNGKey(0), IQL_CFG, M, A).actor.params


@pytest.fixture(scope="module")
def order_params():
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(1), 3)
    return {"vq": vq.init(k1, VQ_CFG, M),
            "proxy": proxy.init(k2, PROXY_CFG, M, VQ_CFG.num_codes, VQ_CFG.code_dim, A),
            "actor": iql.init(k3, IQL_CFG, M * VQ_CFG.code_dim, A).actor.params}


def _inputs(seed=0, T=6, p_obs=0.5):
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    obs = jax.random.normal(k1, (T, B, M))
    mask = (jax.random.uniform(k2, (T, B, M)) < p_obs).astype(jnp.float32)
    prev = jax.random.uniform(k3, (T, B, A), minval=-1, maxval=1)
    return obs, mask, prev


def _run(policy, params, obs, mask, prev):
    """Acts over T steps; returns actions [T, B, A]."""
    carry = policy.init_carry(params, B)
    keys = jax.random.split(jax.random.PRNGKey(9), B)
    act = _jitted(policy)
    out = []
    for t in range(obs.shape[0]):
        a, carry = act(params, carry, obs[t], mask[t], prev[t], keys)
        out.append(a)
    return jnp.stack(out)


_JITTED = {}


def _jitted(policy):
    # one compile per policy instead of op-by-op dispatch of every step (keeps the file fast)
    if policy not in _JITTED:
        _JITTED[policy] = jax.jit(policy.act)
    return _JITTED[policy]


def _nan_masked(obs, mask):
    return jnp.where(mask > 0, obs, jnp.nan)


def _zero_masked(obs, mask):
    return jnp.where(mask > 0, obs, 0.0)


def _all_policies(actor, order_params):
    return {
        "oracle": (policies.iql_raw_policy(IQL_CFG, "none", M), actor),
        "iql_fz": (policies.iql_raw_policy(IQL_CFG, "zero", M), actor),
        "iql_fa": (policies.iql_raw_policy(IQL_CFG, "last", M), actor),
        "order": (policies.order_policy(VQ_CFG, PROXY_CFG, IQL_CFG), order_params),
    }


def test_nan_in_masked_slots_never_reaches_the_action(actor, order_params):
    obs, mask, prev = _inputs()
    for name, (pol, params) in _all_policies(actor, order_params).items():
        a_nan = _run(pol, params, _nan_masked(obs, mask), mask, prev)
        a_zero = _run(pol, params, _zero_masked(obs, mask), mask, prev)
        assert bool(jnp.all(jnp.isfinite(a_nan))), name
        np.testing.assert_array_equal(np.asarray(a_nan), np.asarray(a_zero), err_msg=name)
        # and the masked slots really are masked: garbage there changes nothing either
        a_big = _run(pol, params, jnp.where(mask > 0, obs, 1e6), mask, prev)
        np.testing.assert_array_equal(np.asarray(a_big), np.asarray(a_zero), err_msg=name)


def test_observed_values_do_reach_the_action(actor, order_params):
    # guards against a policy that ignores its input (which would pass the NaN test)
    obs, mask, prev = _inputs()
    for name, (pol, params) in _all_policies(actor, order_params).items():
        a1 = _run(pol, params, obs, jnp.ones_like(mask), prev)
        a2 = _run(pol, params, obs + 1.0, jnp.ones_like(mask), prev)
        assert float(jnp.abs(a1 - a2).max()) > 1e-4, name


def test_zero_fill_equals_actor_on_zero_filled_state(actor):
    obs, mask, prev = _inputs()
    got = _run(policies.iql_raw_policy(IQL_CFG, "zero", M), actor, _nan_masked(obs, mask), mask, prev)
    want = iql.act(IQL_CFG, actor, _zero_masked(obs, mask))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)


def test_last_fill_matches_scanned_fill_last(actor):
    obs, mask, prev = _inputs(T=8, p_obs=0.4)
    got = _run(policies.iql_raw_policy(IQL_CFG, "last", M), actor, _nan_masked(obs, mask), mask, prev)
    # reference: masks.fill_last over time ([..., T, M] layout), 0 before the first observation
    filled = masks.fill_last(jnp.swapaxes(_zero_masked(obs, mask), 0, 1), jnp.swapaxes(mask, 0, 1))
    want = iql.act(IQL_CFG, actor, jnp.swapaxes(filled, 0, 1))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-6)
    # the fill is really "last value", not "zero": they differ once something was seen earlier
    zero = _run(policies.iql_raw_policy(IQL_CFG, "zero", M), actor, obs, mask, prev)
    assert float(jnp.abs(got[1:] - zero[1:]).max()) > 1e-5


def test_oracle_on_full_state_is_the_actor(actor):
    obs, mask, prev = _inputs()
    ones = jnp.ones_like(mask)
    got = _run(policies.iql_raw_policy(IQL_CFG, "none", M), actor, obs, ones, prev)
    np.testing.assert_allclose(np.asarray(got), np.asarray(iql.act(IQL_CFG, actor, obs)), rtol=1e-6, atol=1e-6)


@pytest.mark.slow
def test_order_policy_with_nothing_masked_is_h_of_phi(order_params):
    # with every factor observed the proxy keeps the true codes: a = h(Φ(s)) exactly
    obs, mask, prev = _inputs()
    pol = policies.order_policy(VQ_CFG, PROXY_CFG, IQL_CFG)
    got = _run(pol, order_params, obs, jnp.ones_like(mask), prev)
    want = iql.act(IQL_CFG, order_params["actor"], vq.represent(order_params["vq"], VQ_CFG, obs))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-6)
    # with masking the GRU carry matters: same step, different history, different action
    a_hist = _run(pol, order_params, obs, mask, prev)[-1]
    carry0 = pol.init_carry(order_params, B)
    a_fresh, _ = pol.act(order_params, carry0, obs[-1], mask[-1], prev[-1], None)
    assert float(jnp.abs(a_hist - a_fresh).max()) > 0


def test_constructors_are_memoised_and_fill_checked():
    assert policies.iql_raw_policy(IQL_CFG, "zero", M) is policies.iql_raw_policy(IQL_CFG, "zero", M)
    assert policies.order_policy(VQ_CFG, PROXY_CFG, IQL_CFG) is policies.order_policy(VQ_CFG, PROXY_CFG, IQL_CFG)
    with pytest.raises(ValueError, match="fill"):
        policies.iql_raw_policy(IQL_CFG, "mean", M)


# ---------------------------------------------------------------- policy_io


def _raw_spec(fill):
    return {"env": "hopper", "obs_dim": M, "act_dim": A, "fill": fill,
            "configs": {"iql": policy_io.config_dict(IQL_CFG)}}


def _save_all(run, actor, order_params):
    for method, fill in (("oracle", "none"), ("iql_fz", "zero"), ("iql_fa", "last")):
        policy_io.save_policy(run, method, "raw", actor, _raw_spec(fill))
    policy_io.save_policy(run, "order", "order", order_params, {
        "env": "hopper", "obs_dim": M, "act_dim": A,
        "configs": {"vq": policy_io.config_dict(VQ_CFG), "proxy": policy_io.config_dict(PROXY_CFG),
                    "iql": policy_io.config_dict(IQL_CFG)}})


def test_save_load_roundtrip_gives_the_same_actions(tmp_path, actor, order_params):
    _save_all(tmp_path, actor, order_params)
    loaded = policy_io.load_policies(tmp_path)
    assert sorted(loaded) == ["iql_fa", "iql_fz", "oracle", "order"]
    assert policy_io.full_state(loaded["oracle"][2]) and not policy_io.full_state(loaded["iql_fz"][2])
    obs, mask, prev = _inputs()
    for name, (pol, params) in _all_policies(actor, order_params).items():
        lpol, lparams, spec = loaded[name]
        assert spec["method"] == name and spec["env"] == "hopper"
        np.testing.assert_array_equal(np.asarray(_run(lpol, lparams, obs, mask, prev)),
                                      np.asarray(_run(pol, params, obs, mask, prev)), err_msg=name)
    # same config -> the very same Policy object (the evaluator's compiled program is reused)
    assert loaded["iql_fz"][0] is policies.iql_raw_policy(IQL_CFG, "zero", M)
    assert not list(tmp_path.rglob("*.tmp"))


def test_load_errors_name_file_and_field(tmp_path, actor):
    with pytest.raises(policy_io.PolicyFileError, match="does not exist"):
        policy_io.load_policies(tmp_path / "nope")
    with pytest.raises(policy_io.PolicyFileError, match="no saved policies"):
        policy_io.load_policies(tmp_path)
    policy_io.save_policy(tmp_path, "iql_fz", "raw", actor, _raw_spec("zero"))
    with pytest.raises(policy_io.PolicyFileError, match=r"method 'order'.*found: iql_fz"):
        policy_io.load_policies(tmp_path, ["order"])
    with pytest.raises(policy_io.PolicyFileError, match=r"field 'env' is 'hopper'.*'walker2d'"):
        policy_io.load_policies(tmp_path, env="walker2d")

    folder = tmp_path / "policies" / "iql_fz"
    spec_text = (folder / "spec.json").read_text()
    params_blob = (folder / "params.msgpack").read_bytes()

    (folder / "params.msgpack").write_bytes(params_blob[: len(params_blob) // 2])
    with pytest.raises(policy_io.PolicyFileError, match=r"params\.msgpack: checksum"):
        policy_io.load_policies(tmp_path)
    (folder / "params.msgpack").write_bytes(params_blob)

    (folder / "spec.json").write_text(spec_text[:-5])
    with pytest.raises(policy_io.PolicyFileError, match=r"spec\.json: not valid JSON"):
        policy_io.load_policies(tmp_path)

    def with_spec(**changes):
        d = json.loads(spec_text)
        d.update(changes)
        (folder / "spec.json").write_text(json.dumps(d))

    with_spec(obs_dim=17)
    with pytest.raises(policy_io.PolicyFileError, match=r"field 'obs_dim' is 17, env 'hopper' has 11"):
        policy_io.load_policies(tmp_path)
    with_spec(kind="mystery")
    with pytest.raises(policy_io.PolicyFileError, match=r"field 'kind' is 'mystery'"):
        policy_io.load_policies(tmp_path)
    with_spec(fill="mean")
    with pytest.raises(policy_io.PolicyFileError, match=r"field 'fill'"):
        policy_io.load_policies(tmp_path)
    with_spec(configs={"iql": {"hidden": [16, 16], "bogus": 1}})
    with pytest.raises(policy_io.PolicyFileError, match=r"configs\.iql: unknown IQLConfig field\(s\) \['bogus'\]"):
        policy_io.load_policies(tmp_path)
    # params of another architecture than the config says (hidden 32 vs saved 16)
    with_spec(configs={"iql": {"hidden": [32, 32]}})
    with pytest.raises(policy_io.PolicyFileError, match="params do not fit the spec"):
        policy_io.load_policies(tmp_path)
    with_spec(physics={"iterations": 7, "ls_iterations": 7})
    with pytest.raises(policy_io.PolicyFileError, match="field 'physics'"):
        policy_io.load_policies(tmp_path)


def test_save_rejects_bad_input(tmp_path, actor):
    with pytest.raises(ValueError, match="unknown policy kind"):
        policy_io.save_policy(tmp_path, "x", "nope", actor, _raw_spec("zero"))
    with pytest.raises(ValueError, match="method name"):
        policy_io.save_policy(tmp_path, "Bad Name", "raw", actor, _raw_spec("zero"))
    spec = _raw_spec("zero")
    del spec["configs"]
    with pytest.raises(ValueError, match="lacks field 'configs'"):
        policy_io.save_policy(tmp_path, "x", "raw", actor, spec)
    bad = _raw_spec("zero")
    bad["obs_dim"] = 5
    with pytest.raises(policy_io.PolicyFileError, match="field 'obs_dim' is 5, env 'hopper' has 11"):
        policy_io.save_policy(tmp_path, "x", "raw", actor, bad)
    bad = _raw_spec("zero")
    bad["configs"] = {"iql": {"hidden": [32]}}   # the actor was built with (16, 16)
    with pytest.raises(policy_io.PolicyFileError, match="params do not fit"):
        policy_io.save_policy(tmp_path, "x", "raw", actor, bad)
    assert not (tmp_path / "policies" / "x").exists() or not any((tmp_path / "policies" / "x").iterdir())


@pytest.mark.slow
def test_order_policy_samples_masked_codes_with_each_rows_key(order_params):
    """Default execution samples ω^i: the same keys give the same actions, a row's action
    does not depend on the other rows of its batch, other keys (or argmax execution) can
    give others, and argmax execution ignores the key."""
    obs, mask, prev = _inputs(seed=3, T=1, p_obs=0.3)
    obs, mask, prev = obs[0], mask[0], prev[0]
    params = {**order_params, "proxy": {**order_params["proxy"],
                                        "head": jax.tree.map(lambda x: 0.0 * x, order_params["proxy"]["head"])}}
    sample = policies.order_policy(VQ_CFG, PROXY_CFG, IQL_CFG)                 # uniform ω^i: logits 0
    hard = policies.order_policy(VQ_CFG, proxy.ProxyConfig(hidden=16, embed=(16,), head=(16,),
                                                           execution="argmax"), IQL_CFG)
    assert PROXY_CFG.execution == "sample"
    k1, k2 = jax.random.split(jax.random.PRNGKey(4), B), jax.random.split(jax.random.PRNGKey(5), B)

    def act(pol, keys, rows=slice(None)):
        n = len(range(B)[rows])
        return pol.act(params, pol.init_carry(params, n), obs[rows], mask[rows], prev[rows], keys[rows])[0]

    np.testing.assert_allclose(act(sample, k1, slice(1, 3)), act(sample, k1)[1:3], rtol=1e-6, atol=1e-6)
    assert not np.allclose(act(sample, k1), act(sample, k2))
    np.testing.assert_array_equal(act(hard, k1), act(hard, k2))


def test_with_proxy_gate_rebuilds_only_noise_aware_order_policies(tmp_path, actor, order_params):
    noisy = dataclasses.replace(PROXY_CFG, corruption="train")
    policy_io.save_policy(tmp_path, "iql_fz", "raw", actor, _raw_spec("zero"))
    policy_io.save_policy(tmp_path, "order", "order", order_params, {
        "env": "hopper", "obs_dim": M, "act_dim": A,
        "configs": {"vq": policy_io.config_dict(VQ_CFG), "proxy": policy_io.config_dict(noisy),
                    "iql": policy_io.config_dict(IQL_CFG)}})
    loaded = policy_io.load_policies(tmp_path)
    obs, mask, prev = _inputs()
    ones = jnp.ones_like(mask)
    as_trained = _run(loaded["order"][0], order_params, obs, ones, prev)
    # a gate above 1 never overrides a reading: with everything observed, h(Φ(s)) exactly
    gated = policy_io.with_proxy_gate(loaded, 2.0)
    assert gated["iql_fz"] is loaded["iql_fz"]
    assert gated["order"][2]["configs"]["proxy"]["corruption_gate"] == 2.0
    assert loaded["order"][2]["configs"]["proxy"]["corruption_gate"] == 0.0     # not mutated
    want = iql.act(IQL_CFG, order_params["actor"], vq.represent(order_params["vq"], VQ_CFG, obs))
    np.testing.assert_allclose(np.asarray(_run(gated["order"][0], order_params, obs, ones, prev)),
                               np.asarray(want), rtol=1e-5, atol=1e-6)
    assert float(jnp.abs(as_trained - want).max()) > 1e-3       # the ungated variant differs
    # gate 0 is the variant as trained
    np.testing.assert_array_equal(
        np.asarray(_run(policy_io.with_proxy_gate(loaded, 0.0)["order"][0], order_params, obs, ones, prev)),
        np.asarray(as_trained))
    with pytest.raises(ValueError, match="no noise-aware ORDER policy"):
        policy_io.with_proxy_gate({"iql_fz": loaded["iql_fz"]}, 0.5)

"""The raw-state IQL's standardised inputs (order_jax.input_norm, TrainConfig.raw_input):
statistics against a loop over columns, the first-layer fold against the layer written out in
numpy, and a pipeline run with standardised inputs against a raw-input run on data
standardised beforehand in numpy."""

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import chunk_eval, config, iql, input_norm, pipeline, policy_io
from order_jax.data import formats
from order_jax.data.synthetic import write_synthetic
from order_jax.experiments import iql_settings

sys.path.insert(0, str(Path(__file__).parent))
from test_experiments import ToyEnv  # noqa: E402


def test_stats_are_each_columns_mean_and_std_plus_eps():
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(500, 4)) * [0.01, 1.0, 7.0, 0.0] + [3.0, -2.0, 40.0, 5.0]).astype(np.float32)
    stats = input_norm.observation_stats(x)
    for j in range(4):
        col = [float(v) for v in x[:, j]]
        m = sum(col) / len(col)
        s = (sum((v - m) ** 2 for v in col) / len(col)) ** 0.5
        assert float(stats.mean[j]) == pytest.approx(m, rel=1e-6, abs=1e-6)
        assert float(stats.std[j]) == pytest.approx(s + 1e-3, rel=1e-6)
    # a constant factor is scaled by 1 / EPS, not divided by zero
    assert float(stats.std[3]) == pytest.approx(1e-3)


def _stats(m):
    return input_norm.Stats(jnp.linspace(-3.0, 8.0, m), jnp.linspace(0.05, 9.0, m))


def test_folded_first_layer_equals_the_layer_on_standardised_inputs():
    m, a = 6, 2
    states = jax.vmap(lambda k: iql.init(k, iql.IQLConfig(hidden=(16, 16)), m, a))(
        jax.random.split(jax.random.PRNGKey(0), 3))
    stats = _stats(m)
    folded = input_norm.fold_into_first_layer(states.actor.params, stats)
    x = np.random.default_rng(1).normal(size=(5, m)) * 4 + 2
    mu, sd = np.asarray(stats.mean, np.float64), np.asarray(stats.std, np.float64)
    for s in range(3):
        w = np.asarray(states.actor.params["params"]["MLP_0"]["Dense_0"]["kernel"][s], np.float64)
        b = np.asarray(states.actor.params["params"]["MLP_0"]["Dense_0"]["bias"][s], np.float64)
        w2 = np.asarray(folded["params"]["MLP_0"]["Dense_0"]["kernel"][s], np.float64)
        b2 = np.asarray(folded["params"]["MLP_0"]["Dense_0"]["bias"][s], np.float64)
        np.testing.assert_allclose(x @ w2 + b2, ((x - mu) / sd) @ w + b, rtol=1e-5, atol=1e-5)
        one = lambda p: jax.tree.map(lambda t: t[s], p)  # noqa: E731
        cfg = iql.IQLConfig(hidden=(16, 16))
        np.testing.assert_allclose(
            np.asarray(iql.act(cfg, one(folded), jnp.asarray(x, jnp.float32))),
            np.asarray(iql.act(cfg, one(states.actor.params), jnp.asarray((x - mu) / sd, jnp.float32))),
            atol=1e-5)
    # every other layer is untouched
    assert folded["params"]["MLP_0"]["Dense_1"] is states.actor.params["params"]["MLP_0"]["Dense_1"]
    assert input_norm.fold_into_first_layer(states.actor.params, None) is states.actor.params


def test_fold_and_options_refuse_what_they_cannot_read():
    with pytest.raises(ValueError, match=r"params\['params'\]\['MLP_0'\]\['Dense_0'\]"):
        input_norm.fold_into_first_layer({"params": {"Dense_0": {}}}, _stats(3))
    params = iql.init(jax.random.PRNGKey(0), iql.IQLConfig(hidden=(8,)), 4, 1).actor.params
    with pytest.raises(ValueError, match="reads 4 inputs, the statistics have 3"):
        input_norm.fold_into_first_layer(params, _stats(3))
    with pytest.raises(ValueError, match="TrainConfig.raw_input must be one of raw, standardized; got 'scaled'"):
        input_norm.stats_for("scaled", np.zeros((2, 2)))
    with pytest.raises(ValueError, match="TrainConfig.raw_input"):
        config.preset("tiny", raw_input="scaled")


def test_the_command_lines_offer_the_config_s_choices_with_its_default():
    """train.py and reproduce write the choices out (they import no JAX before the XLA flags)."""
    from script_modules import load_script
    from order_jax.experiments import reproduce

    train = load_script("train.py")
    for value in input_norm.RAW_INPUTS:
        assert train.parse_args(["--raw-input", value]).raw_input == value
    assert train.parse_args([]).raw_input == config.TrainConfig.raw_input == input_norm.RAW_INPUTS[0]
    action = reproduce.build_parser()._option_string_actions["--raw-input"]
    assert tuple(action.choices) == input_norm.RAW_INPUTS and action.default == input_norm.RAW_INPUTS[0]


def test_the_default_is_the_reference_iqls_raw_input_and_the_option_round_trips():
    assert config.preset("tiny").raw_input == "raw"
    cfg = config.preset("tiny", raw_input="standardized")
    assert config.TrainConfig.from_dict(cfg.to_dict()) == cfg


def _write(path, obs, nxt, src):
    arrays = {k: src[k] for k in ("actions", "rewards", "terminals", "timeouts")}
    formats.write_dataset(str(path), {**arrays, "observations": obs, "next_observations": nxt},
                          {"env": "hopper", "level": "synthetic"})


def _raw_cfg(path, raw_input):
    base = config.preset("tiny", dataset=str(path), seeds=(0, 1), raw_input=raw_input)
    return dataclasses.replace(base, raw=dataclasses.replace(base.raw, steps=60, actor_lr=1e-3))


@pytest.mark.slow
def test_standardised_run_equals_a_raw_run_on_data_standardised_in_numpy(tmp_path):
    """Offsets and scales far from 0 / 1, so a fold that was wrong could not pass."""
    write_synthetic(tmp_path / "s.hdf5")
    src, _ = formats.read_dataset(str(tmp_path / "s.hdf5"))
    scale = np.geomspace(0.05, 20.0, 11).astype(np.float32)
    offset = np.linspace(-10.0, 30.0, 11).astype(np.float32)
    obs = src["observations"] * scale + offset
    nxt = src["next_observations"] * scale + offset
    _write(tmp_path / "far.hdf5", obs, nxt, src)
    stats = input_norm.observation_stats(obs)
    mu, sd = np.asarray(stats.mean), np.asarray(stats.std)
    _write(tmp_path / "std.hdf5", (obs - mu) / sd, (nxt - mu) / sd, src)

    log = lambda s: None  # noqa: E731
    for name, path, raw_input in (("a", "far", "standardized"), ("b", "std", "raw"), ("c", "far", "raw")):
        pipeline.train(_raw_cfg(tmp_path / f"{path}.hdf5", raw_input), tmp_path / name, log=log, phases=("raw",))

    def actions(run, x):
        out = []
        for d in policy_io.seed_run_dirs(tmp_path / run, (0, 1)).values():
            policy, params, spec = policy_io.load_policy(d, "iql_oracle", env="hopper")
            cfg = iql.IQLConfig(hidden=tuple(spec["configs"]["iql"]["hidden"]))
            out.append(np.asarray(iql.act(cfg, params, jnp.asarray(x, jnp.float32))))
        return np.stack(out)

    x = obs[::97]
    got = actions("a", x)                        # the saved policy reads raw observations
    # the same training (same inputs, bit for bit); what is left is float32 cancellation in
    # x · W' − μ · W' with |μ / σ| up to ~40 here
    np.testing.assert_allclose(got, actions("b", (x - mu) / sd), atol=1e-4)
    assert np.abs(got - actions("c", x)).max() > 1e-2   # and the option changes what is learned


class _ShiftedToyEnv:
    """test_experiments.ToyEnv seen through obs -> (obs − μ) / σ: the same trajectories for the
    same actions, observed standardised."""

    def __init__(self, mu, sd):
        self.base, self.mu, self.sd = ToyEnv(), jnp.asarray(mu), jnp.asarray(sd)
        self.action_size = self.base.action_size

    def reset(self, key):
        s = self.base.reset(key)
        return s._replace(obs=(s.obs - self.mu) / self.sd)

    def step(self, s, action):
        raw = s._replace(obs=s.obs * self.sd + self.mu)
        n = self.base.step(raw, action)
        return n._replace(obs=(n.obs - self.mu) / self.sd)


@pytest.mark.slow
def test_iql_settings_standardised_scores_equal_a_raw_study_on_standardised_data(tmp_path, monkeypatch):
    """Its between-chunk evaluation folds the map into the actor: a standardised study on data
    far from 0 / 1 scores what a raw study on the same data standardised in numpy scores in an
    env that shows it the same states standardised."""
    write_synthetic(tmp_path / "s.hdf5")
    src, _ = formats.read_dataset(str(tmp_path / "s.hdf5"))
    scale = np.geomspace(0.2, 5.0, 11).astype(np.float32)
    offset = np.linspace(-3.0, 6.0, 11).astype(np.float32)
    obs, nxt = src["observations"] * scale + offset, src["next_observations"] * scale + offset
    _write(tmp_path / "far.hdf5", obs, nxt, src)
    stats = input_norm.observation_stats(obs)
    mu, sd = np.asarray(stats.mean), np.asarray(stats.std)
    _write(tmp_path / "std.hdf5", (obs - mu) / sd, (nxt - mu) / sd, src)

    # the toy env's states are the data's raw units; the shifted one shows them standardised
    def study(name, data, raw_input, env):
        monkeypatch.setattr(chunk_eval.envs_lib, "make_env", lambda _name: env)
        out = tmp_path / f"{name}.json"
        assert iql_settings.main(["--env", "hopper", "--dataset", str(tmp_path / data), "--preset", "tiny",
                                  "--settings", "0.7:3", "--seeds", "0", "--steps", "40", "--chunk", "20",
                                  "--episodes", "2", "--raw-input", raw_input, "--out", str(tmp_path / name),
                                  "--json", str(out)]) == 0
        return json.loads(out.read_text())

    a = study("a", "far.hdf5", "standardized", ToyEnv())
    b = study("b", "std.hdf5", "raw", _ShiftedToyEnv(mu, sd))
    assert a["raw_input"] == "standardized" and b["raw_input"] == "raw"
    assert a["dataset"] == str(tmp_path / "far.hdf5")
    for ra, rb in zip(a["curve"], b["curve"]):
        np.testing.assert_allclose(ra["score"], rb["score"], rtol=1e-3, atol=1e-3)

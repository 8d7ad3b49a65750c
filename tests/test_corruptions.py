"""The observation corruptions (order_jax.corruptions) against their definitions, and the sweep
running them (order_jax.evaluate, on the pure-JAX test env of test_evaluate.py).

Statistical checks state their tolerance in standard errors of the estimate (n draws given);
exact ones compare with a numpy loop of the definition. Readings are distinct at every step
and factor (o_t^i = 1 + t + 100 i + 0.001 b), so a repeated reading is visible as equality.
"""

import csv
import json
import re
import subprocess
import sys
from decimal import ROUND_HALF_UP, Decimal

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import corruptions, evaluate
from test_evaluate import ToyEnv  # noqa: E402  (the pure-JAX env the eval tests use)

M = 4
SCALE = np.array([0.5, 1.0, 2.0, 0.25], np.float32)


def _readings(T, B, M=M):
    t, b, i = np.meshgrid(np.arange(T), np.arange(B), np.arange(M), indexing="ij")
    return (1.0 + t + 100.0 * i + 0.001 * b).astype(np.float32)            # [T, B, M]


@jax.jit
def _run(kind, strength, keys, scale, obs, steps):
    """shown [T, B, M] of rows (kind, strength [B], keys [B, 2]) reading obs [T, B, M] at
    their steps `steps` [T] (0 = an episode's first step)."""
    T, B, M = obs.shape
    rows = corruptions.Rows(jnp.full((B,), kind, jnp.int32), strength, keys)

    def step(c, xs):
        o, t = xs
        shown, c = corruptions.observe(rows, scale, c, o, jnp.full((B,), t))
        return c, shown

    return jax.lax.scan(step, corruptions.init_carry(B, M), (obs, steps))[1]


def _show(name, strength, T, B, seed=0, obs=None, steps=None):
    obs = _readings(T, B) if obs is None else obs
    steps = np.arange(T) if steps is None else steps
    s = jnp.broadcast_to(jnp.asarray(strength, jnp.float32), (B,))
    keys = jax.random.split(jax.random.PRNGKey(seed), B)
    kind = corruptions.kind_of(name) if name else 0
    return np.asarray(_run(kind, s, keys, SCALE, obs, jnp.asarray(steps, jnp.int32))), obs


def _k_reference(s: float) -> int:
    """round(10 s) of the decimal s, halves up."""
    return int((Decimal(repr(s)) * 10).quantize(Decimal(1), rounding=ROUND_HALF_UP))


def test_noise_std_per_factor_is_strength_times_the_scale():
    s, T, B = 0.3, 200, 50
    shown, obs = _show("noise", s, T, B)
    eps = (shown - obs).reshape(-1, M).astype(np.float64)                 # n = 10,000 per factor
    n = eps.shape[0]
    want = s * SCALE
    # sample std: s.e. ≈ σ / sqrt(2n) = 0.7 % of σ; 4 % is > 5 s.e.
    np.testing.assert_allclose(eps.std(0), want, rtol=0.04)
    assert (np.abs(eps.mean(0)) < 5 * want / np.sqrt(n)).all()
    # a fresh draw every step: lag-1 correlation ~ N(0, 1/n'), |r| < 0.05 is > 5 s.e.
    e = (shown - obs) / want
    r = np.mean(e[1:] * e[:-1], axis=(0, 1))
    assert (np.abs(r) < 0.05).all(), r


def test_bias_is_constant_per_episode_with_std_strength_times_scale():
    s, T, B = 0.6, 6, 4000
    shown, obs = _show("bias", s, T, B)
    off = (shown - obs).astype(np.float64)                                # [T, B, M]
    assert np.abs(off - off[:1]).max() < 1e-3                             # float32 of obs + c − obs
    np.testing.assert_allclose(off[0].std(0), s * SCALE, rtol=0.08)       # s.e. 1.1 % (n = 4000)
    assert np.abs(off[0].mean(0)).max() < 5 * (s * SCALE).max() / np.sqrt(B)


@pytest.mark.parametrize("s", [0.2, 0.7])
def test_stale_repeats_the_last_shown_reading_at_rate_strength(s):
    T, B = 100, 100
    shown, obs = _show("stale", s, T, B)
    np.testing.assert_array_equal(shown[0], obs[0])                       # nothing to repeat yet
    repeat = shown[1:] == shown[:-1]
    fresh = shown[1:] == obs[1:]
    assert (repeat | fresh).all() and not (repeat & fresh).any()          # sample-and-hold only
    n = repeat.size
    assert abs(repeat.mean() - s) < 5 * np.sqrt(s * (1 - s) / n), repeat.mean()
    per_factor = repeat.reshape(-1, M).mean(0)
    assert (np.abs(per_factor - s) < 5 * np.sqrt(s * (1 - s) / (n / M))).all(), per_factor
    # independent across steps: held twice in a row (shown_t = shown_{t-2}) with rate s²
    twice = (shown[2:] == shown[:-2]).mean()
    assert abs(twice - s * s) < 5 * np.sqrt(s * s * (1 - s * s) / repeat[1:].size), twice


@pytest.mark.parametrize("s", [0.0, 0.04, 0.05, 0.1, 0.25, 0.35, 0.5, 0.65, 0.99, 1.0])
def test_delay_shows_the_reading_round_10s_steps_back(s):
    T, B = 16, 3
    shown, obs = _show("delay", s, T, B)
    k = _k_reference(s)
    assert int(corruptions.delay_steps(np.float32(s))) == k
    want = np.empty_like(obs)
    for t in range(T):                                  # numpy loop of the definition
        want[t] = obs[max(t - k, 0)]
    np.testing.assert_array_equal(shown, want)


def test_stuck_factors_show_their_first_reading_at_rate_strength():
    s, T, B = 0.4, 8, 2000
    shown, obs = _show("stuck", s, T, B)
    frozen = (shown == obs[:1]).all(0)                                    # [B, M]
    np.testing.assert_array_equal(shown[:, ~frozen], obs[:, ~frozen])    # the others: exact
    n = frozen.size
    assert abs(frozen.mean() - s) < 5 * np.sqrt(s * (1 - s) / n), frozen.mean()


def test_corruptions_are_nested_across_strengths_with_the_same_draws():
    T, B, ss = 40, 60, (0.2, 0.5, 0.9)
    stale = [_show("stale", s, T, B)[0] for s in ss]
    rep = [sh[1:] == sh[:-1] for sh in stale]
    assert all((a <= b).all() and a.sum() < b.sum() for a, b in zip(rep, rep[1:]))
    stuck = [_show("stuck", s, T, B)[0] for s in ss]
    froz = [(sh == sh[:1]).all(0) for sh in stuck]
    assert all((a <= b).all() and a.sum() < b.sum() for a, b in zip(froz, froz[1:]))
    for name in ("noise", "bias"):
        unit = [(_show(name, s, T, B)[0] - _readings(T, B)) / s for s in ss]
        for u in unit[1:]:
            np.testing.assert_allclose(u, unit[0], atol=2e-3 / ss[0])     # float32 of obs ± c
    ks = [int(corruptions.delay_steps(np.float32(s))) for s in ss]
    assert ks == sorted(ks) == [2, 5, 9]


@pytest.mark.parametrize("name", corruptions.NAMES + (None,))
def test_strength_zero_and_the_clean_kind_show_the_reading_exactly(name):
    T, B = 12, 5
    shown, obs = _show(name, 0.0, T, B)
    np.testing.assert_array_equal(shown, obs)
    if name is None:                                    # kind NONE ignores its strength
        np.testing.assert_array_equal(_show(None, 0.8, T, B)[0], obs)


def test_a_rows_step_zero_forgets_the_previous_episode():
    """A slot that takes a new episode starts again at t = 0: its stuck and delayed readings
    are the new episode's first reading, its stale hold too — nothing of the previous one."""
    B, T = 200, 5
    obs = np.concatenate([_readings(T, B), 5000 + _readings(T, B)])      # two episodes, one slot
    steps = np.concatenate([np.arange(T), np.arange(T)])
    for name, s in (("stuck", 0.5), ("delay", 1.0), ("stale", 0.9)):
        second = _show(name, s, 2 * T, B, seed=1, obs=obs, steps=steps)[0][T:]
        assert (second >= 5000).all(), name                              # only the new readings
        np.testing.assert_array_equal(second[0], obs[T])


# ----------------------------------------------------------- the sweep (toy env, hopper sizes)


def _spy(params, carry, obs, mask, prev_action, key):
    """action[0] = factor 0's reading + 100 × the unobserved share: the return shows both."""
    a0 = obs[:, 0] + 100.0 * (1.0 - jnp.mean(mask, -1))
    z = jnp.zeros_like(a0)
    return jnp.stack([a0, z, z], -1), carry


def _base(n):
    return sum(10.0 * t for t in range(1, n + 1))


@pytest.fixture(scope="module")
def corrupted_sweep():
    from order_jax import policies

    env, spy = ToyEnv(), policies.Policy(lambda p, b: (), _spy)
    cfg = evaluate.SweepConfig(scenarios=corruptions.NAMES, ratios=(0.0, 0.5, 1.0), seeds=(0, 1),
                               episodes=12, episode_length=12, block_rows=8,
                               corruption_scale=tuple(np.linspace(0.5, 1.5, 11)))
    res = evaluate.evaluate("hopper", spy, None, cfg, env=env, log=None)
    full = evaluate.evaluate("hopper", spy, None, cfg, env=env, log=None, full_state=True)
    return res, full, cfg


def test_strength_zero_rows_equal_the_full_state_run(corrupted_sweep):
    res, full, cfg = corrupted_sweep
    for i in range(len(cfg.scenarios)):
        assert (res.returns[i, 0] == full.returns[0, 0]).all(), cfg.scenarios[i]
        assert (res.lengths[i, 0] == full.lengths[0, 0]).all()
        assert not (res.returns[i, 1] == full.returns[0, 0]).all(), cfg.scenarios[i]   # control


def test_the_policy_sees_every_factor_observed_and_the_delayed_or_stuck_reading(corrupted_sweep):
    """The toy env's factor 0 reads 1 + t. Delay at s = 0.5 (k = 5) and 1.0 (k = 10): the spy's
    return is the closed form of 1 + max(t − k, 0); stuck at s = 1: 1 at every step. Any mask
    entry other than 1 would add 100 per step."""
    res, _, cfg = corrupted_sweep
    d, st = cfg.scenarios.index("delay"), cfg.scenarios.index("stuck")
    for j, k in ((1, 5), (2, 10)):
        want = np.vectorize(lambda n: _base(n) + sum(1.0 + max(t - k, 0) for t in range(n)))(res.lengths[d, j])
        np.testing.assert_allclose(res.returns[d, j], want, rtol=1e-6)
    want = np.vectorize(lambda n: _base(n) + n)(res.lengths[st, 2])
    np.testing.assert_allclose(res.returns[st, 2], want, rtol=1e-6)
    assert (res.lengths > 6).any()                           # episodes long enough to tell


def test_sweep_config_needs_the_scale_for_noise_and_bias():
    with pytest.raises(ValueError, match="noise scenario needs corruption_scale"):
        evaluate.SweepConfig(scenarios=("noise", "stale"))
    with pytest.raises(ValueError, match="finite values >= 0"):
        evaluate.SweepConfig(scenarios=("bias",), corruption_scale=(1.0, -1.0))
    evaluate.SweepConfig(scenarios=("stale", "delay", "stuck"))             # no scale needed
    with pytest.raises(ValueError, match="3 entries"):
        evaluate.sweep_rows("hopper", evaluate.SweepConfig(scenarios=("noise",),
                                                           corruption_scale=(1, 1, 1)), False)


def test_observation_scale_is_each_factors_population_std():
    obs = np.random.default_rng(0).normal([0, 3, -1], [0.1, 2.0, 5.0], (2000, 3)).astype(np.float32)
    sigma = corruptions.observation_scale(obs)
    ref = [np.sqrt(sum((x - sum(obs[:, i].tolist()) / len(obs)) ** 2 for x in obs[:, i].tolist()) / len(obs))
           for i in range(3)]                               # a Python loop, ddof 0 as vq.init_from_data
    np.testing.assert_allclose(sigma, ref, rtol=1e-6)
    with pytest.raises(ValueError, match="observations"):
        corruptions.observation_scale(obs[:1])


# ------------------------------------------------------------------------------ eval.py


from test_eval_cli import ROOT, _eval, _main, random_policy_run  # noqa: E402


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """Random hopper policies: the noise scale below is the embedded hopper dataset's std."""
    return random_policy_run(tmp_path_factory.mktemp("run"), "hopper")


def test_eval_help_lists_every_scenario_on_its_own_line():
    out = subprocess.run([sys.executable, str(ROOT / "eval.py"), "--help"], capture_output=True,
                         text=True, timeout=120, cwd=ROOT).stdout
    for name in evaluate.SCENARIOS:
        assert re.search(rf"^  {name} +\S", out, re.M), name


def test_noise_needs_a_dataset_for_its_scale(run_dir, monkeypatch, capsys):
    # the test run's specs record no dataset: the error says to give one
    assert _main(monkeypatch, run_dir, "--scenarios", "noise,stale", "--methods", "iql_fz") == 2
    err = capsys.readouterr().err
    assert "--dataset" in err and "record no dataset" in err, err
    assert _main(monkeypatch, run_dir, "--scenarios", "noise", "--dataset", run_dir / "nope.hdf5") == 2
    assert "--dataset" in capsys.readouterr().err


@pytest.mark.slow
def test_eval_runs_the_corruption_scenarios_end_to_end(run_dir, tmp_path):
    from order_jax import pipeline
    from order_jax.data import formats

    out = tmp_path / "c" / "hopper.json"
    r = _eval(run_dir, "--methods", "iql_fz", "--scenarios", "noise,delay", "--ratios", "0,0.5",
              "--max-steps", "20", "--episodes", "2", "--seeds", "0", "--block-rows", "4",
              "--dataset", "default", "--out", out, devices=1)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "hopper — noise" in r.stdout and "s=0.5" in r.stdout
    doc = json.loads(out.read_text())
    obs = formats.read_dataset(str(pipeline.resolve_dataset("default")), env="hopper")[0]["observations"]
    np.testing.assert_allclose(doc["corruption_scale"], np.asarray(obs, np.float64).std(0), rtol=1e-5)
    ret = np.array(doc["methods"]["iql_fz"]["returns"])          # [scenario, s, seed, episode]
    np.testing.assert_array_equal(ret[0, 0], ret[1, 0])            # s = 0: both clean
    assert not (ret[:, 1] == ret[:, :1]).all()
    rows = list(csv.DictReader(out.with_suffix(".csv").open()))
    assert {r["scenario"] for r in rows} == {"noise", "delay"}
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"

"""Missing-factor scenarios and fills."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import masks

# One jitted program per (scenario, shape) instead of dozens of eagerly compiled primitives; η
# is traced, so every ratio of a shape reuses it. The error tests call masks.sample_masks.
_draw = jax.jit(masks.sample_masks, static_argnums=(1, 3, 4, 5))


@pytest.mark.parametrize("scenario", [0, 1])
@pytest.mark.parametrize("eta", [0.1, 0.5, 0.8])
def test_observed_fraction_within_binomial_tolerance(scenario, eta):
    B, T, M = 128, 40, 11
    m = _draw(jax.random.PRNGKey(0), scenario, eta, B, T, M)
    assert m.shape == (B, T, M)
    # Independent Bernoulli draws: per entry (dynamic) or per (trajectory, factor) (reduction).
    n = B * T * M if scenario == 0 else B * M
    sd = np.sqrt(eta * (1 - eta) / n)
    assert abs(float(m.mean()) - (1 - eta)) < 5 * sd


def test_factor_reduction_constant_over_time_dynamic_not():
    red = _draw(jax.random.PRNGKey(1), "reduction", 0.5, 16, 30, 6)
    dyn = _draw(jax.random.PRNGKey(1), "dynamic", 0.5, 16, 30, 6)
    assert bool(jnp.all(red == red[:, :1]))
    assert not bool(jnp.all(dyn == dyn[:, :1]))


def test_masks_differ_across_keys_and_rows():
    a = _draw(jax.random.PRNGKey(2), 0, 0.5, 8, 10, 5)
    b = _draw(jax.random.PRNGKey(3), 0, 0.5, 8, 10, 5)
    assert not bool(jnp.all(a == b))
    # Trajectories in one batch get different masks too.
    assert not bool(jnp.all(a[0] == a[1]))


@pytest.mark.parametrize("scenario", ["dynamic", "reduction", "official"])
def test_masks_are_nested_across_eta_for_one_key(scenario):
    """For one key, a factor missing at η₁ is missing at every η₂ > η₁ (each row, each step),
    whether η is a scalar or a per-row array; a per-row η gives each row the mask the scalar
    η gives it."""
    key, B, T, M = jax.random.PRNGKey(11), 6, 20, 11
    etas = [0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0]
    stack = np.stack([np.asarray(_draw(key, scenario, e, B, T, M)) for e in etas])
    assert np.all(np.diff(stack, axis=0) <= 0)                  # observed set shrinks with η
    assert np.any(np.diff(stack, axis=0) < 0)                   # and really changes
    per_row = np.asarray(_draw(key, scenario, jnp.asarray(etas[1:]), B, T, M))
    for b in range(B):
        np.testing.assert_array_equal(per_row[b], stack[b + 1, b])


@pytest.mark.parametrize("scenario", [0, 1])
def test_eta_zero_and_one(scenario):
    assert bool(jnp.all(_draw(jax.random.PRNGKey(4), scenario, 0.0, 4, 5, 3) == 1))
    assert bool(jnp.all(_draw(jax.random.PRNGKey(4), scenario, 1.0, 4, 5, 3) == 0))


@pytest.mark.parametrize("eta", [-0.1, 1.5, float("nan")])
def test_eta_outside_unit_interval_is_an_error(eta):
    with pytest.raises(ValueError, match="must lie in"):
        masks.sample_masks(jax.random.PRNGKey(0), 0, eta, 2, 3, 4)
    with pytest.raises(ValueError, match="must lie in"):
        masks.dynamic_missing(jax.random.PRNGKey(0), eta, 3, 4)


def test_unknown_scenario_is_an_error():
    with pytest.raises(ValueError, match="unknown scenario"):
        masks.sample_masks(jax.random.PRNGKey(0), "sometimes", 0.5, 2, 3, 4)


def test_per_trajectory_eta():
    eta = jnp.array([0.0, 1.0, 0.0, 1.0])
    m = _draw(jax.random.PRNGKey(5), 0, eta, 4, 20, 3)
    np.testing.assert_array_equal(m.mean(axis=(1, 2)), [1.0, 0.0, 1.0, 0.0])


@pytest.mark.slow
def test_training_masks_alternate_scenarios_and_draw_eta_in_range():
    B, T, M = 64, 25, 8
    even = masks.training_masks(jax.random.PRNGKey(6), 0, B, T, M, (0.2, 0.6))
    odd = masks.training_masks(jax.random.PRNGKey(6), 1, B, T, M, (0.2, 0.6))
    assert not bool(jnp.all(even == even[:, :1]))   # dynamic missing
    assert bool(jnp.all(odd == odd[:, :1]))         # factor reduction
    frac_missing = 1 - even.mean(axis=(1, 2))
    # Each trajectory's missing fraction reflects its own η ∈ [0.2, 0.6] (T*M = 200 draws each).
    assert float(frac_missing.min()) > 0.2 - 0.12 and float(frac_missing.max()) < 0.6 + 0.12
    assert float(frac_missing.std()) > 0.05
    jitted = jax.jit(masks.training_masks, static_argnums=(2, 3, 4))
    np.testing.assert_array_equal(jitted(jax.random.PRNGKey(6), 1, B, T, M, (0.2, 0.6)), odd)


def test_fill_last_matches_python_reference():
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(3, 12, 4)).astype(np.float32)
    mask = (rng.uniform(size=(3, 12, 4)) > 0.6).astype(np.float32)
    ref = np.zeros_like(obs)
    for b in range(3):
        last = np.zeros(4, np.float32)
        for t in range(12):
            for i in range(4):
                if mask[b, t, i]:
                    last[i] = obs[b, t, i]
            ref[b, t] = last
    np.testing.assert_array_equal(np.asarray(masks.fill_last(jnp.asarray(obs), jnp.asarray(mask))), ref)


def test_fills_never_leak_masked_values():
    obs = jnp.array([[1.0, jnp.nan], [jnp.nan, 4.0]])
    mask = jnp.array([[1.0, 0.0], [0.0, 1.0]])
    np.testing.assert_array_equal(masks.fill_zeros(obs, mask), [[1.0, 0.0], [0.0, 4.0]])
    np.testing.assert_array_equal(masks.fill_last(obs, mask), [[1.0, 0.0], [1.0, 4.0]])


def _official_numpy(rng, eta, T, M):
    """The authors' per-step scheme as a numpy loop: each step, min(int(M*eta) + 1, M) indices
    drawn with replacement are masked (their evaluation code, `random_step`)."""
    mask = np.ones((T, M), np.float32)
    n = min(int(M * eta) + 1, M)
    for t in range(T):
        for i in rng.integers(0, M, size=n):
            mask[t, i] = 0.0
    return mask


@pytest.mark.parametrize("M", [11, 17])
def test_official_count_is_int_d_eta_plus_one_capped(M):
    etas = [round(0.1 * i, 1) for i in range(11)]
    got = [int(masks.official_count(e, M)) for e in etas]
    assert got == [min(int(M * e) + 1, M) for e in etas]


@pytest.mark.parametrize("eta", [0.0, 0.3, 0.7])
def test_official_mask_statistics_match_a_numpy_loop_of_the_definition(eta):
    M, T, B = 11, 50, 80
    m = np.asarray(_draw(jax.random.PRNGKey(5), "official", eta, B, T, M))
    ref = np.stack([_official_numpy(np.random.default_rng(i), eta, T, M) for i in range(B)])
    hidden, hidden_ref = (M - m.sum(-1)).ravel(), (M - ref.sum(-1)).ravel()   # distinct masked per step
    n = min(int(M * eta) + 1, M)
    assert hidden.min() >= 1 and hidden.max() <= n            # with replacement: 1..n distinct
    # distribution of the number of distinct masked factors per step (4000 steps each)
    for k in range(1, n + 1):
        assert abs(np.mean(hidden == k) - np.mean(hidden_ref == k)) < 0.04, k
    # per-factor masked probability: 1 - (1 - 1/M)^n, uniform over factors
    p = 1.0 - (1.0 - 1.0 / M) ** n
    np.testing.assert_allclose(1.0 - m.mean((0, 1)), p, atol=0.05)
    # a new draw every step: consecutive steps differ
    assert np.mean(np.any(m[:, 1:] != m[:, :-1], axis=-1)) > 0.5
    if eta == 0.0:
        assert np.all(hidden == 1)                            # one factor missing even at η = 0


@pytest.mark.slow
def test_the_official_scheme_leaves_the_other_draws_unchanged():
    """Same key, same dynamic mask as a direct draw with the first half of the row key."""
    k, M, T = jax.random.PRNGKey(9), 11, 40
    k_dyn, _ = jax.random.split(jax.random.split(k, 1)[0])
    np.testing.assert_array_equal(np.asarray(masks.sample_masks(k, "dynamic", 0.4, 1, T, M)[0]),
                                  np.asarray(masks.dynamic_missing(k_dyn, 0.4, T, M)))


def test_eval_cli_lists_and_accepts_every_mask_scenario(tmp_path, capsys):
    """eval.py's --scenarios help names every scenario of masks.EVAL_SCENARIOS, and parses
    'official' (argparse exits 2 on an unknown one)."""
    from script_modules import load_script

    cli = load_script("eval.py")
    p = cli.build_parser()
    text = " ".join(p.format_help().split())
    for name in masks.EVAL_SCENARIOS:
        assert name in text
    cli.check_args(p, p.parse_args([str(tmp_path), "--scenarios", "dynamic,official"]))   # no error
    with pytest.raises(SystemExit) as e:
        cli.check_args(p, p.parse_args([str(tmp_path), "--scenarios", "offical"]))
    assert e.value.code == 2 and "--scenarios: unknown scenario 'offical'" in capsys.readouterr().err

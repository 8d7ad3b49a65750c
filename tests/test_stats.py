"""order_jax.experiments.stats against references written independently of it: the IQM
against scipy.stats.trim_mean and hand-worked cases; the probability of improvement against a
double loop over pairs and scipy's Mann–Whitney U / (m n); the stratified bootstrap against a
scalar loop over the same Generator draws (statistic by scipy, interval by the statistics
module's quantiles), by what each resample holds, and by the coverage of its intervals;
determinism; clear errors. scipy is in the environment as a dependency of jax."""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest
import scipy.stats

from order_jax.experiments import reproduce, stats


# --- IQM --------------------------------------------------------------------------------------

@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7, 8, 9, 12, 13, 20])
def test_iqm_equals_scipy_trim_mean(n):
    rng = np.random.default_rng(n)
    for x in (rng.normal(size=n), rng.integers(0, 4, size=n).astype(float)):   # ties too
        assert stats.iqm(x) == pytest.approx(scipy.stats.trim_mean(x, 0.25), rel=1e-12, abs=1e-12)


def test_iqm_hand_worked():
    # 8 values: int(0.25 · 8) = 2 dropped each end, the mean of 3, 4, 5, 6
    assert stats.iqm([8, 1, 7, 2, 6, 3, 5, 4]) == 4.5
    # 5 values: int(1.25) = 1 dropped each end (0 and 100), the mean of 4, 6, 10
    assert stats.iqm([10, 0, 4, 100, 6]) == pytest.approx(20 / 3)
    # 4 values: one dropped each end, (2 + 3) / 2
    assert stats.iqm([40, 2, 1, 3]) == 2.5
    # 3 values: int(0.75) = 0, nothing dropped: the plain mean, outlier included
    assert stats.iqm([1, 2, 30]) == 11.0
    assert stats.iqm([7.25]) == 7.25


def test_aggregate_iqm_pools_runs_and_tasks_and_batches_over_leading_axes():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(5, 3))                                   # runs × tasks
    assert float(stats.aggregate_iqm(m)) == pytest.approx(scipy.stats.trim_mean(m, 0.25, axis=None))
    block = rng.normal(size=(4, 6, 2))
    got = stats.aggregate_iqm(block)
    assert got.shape == (4,)
    np.testing.assert_allclose(got, [scipy.stats.trim_mean(b, 0.25, axis=None) for b in block], rtol=1e-12)
    np.testing.assert_allclose(stats.aggregate_mean(block), [b.mean() for b in block], rtol=1e-12)


# --- probability of improvement ---------------------------------------------------------------

def _poi_loop(x, y):
    """P(X > Y) of one task by counting pairs."""
    total = 0.0
    for a in x:
        for b in y:
            total += 1.0 if a > b else 0.5 if a == b else 0.0
    return total / (len(x) * len(y))


@pytest.mark.parametrize("m,n", [(1, 1), (3, 5), (5, 5), (10, 4)])
def test_probability_of_improvement_against_a_pair_loop_and_mann_whitney(m, n):
    rng = np.random.default_rng(10 * m + n)
    x, y = rng.integers(0, 5, size=m).astype(float), rng.integers(0, 5, size=n).astype(float)  # ties
    got = stats.probability_of_improvement(x, y)
    assert got == pytest.approx(_poi_loop(x, y), abs=1e-12)
    if not np.array_equal(x, y):                # rliable's own special case: 0.5 when equal
        u = scipy.stats.mannwhitneyu(x, y, alternative="greater").statistic
        assert got == pytest.approx(u / (m * n), abs=1e-12)
    assert got + stats.probability_of_improvement(y, x) == pytest.approx(1.0)


def test_probability_of_improvement_averages_tasks():
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=(4, 3)), rng.normal(0.5, 1.0, size=(6, 3))
    per_task = [_poi_loop(x[:, t], y[:, t]) for t in range(3)]
    assert stats.probability_of_improvement(x, y) == pytest.approx(sum(per_task) / 3, abs=1e-12)
    assert stats.probability_of_improvement([1.0, 2.0], [1.0, 2.0]) == 0.5
    assert stats.probability_of_improvement([3.0, 4.0], [1.0, 2.0]) == 1.0


# --- the stratified bootstrap -----------------------------------------------------------------

def _loop_resamples(blocks, reps, seed):
    """The documented draw order, one scalar draw at a time: per resample, each block in
    turn, run slot by run slot, task by task; u picks run int(u · runs) of that task."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(reps):
        one = []
        for b in blocks:
            runs, tasks = len(b), len(b[0])
            s = [[0.0] * tasks for _ in range(runs)]
            for i in range(runs):
                for t in range(tasks):
                    s[i][t] = b[int(rng.random() * runs)][t]
            one.append(s)
        out.append(one)
    return out


def _ci_reference(values, confidence=0.95):
    """Percentile interval by the statistics module ('inclusive' = linear interpolation)."""
    q = statistics.quantiles(values, n=40, method="inclusive")     # cut points 1/40 … 39/40
    assert confidence == 0.95
    return q[0], q[-1]


def test_bootstrap_equals_a_scalar_loop_over_the_same_draws():
    rng = np.random.default_rng(7)
    scores = rng.normal(size=(4, 3)).round(3)                       # 4 runs × 3 tasks
    reps, seed = 300, 11
    want = [scipy.stats.trim_mean(np.array(r[0]), 0.25, axis=None)
            for r in _loop_resamples([scores.tolist()], reps, seed)]
    got = stats.bootstrap_replicates(scores, stats.aggregate_iqm, reps=reps, seed=seed)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    ci = stats.stratified_bootstrap_ci(scores, stats.aggregate_iqm, reps=reps, seed=seed)
    assert ci.estimate == pytest.approx(scipy.stats.trim_mean(scores, 0.25, axis=None))
    assert (ci.low, ci.high) == pytest.approx(_ci_reference(want), abs=1e-12)


def test_probability_of_improvement_interval_equals_a_loop_resampling_x_then_y():
    rng = np.random.default_rng(8)
    x, y = rng.integers(0, 6, size=(5, 2)).astype(float), rng.integers(0, 6, size=(3, 2)).astype(float)
    reps, seed = 200, 5
    want = [statistics.fmean(_poi_loop([r[0][i][t] for i in range(5)], [r[1][j][t] for j in range(3)])
                             for t in range(2))
            for r in _loop_resamples([x.tolist(), y.tolist()], reps, seed)]
    ci = stats.probability_of_improvement_ci(x, y, reps=reps, seed=seed)
    assert ci.estimate == pytest.approx(statistics.fmean(_poi_loop(x[:, t], y[:, t]) for t in range(2)))
    assert (ci.low, ci.high) == pytest.approx(_ci_reference(want), abs=1e-12)


def test_each_resample_keeps_every_task_to_its_own_runs(monkeypatch):
    runs, tasks = 5, 4
    scores = np.array([[100.0 * t + i for t in range(tasks)] for i in range(runs)])  # run i of task t
    seen = []

    def record(s):
        seen.append(s.copy())
        return s.mean(axis=(-2, -1))

    monkeypatch.setattr(stats, "_BLOCK_ELEMENTS", 7 * runs * tasks)   # several blocks of 7
    stats.bootstrap_replicates(scores, record, reps=50, seed=0)
    block = np.concatenate(seen)
    assert block.shape == (50, runs, tasks)              # every task keeps its run count
    for t in range(tasks):
        assert set(np.unique(block[:, :, t])) <= set(scores[:, t])   # only that task's runs
    # with replacement: some resample repeats a run; and the runs are drawn per task (strata
    # independent): some resample picks different runs for two tasks in the same slot
    assert any(len(set(r[:, 0])) < runs for r in block)
    assert np.any(block[:, :, 0] % 100 != block[:, :, 1] % 100)


def test_the_resamples_do_not_depend_on_the_block_size(monkeypatch):
    scores = np.random.default_rng(1).normal(size=(6, 2))
    whole = stats.bootstrap_replicates(scores, stats.aggregate_iqm, reps=500, seed=3)
    monkeypatch.setattr(stats, "_BLOCK_ELEMENTS", 13 * 6 * 2)
    assert stats.bootstrap_replicates(scores, stats.aggregate_iqm, reps=500, seed=3).tobytes() == whole.tobytes()


def test_the_mean_interval_covers_the_true_mean_about_95_percent_of_the_time():
    # 200 data sets of 30 normal runs. The percentile bootstrap undercovers a little at n = 30:
    # ≈ 0.94 over 2000 such data sets. σ of the observed share is √(.94 · .06 / 200) ≈ 0.017;
    # the lower bound is 4σ below 0.94, the upper one fails only on 199 or 200 hits (a far
    # wider interval). Far narrower intervals, or none at all, land below.
    rng = np.random.default_rng(2024)
    hits = 0
    for k in range(200):
        data = rng.normal(3.0, 2.0, size=30)
        ci = stats.stratified_bootstrap_ci(data, stats.aggregate_mean, reps=2000, seed=k)
        hits += ci.low <= 3.0 <= ci.high
    assert 0.87 <= hits / 200 <= 0.99, hits


def test_same_seed_same_bytes_other_seed_other_draws():
    scores = np.random.default_rng(4).normal(size=(5, 3))
    a = stats.bootstrap_replicates(scores, stats.aggregate_iqm, reps=1000, seed=9)
    b = stats.bootstrap_replicates(scores, stats.aggregate_iqm, reps=1000, seed=9)
    c = stats.bootstrap_replicates(scores, stats.aggregate_iqm, reps=1000, seed=10)
    assert a.tobytes() == b.tobytes() and a.tobytes() != c.tobytes()
    x, y = scores[:, 0], scores[:, 1]
    assert stats.probability_of_improvement_ci(x, y, reps=500, seed=2) == \
        stats.probability_of_improvement_ci(x, y, reps=500, seed=2)
    assert stats.seed_summary(x, reps=500) == stats.seed_summary(x, reps=500)


def test_one_run_or_equal_runs_give_a_degenerate_interval():
    ci = stats.stratified_bootstrap_ci([4.5], stats.aggregate_iqm, reps=100)
    assert ci == (4.5, 4.5, 4.5)
    assert stats.stratified_bootstrap_ci([2.0, 2.0, 2.0], stats.aggregate_mean, reps=100) == (2.0, 2.0, 2.0)
    assert stats.probability_of_improvement_ci([1.0], [0.0], reps=50) == (1.0, 1.0, 1.0)


# --- seed_summary -----------------------------------------------------------------------------

def test_seed_summary_against_the_statistics_module_and_scipy():
    per_seed = [61.0, 48.5, 70.25, 12.0, 55.0]
    s = stats.seed_summary(per_seed, reps=4000, seed=1)
    assert s["n"] == 5
    assert s["mean"] == pytest.approx(statistics.fmean(per_seed))
    assert s["stderr"] == pytest.approx(statistics.stdev(per_seed) / math.sqrt(5))
    assert s["iqm"] == pytest.approx(scipy.stats.trim_mean(per_seed, 0.25)) == pytest.approx((48.5 + 55 + 61) / 3)
    assert min(per_seed) <= s["mean_ci_low"] < s["mean"] < s["mean_ci_high"] <= max(per_seed)
    assert min(per_seed) <= s["iqm_ci_low"] < s["iqm"] < s["iqm_ci_high"] <= max(per_seed)
    one = stats.seed_summary([33.0], reps=100)
    assert one == {"n": 1, "mean": 33.0, "mean_ci_low": 33.0, "mean_ci_high": 33.0, "stderr": None,
                   "iqm": 33.0, "iqm_ci_low": 33.0, "iqm_ci_high": 33.0}


def test_reproduce_seed_statistics_summarise_every_cell_over_training_seeds():
    per_seed = {"0": [[10.0, 1.0]], "1": [[20.0, 2.0]], "2": [[60.0, 6.0]]}
    curve = {"scenarios": ["dynamic"], "ratios": [0.0, 0.5], "per_seed_mean": per_seed}
    cells = reproduce.seed_statistics(curve, reps=200)
    assert len(cells) == 1 and len(cells[0]) == 2
    assert cells[0][0]["mean"] == pytest.approx(30.0) and cells[0][1]["mean"] == pytest.approx(3.0)
    assert cells[0][1]["stderr"] == pytest.approx(statistics.stdev([1.0, 2.0, 6.0]) / math.sqrt(3))
    assert cells[0][0]["iqm"] == pytest.approx(30.0)              # 3 seeds: nothing trimmed
    assert cells[0][0]["n"] == 3


# --- errors -----------------------------------------------------------------------------------

@pytest.mark.parametrize("call,name", [
    (lambda: stats.iqm([]), "scores"),
    (lambda: stats.iqm([[1.0, 2.0]]), "scores"),
    (lambda: stats.iqm([1.0, float("nan")]), "scores"),
    (lambda: stats.stratified_bootstrap_ci([], stats.aggregate_mean), "scores_by_task"),
    (lambda: stats.stratified_bootstrap_ci(np.zeros((2, 0)), stats.aggregate_mean), "scores_by_task"),
    (lambda: stats.stratified_bootstrap_ci(np.zeros((2, 2, 2)), stats.aggregate_mean), "scores_by_task"),
    (lambda: stats.stratified_bootstrap_ci([1.0], stats.aggregate_mean, reps=0), "reps"),
    (lambda: stats.stratified_bootstrap_ci([1.0], stats.aggregate_mean, confidence=1.0), "confidence"),
    (lambda: stats.stratified_bootstrap_ci([1.0], stats.aggregate_mean, seed=-1), "seed"),
    (lambda: stats.probability_of_improvement([], [1.0]), "x"),
    (lambda: stats.probability_of_improvement([1.0], [float("inf")]), "y"),
    (lambda: stats.probability_of_improvement(np.ones((2, 3)), np.ones((2, 2))), "y"),
    (lambda: stats.seed_summary([]), "per_seed"),
    (lambda: stats.seed_summary([[1.0, 2.0]]), "per_seed"),
])
def test_bad_input_is_a_value_error_naming_the_argument(call, name):
    with pytest.raises(ValueError, match=rf"^{name}:"):
        call()

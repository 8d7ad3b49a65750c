"""Aggregate scores over training seeds as Agarwal et al. (2021) report them, in numpy alone.

The definitions are those of the `rliable` library ("Deep RL at the Edge of the Statistical
Precipice", NeurIPS 2021), written out here so the project needs no new dependency:

- interquartile mean (IQM): `scipy.stats.trim_mean(x, 0.25)` of all runs (and tasks) pooled:
  with n values sorted, drop int(0.25 n) from each end and average the rest. Below 4 values
  nothing is dropped (IQM = mean); 5 values keep the middle 3, 8 the middle 4.
- stratified bootstrap: each task (stratum) of a (runs × tasks) score matrix is resampled
  with replacement over its own runs, independently of the others, so every resample keeps
  every task's run count; the confidence interval is the percentile interval of the
  statistic over the resamples (rliable's default `method="percentile"`, 50,000 reps).
- probability of improvement P(X > Y): per task the share of pairs (x_i, y_j) with
  x_i > y_j, ties counting one half (Mann–Whitney U / (m n)), averaged over tasks; its
  interval resamples X and Y independently, each stratified by task.

A statistic given to the bootstrap maps arrays of shape (..., runs, tasks) to shape (...):
it is called on a whole block of resamples at once, so 50,000 reps cost a few numpy calls.
Draws come from `numpy.random.default_rng(seed)`: the same call gives the same bytes. Bad
input is a ValueError naming the argument.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple, Sequence

import numpy as np

DEFAULT_REPS = 50_000        # rliable's get_interval_estimates default
DEFAULT_CONFIDENCE = 0.95
DEFAULT_SEED = 0
IQM_CUT = 0.25               # the share trimmed from each end (rliable's proportiontocut)
# Resamples evaluated per numpy call are capped so a block's largest array (the pairwise
# table of the probability of improvement: reps × m × n × tasks) stays near 32 MiB of bools.
_BLOCK_ELEMENTS = 1 << 25


class Interval(NamedTuple):
    """A point estimate on the data and its bootstrap confidence interval [low, high]."""

    estimate: float
    low: float
    high: float


# --- input checks ------------------------------------------------------------------------------

def _runs_by_tasks(scores, name: str) -> np.ndarray:
    """`scores` as a finite float (runs × tasks) matrix; a 1-D array is one task's runs."""
    a = np.asarray(scores, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise ValueError(f"{name}: expected per-run scores, shape (runs,) or (runs, tasks); "
                         f"got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"{name}: no scores (shape {a.shape}); need at least one run and one task")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: scores must be finite; got {a[~np.isfinite(a)][:3].tolist()}")
    return a


def _batched(scores, name: str) -> np.ndarray:
    a = np.asarray(scores, dtype=float)
    if a.ndim < 2 or a.shape[-1] == 0 or a.shape[-2] == 0:
        raise ValueError(f"{name}: expected shape (..., runs, tasks) with at least one run and one "
                         f"task; got shape {a.shape}")
    return a


# --- statistics --------------------------------------------------------------------------------

def aggregate_mean(scores) -> np.ndarray:
    """Mean over runs of each task, then over tasks (rliable's `aggregate_mean`), for scores
    of shape (..., runs, tasks); returns shape (...)."""
    return _batched(scores, "scores").mean(axis=-2).mean(axis=-1)


def aggregate_iqm(scores) -> np.ndarray:
    """Interquartile mean of all runs and tasks pooled (rliable's `aggregate_iqm`, i.e.
    `scipy.stats.trim_mean(scores, 0.25, axis=None)`), for scores of shape (..., runs, tasks);
    returns shape (...)."""
    a = _batched(scores, "scores")
    flat = np.sort(a.reshape(*a.shape[:-2], -1), axis=-1)
    n = flat.shape[-1]
    cut = int(IQM_CUT * n)          # trim_mean's rule: whole values only, rounded down
    return flat[..., cut:n - cut].mean(axis=-1)


def iqm(scores: Sequence[float]) -> float:
    """Interquartile mean of a 1-D array of per-run scores: the mean of what is left after
    dropping int(n / 4) values from each end of the sorted scores (one run: its score)."""
    a = np.asarray(scores, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"scores: expected a 1-D array of per-run scores; got shape {a.shape}")
    return float(aggregate_iqm(_runs_by_tasks(a, "scores")))


def _improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) for x (..., m, tasks) and y (..., n, tasks): per task the mean over all
    (m, n) pairs of [x > y] + ½ [x = y], then the mean over tasks; returns shape (...)."""
    xs, ys = x[..., :, None, :], y[..., None, :, :]
    per_task = (xs > ys).mean(axis=(-3, -2)) + 0.5 * (xs == ys).mean(axis=(-3, -2))
    return per_task.mean(axis=-1)


def _pair(x, y) -> tuple[np.ndarray, np.ndarray]:
    xa, ya = _runs_by_tasks(x, "x"), _runs_by_tasks(y, "y")
    if xa.shape[1] != ya.shape[1]:
        raise ValueError(f"y: {ya.shape[1]} task(s) but x has {xa.shape[1]}; both need the same tasks "
                         "(their run counts may differ)")
    return xa, ya


def probability_of_improvement(x, y) -> float:
    """P(X > Y) between two methods' per-run scores (rliable's `probability_of_improvement`):
    x (m,) or (m, tasks), y (n,) or (n, tasks) with the same tasks. Per task it is
    Mann–Whitney's U / (m n): the share of pairs with x_i > y_j, ties counting ½; then the
    mean over tasks. 0.5 means neither is better; it says how often, not by how much."""
    xa, ya = _pair(x, y)
    return float(_improvement(xa, ya))


# --- the stratified bootstrap ------------------------------------------------------------------

def _check_bootstrap_args(reps: int, seed: int, confidence: float = DEFAULT_CONFIDENCE) -> None:
    if isinstance(reps, bool) or not isinstance(reps, (int, np.integer)) or reps < 1:
        raise ValueError(f"reps: expected a whole number of resamples >= 1, got {reps!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence: expected a coverage strictly between 0 and 1, got {confidence!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")


def _replicates(arrays: Sequence[np.ndarray], statistic: Callable[..., np.ndarray], reps: int,
                seed: int) -> np.ndarray:
    """The statistic on `reps` stratified resamples of `arrays` (each runs_k × tasks).

    Draw order, fixed so that a plain loop can repeat it: resample after resample; within
    one, the arrays in turn, each as a (runs_k × tasks) block of `rng.random()` in C order;
    the uniform u in slot (i, t) picks run floor(u · runs_k) of task t. Uniforms rather than
    `rng.integers` because a block of doubles is the same stream however it is split, so the
    resamples do not depend on how many are evaluated per call."""
    rng = np.random.default_rng(seed)
    tasks = arrays[0].shape[1]
    sizes = [a.shape[0] * tasks for a in arrays]
    block = max(1, _BLOCK_ELEMENTS // (tasks * math.prod(a.shape[0] for a in arrays)))
    cols = np.arange(tasks)
    out = []
    for start in range(0, reps, block):
        c = min(block, reps - start)
        u = rng.random((c, sum(sizes)))
        samples, at = [], 0
        for a, size in zip(arrays, sizes):
            runs = a.shape[0]
            # u < 1, but u · runs can round up to runs itself
            idx = np.minimum((u[:, at:at + size] * runs).astype(np.intp), runs - 1).reshape(c, runs, tasks)
            samples.append(a[idx, cols])
            at += size
        out.append(np.asarray(statistic(*samples), dtype=float).reshape(c))
    return np.concatenate(out)


def _percentile_interval(values: np.ndarray, confidence: float) -> tuple[float, float]:
    """The central `confidence` share of the bootstrap values (np.quantile, linear)."""
    tail = (1.0 - confidence) / 2.0
    low, high = np.quantile(values, [tail, 1.0 - tail])
    return float(low), float(high)


def bootstrap_replicates(scores_by_task, statistic: Callable[[np.ndarray], np.ndarray],
                         reps: int = DEFAULT_REPS, seed: int = DEFAULT_SEED) -> np.ndarray:
    """The statistic on each of `reps` stratified bootstrap resamples of `scores_by_task`
    ((runs,) or (runs, tasks)): every task's runs resampled with replacement on their own.
    `statistic` maps (..., runs, tasks) to (...) (e.g. `aggregate_iqm`). Returns (reps,)."""
    scores = _runs_by_tasks(scores_by_task, "scores_by_task")
    _check_bootstrap_args(reps, seed)
    return _replicates([scores], statistic, reps, seed)


def stratified_bootstrap_ci(scores_by_task, statistic: Callable[[np.ndarray], np.ndarray],
                            reps: int = DEFAULT_REPS, confidence: float = DEFAULT_CONFIDENCE,
                            seed: int = DEFAULT_SEED) -> Interval:
    """`statistic` on `scores_by_task` ((runs,) or (runs, tasks)) and its percentile
    confidence interval over `reps` stratified bootstrap resamples (rliable's
    `get_interval_estimates` with method="percentile"). One run: the interval is the point."""
    scores = _runs_by_tasks(scores_by_task, "scores_by_task")
    _check_bootstrap_args(reps, seed, confidence)
    values = _replicates([scores], statistic, reps, seed)
    return Interval(float(np.asarray(statistic(scores[None]))[0]), *_percentile_interval(values, confidence))


def probability_of_improvement_ci(x, y, reps: int = DEFAULT_REPS, confidence: float = DEFAULT_CONFIDENCE,
                                  seed: int = DEFAULT_SEED) -> Interval:
    """P(X > Y) (`probability_of_improvement`) and its percentile interval, X and Y resampled
    independently, each stratified by task (rliable's StratifiedIndependentBootstrap)."""
    xa, ya = _pair(x, y)
    _check_bootstrap_args(reps, seed, confidence)
    values = _replicates([xa, ya], _improvement, reps, seed)
    return Interval(float(_improvement(xa, ya)), *_percentile_interval(values, confidence))


def seed_summary(per_seed: Sequence[float], reps: int = DEFAULT_REPS,
                 confidence: float = DEFAULT_CONFIDENCE, seed: int = DEFAULT_SEED) -> dict:
    """One cell's scores over training seeds (one score per seed) as a JSON-ready dict:

    n            the number of seeds
    mean         their mean; mean_ci_low / mean_ci_high its bootstrap interval
    stderr       the standard error over seeds (sample std / √n); None for one seed
    iqm          their interquartile mean; iqm_ci_low / iqm_ci_high its bootstrap interval

    The intervals resample the seeds (`stratified_bootstrap_ci`, one task); both use the same
    resamples (same seed). With one seed the intervals collapse onto the value."""
    a = np.asarray(per_seed, dtype=float)
    if a.ndim != 1:
        raise ValueError(f"per_seed: expected one score per training seed (1-D); got shape {a.shape}")
    scores = _runs_by_tasks(a, "per_seed")
    mean = stratified_bootstrap_ci(scores, aggregate_mean, reps, confidence, seed)
    mid = stratified_bootstrap_ci(scores, aggregate_iqm, reps, confidence, seed)
    n = len(a)
    return {"n": n, "mean": mean.estimate, "mean_ci_low": mean.low, "mean_ci_high": mean.high,
            "stderr": float(a.std(ddof=1) / math.sqrt(n)) if n > 1 else None,
            "iqm": mid.estimate, "iqm_ci_low": mid.low, "iqm_ci_high": mid.high}

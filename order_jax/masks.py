"""Missing-factor scenarios of the paper and the fills used by the IQL baselines.

Convention throughout the project: a mask is a float32 array with 1 where a factor is
observed and 0 where it is missing; time is the second-to-last axis, factors the last.

* dynamic missing (scenario M1, index 0): each factor at each step is missing with prob. η;
* factor reduction (scenario M2, index 1): each factor is missing for the whole trajectory
  with prob. η;
* official (index 2, evaluation only): the per-step scheme of the authors' released code
  (its `random_step` observation type): at every step n = min(int(d·η) + 1, d) factor indices
  are drawn uniformly *with replacement* and masked, so between 1 and n distinct factors are
  missing — and one is missing even at η = 0. See docs/EVAL.md.

`training_masks` is the sampler used to train the proxy encoder: it alternates the two
scenarios from one update step to the next and draws η per trajectory from a range.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

SCENARIOS = ("dynamic", "reduction")            # the paper's two, used in training
EVAL_SCENARIOS = SCENARIOS + ("official",)       # every scenario sample_masks can draw
DYNAMIC, REDUCTION, OFFICIAL = 0, 1, 2
# int(d·η) is taken of the decimal η: d·η is computed in float32 here, so a product that is an
# integer in exact arithmetic (d = 10, η = 0.7) could land just below it; the tolerance
# rounds it up. No product d·η of hopper's, walker2d's or halfcheetah's d with η on a 0.1
# grid lies within it of an integer otherwise.
_INT_TOL = 1e-4


def check_ratio(eta, name: str = "eta") -> None:
    """Raises ValueError for a concrete missing ratio outside [0, 1] (traced values pass)."""
    try:
        values = jnp.asarray(eta)
        bad = bool(jnp.any((values < 0) | (values > 1) | jnp.isnan(values)))
    except jax.errors.ConcretizationTypeError:
        return
    if bad:
        raise ValueError(f"{name} must lie in [0, 1], got {eta!r}")


def scenario_index(scenario) -> int:
    """Maps 'dynamic' / 'reduction' / 'official' (or 0 / 1 / 2) to the scenario index."""
    if isinstance(scenario, str):
        if scenario not in EVAL_SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; expected one of {EVAL_SCENARIOS}")
        return EVAL_SCENARIOS.index(scenario)
    return scenario


def as_fixed_mask(value, where: str) -> tuple:
    """One observation function as a tuple of floats 0/1 (1 = observed); ValueError naming
    `where` for an empty sequence or any other value."""
    fm = tuple(float(v) for v in value)
    if not fm or any(v not in (0.0, 1.0) for v in fm):
        raise ValueError(f"{where}: expected a non-empty sequence of 0/1 (1 = observed), got {value!r}")
    return fm


def dynamic_missing(key, eta, T: int, M: int):
    """[T, M] mask, each entry observed independently with probability 1 - η."""
    check_ratio(eta)
    return (jax.random.uniform(key, (T, M)) >= eta).astype(jnp.float32)


def factor_reduction(key, eta, T: int, M: int):
    """[T, M] mask, each factor observed (for all T steps) with probability 1 - η."""
    check_ratio(eta)
    keep = (jax.random.uniform(key, (M,)) >= eta).astype(jnp.float32)
    return jnp.broadcast_to(keep, (T, M))


def official_count(eta, M: int):
    """n = min(int(M·η) + 1, M): how many indices the official scheme draws per step."""
    return jnp.minimum(jnp.floor(M * jnp.asarray(eta, jnp.float32) + _INT_TOL).astype(jnp.int32) + 1, M)


def official_missing(key, eta, T: int, M: int):
    """[T, M] mask of the official code's per-step scheme: each step, official_count(η, M)
    indices uniform on 0..M−1 with replacement are masked. The draws are M indices per step of
    which the first n count, so for one key a larger η masks a superset (nested across η)."""
    check_ratio(eta)
    draws = jax.random.randint(key, (T, M), 0, M)                          # [T, M draws]
    used = jnp.arange(M) < official_count(eta, M)                          # [M draws]
    hit = (draws[:, :, None] == jnp.arange(M)) & used[None, :, None]       # [T, draw, factor]
    return (~jnp.any(hit, axis=1)).astype(jnp.float32)


def _one_mask(key, scenario, eta, T: int, M: int):
    # Every draw is cheap, so computing all and selecting keeps `scenario` traceable. The
    # official scheme's key is folded from the row key, so the other two keep their draws.
    k_dyn, k_red = jax.random.split(key)
    dyn = dynamic_missing(k_dyn, eta, T, M)
    red = factor_reduction(k_red, eta, T, M)
    off = official_missing(jax.random.fold_in(key, OFFICIAL), eta, T, M)
    return jnp.where(scenario == REDUCTION, red, jnp.where(scenario == OFFICIAL, off, dyn))


def sample_masks(key, scenario, eta, B: int, T: int, M: int):
    """[B, T, M] masks; `scenario` is 0/1/2 or a name, `eta` a scalar or a [B] array."""
    check_ratio(eta)
    scenario = jnp.asarray(scenario_index(scenario), jnp.int32)
    eta = jnp.broadcast_to(jnp.asarray(eta, jnp.float32), (B,))
    scenario = jnp.broadcast_to(scenario, (B,))
    keys = jax.random.split(key, B)
    return jax.vmap(_one_mask, in_axes=(0, 0, 0, None, None))(keys, scenario, eta, T, M)


def training_masks(key, step, B: int, T: int, M: int, eta_range=(0.1, 0.9)):
    """Masks for proxy training: scenario alternates with `step`'s parity, η ~ U(eta_range)."""
    lo, hi = eta_range
    check_ratio(jnp.asarray([lo, hi]), "eta_range")
    k_eta, k_mask = jax.random.split(key)
    eta = jax.random.uniform(k_eta, (B,), minval=lo, maxval=hi)
    return sample_masks(k_mask, jnp.asarray(step) % 2, eta, B, T, M)


def fill_zeros(obs, mask):
    """Masked factors set to 0; NaN or any other value in a masked slot never leaks."""
    return jnp.where(mask > 0, obs, 0.0)


def fill_last_step(last, obs, mask):
    """One step of last-value fill: observed factors update `last`, masked ones keep it."""
    return jnp.where(mask > 0, obs, last)


def fill_last(obs, mask, initial=None):
    """Last observed value per factor along time (axis -2); 0 before the first observation.

    obs, mask: [..., T, M]. Runs as a `lax.scan` over T.
    """
    obs_t = jnp.moveaxis(obs, -2, 0)
    mask_t = jnp.moveaxis(mask, -2, 0)
    if initial is None:
        initial = jnp.zeros(obs_t.shape[1:], obs.dtype)

    def step(last, xs):
        o, m = xs
        new = fill_last_step(last, o, m)
        return new, new

    _, filled = jax.lax.scan(step, initial, (obs_t, mask_t))
    return jnp.moveaxis(filled, 0, -2)

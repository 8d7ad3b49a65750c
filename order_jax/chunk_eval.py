"""Evaluation between training chunks: a short MJX rollout of what each phase is training.

`pipeline.train(..., chunk_eval=ChunkEvalConfig(every=n))` runs, after every n-th chunk of a
phase and after its last one, a batch of episodes of that phase's policy for every training
seed at once (the rollout is vmapped over the seeds' parameters):

  head   "oracle": h(a | Φ(s)) on the full state (the saved oracle policy, same actions);
  raw    "iql_oracle": the raw-state IQL on the full state (its input standardisation folded
         into the actor, as in the saved policy);
  proxy  "order": h(a | Φ̃(τ)) under `scenario` masks at missing ratio `eta`.
The VQ phase has no policy yet; its progress is the reconstruction loss in metrics.jsonl.

Rows go to RUN_DIR/eval.jsonl (phase, chunk, step, method, scenario, η, per-seed mean return
and D4RL score). Every evaluation uses the same episodes (reset, mask and policy keys from
`seed`, as `evaluate.episode_keys`), so a curve compares like with like, and the last row of
a phase equals `eval.py`'s number for that cell with `--seeds <seed> --episodes <episodes>`.
Evaluation keys never touch the training keys: a run's metrics are the same with or without
it. The options live outside TrainConfig, so `--resume` may change them; chunks redone by a
resume rewrite their rows.

Cost: one compile per policy kind (order, raw) per process — tens of seconds for MJX hopper
on 2 cores — and `episodes × episode_length` env steps per seed per evaluation.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from order_jax import envs as envs_lib
from order_jax import evaluate, input_norm, masks as masks_lib, policies, proxy

PHASE_METHODS = {"head": "oracle", "raw": "iql_oracle", "proxy": "order"}


@dataclasses.dataclass(frozen=True)
class ChunkEvalConfig:
    every: int = 1                      # evaluate after every n-th chunk of a phase (and its last)
    episodes: int = 5                   # episodes per training seed
    scenario: str = "dynamic"           # the proxy phase's mask scenario ("dynamic" / "reduction")
    eta: float = 0.5                    # the proxy phase's missing ratio
    episode_length: int | None = None   # None: the env spec's (1000)
    seed: int = 0                       # episode keys (the same at every evaluation)

    def __post_init__(self):
        for name in ("every", "episodes"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"ChunkEvalConfig.{name}: expected an integer >= 1, got {v!r}")
        if self.scenario not in masks_lib.SCENARIOS:
            raise ValueError(f"ChunkEvalConfig.scenario: expected one of {masks_lib.SCENARIOS}, "
                             f"got {self.scenario!r}")
        masks_lib.check_ratio(self.eta, "ChunkEvalConfig.eta")
        if self.episode_length is not None and (not isinstance(self.episode_length, int)
                                                or self.episode_length < 1):
            raise ValueError("ChunkEvalConfig.episode_length: expected an integer >= 1 or None, "
                             f"got {self.episode_length!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"ChunkEvalConfig.seed: expected an integer >= 0, got {self.seed!r}")

    def due(self, chunk: int, n_chunks: int) -> bool:
        return (chunk + 1) % self.every == 0 or chunk + 1 == n_chunks


def _runner(env, policy: policies.Policy, T: int, M: int):
    """jit(params [N, ...], keys [P, 2], scenario, η) -> returns, lengths, nonfinite [N, P]."""

    def run(params, keys, scen, eta):
        B = keys.shape[0]
        reset_k, pol_k, m = evaluate.row_inputs(keys, jnp.broadcast_to(scen, (B,)),
                                                jnp.broadcast_to(eta, (B,)), T, M)
        return jax.vmap(lambda p: evaluate.rollout(env, policy, p, reset_k, pol_k, m))(params)

    # the sweep's compile settings, so a row is computed as eval.py computes its episodes
    return jax.jit(run, compiler_options=evaluate.compiler_options())


class ChunkEvaluator:
    """Holds the env and the compiled rollouts of one training run (see the module docstring)."""

    def __init__(self, cfg: ChunkEvalConfig, train_cfg, obs_dim: int, act_dim: int, env=None,
                 raw_stats=None):
        """`raw_stats`: what the raw phase standardises its inputs by (input_norm.stats_for),
        folded into the actor it evaluates, as the saved raw-state policies are."""
        spec = envs_lib.get_spec(train_cfg.env)
        self.cfg, self.train_cfg = cfg, train_cfg
        self.env = env if env is not None else envs_lib.make_env(train_cfg.env)
        self.T = int(cfg.episode_length or spec.episode_length)
        self.M, self.A = obs_dim, act_dim
        self.keys = evaluate.episode_keys((cfg.seed,), cfg.episodes)[0]
        tc = train_cfg
        self.policies = {"order": policies.order_policy(tc.vq, tc.proxy, tc.head),
                         "raw": policies.iql_raw_policy(tc.raw, "none", obs_dim)}
        self._runs: dict[str, Any] = {}
        self._stand_in = None
        self.raw_stats = raw_stats

    @staticmethod
    def describe(row: dict) -> str:
        """One log line for an eval.jsonl row."""
        where = "full state" if row["scenario"] == "full" else f"{row['scenario']} η={row['eta']:g}"
        scores = ", ".join(f"{s:.1f}" for s in row["score"])
        return (f"[eval] {row['phase']} step {row['step']}: {row['method']} ({where}, "
                f"{row['episodes']} episodes) score per seed [{scores}]  ({row['seconds']:.1f} s)")

    def _proxy_stand_in(self, vq_params):
        # With every factor observed ORDER's policy reads only Φ(s): the proxy's weights do not
        # reach the action, so freshly initialised ones stand in before phase 3 (built once).
        if self._stand_in is None:
            m, k, d = vq_params["codebook"].shape[-3:]
            n = jax.tree.leaves(vq_params)[0].shape[0]
            one = proxy.init(jax.random.PRNGKey(0), self.train_cfg.proxy, m, k, d, self.A)
            self._stand_in = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), one)
        return self._stand_in

    def _params(self, phase: str, state, deps: dict):
        if phase == "raw":
            return ("raw", input_norm.fold_into_first_layer(state.actor.params, self.raw_stats),
                    masks_lib.DYNAMIC, 0.0)
        vq_params = deps["vq"].params
        if phase == "head":
            params = {"vq": vq_params, "proxy": self._proxy_stand_in(vq_params),
                      "actor": state.actor.params}
            return "order", params, masks_lib.DYNAMIC, 0.0
        return "order", {"vq": vq_params, "proxy": state.params, "actor": deps["head"].actor.params}, \
            masks_lib.scenario_index(self.cfg.scenario), float(self.cfg.eta)

    def __call__(self, phase: str, chunk: int, step: int, state, deps: dict) -> dict | None:
        """Evaluates `phase`'s policy after `chunk`; returns the eval.jsonl row (None: no policy)."""
        if phase not in PHASE_METHODS:
            return None
        kind, params, scen, eta = self._params(phase, state, deps)
        if kind not in self._runs:
            self._runs[kind] = _runner(self.env, self.policies[kind], self.T, self.M)
        t0 = time.time()
        ret, length, bad = jax.block_until_ready(
            self._runs[kind](params, self.keys, jnp.int32(scen), jnp.float32(eta)))
        ret = np.asarray(ret, np.float64)
        scores = np.asarray(envs_lib.normalized_score(self.train_cfg.env, ret), np.float64)
        full = phase != "proxy"
        return {
            "phase": phase, "chunk": chunk, "step": step, "method": PHASE_METHODS[phase],
            "scenario": "full" if full else self.cfg.scenario, "eta": 0.0 if full else eta,
            "episodes": self.cfg.episodes, "episode_length": self.T, "eval_seed": self.cfg.seed,
            "return": [float(x) for x in ret.mean(1)], "score": [float(x) for x in scores.mean(1)],
            "length": [float(x) for x in np.asarray(length).mean(1)],
            "nonfinite": int(np.asarray(bad).sum()), "seconds": round(time.time() - t0, 3),
        }


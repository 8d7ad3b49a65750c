"""Run configuration: one frozen dataclass per phase, gathered in `TrainConfig`, and presets.

Presets:
  quick  the default; finishes on the embedded hopper-medium data in under 10 minutes on a
         2-core CPU, compile included (small step counts, the reference network sizes).
  paper  the paper's scale: 200k encoder steps at batch 1024, K = 50 codes, 1M IQL steps,
         200k proxy steps on 64 sequences × 64 steps; its proxy reads the codes standardised
         per factor too (ProxyConfig.standardize_codes): at this scale the codebook drifts
         far from the origin.
  tiny   a few steps of tiny networks, for tests and smoke runs.
Every preset follows the paper: the decision head reads z, the concatenated per-factor code
vectors, standardised per factor by their own codebook (VQConfig.head_input="standardized",
a fixed affine map of z); Eq. (3) sums the reconstruction over factors; the proxy trains on
sequences from episode starts and samples masked codes at execution (ProxyConfig defaults).
The raw-state IQL behind the fill baselines reads unscaled states, as the reference IQL does
(`raw_input="raw"`); `raw_input="standardized"` (order_jax.input_norm) scales them by the
data's mean and std, as the head reads standardised codes and IQL_R standardised observations.
Configs round-trip through JSON (`to_dict` / `from_dict`), which is how a run directory
records what trained it and how `--resume` refuses a checkpoint from another config.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from order_jax.choices import check_choice
from order_jax.input_norm import RAW_INPUTS
from order_jax.iql import IQLConfig
from order_jax.proxy import ProxyConfig
from order_jax.vq import VQConfig


@dataclass(frozen=True)
class TrainConfig:
    env: str = "hopper"
    dataset: str = "default"       # a file path, or "default" for the embedded hopper-medium
    seeds: tuple = (0,)
    vq: VQConfig = field(default_factory=VQConfig)
    head: IQLConfig = field(default_factory=IQLConfig)        # h(a|z) on z = Φ(s)
    raw: IQLConfig = field(default_factory=IQLConfig)         # IQL on raw states (FZ / FA)
    proxy: ProxyConfig = field(default_factory=ProxyConfig)
    chunk: int = 1000              # updates per jitted call; metrics are logged per chunk
    checkpoint_every: int = 5      # chunks between checkpoints (and one at each phase's end)
    scale_rewards: bool = True     # IQL locomotion reference: r · 1000 / (max − min return)
    # The raw-state IQL's inputs (order_jax.input_norm): "raw" (the reference IQL's unscaled
    # states) or "standardized" (the data's mean / std, as ORDER's head and IQL_R read theirs).
    raw_input: str = "raw"
    preset: str = "custom"

    def __post_init__(self):
        if not self.seeds:
            raise ValueError("TrainConfig.seeds must name at least one seed")
        check_choice("TrainConfig", "raw_input", self.raw_input, RAW_INPUTS)
        if self.chunk < 1 or self.checkpoint_every < 1:
            raise ValueError("TrainConfig.chunk and checkpoint_every must be >= 1")
        for name, steps in self.phase_steps().items():
            if steps % self.chunk_of(name):
                raise ValueError(f"{name} steps ({steps}) must be a multiple of the chunk "
                                 f"({self.chunk_of(name)})")

    def phase_steps(self) -> dict[str, int]:
        return {"vq": self.vq.steps, "head": self.head.steps, "raw": self.raw.steps,
                "proxy": self.proxy.steps}

    def chunk_of(self, phase: str) -> int:
        return min(self.chunk, self.phase_steps()[phase])

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TrainConfig":
        sub = {"vq": VQConfig, "head": IQLConfig, "raw": IQLConfig, "proxy": ProxyConfig}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown TrainConfig fields: {sorted(unknown)}")
        kw = {}
        for k, v in d.items():
            if k in sub:
                kw[k] = _sub_from_dict(sub[k], v)
            elif k == "seeds":
                kw[k] = tuple(v)
            else:
                kw[k] = v
        return cls(**kw)


def _sub_from_dict(cls, d):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


#: Environment-specific defaults, applied by `preset` when env= names such an env (explicit
#: overrides still win). maze2d (sparse reward near a fixed goal, planner data heading for
#: random goals, 300-800-step episodes): IQL expectile 0.9 and inverse temperature 10 (the IQL
#: paper's antmaze values), rewards unscaled. Measured on maze2d-umaze, raw-state IQL on the
#: full state, 20k updates (docs/RESULTS.md, "maze2d (umaze, medium)"): 62.8 ± 3.9 against 35.0 ± 2.8
#: at the locomotion 0.7 / 3 (64-wide nets, 2 seeds); the higher expectile carries the goal's
#: value out of the goal cell sooner, the higher β makes the actor follow it. At the presets'
#: 256-wide nets that alone fell apart by 20k updates (8.1, one seed; 11.3 ± 2.1 in the quick
#: comparison); with LayerNorm on the first hidden layer of every IQL network (actor, critics,
#: value: `layer_norm`) it scored 47.4 ± 2.3 (2 seeds), so maze2d's IQL heads take it too.
ENV_DEFAULTS: dict[str, dict[str, Any]] = {
    "maze2d": {"scale_rewards": False, "expectile": 0.9, "beta": 10.0, "layer_norm": True},
}


def env_defaults(env: str) -> dict[str, Any]:
    """The ENV_DEFAULTS entry whose key prefixes `env` ({} for the locomotion envs)."""
    return next((d for k, d in ENV_DEFAULTS.items() if str(env).startswith(k)), {})


def iql_env_defaults(env: str) -> dict[str, Any]:
    """The IQL fields (expectile, beta, layer_norm) `env`'s ENV_DEFAULTS set: every IQL of a
    run takes them (head, raw, and the baselines' IQL heads, experiments.phases.preset)."""
    return {k: v for k, v in env_defaults(env).items() if k in ("expectile", "beta", "layer_norm")}


def _with_env_defaults(cfg: "TrainConfig", env: str) -> "TrainConfig":
    d = env_defaults(env)
    if not d:
        return cfg
    iql_kw = iql_env_defaults(env)
    return dataclasses.replace(
        cfg, scale_rewards=d.get("scale_rewards", cfg.scale_rewards),
        head=dataclasses.replace(cfg.head, **iql_kw), raw=dataclasses.replace(cfg.raw, **iql_kw))


def preset(name: str, **overrides) -> TrainConfig:
    """The named preset with field overrides (e.g. env=, dataset=, seeds=); an env with
    ENV_DEFAULTS gets those first."""
    if name == "quick":
        cfg = TrainConfig(
            vq=VQConfig(num_codes=40, code_dim=2, batch_size=512, steps=3000, head_input="standardized"),
            head=IQLConfig(steps=20_000),
            raw=IQLConfig(steps=20_000),
            proxy=ProxyConfig(batch_size=32, window=32, steps=4000),
            chunk=1000, checkpoint_every=5, preset="quick")
    elif name == "paper":
        cfg = TrainConfig(
            # Over 200k steps hopper's code vectors drift to |e| ≈ 94 (std ≈ 1 around offsets of
            # ≈ 13): an IQL head reading them raw saturated its tanh actor (every |a| = 1, oracle
            # score 0.8 after 100k updates). So the head and the proxy read the code vectors
            # standardised per factor.
            vq=VQConfig(num_codes=50, code_dim=2, batch_size=1024, steps=200_000, head_input="standardized"),
            head=IQLConfig(steps=1_000_000),
            raw=IQLConfig(steps=1_000_000),
            proxy=ProxyConfig(batch_size=64, window=64, steps=200_000, standardize_codes=True),
            chunk=5000, checkpoint_every=4, preset="paper")
    elif name == "tiny":
        cfg = TrainConfig(
            vq=VQConfig(num_codes=8, code_dim=2, enc_hidden=(16,), dec_hidden=(32,), batch_size=64, steps=40,
                        head_input="standardized"),
            head=IQLConfig(hidden=(32, 32), batch_size=64, steps=40),
            raw=IQLConfig(hidden=(32, 32), batch_size=64, steps=40),
            proxy=ProxyConfig(hidden=16, embed=(16,), head=(32,), batch_size=8, window=8, steps=40),
            chunk=20, checkpoint_every=1, preset="tiny")
    else:
        raise ValueError(f"unknown preset {name!r}; expected one of: quick, paper, tiny")
    cfg = _with_env_defaults(cfg, overrides.get("env", cfg.env))
    return dataclasses.replace(cfg, **overrides)


PRESETS = ("quick", "paper", "tiny")


def with_iql_updates(cfg: TrainConfig, n: int) -> TrainConfig:
    """`cfg` with the decision head and the raw-state IQL at n updates (train.py / reproduce
    --iql-updates): one budget for both, each actor's cosine schedule n long. ValueError naming
    the chunk when n is not a positive multiple of it."""
    if n < 1 or n % cfg.chunk:
        raise ValueError(f"expected a positive multiple of {cfg.chunk} (the {cfg.preset} preset's chunk), got {n}")
    return dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, steps=n),
                               raw=dataclasses.replace(cfg.raw, steps=n))

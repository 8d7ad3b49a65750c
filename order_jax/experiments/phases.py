"""Training drivers for the methods the paper compares ORDER with, in the
pipeline's style: every phase is `chunk_loop.vmapped_chunk` — `chunk` scanned updates in one
jitted call, vmapped over training seeds — driven by the pipeline's host loop
(`chunk_loop.run_chunks`), which logs per-chunk mean metrics to RUN_DIR/experiments.jsonl,
refuses non-finite metrics and saves resumable checkpoints every `checkpoint_every` chunks.

Methods (saved with `policy_io.save_policy` under RUN_DIR/policies/<method>/, per training
seed in `policy_io.seed_run_dirs(RUN_DIR, seeds)` by `policy_io.export_per_seed`, as the
pipeline saves ORDER):

  iql_r        recurrent IQL (baselines.recurrent_iql) on masked windows (training masks)
  iql_r_norew  iql_r without the previous reward among its inputs (RecurrentIQLConfig.prev_reward
               False): in brax's hopper r_{t−1} reveals the x-velocity, a masked factor
  iql_r_fixed  the same, trained on one fixed observation function (`fixed_mask`, drawn once
               from ExperimentConfig.fixed_seed at ratio fixed_ratio, recorded in the spec)
  continuous   VAE phase 1 -> IQL head on the VAE posterior means -> Gaussian proxy
  raw_proxy    Gaussian proxy over the raw factors + the pipeline's "raw" IQL actor (read
               back from the seed's saved iql_fz policy, so the pipeline must have run first)

Keys: phase p of seed s uses k = fold_in(PRNGKey(s), 100 + p) (the pipeline uses 0..3);
its init key is fold_in(k, 1 << 20) and chunk c runs with fold_in(k, c). Same seed, same
numbers.

  ExperimentConfig, preset(name) -> ExperimentConfig, PRESETS
  fixed_mask(M, ratio, seed) -> tuple of M 0/1 values (at least one observed)
  train_extras(train_cfg, exp_cfg, run_dir, methods=METHODS, log=print) -> summary dict
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from order_jax import (atomic, checkpoints, chunk_loop, config, iql, pipeline, policy_io, policy_spec,
                       proxy, run_log, training, vq)
from order_jax.baselines import continuous as C
from order_jax.baselines import raw_proxy as RP
from order_jax.baselines import recurrent_iql as R
from order_jax.config import TrainConfig
from order_jax.data import dataset as ds
from order_jax.proxy import ProxyConfig

METHODS = ("iql_r", "iql_r_norew", "iql_r_fixed", "continuous", "raw_proxy")
# Phase names, in key order (their index + 100 is folded into the seed key; new phases go last
# so the older phases keep their keys).
PHASES = ("iql_r", "iql_r_fixed", "vae", "cont_head", "cont_proxy", "raw_proxy", "iql_r_norew")
RECURRENT = ("iql_r", "iql_r_norew", "iql_r_fixed")
_NEEDS = {"iql_r": ("iql_r",), "iql_r_norew": ("iql_r_norew",), "iql_r_fixed": ("iql_r_fixed",),
          "continuous": ("vae", "cont_head", "cont_proxy"), "raw_proxy": ("raw_proxy",)}


@dataclass(frozen=True)
class ExperimentConfig:
    """Sizes of the extra methods' phases. `iql_r.fixed_mask` is ignored: the fixed variant's
    mask comes from fixed_ratio / fixed_seed (so one config serves every environment)."""
    iql_r: R.RecurrentIQLConfig = field(default_factory=R.RecurrentIQLConfig)
    vae: C.VAEConfig = field(default_factory=C.VAEConfig)
    cont_head: iql.IQLConfig = field(default_factory=iql.IQLConfig)
    cont_proxy: ProxyConfig = field(default_factory=ProxyConfig)
    raw_proxy: ProxyConfig = field(default_factory=ProxyConfig)
    fixed_ratio: float = 0.5        # share of factors hidden by the fixed observation function
    fixed_seed: int = 0
    chunk: int = 1000               # updates per jitted call (per phase: min(chunk, steps))
    checkpoint_every: int = 0       # chunks between resumable checkpoints (0: none)
    preset: str = "custom"

    def __post_init__(self):
        if self.chunk < 1 or self.checkpoint_every < 0:
            raise ValueError(f"ExperimentConfig: chunk must be >= 1 and checkpoint_every >= 0, got "
                             f"{self.chunk}, {self.checkpoint_every}")
        if not 0.0 <= self.fixed_ratio < 1.0:
            raise ValueError(f"ExperimentConfig.fixed_ratio must be in [0, 1), got {self.fixed_ratio}")
        for name, steps in self.phase_steps().items():
            if steps < 1 or steps % self.chunk_of(name):
                raise ValueError(f"ExperimentConfig: {name} steps ({steps}) must be a positive "
                                 f"multiple of the chunk ({self.chunk_of(name)})")

    def phase_steps(self) -> dict[str, int]:
        return {"iql_r": self.iql_r.steps, "iql_r_norew": self.iql_r.steps,
                "iql_r_fixed": self.iql_r.steps, "vae": self.vae.steps,
                "cont_head": self.cont_head.steps, "cont_proxy": self.cont_proxy.steps,
                "raw_proxy": self.raw_proxy.steps}

    def chunk_of(self, phase: str) -> int:
        return min(self.chunk, self.phase_steps()[phase])

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def identity(self) -> dict:
        """to_dict without checkpoint_every (how often one saves does not change the numbers)."""
        d = self.to_dict()
        d.pop("checkpoint_every")
        return d

    @classmethod
    def complete(cls, saved: dict) -> dict:
        """A config dict written by an earlier version with every field added since (at any
        depth) filled in at its default, so it compares equal to `to_dict()` / `identity()`
        of the same config: a new field's default keeps the earlier behaviour."""
        return _with_defaults(saved, cls().to_dict())


def _with_defaults(saved, defaults):
    if not (isinstance(saved, dict) and isinstance(defaults, dict)):
        return saved
    out = {k: _with_defaults(v, defaults.get(k)) for k, v in saved.items()}
    for k, v in defaults.items():
        if k not in out and k != "checkpoint_every":   # identity() leaves that one out
            out[k] = v
    return out


def preset(name: str, env: str | None = None, **overrides) -> ExperimentConfig:
    """tiny (tests, smoke runs: seconds), quick (minutes on a 2-core CPU; every head, IQL_R
    included, gets the decision head's 20k updates of 256 transitions), paper (the baselines'
    reference sizes and the paper's step counts: 1M updates, as the head). quick and paper
    save a resumable checkpoint every 4 chunks (a later call with the same config resumes).
    `env`: its IQL settings (config.iql_env_defaults, e.g. maze2d's) go to IQL_R and the
    continuous head too, as config.preset gives them to the decision head and raw IQL."""
    # The Gaussian proxies train on mid-episode windows (their trainers sample windows), so
    # their configs say so: ORDER's proxy streams episodes from their starts instead.
    if name == "tiny":
        cfg = ExperimentConfig(
            iql_r=R.RecurrentIQLConfig(gru_hidden=16, embed=(16,), hidden=(32, 32), batch_size=4,
                                       window=8, steps=20, actor_lr=1e-3, critic_lr=1e-3, value_lr=1e-3),
            vae=C.VAEConfig(enc_hidden=(16,), dec_hidden=(32,), batch_size=64, steps=40),
            cont_head=iql.IQLConfig(hidden=(32, 32), batch_size=64, steps=40),
            cont_proxy=ProxyConfig(sequences="windows", hidden=16, embed=(16,), head=(32,), batch_size=8, window=8, steps=40),
            raw_proxy=ProxyConfig(sequences="windows", hidden=16, embed=(16,), head=(32,), batch_size=8, window=8, steps=40),
            chunk=20, preset="tiny")
    elif name == "quick":
        cfg = ExperimentConfig(
            # The head's budget: 20k updates of 256 transitions each (8 windows x 32 steps; the
            # head's IQL batch is 256 transitions), a GRU as wide as the proxy encoder's (128).
            iql_r=R.RecurrentIQLConfig(gru_hidden=128, embed=(128,), batch_size=8, window=32,
                                       steps=20_000),
            vae=C.VAEConfig(batch_size=512, steps=3000),
            cont_head=iql.IQLConfig(steps=20_000),
            cont_proxy=ProxyConfig(sequences="windows", batch_size=32, window=32, steps=4000),
            raw_proxy=ProxyConfig(sequences="windows", batch_size=32, window=32, steps=4000),
            chunk=500, checkpoint_every=4, preset="quick")
    elif name == "paper":
        cfg = ExperimentConfig(
            iql_r=R.RecurrentIQLConfig(steps=1_000_000),
            vae=C.VAEConfig(batch_size=1024, steps=200_000),
            cont_head=iql.IQLConfig(steps=1_000_000),
            cont_proxy=ProxyConfig(sequences="windows", batch_size=64, window=64, steps=200_000),
            raw_proxy=ProxyConfig(sequences="windows", batch_size=64, window=64, steps=200_000),
            chunk=5000, checkpoint_every=4, preset="paper")
    else:
        raise ValueError(f"unknown experiment preset {name!r}; expected one of: {', '.join(PRESETS)}")
    iql_kw = config.iql_env_defaults(env) if env is not None else {}
    if iql_kw:
        cfg = dataclasses.replace(cfg, iql_r=dataclasses.replace(cfg.iql_r, **iql_kw),
                                  cont_head=dataclasses.replace(cfg.cont_head, **iql_kw))
    return dataclasses.replace(cfg, **overrides)


PRESETS = ("tiny", "quick", "paper")


def fixed_mask(num_factors: int, ratio: float, seed: int) -> tuple:
    """One observation function: round(ratio·M) factors hidden, chosen by a permutation drawn
    from PRNGKey(seed); at least one factor stays observed. 1 = observed."""
    hidden = min(int(round(ratio * num_factors)), num_factors - 1)
    order = np.asarray(jax.random.permutation(jax.random.PRNGKey(seed), num_factors))
    mask = np.ones(num_factors)
    mask[order[:hidden]] = 0.0
    return tuple(float(v) for v in mask)


# ----------------------------------------------------------------------------- the loop


def _ident_path(run_dir: Path, name: str) -> Path:
    return run_dir / "checkpoints" / f"extras-{name}.json"


def _resumable(name: str, state, run_dir: Path, ident: dict, log: Callable):
    """(checkpoint store, state, step resumed at or 0): the phase's orbax checkpoints (the
    pipeline's store, order_jax.checkpoints, in checkpoints/extras-<name>/), resumed from the
    newest intact one when the file beside them names this call's config and seeds (`ident`);
    checkpoints of another config, or of none recorded, are discarded and the phase starts over."""
    store, path = checkpoints.PhaseCheckpoints(run_dir, f"extras-{name}"), _ident_path(run_dir, name)
    try:
        saved = json.loads(path.read_text()).get("ident")
    except (OSError, json.JSONDecodeError, AttributeError):
        saved = None
    if isinstance(saved, dict) and isinstance(saved.get("config"), dict):
        saved = dict(saved, config=ExperimentConfig.complete(saved["config"]))
    if saved != ident:
        if store.all_steps():
            log(f"[{name}] checkpoints in {store.folder} are from another config or seeds; starting over")
        store.discard()
        atomic.write_json(path, {"ident": ident})   # before the first save: a save is always this ident's
        return store, state, 0
    step, state = store.restore_newest_intact(state, log)
    if step is None:
        return store, state, 0
    log(f"[{name}] resumed at step {step}")
    return store, state, step


def _run_phase(name: str, chunk_fn: Callable, state, data, keys, total: int, chunk: int,
               log_path: Path, log: Callable, n_seeds: int, ident: dict | None = None,
               checkpoint_every: int = 0):
    """`total // chunk` chunks through chunk_loop.run_chunks, under the phase's lock
    (checkpoints/extras-<name>.lock); with `checkpoint_every` > 0 the state is saved every that
    many chunks and a later call with the same `ident` resumes after the last save (chunk c
    always runs with fold_in(key, c), so a resumed phase repeats the uninterrupted one's
    numbers). The log keeps each chunk's row once."""
    rows, run_dir = run_log.Log(log_path), log_path.parent
    with run_log.phase_lock(run_dir, f"extras-{name}"):
        store, start = None, 0
        if checkpoint_every:
            store, state, step = _resumable(name, state, run_dir, ident, log)
            start = step // chunk
        rows.keep_chunks_before(name, start)
        try:
            # on_nonfinite does nothing more: run_chunks then raises FloatingPointError naming them.
            state, _ = chunk_loop.run_chunks(
                name, chunk_fn, state, data, keys, total=total, chunk=chunk, n_seeds=n_seeds,
                start=start, rows=rows, log=log, on_nonfinite=lambda c, bad: None,
                checkpoints=store, checkpoint_every=checkpoint_every)
        finally:
            if store is not None:
                store.close()
    return state


def chunk_seconds(run_dir, methods) -> float | None:
    """Seconds the chunks of `methods`' phases took, summed over the run's experiments.jsonl:
    each chunk once, from whichever call trained it, so a phase finished over several calls
    (resumed from its checkpoints) is counted whole. None without a log."""
    path = Path(run_dir) / "experiments.jsonl"
    if not path.exists():
        return None
    wanted = {ph for m in methods for ph in _NEEDS[m]}
    return round(sum(r["seconds"] for r in run_log.read(path) if r["phase"] in wanted), 3)


def _keys(seeds, phase: str):
    idx = 100 + PHASES.index(phase)
    return jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s), idx))(seeds)


def _init_keys(keys):
    return jax.vmap(lambda k: jax.random.fold_in(k, 1 << 20))(keys)


def _raw_actors(train_cfg: TrainConfig, run_dir: Path):
    """The pipeline's raw IQL actor (saved as iql_fz) of every training seed, stacked [S, ...]."""
    actors, iql_cfg = [], None
    for seed, d in policy_io.seed_run_dirs(run_dir, train_cfg.seeds).items():
        try:
            _, params, spec = policy_io.load_policy(d, "iql_fz", env=train_cfg.env)
        except policy_io.PolicyFileError as e:
            raise policy_io.PolicyFileError(
                f"raw_proxy needs the pipeline's raw IQL actor of seed {seed}: {e} "
                "(run pipeline.train into this run directory first)") from None
        actors.append(params)
        iql_cfg = policy_spec.config_from_json(iql.IQLConfig, spec["configs"]["iql"], f"{d}: configs.iql")
    return jax.tree.map(lambda *xs: jnp.stack(xs), *actors), iql_cfg


def _earlier_summary(run_dir: Path, exp_cfg: ExperimentConfig) -> dict:
    """The summary an earlier train_extras call left in run_dir with this same config, else {}."""
    summ, conf = run_dir / "experiments_summary.json", run_dir / "experiments_config.json"
    try:
        if ExperimentConfig.complete(json.loads(conf.read_text())) == exp_cfg.to_dict():
            return json.loads(summ.read_text())
    except (OSError, json.JSONDecodeError):
        pass
    return {}


def train_extras(train_cfg: TrainConfig, exp_cfg: ExperimentConfig, run_dir, methods=METHODS,
                 log: Callable[[str], None] = print) -> dict:
    """Trains `methods` on train_cfg's dataset and seeds; saves their policies beside the
    pipeline's in run_dir; returns {"wall_seconds": {phase: s}, "final_metrics": {...}}."""
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise ValueError(f"train_extras: unknown method(s) {unknown}; expected some of {list(METHODS)}")
    run_dir = Path(run_dir)
    raw_actor = raw_iql_cfg = None
    if "raw_proxy" in methods:   # before any work: fail fast without the pipeline's actor
        raw_actor, raw_iql_cfg = _raw_actors(train_cfg, run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    data, _meta, scale, path = pipeline.load_data(train_cfg)
    obs, M, A = data.observations, data.observations.shape[1], data.actions.shape[1]
    seeds = jnp.asarray(train_cfg.seeds, jnp.uint32)
    S = len(train_cfg.seeds)
    log_path = run_dir / "experiments.jsonl"
    earlier = _earlier_summary(run_dir, exp_cfg)
    if earlier.get("seeds") != list(train_cfg.seeds):
        earlier = {}
    atomic.write_json(run_dir / "experiments_config.json", exp_cfg.to_dict())
    wall, states, final = {}, {}, {}
    # Inits are jitted whole: Flax/optax init op by op under vmap is slow on a loaded CPU.

    def run(phase, update, sample, data_axes, init_state, phase_data):
        t0 = time.time()
        n = exp_cfg.chunk_of(phase)
        chunk_fn = chunk_loop.vmapped_chunk(update, sample, n, data_axes)
        ident = {"config": exp_cfg.identity(), "seeds": list(train_cfg.seeds), "dataset": path}
        state = _run_phase(phase, chunk_fn, init_state, phase_data, _keys(seeds, phase),
                           exp_cfg.phase_steps()[phase], n, log_path, log, S, ident,
                           exp_cfg.checkpoint_every)
        wall[phase] = time.time() - t0
        rows = [json.loads(x) for x in log_path.read_text().splitlines() if x.strip()]
        final[phase] = [r for r in rows if r["phase"] == phase][-1]["metrics"]
        states[phase] = state
        return state

    # IQL_R: random training masks, and one fixed observation function.
    rcfgs = {"iql_r": dataclasses.replace(exp_cfg.iql_r, fixed_mask=None),
             "iql_r_norew": dataclasses.replace(exp_cfg.iql_r, fixed_mask=None, prev_reward=False),
             "iql_r_fixed": dataclasses.replace(
                 exp_cfg.iql_r, fixed_mask=fixed_mask(M, exp_cfg.fixed_ratio, exp_cfg.fixed_seed))}
    mean, std = obs.mean(0), obs.std(0)
    for name in RECURRENT:
        if name not in methods:
            continue
        rc = rcfgs[name]
        episodes = ds.make_episodes(data, min_len=rc.window)
        init = jax.jit(jax.vmap(lambda k: R.init(k, rc, M, A, mean, std, scale)))(_init_keys(_keys(seeds, name)))
        run(name, R.make_update(rc), R.window_sampler(rc), None, init, episodes)

    if "continuous" in methods:
        vc, hc, pc = exp_cfg.vae, exp_cfg.cont_head, exp_cfg.cont_proxy
        init = jax.jit(jax.vmap(lambda k: training.create(C.init_from_data(k, vc, obs), C.optimizer(vc))))(
            _init_keys(_keys(seeds, "vae")))
        # vq.make_sampler reads only batch_size: uniform rows of the observations.
        vae = run("vae", C.make_update(vc), vq.make_sampler(vc), None, init, obs).params
        vae = jax.jit(jax.vmap(lambda p: C.with_latent_stats(p, vc, obs)))(vae)
        states["vae"] = states["vae"]._replace(params=vae)      # saved with the fitted map
        rep = training.map_rows_per_seed(lambda p, x: C.represent(p, vc, x))
        batch = iql.as_batch(data)
        head_data = batch._replace(observations=rep(vae, obs), next_observations=rep(vae, data.next_observations))
        init = jax.jit(jax.vmap(lambda k: iql.init(k, hc, C.head_dim(vc, M), A)))(_init_keys(_keys(seeds, "cont_head")))
        run("cont_head", lambda s, b, k: iql.update(hc, s, b, k),
            lambda k, d: ds.sample_batch(k, d, hc.batch_size), pipeline.HEAD_AXES, init, head_data)
        episodes = ds.make_episodes(data, min_len=1)
        init = jax.jit(jax.vmap(lambda k, v: training.create(C.proxy_init(k, pc, v, vc, A), proxy.optimizer(pc))))(
            _init_keys(_keys(seeds, "cont_proxy")), vae)
        run("cont_proxy", C.make_proxy_update(pc, vc), proxy.make_sampler(C.window_sampler(pc)),
            (None, 0), init, (episodes, vae))

    if "raw_proxy" in methods:
        pc = exp_cfg.raw_proxy
        enc = RP.encoder_from_data(obs)
        episodes = ds.make_episodes(data, min_len=1)
        init = jax.jit(jax.vmap(lambda k: training.create(RP.proxy_init(k, pc, M, A), proxy.optimizer(pc))))(
            _init_keys(_keys(seeds, "raw_proxy")))
        run("raw_proxy", RP.make_proxy_update(pc), proxy.make_sampler(C.window_sampler(pc)),
            (None, None), init, (episodes, enc))

    # ---- save, per training seed (and RUN_DIR/policies = first seed for a multi-seed run)
    common = {"env": train_cfg.env, "obs_dim": int(M), "act_dim": int(A), "dataset": train_cfg.dataset,
              "experiment_preset": exp_cfg.preset}
    cd = policy_io.config_dict
    exports = []
    for name in RECURRENT:
        if name in states:
            extra = {"fixed_mask": list(rcfgs[name].fixed_mask)} if rcfgs[name].fixed_mask else {}
            exports.append(policy_io.Export(name, "iql_r", R.policy_params(states[name]),
                                            {**common, **extra, "configs": {"iql_r": cd(rcfgs[name])}}))
    if "cont_proxy" in states:
        params = {"vae": states["vae"].params, "proxy": states["cont_proxy"].params,
                  "actor": states["cont_head"].actor.params}
        exports.append(policy_io.Export("continuous", "continuous", params, {
            **common, "configs": {"vae": cd(exp_cfg.vae), "proxy": cd(exp_cfg.cont_proxy),
                                  "iql": cd(exp_cfg.cont_head)}}))
    if "raw_proxy" in states:
        # the encoder is the data's, one for every seed: broadcast to the seeds' axis
        enc = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (S, *np.shape(x))),
                           RP.encoder_from_data(obs))
        params = {"enc": enc, "proxy": states["raw_proxy"].params, "actor": raw_actor}
        exports.append(policy_io.Export("raw_proxy", "raw_proxy", params, {
            **common, "configs": {"proxy": cd(exp_cfg.raw_proxy), "iql": cd(raw_iql_cfg)}}))
    policy_io.export_per_seed(run_dir, train_cfg.seeds, exports)
    # Methods trained earlier into this run dir with the same config stay listed, so methods
    # can be trained by separate calls (one per method) and reproduce still reuses them all.
    done = set(methods) | set(earlier.get("methods", ()))
    summary = {"run_dir": str(run_dir), "dataset": path, "seeds": list(train_cfg.seeds),
               "methods": [m for m in METHODS if m in done],
               "wall_seconds": {**earlier.get("wall_seconds", {}), **wall},
               "final_metrics": {**earlier.get("final_metrics", {}), **final}}
    atomic.write_json(run_dir / "experiments_summary.json", summary)
    return summary



def main(argv=None) -> int:
    """python -m order_jax.experiments.phases RUN_DIR --methods iql_r[,...] [--preset quick]
    [--seeds 0,1,2] [--env hopper] [--dataset FILE]: trains extra methods into a run directory
    (one call per method can run beside another; reproduce then reuses them all)."""
    import argparse

    from order_jax import config

    p = argparse.ArgumentParser(prog="python -m order_jax.experiments.phases", description=main.__doc__)
    p.add_argument("run_dir")
    p.add_argument("--methods", required=True, help=f"comma list of {', '.join(METHODS)}")
    p.add_argument("--preset", default="quick", help=f"one of {', '.join(PRESETS)} (default quick)")
    p.add_argument("--seeds", default="0,1,2", help="comma list of training seeds (default 0,1,2)")
    p.add_argument("--env", default="hopper")
    p.add_argument("--dataset", default="default")
    a = p.parse_args(argv)
    methods = tuple(m for m in a.methods.split(",") if m)
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        p.error(f"--methods: unknown method(s) {bad}; expected some of {', '.join(METHODS)}")
    if a.preset not in PRESETS:
        p.error(f"--preset: expected one of {', '.join(PRESETS)}, got {a.preset!r}")
    try:
        seeds = tuple(int(s) for s in a.seeds.split(",") if s)
    except ValueError:
        p.error(f"--seeds: expected a comma list of integers, got {a.seeds!r}")
    cfg = config.preset(a.preset, env=a.env, dataset=a.dataset, seeds=seeds)
    train_extras(cfg, preset(a.preset, env=a.env), a.run_dir, methods=methods, log=lambda m: print(m, flush=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The three phases of ORDER chained into one training program, with checkpoints and resume.

Phases (each a pure, jitted chunk of `lax.scan`ned updates, vmapped over seeds):
  vq     the per-factor VQ-VAE state encoder Φ on full states;
  head   the IQL decision head h(a|z) on (Φ(s), a, r, Φ(s'));
  raw    IQL on raw states, for the zero-fill (FZ) and last-value-fill (FA) baselines;
  proxy  the proxy encoder Φ̃ on masked trajectory windows (both scenarios in turn), aligned
         to the frozen codes of Φ.
A thin host loop runs one chunk per call, logs the chunk's mean metrics (JSONL), writes an
orbax checkpoint every `checkpoint_every` chunks and at each phase's end, and (with
`chunk_eval=`, order_jax.chunk_eval) evaluates the phase's policy in the env between chunks.
All randomness of chunk c of a phase comes from fold_in(phase key, c), so a run resumed from
any checkpoint repeats the uninterrupted run's numbers exactly.

Run directory:
  config.json            the TrainConfig and the dataset's fingerprint (order_jax.data.fingerprint):
                         a resume with another config, or with other data, is refused; the
                         same data under another path is accepted
  failed.json            only after a phase diverged (non-finite metrics): why; later calls
                         on the run refuse it, saying so
  metrics.jsonl          one line per (phase, chunk): step, seconds, steps/s, mean metrics per seed
  eval.jsonl             with chunk_eval: one line per evaluation between chunks
  checkpoints/<phase>/   orbax checkpoints of the vmapped phase state (order_jax.checkpoints, the
                         newest two); a resume falls back from an unreadable newest one to the
                         one before, moving the unreadable one to checkpoints/<phase>.corrupt/
  policies/<method>/     what eval.py loads (order_jax.policy_io)
  summary.json           wall times and final metrics
"""

from __future__ import annotations

import functools
import json
import os
import time
from importlib import resources
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp

from order_jax import atomic, checkpoints, chunk_loop, distributed, input_norm, iql, proxy, run_log, training, vq
from order_jax.config import TrainConfig
from order_jax.data import dataset as ds
from order_jax.data import fingerprint, formats
from order_jax.run_log import CheckpointError

PHASES = ("vq", "head", "raw", "proxy")
DEFAULT_DATASET = "hopper-medium.hdf5"


# What each phase trains on besides the dataset: head reads Φ(s), proxy aligns to Φ's codes.
DEPENDS = {"vq": (), "head": ("vq",), "raw": (), "proxy": ("vq",)}


# ----------------------------------------------------------------------------- data


def default_dataset_path() -> Path:
    return Path(str(resources.files("order_jax") / "assets" / DEFAULT_DATASET))


def resolve_dataset(name: str) -> Path:
    path = default_dataset_path() if name == "default" else Path(name)
    if not path.exists():
        raise FileNotFoundError(f"dataset {str(path)!r} does not exist")
    return path


def load_data(cfg: TrainConfig):
    """(Transitions on device with scaled rewards, metadata, reward scale factor, path).

    metadata is the reader's (order_jax.data.formats) plus "fingerprint" (the data's
    order_jax.data.fingerprint) and "episodes"."""
    path = resolve_dataset(cfg.dataset)
    arrays, meta = formats.read_dataset(str(path), env=cfg.env)
    meta["fingerprint"] = fingerprint.of_arrays(arrays, meta["format"]["path"])
    meta["episodes"] = meta["fingerprint"]["episodes"]
    data = ds.from_arrays(arrays, action_clip=1 - 1e-5)
    scale = 1.0
    if cfg.scale_rewards:
        rets = ds.episode_returns(data.rewards, data.episode_ends)
        if not rets.max() - rets.min() > 0:  # checked here: the scaling's ValueError names no file
            raise formats.DatasetError(
                path, "rewards", "episodes with different returns (rewards are scaled by "
                "1000 / (max - min episode return))",
                f"{len(rets)} episode(s) with returns in [{rets.min():.6g}, {rets.max():.6g}]")
        data, scale = ds.scale_rewards(data)
    return data, meta, float(scale), str(path)


def describe_read(path: str, data: ds.Transitions, meta: dict) -> str:
    """One line on what the reader did: format, episodes, transitions, rows dropped and
    whether next_observations were derived."""
    fmt = meta["format"]["name"]
    if meta.get("next_observations_derived"):
        nxt = (f"next_observations derived from the next row ({meta.get('rows_dropped', 0)} "
               "rows dropped: those at timeouts and the last)")
    elif fmt == "minari":
        nxt = "next_observations from each episode's T+1 observations"
    else:
        nxt = "next_observations as stored"
    return (f"[data] {path} ({fmt}): {meta['episodes']} episodes, {data.rewards.shape[0]} transitions, "
            f"obs {data.observations.shape[1]}, act {data.actions.shape[1]}; {nxt}; "
            f"sha256 {meta['fingerprint']['sha256'][:16]}…")


# ------------------------------------------------------------------- phase builders


# Only the representation differs between seeds in the head's data; the rest is shared.
HEAD_AXES = iql.Batch(0, None, None, 0, None)
DATA_AXES = {"vq": None, "head": HEAD_AXES, "raw": None, "proxy": (None, 0, 0)}


def chunk_fns(cfg: TrainConfig, chunks: tuple[int, ...] | None = None) -> dict[str, Callable]:
    """phase -> jitted `chunk(state[S], data, keys[S]) -> (state, metrics[S, chunk])`.

    Built from the phase configs alone (data are arguments), and cached, so a second run
    with the same phase configs in one process (a test, a resume) reuses the compiled programs.
    `chunks`: updates per call of each phase in PHASES order (default: the config's).
    """
    chunks = tuple(cfg.chunk_of(p) for p in PHASES) if chunks is None else tuple(chunks)
    return _chunk_fns(cfg.vq, cfg.head, cfg.raw, cfg.proxy, chunks)


def update_and_sampler(vq_cfg, head_cfg, raw_cfg, pc) -> dict[str, tuple[Callable, Callable]]:
    """phase -> (update(state, batch, key) -> (state, metrics), sample(key, data) -> batch):
    one seed's step of each phase, the pieces a chunk scans (benchmarks/profile_phases.py
    times them apart)."""

    def iql_update(icfg):
        return lambda s, b, k: iql.update(icfg, s, b, k)

    def iql_sample(icfg):
        return lambda k, d: ds.sample_batch(k, d, icfg.batch_size)

    return {
        "vq": (vq.make_update(vq_cfg), vq.make_sampler(vq_cfg)),
        "head": (iql_update(head_cfg), iql_sample(head_cfg)),
        "raw": (iql_update(raw_cfg), iql_sample(raw_cfg)),
        "proxy": (proxy.make_update(pc, vq_cfg), proxy.make_batch_sampler(pc)),
    }


@functools.lru_cache(maxsize=8)
def _chunk_fns(vq_cfg, head_cfg, raw_cfg, pc, chunks) -> dict[str, Callable]:
    n = dict(zip(PHASES, chunks))
    steps = update_and_sampler(vq_cfg, head_cfg, raw_cfg, pc)
    return {p: chunk_loop.vmapped_chunk(*steps[p], n[p], DATA_AXES[p]) for p in PHASES}


def phase_inits(cfg: TrainConfig, data: ds.Transitions, raw_stats: input_norm.Stats | None = None):
    """phase -> (init(keys[S], deps) -> state[S], phase_data(deps)); deps = earlier phases' states.

    Each init is one jitted program, the data it reads passed as arguments (not closed over,
    which would put a dataset into the program as a constant). Run eagerly, a vmapped init is
    some hundred single-op programs, each compiled on first use: most of a small run's start-up
    time (a tiny-preset train.py spent about half its wall time there)."""
    obs_dim, act_dim = data.observations.shape[1], data.actions.shape[1]
    batch = iql.as_batch(data)
    # the raw-state IQL's data, standardised once here (cfg.raw_input; input_norm); `raw_stats`
    # are the statistics when the caller has them (the same as stats_for computes)
    if raw_stats is None:
        raw_stats = input_norm.stats_for(cfg.raw_input, data.observations)
    raw_batch = input_norm.standardize_batch(batch, raw_stats)

    @jax.jit
    def _vq_init(keys, observations):
        params = jax.vmap(lambda k: vq.init_from_data(k, cfg.vq, observations))(keys)
        return jax.vmap(lambda p: training.create(p, vq.optimizer(cfg.vq)))(params)

    def head_data(deps):
        # in row blocks: the encoder's activations over a whole 1M-row dataset at once, per
        # seed, do not fit in memory (training.ROW_BLOCK)
        rep = training.map_rows_per_seed(lambda p, x: vq.represent(p, cfg.vq, x))
        vq_params = deps["vq"].params
        return batch._replace(observations=rep(vq_params, data.observations),
                              next_observations=rep(vq_params, data.next_observations))

    def iql_init(icfg, dim):
        init = jax.jit(lambda keys: jax.vmap(lambda k: iql.init(k, icfg, dim, act_dim))(keys))
        return lambda keys, deps: init(keys)

    @functools.partial(jax.jit, static_argnums=(1,))
    def _proxy_init(keys, sizes, episodes):
        m, k, d = sizes
        params = jax.vmap(lambda key: proxy.init(key, cfg.proxy, m, k, d, act_dim))(keys)
        stream_keys = jax.vmap(lambda key: jax.random.fold_in(key, 1))(keys)
        return jax.vmap(lambda p, key: proxy.create_state(key, p, cfg.proxy, episodes, m))(params, stream_keys)

    def proxy_data(deps):
        codes = training.map_rows_per_seed(lambda p, x: vq.encode_indices(p, cfg.vq, x))
        vq_params = deps["vq"].params
        return episodes, vq_params, codes(vq_params, data.observations)

    episodes = proxy.sequence_index(cfg.proxy, data)
    return {
        "vq": (lambda keys, deps: _vq_init(keys, data.observations), lambda deps: data.observations),
        "head": (iql_init(cfg.head, vq.head_dim(cfg.vq, obs_dim)), head_data),
        "raw": (iql_init(cfg.raw, obs_dim), lambda deps: raw_batch),
        "proxy": (lambda keys, deps: _proxy_init(keys, tuple(deps["vq"].params["codebook"].shape[-3:]), episodes),
                  proxy_data),
    }


# ------------------------------------------------------------------- run directory


CONFIG_FILE, FAILED_FILE, FINGERPRINT_KEY = "config.json", "failed.json", "dataset_fingerprint"


def read_run_config(run_dir: str | os.PathLike) -> tuple[TrainConfig, dict | None]:
    """(TrainConfig, recorded dataset fingerprint or None) of a run directory's config.json."""
    path = Path(run_dir) / CONFIG_FILE
    try:
        saved = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: not valid JSON ({e})") from e
    fp = saved.pop(FINGERPRINT_KEY, None)
    return TrainConfig.from_dict(saved), fp


def _config_diff(saved, now, prefix: str = "") -> list[str]:
    """'field (run: A, now: B)' for every leaf that differs between two config dicts."""
    out = []
    for k in sorted(set(saved) | set(now)):
        a, b = saved.get(k), now.get(k)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _config_diff(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k} (run: {a!r}, now: {b!r})")
    return out


def _check_failed(run_dir: Path) -> None:
    path = run_dir / FAILED_FILE
    if not path.exists():
        return
    try:
        why = json.loads(path.read_text()).get("error", "?")
    except (json.JSONDecodeError, AttributeError):
        why = "(failed.json unreadable)"
    raise CheckpointError(
        f"{run_dir}: this run failed ({why}); the same options and data fail the same way: fix the "
        f"input, then delete {run_dir} or choose another --out")


def _check_config(run_dir: Path, cfg: TrainConfig, resume: bool, fp: dict, log) -> TrainConfig:
    """Refuses a run directory that holds another run (or a failed one), a resume with
    another config or other data; writes config.json for a new run. Returns the config to
    train with: the recorded one when the same data were given under another path (so what
    the run writes does not depend on how the path was typed)."""
    path = run_dir / CONFIG_FILE
    if run_dir.exists() and not run_dir.is_dir():
        raise CheckpointError(f"{run_dir}: exists and is not a directory; choose another --out")
    if path.exists():
        _check_failed(run_dir)
        if not resume:
            raise CheckpointError(f"{run_dir} already holds a run (config.json); pass --resume "
                                  "to continue it, or choose another --out")
        try:
            saved = json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise CheckpointError(f"{path}: not valid JSON ({e})") from e
        saved_fp = saved.pop(FINGERPRINT_KEY, None)
        now = cfg.to_dict()
        try:  # a field added since the run was written takes its default, as read_run_config does
            full = TrainConfig.from_dict(saved).to_dict()
        except (TypeError, ValueError):
            full = saved
        diff = _config_diff({k: v for k, v in full.items() if k != "dataset"},
                            {k: v for k, v in now.items() if k != "dataset"})
        if saved_fp is None and saved.get("dataset") != now["dataset"]:
            # A run from before fingerprints: the path as typed is all there is to compare.
            diff += _config_diff({"dataset": saved.get("dataset")}, {"dataset": now["dataset"]})
        if diff:
            raise CheckpointError(f"{path}: the run was written by another config (fields differ: "
                                  f"{'; '.join(diff)}); resume with the same options or use another --out")
        if saved_fp is None:
            log(f"[data] {path} records no dataset fingerprint (an older run); recording this data's")
            atomic.write_json(path, {**saved, FINGERPRINT_KEY: fp})
        elif fingerprint.differences(saved_fp, fp):
            raise CheckpointError(
                f"{path}: the dataset is not the one this run was trained on (differs in "
                f"{', '.join(fingerprint.differences(saved_fp, fp))}): run: {fingerprint.describe(saved_fp)}; "
                f"now ({cfg.dataset}): {fingerprint.describe(fp)}; give the run's data, or use another --out")
        if saved["dataset"] != now["dataset"]:
            log(f"[data] the run recorded the dataset as {saved['dataset']!r}; {now['dataset']!r} holds "
                "the same arrays (same fingerprint), continuing")
            cfg = TrainConfig.from_dict(saved)
    elif resume:
        raise CheckpointError(f"{run_dir}: nothing to resume (no config.json)")
    else:
        run_dir.mkdir(parents=True, exist_ok=True)
        atomic.write_json(path, {**cfg.to_dict(), FINGERPRINT_KEY: fp})
    return cfg


def _check_run_dir(run_dir: Path, cfg: TrainConfig, resume: bool, fp: dict, log,
                   processes: distributed.Processes) -> TrainConfig:
    """_check_config on process 0 (it alone writes config.json), its answer shared with every
    process: the config to train with, or the same CheckpointError everywhere. Also refuses a
    resume with another process count than the one that wrote the checkpoints."""
    if processes.count == 1:
        _check_layout(run_dir, processes, resume)
        return _check_config(run_dir, cfg, resume, fp, log)
    answer = {}
    if processes.lead:
        try:
            _check_layout(run_dir, processes, resume)
            answer = {"config": _check_config(run_dir, cfg, resume, fp, log).to_dict()}
        except CheckpointError as e:
            answer = {"error": str(e)}
    answer = processes.gather(answer)[0]
    if "error" in answer:
        raise CheckpointError(answer["error"])
    run_dir.mkdir(parents=True, exist_ok=True)
    return TrainConfig.from_dict(answer["config"])


def _check_layout(run_dir: Path, processes: distributed.Processes, resume: bool) -> None:
    """On resume: the checkpoints must be this process count's (checkpoint_dir)."""
    root = Path(run_dir) / "checkpoints"
    if not resume or not root.is_dir():
        return
    counts = {int(p.name.rsplit("-", 1)[1]) for p in root.glob("process-*-of-*") if p.is_dir()}
    if any((root / p).is_dir() for p in PHASES):
        counts.add(1)
    other = sorted(counts - {processes.count})
    if other:
        raise CheckpointError(
            f"{root}: checkpoints written by {other[0]} process(es), this call has "
            f"{processes.count}; resume with --num-processes {other[0]}")


# ------------------------------------------------------------------------- the run


class TrainingDiverged(FloatingPointError):
    """A phase's metrics became non-finite; the run directory is marked failed (failed.json)."""


def _mark_failed(run_dir: Path, phase: str, chunk: int, bad: list[str], data: ds.Transitions,
                 lead: bool = True) -> None:
    """Writes failed.json (a later call on the run says why and what to do) and raises
    TrainingDiverged. The data's largest magnitudes are named: finite values too large for
    float32 arithmetic (|x| near 3e38) are the usual cause of a divergence in the first chunks."""
    big = {k: float(jnp.max(jnp.abs(getattr(data, k)))) for k in ("observations", "actions", "rewards")}
    error = (f"non-finite metrics {', '.join(bad)} in the {phase} phase at chunk {chunk}, no checkpoint "
             f"written for it; the data's largest |values|: "
             + ", ".join(f"{k} {v:.3g}" for k, v in big.items()))
    if lead:  # under jax.distributed every process sees every seed's metrics and stops here
        atomic.write_json(run_dir / FAILED_FILE, {"phase": phase, "chunk": chunk, "metrics": bad,
                                                  "max_abs": big, "error": error})
    raise TrainingDiverged(f"{run_dir}: {error}; marked the run failed ({run_dir / FAILED_FILE})")


def phases_to_train(skip: tuple[str, ...], phases: tuple[str, ...] | None) -> list[str]:
    """The phases a `train(skip=, phases=)` call trains, in order; a bad request is a ValueError."""
    if set(skip) - {"raw"}:
        raise ValueError(f"pipeline.train: only the 'raw' phase can be skipped, got skip={skip}")
    allowed = [p for p in PHASES if p not in skip]
    if phases is None:
        return allowed
    if not phases or any(p not in allowed for p in phases) or len(set(phases)) != len(phases):
        raise ValueError(f"expected distinct phases from {', '.join(allowed)}, got {','.join(phases) or 'none'}")
    return [p for p in PHASES if p in phases]


def _check_inputs(run_dir: Path, name: str, available, evaluating: bool) -> None:
    """Refuses to train `name` before the phases it reads are complete (`available`)."""
    needs = DEPENDS[name] + (("head",) if evaluating and name == "proxy" else ())
    missing = [d for d in needs if d not in available]
    if missing:
        raise CheckpointError(
            f"{run_dir}: the {name} phase needs the {' and '.join(missing)} phase complete first"
            + (" (evaluating the proxy between chunks runs ORDER, which needs the head)"
               if "head" in missing else "")
            + "; train it before, or in the same call")


class _Run:
    """What one `train` call shares between its phases: the config, data, compiled chunks,
    logs, the evaluator and `deps` (the states of the phases complete so far)."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, data: ds.Transitions, resume: bool, log,
                 chunk_eval, eval_env, processes: distributed.Processes):
        self.cfg, self.run_dir, self.data, self.resume, self.log = cfg, run_dir, data, resume, log
        # what the raw phase standardises by (None: raw inputs), for its data, evaluation and export
        self.raw_stats = input_norm.stats_for(cfg.raw_input, data.observations)
        self.chunks, self.inits = chunk_fns(cfg), phase_inits(cfg, data, self.raw_stats)
        # This process's seeds (all of them for one process); a seed's numbers depend on
        # its value alone, so which process trains it changes nothing.
        self.processes, self.ckpt = processes, checkpoints.checkpoint_dir(run_dir, processes)
        self.seeds = jnp.asarray(processes.share(cfg.seeds), jnp.uint32)
        self.metrics_log = run_log.Log(run_dir / "metrics.jsonl", writer=processes.lead)
        self.eval_log = run_log.Log(run_dir / "eval.jsonl", writer=processes.lead)
        self.chunk_eval, self.evaluator = chunk_eval, None
        if chunk_eval is not None:
            from order_jax.chunk_eval import ChunkEvaluator

            self.evaluator = ChunkEvaluator(chunk_eval, cfg, int(data.observations.shape[1]),
                                            int(data.actions.shape[1]), env=eval_env,
                                            raw_stats=self.raw_stats)
        self.deps: dict[str, Any] = {}
        self.wall: dict[str, float] = {}

    def phase_keys(self, name):
        return jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s), PHASES.index(name)))(self.seeds)

    def init_state(self, name):
        keys = jax.vmap(lambda k: jax.random.fold_in(k, 1 << 20))(self.phase_keys(name))
        return self.inits[name][0](keys, self.deps)


def _restore_if_complete(run: _Run, name: str) -> bool:
    """Restores a phase this call does not train into `run.deps` if the run directory has it
    at its total steps (and the phases it reads are in `deps`)."""
    log, run_dir = run.log, run.run_dir
    if any(d not in run.deps for d in DEPENDS[name]):
        log(f"[{name}] not trained by this call (nor are the phases it reads complete)")
        return False
    store, total = checkpoints.PhaseCheckpoints(run_dir, name, run.processes), run.cfg.phase_steps()[name]
    latest = store.latest_step()
    try:
        if latest == total:
            run.deps[name] = store.restore(latest, run.init_state(name))
            log(f"[{name}] complete in the run directory; restored")
            return True
        log(f"[{name}] not trained by this call (at step {latest or 0} of {total})")
        return False
    except CheckpointError as e:  # left as it is: only a call training the phase repairs it
        log(f"[{name}] its final checkpoint cannot be restored ({checkpoints.short_error(e.__cause__ or e)}); "
            f"a call that trains {name} falls back to an intact one")
        return False
    finally:
        store.close()


def _agree_on_step(run: _Run, store: checkpoints.PhaseCheckpoints, name: str, latest: int | None, state):
    """Under jax.distributed: every process resumes `name` at the newest step all of them
    have (a kill can leave one process a checkpoint ahead of another; the chunks run in
    lockstep, their metrics gathered). A process ahead drops its newer checkpoints and
    restores that step (the two newest are kept, so the one before is there)."""
    if run.processes.count == 1:
        return latest, state
    agreed = min(run.processes.gather(latest or 0))
    if (latest or 0) == agreed:
        return latest, state
    for step in sorted(store.all_steps(), reverse=True):
        if step > agreed:
            store.delete(step)
    run.log(f"[{name}] another process has checkpoints only up to step {agreed}: resuming there")
    if agreed == 0:
        return None, run.init_state(name)
    if agreed not in store.all_steps():
        raise CheckpointError(f"{store.folder}: no checkpoint at step {agreed}, where the other "
                              "processes resume; delete the phase's folders of every process to "
                              "train it again from its start")
    return agreed, store.restore(agreed, state)


def _gather_means(processes: distributed.Processes):
    """chunk_loop's gather under jax.distributed: every seed's chunk means (in the seeds'
    order, each process's block after the one before) and the slowest process's seconds."""
    if processes.count == 1:
        return None

    def gather(means, seconds):
        parts = processes.gather({"means": means, "seconds": seconds})
        return ({k: [x for part in parts for x in part["means"][k]] for k in means},
                max(part["seconds"] for part in parts))

    return gather


def _train_phase(run: _Run, name: str, stop_after: int | None) -> bool:
    """Trains (or resumes) phase `name` under its lock into `run.deps`; True if stopped early."""
    cfg, run_dir, log = run.cfg, run.run_dir, run.log
    _check_inputs(run_dir, name, run.deps, run.chunk_eval is not None)
    total, chunk = cfg.phase_steps()[name], cfg.chunk_of(name)
    state = run.init_state(name)
    with run_log.phase_lock(run_dir, name, checkpoints=run.ckpt):
        store, done_chunks = checkpoints.PhaseCheckpoints(run_dir, name, run.processes), 0
        if run.resume:
            latest, state = store.restore_newest_intact(state, log)
            latest, state = _agree_on_step(run, store, name, latest, state)
            if latest is not None:
                done_chunks = latest // chunk
                log(f"[{name}] resumed at step {latest}")
        run.metrics_log.keep_chunks_before(name, done_chunks)
        run.eval_log.keep_chunks_before(name, done_chunks)
        phase_data = run.inits[name][1](run.deps)

        def on_nonfinite(c, bad):
            store.close()
            _mark_failed(run_dir, name, c, bad, run.data, lead=run.processes.lead)

        def evaluate(c, step, state, n_chunks):
            if run.evaluator is not None and run.chunk_eval.due(c, n_chunks):
                erow = run.evaluator(name, c, step, state, run.deps)
                if erow is not None:
                    run.eval_log.append(erow)
                    log(run.evaluator.describe(erow))

        t0 = time.time()
        state, stopped = chunk_loop.run_chunks(
            name, run.chunks[name], state, phase_data, run.phase_keys(name), total=total, chunk=chunk,
            n_seeds=len(cfg.seeds), start=done_chunks, rows=run.metrics_log, log=log,
            on_nonfinite=on_nonfinite, checkpoints=store, checkpoint_every=cfg.checkpoint_every,
            after_chunk=evaluate, stop_after=stop_after, gather=_gather_means(run.processes))
        if stopped:
            return True
        store.close()
    run.wall[name] = time.time() - t0
    run.deps[name] = state
    return False


def _summary(run: _Run, path: str, scale: float, meta: dict, skip, t_start: float) -> dict:
    """summary.json's content (without "policies"), read from the logs of every process."""
    cfg, data = run.cfg, run.data
    rows, eval_rows = run.metrics_log.rows(), run.eval_log.rows()
    return {
        "run_dir": str(run.run_dir), "dataset": path, "env": cfg.env, "seeds": list(cfg.seeds),
        "reward_scale": scale, "wall_seconds": {**run.wall, "total": time.time() - t_start},
        # Summed over the log: every process and resume that trained the phase.
        "chunk_seconds": {p: round(sum(r["seconds"] for r in rows if r["phase"] == p), 3)
                          for p in PHASES if p not in skip},
        "final_metrics": {p: r["metrics"] for p in PHASES for r in rows if r["phase"] == p},
        "skipped_phases": sorted(skip),
        "last_chunk_eval": {r["phase"]: r for r in eval_rows},
        "dataset_metadata": {k: v for k, v in meta.items() if k in ("env", "level", "behaviour", "physics")},
        "dataset_fingerprint": meta["fingerprint"],
        "dataset_read": {"format": meta["format"]["name"], "episodes": meta["episodes"],
                         "transitions": int(data.rewards.shape[0]),
                         "next_observations_derived": bool(meta.get("next_observations_derived", False)),
                         "rows_dropped": int(meta.get("rows_dropped", 0))},
    }


def train(cfg: TrainConfig, run_dir: str | os.PathLike, resume: bool = False,
          log: Callable[[str], None] = print, stop_after: tuple[str, int] | None = None,
          skip: tuple[str, ...] = (), phases: tuple[str, ...] | None = None,
          chunk_eval=None, eval_env=None, processes: distributed.Processes | None = None) -> dict:
    """Runs (or resumes) the phases; returns the summary. `stop_after=(phase, chunk)` stops
    the program right after that chunk's checkpoint decision (used to test resume).
    `chunk_eval`: a `chunk_eval.ChunkEvalConfig` to evaluate between chunks (eval.jsonl);
    `eval_env` replaces the MJX env it builds (tests).
    `skip=("raw",)` leaves out the raw-state IQL (and its iql_* policies): a codebook-size sweep
    needs only ORDER, and the raw phase does not depend on the codebook.
    `phases`: train only these now. The others are restored from the run directory if they are
    complete there, and otherwise left for a later call. They are looked at again after this
    call's own training (another process may have finished one meanwhile); summary.json is
    written by the call that then finds every phase complete (the summary then has no
    `pending`), so of two calls side by side the one that ends last writes it. Every call
    writes the policies whose phases are complete (`save_policies`; summary["policies"]).
    Two processes may train different phases of one run at once (see order_jax.run_log).
    `processes` (default: one process): under jax.distributed, this process's place in the
    job (`distributed.current()`); it trains its block of the seeds, checkpoints them in its
    own folder (`checkpoint_dir`) and writes their policies; the chunks' metrics are gathered
    and process 0 writes config.json, the logs and summary.json; every process calls this
    with the same arguments and returns once all have written their policies."""
    run_dir = Path(run_dir)
    processes = processes or distributed.Processes()
    todo = phases_to_train(skip, phases)
    if processes.count > 1 and chunk_eval is not None:
        raise ValueError("evaluation between chunks runs in one process only (leave out --eval-every, "
                         "or evaluate the run afterwards with eval.py)")
    processes.share(cfg.seeds)   # every process needs a seed: a ValueError before anything is written
    if not resume:  # a new run has only what this call trains: refuse before writing anything
        for i, name in enumerate(todo):
            _check_inputs(run_dir, name, todo[:i], chunk_eval is not None)
    t_start = time.time()
    # Data are validated before anything is written, so a bad dataset leaves no run behind.
    data, meta, scale, path = load_data(cfg)
    log(describe_read(path, data, meta) + f"; reward scale {scale:.4g}")
    cfg = _check_run_dir(run_dir, cfg, resume, meta["fingerprint"], log, processes)
    run = _Run(cfg, run_dir, data, resume, log, chunk_eval, eval_env, processes)
    trained = [p for p in PHASES if p in todo]
    pending: list[str] = []
    for name in PHASES:
        if name in skip:
            continue
        if name not in todo:
            if not _restore_if_complete(run, name):
                pending.append(name)
            continue
        k = trained.index(name) + 1
        log(f"[train] phase {name} ({k} of {len(trained)} this call): {cfg.phase_steps()[name]} updates "
            f"in chunks of {cfg.chunk_of(name)}; {time.time() - t_start:.0f} s since the start")
        if _train_phase(run, name, stop_after[1] if stop_after and stop_after[0] == name else None):
            return {"stopped": stop_after}
    if pending:
        # Another process may have finished a pending phase while this one trained (with
        # `--phases`, the call training the longest phase ends last and must write the results).
        log("[train] looking again at the phases not trained by this call")
        pending = [name for name in pending if not _restore_if_complete(run, name)]
    if processes.count > 1:  # one answer for every process (all must gather): pending anywhere is pending
        pending = [p for p in PHASES if any(p in part for part in processes.gather(pending))]
    summary = _summary(run, path, scale, meta, skip, t_start)
    # Written as soon as their phases are complete, so the raw-state baselines can be evaluated
    # while the proxy still trains (a complete phase never changes: a rewrite writes the same bytes).
    summary["policies"] = save_policies(cfg, run_dir, run.deps, obs_dim=int(data.observations.shape[1]),
                                        act_dim=int(data.actions.shape[1]), processes=processes,
                                        raw_stats=run.raw_stats)
    processes.barrier("order_jax.pipeline.policies")   # every seed's policies are on disk
    if pending:
        return {**summary, "pending": pending}
    if processes.lead:
        atomic.write_json(run_dir / "summary.json", summary)
    return summary


def save_policies(cfg: TrainConfig, run_dir: Path, deps: dict, obs_dim: int, act_dim: int,
                  processes: distributed.Processes | None = None,
                  raw_stats: input_norm.Stats | None = None) -> list[str]:
    """Writes, per training seed, the policies for eval.py whose phases are in `deps`: oracle /
    order (vq, head and proxy) and iql_fz / iql_fa / iql_oracle (raw). Returns their names.
    `processes`: under jax.distributed `deps` hold this process's block of the seeds, and it
    writes only their folders (the folders a one-process run writes, the same bytes).
    `raw_stats`: what the raw phase standardised its inputs by (input_norm.stats_for), folded
    into the raw actor's first layer, so the iql_* policies read raw observations."""
    from order_jax import policy_io

    d = cfg.to_dict()
    common = {"env": cfg.env, "obs_dim": obs_dim, "act_dim": act_dim, "dataset": cfg.dataset}
    exports = []
    if all(p in deps for p in ("vq", "head", "proxy")):
        order_params = {"vq": deps["vq"].params, "proxy": deps["proxy"].params,
                        "actor": deps["head"].actor.params}
        order_spec = {**common, "configs": {"vq": d["vq"], "proxy": d["proxy"], "iql": d["head"]}}
        exports += [policy_io.Export("oracle", "order", order_params, {**order_spec, "full_state": True}),
                    policy_io.Export("order", "order", order_params, order_spec)]
    if "raw" in deps:
        raw_spec = {**common, "configs": {"iql": d["raw"]}}
        raw_actor = input_norm.fold_into_first_layer(deps["raw"].actor.params, raw_stats)
        exports += [policy_io.Export(name, "raw", raw_actor, {**raw_spec, "fill": fill})
                    for name, fill in (("iql_fz", "zero"), ("iql_fa", "last"), ("iql_oracle", "none"))]
    return policy_io.export_per_seed(run_dir, cfg.seeds, exports, processes)

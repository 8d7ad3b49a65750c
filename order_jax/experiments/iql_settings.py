"""Raw-state IQL on the full state at several (expectile, inverse temperature) settings at once:
learning curves and the learned value, for choosing an environment's IQL settings.

    python -m order_jax.experiments.iql_settings --env maze2d-umaze --dataset FILE \\
        --settings 0.7:3,0.9:10 --seeds 0,1 --steps 40000 --chunk 5000 --episodes 50 \\
        --out DIR --json OUT.json [--preset quick] [--scale-rewards on|off]

Every (setting, seed) pair is one member of a single vmapped program: the expectile and β
enter `iql.update` as traced values, so all members train in one scan (on a CPU the update's
small kernels are overhead-bound and vmapping amortises that). A seed's members share their
initial parameters and batches across settings (keys from the seed alone), so a difference
between settings is not initialisation noise. The rest is the preset's raw-state IQL with
the env's defaults (config.preset), on the inputs the pipeline's raw phase reads (`--raw-input`:
unscaled by default, or standardised as order_jax.input_norm does). After every chunk each member's deterministic policy runs
`--episodes` full-state episodes from the same start states (chunk_eval's episode keys, seed
`--eval-seed`), scored by envs.normalized_score.

For a maze2d env the JSON also holds each member's V at rest (velocity 0) at every free cell
beside the cell's BFS distance to the goal: a value that has propagated falls with distance.
Resumable: DIR/state.msgpack (the state after the chunks done) and DIR/curve.json, written
atomically after every chunk (so is the result JSON, with `complete` false until the last
chunk); a call with other options starts over.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from order_jax import atomic, config, input_norm, iql, maze, pipeline, revision
from order_jax.chunk_eval import ChunkEvalConfig, ChunkEvaluator
from order_jax.data import dataset as ds


def parse_settings(text: str) -> list[tuple[float, float]]:
    """'0.7:3,0.9:10' -> [(0.7, 3.0), (0.9, 10.0)]; ValueError naming the bad item."""
    out = []
    for item in text.split(","):
        parts = item.split(":")
        try:
            e, b = (float(p) for p in parts)
        except ValueError:
            raise ValueError(f"--settings: expected expectile:beta items, got {item!r}") from None
        if not 0.0 < e < 1.0 or not b > 0.0:
            raise ValueError(f"--settings: expectile must lie in (0, 1) and beta be > 0, got {item!r}")
        out.append((e, b))
    return out


def make_chunk(cfg: iql.IQLConfig, batch: iql.Batch, n: int):
    """jit(state[N], expectile[N], beta[N], keys[N]) -> (state, metrics[N, n]): n updates of
    every member, its expectile and β traced."""

    def member(state, e, b, key):
        c = dataclasses.replace(cfg, expectile=e, beta=b)

        def body(s, k):
            k_batch, k_update = jax.random.split(k)
            return iql.update(c, s, ds.sample_batch(k_batch, batch, c.batch_size), k_update)

        return jax.lax.scan(body, state, jax.random.split(key, n))

    return jax.jit(jax.vmap(member))


def value_at_rest(cfg: iql.IQLConfig, value_params, env_name: str) -> dict:
    """V(cell, velocity 0) of every member at every free cell, with each cell's BFS distance
    to the goal (maze2d only)."""
    from order_jax.data import maze_planner
    from order_jax.nets import ValueNet

    layout = maze.parse_layout(maze.env_name_parts(env_name)[0])
    cells = layout.free
    dist = maze_planner.bfs_distances(layout, layout.goal)
    x = jnp.asarray(np.concatenate([cells, np.zeros_like(cells)], 1), jnp.float32)
    v = jax.vmap(lambda p: ValueNet(tuple(cfg.hidden), layer_norm=cfg.layer_norm).apply(p, x))(value_params)
    return {"cells": cells.tolist(), "distance": [int(dist[w, h]) for w, h in cells],
            "v": np.asarray(v, np.float64).round(3).tolist()}


def study_config(base: iql.IQLConfig, steps: int, *, hidden=None, actor_lr=None,
                 layer_norm=None) -> iql.IQLConfig:
    """The members' IQL config: `base` with `steps` (the actor's cosine schedule runs over the
    study's length) and each option given (None keeps the base's value)."""
    over = {"hidden": hidden, "actor_lr": actor_lr, "layer_norm": layer_norm}
    return dataclasses.replace(base, steps=steps, **{k: v for k, v in over.items() if v is not None})


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m order_jax.experiments.iql_settings",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--env", required=True)
    p.add_argument("--dataset", required=True)
    p.add_argument("--preset", default="quick", choices=config.PRESETS)
    p.add_argument("--settings", required=True, help="expectile:beta,... e.g. 0.7:3,0.9:10")
    p.add_argument("--seeds", default="0,1")
    p.add_argument("--steps", type=int, required=True, help="updates per member")
    p.add_argument("--chunk", type=int, default=5000, help="updates between evaluations")
    p.add_argument("--episodes", type=int, default=50, help="evaluation episodes per member")
    p.add_argument("--eval-seed", type=int, default=0)
    p.add_argument("--hidden", default=None,
                   help="IQL hidden widths, e.g. 64,64 (default: the preset's); a narrower net "
                        "learns V at the same pace per update (the target's Polyak lag sets it) "
                        "for a fraction of the compute")
    p.add_argument("--scale-rewards", choices=("on", "off"), default=None,
                   help="default: the env's (config.ENV_DEFAULTS)")
    p.add_argument("--layer-norm", choices=("on", "off"), default=None,
                   help="LayerNorm on the first hidden layer of IQL's networks (IQLConfig.layer_norm; default: the preset's)")
    p.add_argument("--actor-lr", type=float, default=None,
                   help="the actor's peak learning rate (IQLConfig.actor_lr; default: the preset's)")
    p.add_argument("--raw-input", choices=input_norm.RAW_INPUTS, default=None,
                   help="raw: unscaled states; standardized: scaled by the data's mean / std "
                        "(TrainConfig.raw_input; default: the preset's, raw)")
    p.add_argument("--out", required=True, help="folder for the resumable state")
    p.add_argument("--json", required=True, help="result file (written atomically at the end)")
    a = p.parse_args(argv)
    try:
        settings = parse_settings(a.settings)
        seeds = [int(s) for s in a.seeds.split(",")]
    except ValueError as e:
        p.error(str(e))
    try:
        hidden = None if a.hidden is None else tuple(int(h) for h in a.hidden.split(","))
    except ValueError:
        p.error(f"--hidden: expected a comma list of widths, got {a.hidden!r}")
    if a.steps < 1 or a.chunk < 1 or a.steps % a.chunk:
        p.error(f"--steps ({a.steps}) must be a positive multiple of --chunk ({a.chunk})")
    if a.episodes < 2:
        p.error(f"--episodes must be >= 2, got {a.episodes}")
    if a.actor_lr is not None and not a.actor_lr > 0:
        p.error(f"--actor-lr must be > 0, got {a.actor_lr}")
    rev = revision.git_revision()
    kw = {} if a.scale_rewards is None else {"scale_rewards": a.scale_rewards == "on"}
    if a.raw_input is not None:
        kw["raw_input"] = a.raw_input
    cfg = config.preset(a.preset, env=a.env, dataset=a.dataset, seeds=(0,), **kw)
    raw = study_config(cfg.raw, a.steps, hidden=hidden, actor_lr=a.actor_lr,
                       layer_norm=None if a.layer_norm is None else a.layer_norm == "on")
    cfg = dataclasses.replace(cfg, raw=raw)
    data, meta, scale, path = pipeline.load_data(cfg)
    # as the pipeline's raw phase: with --raw-input standardized, trained on standardised states
    # and evaluated with the map folded into the actor (stats None: the data as they are)
    stats = input_norm.stats_for(cfg.raw_input, data.observations)
    data = input_norm.standardize_batch(data, stats)
    members = [(e, b, s) for e, b in settings for s in seeds]
    ident = {"env": a.env, "dataset": meta["fingerprint"]["sha256"], "raw": dataclasses.asdict(raw),
             "raw_input": cfg.raw_input,
             "scale": scale, "members": members, "chunk": a.chunk, "episodes": a.episodes,
             "eval_seed": a.eval_seed}
    obs_dim, act_dim = data.observations.shape[1], data.actions.shape[1]
    keys = jnp.stack([jax.random.PRNGKey(s) for _, _, s in members])
    state = jax.vmap(lambda k: iql.init(jax.random.fold_in(k, 1), raw, obs_dim, act_dim))(keys)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    done, curve = 0, []
    if (out / "curve.json").exists() and (out / "state.msgpack").exists():
        saved = json.loads((out / "curve.json").read_text())
        if saved.get("ident") == json.loads(json.dumps(ident)):
            state = serialization.from_bytes(state, (out / "state.msgpack").read_bytes())
            done, curve = saved["done"], saved["curve"]
            print(f"[settings] resumed after {done} updates", flush=True)
    chunk = make_chunk(raw, iql.as_batch(data), a.chunk)
    evaluator = ChunkEvaluator(ChunkEvalConfig(episodes=a.episodes, seed=a.eval_seed), cfg,
                               obs_dim, act_dim, raw_stats=stats)
    E = jnp.asarray([m[0] for m in members], jnp.float32)
    B = jnp.asarray([m[1] for m in members], jnp.float32)
    t_start = time.time()

    def write_result():
        result = {
            "command": revision.command_line("python -m order_jax.experiments.iql_settings", argv or sys.argv[1:]),
            # "default" as given: the resolved path of the embedded file is this machine's
            "git_revision": rev, "env": a.env, "dataset": "default" if a.dataset == "default" else path,
            "dataset_sha256": meta["fingerprint"]["sha256"], "preset": a.preset,
            "reward_scale": scale, "raw_iql": dataclasses.asdict(raw), "raw_input": cfg.raw_input,
            "members": [{"expectile": e, "beta": b, "seed": s} for e, b, s in members],
            "episodes_per_member": a.episodes, "eval_seed": a.eval_seed,
            "updates_done": done, "complete": done == a.steps, "curve": curve,
            "wall_s_this_call": round(time.time() - t_start, 1),
            "loadavg": open("/proc/loadavg").read().split()[:3],
        }
        if maze.is_maze(a.env):
            value = input_norm.fold_into_first_layer(state.value.params, stats)
            result["value_at_rest"] = value_at_rest(raw, value, a.env)
        atomic.write_json(a.json, result, indent=1)

    while done < a.steps:
        t0 = time.time()
        # chunk c runs with fold_in(seed key, c): a resumed call repeats the uninterrupted one
        state, metrics = chunk(state, E, B, jax.vmap(lambda k: jax.random.fold_in(k, done // a.chunk))(keys))
        jax.block_until_ready(metrics)
        train_s = time.time() - t0
        done += a.chunk
        row = evaluator("raw", done // a.chunk - 1, done, state, {})
        curve.append({"step": done, "score": [round(x, 2) for x in row["score"]],
                      "v_mean": np.asarray(metrics["iql/v"]).mean(1).round(3).tolist(),
                      "train_s": round(train_s, 1), "eval_s": row["seconds"]})
        print(f"[settings] step {done}/{a.steps}: score per member "
              f"{[round(x, 1) for x in row['score']]} ({train_s:.0f} s training)", flush=True)
        atomic.write_bytes(out / "state.msgpack", serialization.to_bytes(jax.device_get(state)))
        atomic.write_json(out / "curve.json", {"ident": ident, "done": done, "curve": curve})
        # the result so far after every chunk (`complete` says whether every update ran)
        write_result()
    for (e, b) in settings:
        idx = [i for i, m in enumerate(members) if m[:2] == (e, b)]
        last = np.asarray(curve[-1]["score"])[idx]
        se = last.std(ddof=1) / math.sqrt(len(idx)) if len(idx) > 1 else float("nan")
        print(f"[settings] expectile {e:g}, beta {b:g}: {last.mean():.1f} ± {se:.1f} at {done} updates", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

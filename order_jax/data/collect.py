"""The `collect` command: D4RL-style behaviour datasets recorded in MJX, and its CLI.

CLI (python -m order_jax.data.collect ...):
  --env E --level L --out FILE [--transitions N] [--policies [DIR] | --run-dir DIR] [--minari D]
                                record a level (random, medium, medium-replay, medium-expert,
                                expert; D4RL's sizes by default) from policy files or a run.
  train --env E --run-dir DIR [--trainer sac|ppo] [--steps N]   a resumable behaviour run
                                (SAC: order_jax.data.sac).
  score --env E --level medium|expert [--episodes N] [--max-steps N]
                                the shipped policy's normalised score (last line:
                                `normalised score X ± Y (return R over N episodes)`).
  stats FILE... [--json OUT]    datasets' statistics.

The command, its level recipes and the policy sources behind them; training behaviour
policies is order_jax.data.ppo (PPO) and order_jax.data.sac (SAC), recording and episode
statistics order_jax.data.recording (whose names used here are importable from this module too).

  choose_checkpoints(ckpts, level, ...)     which policies make a level (medium / best / replay).
  ppo_run_settings(run_dir)                 the PPO settings a run's config.json records.
  collect(env, level, transitions, out, ...)  the whole thing; used by the CLI (policies
                                            from files (behaviour.py), a SAC run or a PPO run).
  dataset_stats(path)                       a dataset file's statistics (the `stats` command).

Design notes:
  * The CLI asks XLA for 2 host devices (before jax initialises its backend): PPO pmaps over
    them, recording shards its env batch over them with `jax.shard_map`. Each env carries its
    own key, so the recorded data do not depend on the number of devices.
  * brax PPO does not expose its rollouts, so a PPO run's `medium-replay` is made by re-recording every
    checkpoint from the start of training up to the medium one, an equal share each (the
    checkpoints are equally spaced in env steps, so each stage of training gets the share of
    data its replay buffer would have held).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import sys
import time
from typing import Any, Callable, Sequence

import numpy as np

from order_jax import atomic, xla_flags
from order_jax.data.ppo import (COLLECT_VERSION, PPOSettings, default_ppo_settings, list_checkpoints,
                                load_params, make_policy, save_policy, train_behaviour)
from order_jax.data.recording import episode_returns, random_policy, record
from order_jax.revision import command_line, git_revision
from order_jax.data.recording import make_evaluator  # noqa: F401  (re-exported)

LEVELS = ("random", "medium", "medium-replay", "medium-expert", "expert")
_CKPT_RE = re.compile(r"step_(\d{10})\.msgpack$")

# ---------------------------------------------------------------------------------------------
# choosing policies for a level


def choose_checkpoints(ckpts: Sequence[dict], level: str, medium_fraction: float = 1 / 3,
                       medium_return: float | None = None, medium_step: int | None = None):
    """{'medium': ckpt, 'best': ckpt, 'replay': [ckpts from step 0 to medium]}.

    medium: the checkpoint whose eval return is closest to `medium_return` if given, else to
    medium_fraction * best eval return (earliest wins ties), or exactly `medium_step`.
    """
    if not ckpts:
        raise ValueError("no behaviour checkpoints to choose from")
    best = max(ckpts, key=lambda c: c["eval_return"])
    if medium_step is not None:
        match = [c for c in ckpts if c["step"] == medium_step]
        if not match:
            raise ValueError(f"no checkpoint at step {medium_step}; have "
                             f"{[c['step'] for c in ckpts]}")
        medium = match[0]
    else:
        target = medium_return if medium_return is not None else \
            medium_fraction * best["eval_return"]
        upto_best = [c for c in ckpts if c["step"] <= best["step"]]
        medium = min(upto_best, key=lambda c: (abs(c["eval_return"] - target), c["step"]))
    replay = [c for c in ckpts if c["step"] <= medium["step"]]
    return {"medium": medium, "best": best, "replay": replay}


# ---------------------------------------------------------------------------------------------
# the whole collection


def _versions() -> dict:
    import importlib.metadata as md

    out = {}
    for p in ("order-jax", "jax", "brax", "mujoco", "mujoco-mjx", "flax"):
        try:
            out[p] = md.version(p)
        except md.PackageNotFoundError:
            out[p] = None
    return out


def default_run_dir(env: str, seed: int) -> str:
    root = os.environ.get("ORDER_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache",
                                                           "order_jax"))
    return os.path.join(root, "behaviour", f"{env}-ppo-seed{seed}")


#: D4RL's sizes (transitions) per level; medium-replay of a SAC run is its whole replay up to
#: the medium checkpoint (None).
D4RL_SIZES = {"random": 1_000_000, "medium": 1_000_000, "expert": 1_000_000,
              "medium-expert": 2_000_000, "medium-replay": None}


def run_trainer(run_dir: str) -> str:
    """'sac' or 'ppo' (the first runs' config.json has no trainer field) of a run directory."""
    cpath = os.path.join(run_dir, "config.json")
    if not os.path.exists(cpath):
        return "ppo"
    with open(cpath) as f:
        return json.load(f).get("trainer", "ppo")


def ppo_run_settings(run_dir: str) -> PPOSettings | None:
    """The PPO settings a run directory's config.json records (None if it has none)."""
    cpath = os.path.join(run_dir, "config.json")
    if not os.path.exists(cpath):
        return None
    try:
        with open(cpath) as f:
            return PPOSettings.from_dict(json.load(f)["ppo"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{cpath}: no readable 'ppo' settings ({e})") from e


def _level_policies(level: str, medium: dict, best: dict, replay: Sequence[dict]):
    """The checkpoints a level records, in order."""
    return {"medium": [medium], "expert": [best], "medium-expert": [medium, best],
            "medium-replay": list(replay)}[level]


def _split(level: str, transitions: int, k: int) -> list[int]:
    """Transitions per policy: medium-expert half and half, replay equal shares."""
    if level == "medium-expert":
        return [transitions // 2, transitions - transitions // 2]
    return [transitions // k + (1 if i < transitions % k else 0) for i in range(k)]


def _policy_source(env: str, level: str, *, run_dir, policies, seed, settings, no_train,
                   medium_fraction, medium_return, medium_step, log) -> dict:
    """Where a level's behaviour comes from: a folder of shipped policies, a SAC run, or a
    PPO run (trained/resumed here unless no_train). Returns {act, use: [{step, eval_return,
    params, role}], cache_key, collection, run_dir, trainer, settings}."""
    from order_jax.envs import get_spec

    spec = get_spec(env)
    if policies is not None:
        from order_jax.data import behaviour

        if level == "medium-replay":
            raise ValueError("--level medium-replay needs --run-dir (the training run's "
                             "replay data), not --policies")
        roles = {"medium": ["medium"], "expert": ["expert"],
                 "medium-expert": ["medium", "expert"]}[level]
        loaded = [behaviour.load_behaviour(env, r, policies) for r in roles]
        kinds = {p.info.get("trainer", "ppo") for p in loaded}
        if len(kinds) != 1 or len({json.dumps(p.info.get(next(iter(kinds))), sort_keys=True)
                                   for p in loaded}) != 1:
            raise ValueError(f"{policies}: the {' and '.join(roles)} policies of {env} come "
                             "from different trainers/settings; record them separately")
        trainer = kinds.pop()
        use = [{"role": r, "step": p.info["step"], "params": p.params,
                "eval_return": p.info.get("eval_return", p.info.get("ppo_eval_return"))}
               for r, p in zip(roles, loaded)]
        hidden = tuple(loaded[0].info[trainer]["hidden"])
        return {"act": loaded[0].act, "use": use, "cache_key": (trainer, hidden, "file"),
                "trainer": trainer, "run_dir": None, "settings": loaded[0].info[trainer],
                "collection": {"policies": {r: {k: p.info.get(k) for k in
                                                ("step", "seed", "trainer")}
                                            for r, p in zip(roles, loaded)},
                               "policy_dir": os.path.abspath(policies)}}
    run_dir = run_dir or default_run_dir(env, seed)
    trainer = run_trainer(run_dir)
    if trainer == "sac":
        from order_jax.data import sac

        with open(os.path.join(run_dir, "config.json")) as f:
            cfg = json.load(f)
        s = sac.SACSettings.from_dict(cfg["sac"])
        # datasets are recorded (and policies scored) under the spec's physics: a run trained
        # under other solver options would hand its policy a simulator it never trained in
        if cfg.get("physics", spec.physics.as_dict()) != spec.physics.as_dict():
            raise ValueError(f"{os.path.join(run_dir, 'config.json')}: physics "
                             f"{cfg['physics']}, but {env}'s spec records under "
                             f"{spec.physics.as_dict()}; use a run trained under the spec's "
                             "physics")
        ckpts = list_checkpoints(run_dir)
        if not ckpts:
            raise ValueError(f"{run_dir}: no checkpoints to use (train with `collect train`)")
        load = lambda c: sac.load_actor(c["path"], spec.obs_dim, spec.act_dim, s)  # noqa: E731
        act, cache_key, settings_d = sac.make_act(s, spec.act_dim), ("sac", s.hidden), \
            s.as_dict()
        wall = ckpts[-1]["wall_s"]
        finished = os.path.exists(os.path.join(run_dir, "DONE"))
    else:
        # a PPO run's checkpoints were trained under its config.json's settings (e.g. `collect
        # train --ppo-evals 101 --steps 10000000`): record and export under those, not the
        # defaults, so the datasets' and policy files' settings say how the policy was trained
        run_settings = ppo_run_settings(run_dir)
        if settings is None:
            settings = run_settings or default_ppo_settings(env)
        elif no_train and run_settings is not None and settings != run_settings:
            raise ValueError(f"{os.path.join(run_dir, 'config.json')}: ppo settings "
                             f"{run_settings.as_dict()} differ from the options' "
                             f"{settings.as_dict()}; leave --ppo-steps out with --no-train")
        if no_train:
            ckpts = list_checkpoints(run_dir)
            if not ckpts:
                raise ValueError(f"{run_dir}: no checkpoints to use (--no-train)")
        else:
            ckpts = train_behaviour(env, run_dir, settings, seed, log)
        load = lambda c: load_params(c["path"], env, settings)[:2]  # noqa: E731  no value net
        act, settings_d = make_policy(env, settings), settings.as_dict()
        cache_key = ("ppo", settings.hidden, settings.normalize_observations)
        wall = ckpts[-1]["wall_s"] if ckpts else None
        finished = os.path.exists(os.path.join(run_dir, "DONE"))
    chosen = choose_checkpoints(ckpts, level if level != "expert" else "medium",
                                medium_fraction, medium_return, medium_step)
    roles = {"medium": ["medium"], "expert": ["expert"], "medium-expert": ["medium", "expert"],
             "medium-replay": ["replay"] * len(chosen["replay"])}[level]
    use = [{"role": r, "step": c["step"], "eval_return": c["eval_return"], "params": load(c)}
           for r, c in zip(roles, _level_policies(level, chosen["medium"], chosen["best"],
                                                  chosen["replay"]))]
    collection = {
        # as given, like the recorded command: a dataset file carries no path of the machine
        # that made it unless its user typed one
        "behaviour_run_dir": run_dir, "trainer": trainer, trainer: settings_d,
        "best_checkpoint": {k: chosen["best"][k] for k in ("step", "eval_return")},
        "medium_checkpoint": {k: chosen["medium"][k] for k in ("step", "eval_return")},
        "medium_rule": (f"step {medium_step}" if medium_step is not None else
                        f"eval return closest to {medium_return}" if medium_return
                        is not None else f"eval return closest to {medium_fraction:.4g} x "
                                         "best eval return"),
        "train_wall_s": wall, "run_finished": finished, "run_last_step": ckpts[-1]["step"],
    }
    return {"act": act, "use": use, "cache_key": cache_key, "collection": collection,
            "trainer": trainer, "run_dir": run_dir, "settings": settings_d,
            "chosen": chosen}


def _export(env: str, src: dict, folder: str, seed: int, log) -> None:
    """Writes the medium and best checkpoints of a run as `<env>-medium` / `<env>-expert`."""
    from order_jax.data import behaviour, sac
    from order_jax.envs import get_spec

    spec = get_spec(env)
    trainer, settings_d = src["trainer"], src["settings"]
    # the training run's own seed (its config.json), not this call's recording seed
    try:
        with open(os.path.join(src["run_dir"], "config.json")) as f:
            seed = int(json.load(f).get("seed", seed))
    except (OSError, ValueError, TypeError):
        pass
    for role, c in (("medium", src["chosen"]["medium"]), ("expert", src["chosen"]["best"])):
        p = os.path.join(folder, f"{env}-{role}.msgpack")
        info = {"env": env, "role": role, "trainer": trainer, trainer: settings_d,
                "physics": spec.physics.as_dict(), "seed": seed, "step": c["step"],
                "eval_return": c["eval_return"],
                "eval_episodes": (settings_d.get("eval_episodes") if trainer == "sac"
                                  else settings_d.get("num_eval_envs"))}
        if trainer == "sac":
            s = sac.SACSettings.from_dict(settings_d)
            behaviour.export_sac_policy(p, sac.load_actor(c["path"], spec.obs_dim,
                                                          spec.act_dim, s), info)
        else:
            info["ppo_eval_return"] = c["eval_return"]
            save_policy(p, load_params(c["path"], env, PPOSettings.from_dict(settings_d)), info)
        log(f"[collect] exported {p} ({os.path.getsize(p) / 1e6:.2f} MB)")


def collect(env: str, level: str, transitions: int | None, out: str, *,
            run_dir: str | None = None, policies: str | None = None,
            seed: int = 0, num_envs: int = 64, settings: PPOSettings | None = None,
            medium_fraction: float = 1 / 3, medium_return: float | None = None,
            medium_step: int | None = None, export_policies: str | None = None,
            no_train: bool = False, command: str | None = None, minari: str | None = None,
            log: Callable[[str], None] = print) -> dict:
    """Records a level's dataset and writes `out` (and, with `minari`, the same data as a
    Minari dataset folder there). The behaviour comes from `policies` (a
    folder of `<env>-medium` / `<env>-expert` policy files, e.g. the shipped ones), or from
    the run in `run_dir`: a SAC run (`collect train`) as it stands, or a PPO run trained /
    resumed first unless no_train. transitions None: D4RL's size (D4RL_SIZES).
    Returns the metadata written."""
    import jax

    from order_jax.data.formats import write_dataset
    from order_jax.envs import get_spec, normalized_score

    spec = get_spec(env)
    if level not in LEVELS:
        raise ValueError(f"unknown level {level!r}; expected one of {', '.join(LEVELS)}")
    if run_dir is not None and policies is not None:
        raise ValueError("give --run-dir or --policies, not both")
    if transitions is None and level != "medium-replay":
        transitions = D4RL_SIZES[level]
    if transitions is not None and transitions < 2:
        raise ValueError(f"--transitions must be >= 2, got {transitions}")
    t_start = time.time()
    env_obj = None  # loaded by record() unless a compiled recorder is cached
    key = jax.random.PRNGKey(seed)
    meta: dict[str, Any] = {
        "env": env, "level": level, "physics": spec.physics.as_dict(),
        "episode_length": spec.episode_length, "obs_dim": spec.obs_dim,
        "act_dim": spec.act_dim, "factor_names": list(spec.factor_names),
        "d4rl_ref": {"random": spec.d4rl_random, "expert": spec.d4rl_expert},
        "version": {"collect": COLLECT_VERSION, **_versions()},
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": command,
    }
    collection = {"seed": seed, "num_envs": num_envs, "devices": jax.device_count(),
                  "stochastic_policy": level != "random",
                  "stream_end": "last transition of each parallel env stream marked "
                                "timeouts=1 (truncated by the end of recording)"}
    if level == "random":
        arrays, stats = record(env, random_policy(env), [None], transitions, key, num_envs,
                               env_obj, log, cache_key="random")
        parts = [{"policy": "uniform random actions in [-1, 1]", **stats[0]}]
    else:
        src = _policy_source(env, level, run_dir=run_dir, policies=policies, seed=seed,
                             settings=settings, no_train=no_train,
                             medium_fraction=medium_fraction, medium_return=medium_return,
                             medium_step=medium_step, log=log)
        use = src["use"]
        if level == "medium-replay" and src["trainer"] == "sac":
            from order_jax.data import sac

            if transitions is not None:
                raise ValueError("--transitions: a SAC run's medium-replay is its whole replay "
                                 "up to the medium checkpoint; leave --transitions out")
            upto = src["chosen"]["medium"]["step"]
            arrays = sac.read_replay(src["run_dir"], upto)
            arrays["terminals"] = arrays["terminals"].astype(bool)
            arrays["timeouts"] = arrays["timeouts"].astype(bool)
            if not arrays["terminals"][-1]:
                arrays["timeouts"][-1] = True  # the episode running at the medium checkpoint
            parts = [{"replay_steps": [0, upto], "n": int(upto)}]
            collection["replay_note"] = ("the SAC run's own replay data (MJX transitions) from "
                                         f"env step 0 to the medium checkpoint ({upto})")
        else:
            if transitions is None:
                raise ValueError("--transitions is needed for a PPO run's medium-replay "
                                 "(re-recorded checkpoints)")
            ns = _split(level, transitions, len(use))
            # equal n per policy keeps one compiled recorder; record max(ns) and trim
            arr_all, _ = record(env, src["act"], [u["params"] for u in use], max(ns), key,
                                num_envs, env_obj, log, cache_key=src["cache_key"])
            parts_arrays, off = [], 0
            for n in ns:
                part = {k: v[off:off + n].copy() for k, v in arr_all.items()}
                if not part["terminals"][-1]:
                    part["timeouts"][-1] = True
                parts_arrays.append(part)
                off += max(ns)
            arrays = {k: np.concatenate([p[k] for p in parts_arrays]) for k in arrays_keys()}
            parts = []
            for u, n, p in zip(use, ns, parts_arrays):
                r, _ = episode_returns(p["rewards"], p["terminals"], p["timeouts"],
                                       spec.episode_length)
                parts.append({"role": u["role"], "checkpoint_step": u["step"],
                              "eval_return": u["eval_return"], "n": n,
                              "episodes": int(len(r)),
                              "mean_return": float(np.mean(r)) if len(r) else float("nan")})
            if level == "medium-replay":
                collection["replay_note"] = (
                    "brax PPO does not expose its rollouts: the successive checkpoints from "
                    "step 0 to the medium one were re-recorded, an equal share each")
        collection.update(src["collection"])
        if export_policies:
            if src["run_dir"] is None:
                raise ValueError("--export-policies needs --run-dir (policies are exported "
                                 "from a training run's checkpoints)")
            _export(env, src, export_policies, seed, log)
    rets, lens = episode_returns(arrays["rewards"], arrays["terminals"], arrays["timeouts"],
                                 spec.episode_length)
    meta["behaviour"] = {
        "mean_return": float(np.mean(rets)) if len(rets) else float("nan"),
        "std_return": float(np.std(rets)) if len(rets) else float("nan"),
        "stderr_return": float(np.std(rets) / np.sqrt(len(rets))) if len(rets) else float("nan"),
        "normalized_score": float(normalized_score(env, np.mean(rets))) if len(rets)
        else float("nan"),
        "episodes_complete": int(len(rets)), "mean_length": float(np.mean(lens))
        if len(lens) else float("nan"),
        "returns_over": "complete episodes only (terminal or 1000 steps)",
        "parts": parts,
    }
    collection["transitions"] = int(arrays["rewards"].shape[0])
    collection["wall_s"] = round(time.time() - t_start, 1)
    meta["collection"] = collection
    write_dataset(out, arrays, meta)
    if minari:
        from order_jax.data.formats import write_minari

        write_minari(minari, arrays, meta, dataset_id=f"{env}-{level}-v0", overwrite=True)
        log(f"[collect] wrote Minari dataset {minari}")
    log(f"[collect] wrote {out}: {collection['transitions']} transitions, behaviour return "
        f"{meta['behaviour']['mean_return']:.1f} (normalised "
        f"{meta['behaviour']['normalized_score']:.1f}) over {len(rets)} episodes, "
        f"{collection['wall_s']} s")
    return meta


def arrays_keys():
    return ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")


def train_main(argv: Sequence[str]) -> int:
    """`collect train`: the SAC behaviour-policy run (order_jax.data.sac), resumable."""
    from order_jax.data import sac

    p = argparse.ArgumentParser(
        prog="python -m order_jax.data.collect train",
        description="Train (or resume) a SAC behaviour-policy run in the MJX env; checkpoints, "
                    "replay data and the learning curve (progress.jsonl) go to --run-dir.")
    p.add_argument("--env", required=True, help="hopper, walker2d or halfcheetah")
    p.add_argument("--run-dir", default=None, help="run directory (created or resumed)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None,
                   help="total env steps of the run (default per env, see docs/DATASETS.md)")
    p.add_argument("--stop-after", type=int, default=None,
                   help="stop this call once the run has reached this many env steps (SAC)")
    p.add_argument("--trainer", choices=("sac", "ppo"), default="sac",
                   help="sac (default) or brax PPO (the project's PPO settings)")
    p.add_argument("--ppo-evals", type=int, default=None,
                   help="PPO: evaluations + checkpoints over the run (default 41)")
    p.add_argument("--physics", choices=("spec", "default"), default="spec",
                   help="SAC: the env's solver options — the spec's (default; what the datasets "
                        "are recorded and evaluated under) or MJX's defaults (iterations 4 / ls "
                        "50), recorded in the run's config.json")
    p.add_argument("--time-updates", type=int, default=None, metavar="N",
                   help="only time N SAC gradient steps (no run) and print JSON lines")
    a = p.parse_args(argv)
    from order_jax.envs import get_spec

    if a.time_updates is not None:
        spec = get_spec(a.env)
        for rec in sac.time_updates(spec.obs_dim, spec.act_dim, sac.default_sac_settings(a.env),
                                    a.time_updates):
            print(json.dumps({"env": a.env, "command": command_line(
                "python -m order_jax.data.collect train", argv),
                "git_revision": git_revision(), **rec}), flush=True)
        return 0
    if a.run_dir is None:
        p.error("--run-dir is required")
    if a.physics != "spec" and a.trainer != "sac":
        p.error("--physics: only SAC runs take it; the PPO runs use the spec's physics")
    try:
        get_spec(a.env)
        if a.trainer == "sac":
            settings = sac.default_sac_settings(a.env)
            if a.steps is not None:
                settings = dataclasses.replace(settings, total_steps=a.steps)
        else:
            settings = default_ppo_settings(a.env)
            if a.steps is not None:
                settings = dataclasses.replace(settings, num_timesteps=a.steps)
            if a.ppo_evals is not None:
                settings = dataclasses.replace(settings, num_evals=a.ppo_evals)
    except ValueError as e:
        p.error(str(e))
    _compile_cache(os.path.join(os.path.dirname(os.path.abspath(a.run_dir)), "jax-cache"))
    log = lambda s: print(s, flush=True)  # noqa: E731
    try:
        if a.trainer == "sac":
            sac.train_sac(a.env, a.run_dir, settings, a.seed, stop_after=a.stop_after, log=log,
                          physics=None if a.physics == "spec" else a.physics)
        else:
            train_behaviour(a.env, a.run_dir, settings, a.seed, log)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def _compile_cache(path: str) -> None:
    """A persistent XLA cache: a resumed run skips its minutes-long compile."""
    import jax

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 5)


def score_main(argv: Sequence[str]) -> int:
    """`collect score`: rolls a behaviour policy out in the MJX env; the last line printed is
    `normalised score X ± Y (return R over N episodes)` (Y: standard error)."""
    import jax

    from order_jax.data import behaviour

    p = argparse.ArgumentParser(
        prog="python -m order_jax.data.collect score",
        description="Score a shipped behaviour policy (stochastic, as the datasets are "
                    "recorded) over full episodes in the MJX env.")
    p.add_argument("--env", required=True,
                   help="hopper, walker2d or halfcheetah (maze2d-*: handed to the planner's scorer)")
    p.add_argument("--level", required=True, choices=behaviour.ROLES)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policies", default=None,
                   help="folder of ENV-LEVEL policy files (default: the shipped ones)")
    p.add_argument("--json", default=None, help="also write the summary to this JSON file")
    p.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="cap each episode at N steps, for smoke tests (default: the env's full "
                        "episode; D4RL's normalised score is defined on full episodes only)")
    a = p.parse_args(argv)
    if a.episodes < 2:
        p.error(f"--episodes must be >= 2 (a standard error needs two), got {a.episodes}")
    if a.max_steps is not None and a.max_steps < 1:
        p.error(f"--max-steps must be >= 1, got {a.max_steps}")
    try:
        pol = behaviour.load_behaviour(a.env, a.level, a.policies)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    info = pol.info
    print(f"[score] {a.env}-{a.level}: {info.get('trainer', 'ppo')} policy, step "
          f"{info.get('step')}, seed {info.get('seed')}; {a.episodes} episodes", flush=True)
    t0 = time.time()
    rets, lens = behaviour.rollout_returns(a.env, pol, a.episodes, jax.random.PRNGKey(a.seed),
                                           episode_length=a.max_steps)
    summary = behaviour.score_summary(a.env, rets)
    if a.max_steps is not None:   # recorded, so a capped score is never read as D4RL's
        summary["max_steps"] = a.max_steps
        print(f"[score] episodes capped at {a.max_steps} steps: not comparable with D4RL's "
              "full-episode scores", flush=True)
    summary.update(level=a.level, seed=a.seed, mean_length=float(np.mean(lens)),
                   policy_step=info.get("step"), wall_s=round(time.time() - t0, 1),
                   command=" ".join(["python -m order_jax.data.collect score"] + list(argv)),
                   git_revision=git_revision(), returns=[float(r) for r in rets],
                   lengths=[int(n) for n in lens])
    if a.json:
        atomic.write_json(a.json, summary, indent=1)
    print(behaviour.score_line(summary), flush=True)
    return 0


def dataset_stats(path: str) -> dict:
    """One dataset's row for docs/DATASETS.md, recomputed from its arrays (returns over
    complete episodes) plus what its metadata says about how it was made."""
    from order_jax.data.formats import read_dataset
    from order_jax.envs import get_spec, normalized_score

    arrays, meta = read_dataset(path)
    env = meta.get("env")
    from order_jax import maze

    if maze.is_maze(env):  # planner data: episodes are goal segments (order_jax.data.maze_planner)
        from order_jax.data import maze_planner

        return maze_planner.dataset_stats(path, arrays, meta)
    spec = get_spec(env)
    rets, lens = episode_returns(arrays["rewards"], arrays["terminals"], arrays["timeouts"],
                                 spec.episode_length)
    col = meta.get("collection", {})
    return {"file": os.path.basename(path), "env": env, "level": meta.get("level"),
            "transitions": int(arrays["rewards"].shape[0]),
            "episodes_complete": int(len(rets)),
            "episodes": int(np.sum(arrays["terminals"] | arrays["timeouts"])),
            "mean_return": float(np.mean(rets)) if len(rets) else None,
            "stderr_return": float(np.std(rets, ddof=1) / np.sqrt(len(rets)))
            if len(rets) > 1 else None,
            "normalized": float(normalized_score(env, np.mean(rets))) if len(rets) else None,
            "mean_length": float(np.mean(lens)) if len(lens) else None,
            "recording_wall_s": col.get("wall_s"), "policies": col.get("policies"),
            "size_mb": round(os.path.getsize(path) / 1e6, 1), "command": meta.get("command"),
            "parts": meta.get("behaviour", {}).get("parts")}


def stats_main(argv: Sequence[str]) -> int:
    """`collect stats FILE... [--json OUT]`: the datasets' statistics as JSON."""
    p = argparse.ArgumentParser(prog="python -m order_jax.data.collect stats",
                                description="Statistics of recorded datasets (JSON).")
    p.add_argument("files", nargs="+")
    p.add_argument("--json", default=None, help="write them here (else print)")
    a = p.parse_args(argv)
    try:
        rows = [dataset_stats(f) for f in a.files]
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = {"command": command_line("python -m order_jax.data.collect stats", argv),
           "git_revision": git_revision(), "datasets": rows}
    if a.json:
        atomic.write_json(a.json, out, indent=1)
    else:
        print(json.dumps(out, indent=1))
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    from order_jax.data import maze_planner

    if maze_planner.wants(argv):  # --env maze2d-*: the waypoint-planner data and scores
        return maze_planner.main(argv)
    if argv and argv[0] == "stats":
        return stats_main(argv[1:])
    if argv and argv[0] == "train":
        return train_main(argv[1:])
    if argv and argv[0] == "score":
        return score_main(argv[1:])
    p = argparse.ArgumentParser(
        prog="python -m order_jax.data.collect",
        description="Record a D4RL-style dataset from behaviour-policy files or a training "
                    "run (a SAC run, or a brax PPO run trained / resumed first) as a "
                    "D4RL-style dataset (observations, actions, rewards, next_observations, "
                    "terminals, timeouts + metadata) in batched, scanned MJX rollouts.")
    p.add_argument("--env", required=True,
                   help="hopper, walker2d or halfcheetah (maze2d-*: handed to the waypoint planner)")
    p.add_argument("--level", required=True, choices=LEVELS)
    p.add_argument("--transitions", type=int, default=None,
                   help="number of transitions N (default D4RL's: 1M, medium-expert 2M; a "
                        "SAC run's medium-replay is its replay up to the medium checkpoint)")
    p.add_argument("--out", required=True, help="output HDF5 file (written atomically)")
    p.add_argument("--run-dir", default=None,
                   help="behaviour-policy run directory (checkpoints, progress.jsonl); reused "
                        "and resumed across levels. Default ~/.cache/order_jax/behaviour/"
                        "ENV-ppo-seedS (or $ORDER_JAX_CACHE)")
    p.add_argument("--policies", nargs="?", const="shipped", default=None,
                   help="record from the policy files ENV-medium / ENV-expert in this folder "
                        "(no folder: the shipped ones, order_jax/assets/policies)")
    p.add_argument("--minari", default=None,
                   help="also write the dataset as a Minari folder here (data/main_data.hdf5 "
                        "+ data/metadata.json; replaced if it exists)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-envs", type=int, default=64, help="parallel envs while recording")
    p.add_argument("--ppo-steps", type=int, default=None, help="PPO env steps (default per env)")
    p.add_argument("--medium-fraction", type=float, default=1 / 3,
                   help="medium = checkpoint with eval return closest to this x best (D4RL)")
    p.add_argument("--medium-return", type=float, default=None,
                   help="medium = checkpoint with eval return closest to this value instead")
    p.add_argument("--medium-step", type=int, default=None, help="medium = this checkpoint")
    p.add_argument("--export-policies", default=None,
                   help="folder to write ENV-medium.msgpack / ENV-expert.msgpack policies to")
    p.add_argument("--no-train", action="store_true",
                   help="use the checkpoints already in --run-dir (even of an unfinished run) "
                        "instead of training/resuming first")
    p.add_argument("--devices", type=int, default=2,
                   help="host CPU devices for PPO pmap and recording (XLA_FLAGS)")
    a = p.parse_args(argv)
    from order_jax.envs import get_spec

    try:
        get_spec(a.env)
    except ValueError as e:
        p.error(str(e))
    settings = None  # a PPO run's own settings (config.json), else the env's defaults
    if a.ppo_steps is not None:
        settings = dataclasses.replace(default_ppo_settings(a.env), num_timesteps=a.ppo_steps)
    policies = a.policies
    if policies == "shipped":
        from order_jax.data.behaviour import POLICY_DIR

        policies = POLICY_DIR
    try:
        collect(a.env, a.level, a.transitions, a.out, run_dir=a.run_dir, policies=policies,
                seed=a.seed, num_envs=a.num_envs, settings=settings,
                medium_fraction=a.medium_fraction, medium_return=a.medium_return,
                medium_step=a.medium_step, export_policies=a.export_policies,
                no_train=a.no_train, minari=a.minari,
                command=" ".join(["python -m order_jax.data.collect"] + list(argv)),
                log=lambda s: print(s, flush=True))
    except ValueError as e:  # bad option / file: one line, exit 2, nothing written
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def _set_host_devices(argv: Sequence[str]) -> None:
    """Must run before jax creates its CPU backend (XLA reads the flag only then)."""
    n = 2
    for i, s in enumerate(argv):
        if s == "--devices" and i + 1 < len(argv):
            n = int(argv[i + 1])
        elif s.startswith("--devices="):
            n = int(s.split("=", 1)[1])
    xla_flags.set_host_devices(n, override=False)


if __name__ == "__main__":
    _set_host_devices(sys.argv[1:])
    sys.exit(main())

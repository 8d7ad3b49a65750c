"""maze2d datasets as D4RL makes them: a waypoint controller over a BFS path, in vmapped scans.

CLI (reached through `python -m order_jax.data.collect` when --env names a maze2d env):
  --env maze2d-umaze --out FILE [--transitions N] [--seed S] [--num-envs B] [--noise STD]
                         record the planner dataset (1M umaze / 2M medium / 4M large by default).
  score --env maze2d-umaze --level expert|random [--episodes N] [--json OUT]
                         the planner (noise-free, to the layout's goal) or the uniform-random
                         policy; last line as for locomotion: `normalised score X ± Y (...)`.
  references [--episodes N] [--json OUT]   random and planner returns of every maze2d env
                         (the normalisation references in order_jax/envs.py).
  (`references`: python -m order_jax.data.maze_planner references ...; `collect stats` hands
  maze2d files to dataset_stats here: their episodes are goal segments.)

Holds:
  PathTables, path_tables(layout)   BFS shortest paths between every pair of free cells.
  Controller, controller_init(layout), controller_act(...)   D4RL's waypoint controller.
  make_generator(env, ...)          the dataset stream: B balls x T steps in one jitted scan.
  cut_streams(out, n)               [B, T] streams -> the first n transitions, episodes cut.
  make_scorer(env, ...)             returns of full episodes of the planner / random policy.

The controller (d4rl/pointmaze/waypoint_controller.py): on a new target cell it plans a path
of grid cells from the ball's cell to the target's (D4RL runs Q-iteration on the grid and
follows its argmax; on a 4-connected grid with unit costs that is a shortest path, here found
by BFS, ties broken in the fixed neighbour order N_ORDER), and makes each cell but the last a
waypoint shifted by -U(0, 0.2)^2; the last waypoint is the target cell itself. Each step it
applies a PD law `10 (waypoint - position) - velocity`, clipped to [-1, 1]; it moves on to the
next waypoint when within 0.1 of the current one and the position moved less than 0.1 since
the last step; "solved" is within 0.1 of the target cell with the same motion test.

The generator (scripts/generation/generate_maze2d_datasets.py, --noisy): action noise
N(0, 0.5^2) added to the controller's action, clipped; the goal is a random free cell +
U(-0.1, 0.1)^2, re-drawn when the controller reports solved or the segment has run
`episode_length` steps (D4RL's `ts >= max_episode_steps`, so a segment is at most
episode_length + 1 transitions); the ball is never reset, one long stream. We run B such
streams side by side (one ball and one controller each, vmapped, one lax.scan) and concatenate
them: the dataset is B D4RL streams back to back. Each goal re-draw ends an episode and is
written as `timeouts=1` (the task never terminates, so it is a truncation: IQL bootstraps
through it); the last transition of every stream is a timeout too, so no episode runs across
a stream boundary; `terminals` are all 0. Rewards are relabelled w.r.t. the layout's fixed goal
as D4RL's relabel_maze2d_rewards.py does: on the observation s_t (reward_on="observation"),
or, as a named option, on the state reached (reward_on="next", the env's own step reward).
The controller's goal of each row is kept as the extra array `infos/goal`.
Not reproduced: after a goal re-draw D4RL's script keeps the pre-step observation as the next
row's observation (one stale row per episode); our rows are continuous (next_observations[t]
== observations[t + 1] within a stream).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from order_jax import atomic, maze

#: BFS neighbour order (ties between equally short paths go to the first)
N_ORDER = ((-1, 0), (1, 0), (0, -1), (0, 1))
P_GAIN, D_GAIN, SOLVE_THRESH, VEL_THRESH = 10.0, -1.0, 0.1, 0.1
WAYPOINT_JITTER = 0.2
ACTION_NOISE = 0.5
#: transitions per dataset (D4RL's maze2d-*-v1 sizes)
DATASET_SIZES = {"umaze": 1_000_000, "medium": 2_000_000, "large": 4_000_000}
REWARD_ON = ("observation", "next")


@dataclasses.dataclass(frozen=True)
class PathTables:
    """Shortest paths between free cells (indices into layout.free)."""

    cells: np.ndarray      # [C, 2] int, layout.free
    index: np.ndarray      # [W, H] int: free-cell index of each cell, -1 for walls
    path: np.ndarray       # [C(goal), C(start), L] cell index of the k-th cell after start
    length: np.ndarray     # [C(goal), C(start)] cells on the path (>= 1: a start at the goal
    #                        gets the goal itself as its one waypoint)


def bfs_distances(layout: maze.Layout, goal: tuple[int, int]) -> np.ndarray:
    """[W, H] steps from every cell to `goal` on the 4-connected free grid (-1: wall or
    unreachable)."""
    W, H = layout.shape
    dist = -np.ones((W, H), np.int64)
    dist[goal] = 0
    frontier = [tuple(goal)]
    while frontier:
        nxt = []
        for w, h in frontier:
            for dw, dh in N_ORDER:
                a, b = w + dw, h + dh
                if 0 <= a < W and 0 <= b < H and not layout.walls[a, b] and dist[a, b] < 0:
                    dist[a, b] = dist[w, h] + 1
                    nxt.append((a, b))
        frontier = nxt
    return dist


def path_tables(layout: maze.Layout) -> PathTables:
    cells = layout.free
    C = len(cells)
    index = -np.ones(layout.shape, np.int64)
    index[cells[:, 0], cells[:, 1]] = np.arange(C)
    L = C
    path = np.zeros((C, C, L), np.int32)
    length = np.zeros((C, C), np.int32)
    for g, goal in enumerate(map(tuple, cells)):
        dist = bfs_distances(layout, goal)
        for s, start in enumerate(map(tuple, cells)):
            if dist[start] < 0:
                raise ValueError(f"maze layout {layout.name!r}: cell {start} cannot reach {goal}")
            seq, cur = [], start
            while cur != goal:
                # first neighbour (in N_ORDER) one step closer to the goal
                cur = next((cur[0] + dw, cur[1] + dh) for dw, dh in N_ORDER
                           if 0 <= cur[0] + dw < layout.shape[0] and 0 <= cur[1] + dh < layout.shape[1]
                           and dist[cur[0] + dw, cur[1] + dh] == dist[cur] - 1)
                seq.append(index[cur])
            if not seq:
                seq = [g]
            path[g, s, :len(seq)] = seq
            path[g, s, len(seq):] = g
            length[g, s] = len(seq)
    return PathTables(cells.astype(np.int32), index.astype(np.int32), path, length)


class Controller(NamedTuple):
    """One ball's controller state (a pytree; vmapped over balls)."""

    waypoints: Any     # [L, 2] float
    count: Any         # [] int: waypoints in use
    idx: Any           # [] int: current waypoint
    target: Any        # [2] float: the target cell (integer coordinates)
    prev_loc: Any      # [2] float: position at the previous step


def controller_init(tables: PathTables) -> Controller:
    import jax.numpy as jnp

    L = tables.path.shape[-1]
    return Controller(jnp.zeros((L, 2), jnp.float32), jnp.int32(1), jnp.int32(0),
                      jnp.full((2,), -1000.0, jnp.float32), jnp.zeros((2,), jnp.float32))


def _start_cell(tables: PathTables, loc):
    """Free-cell index the plan starts from: D4RL's `round(position)`; where that rounds into
    a wall (the walls sit 0.2 off the integer grid), the cell the ball really is in."""
    import jax.numpy as jnp

    W, H = tables.index.shape
    index = jnp.asarray(tables.index)
    r = jnp.clip(jnp.round(loc).astype(jnp.int32), 0, jnp.array([W - 1, H - 1]))
    g = jnp.clip(jnp.floor(loc - maze.WALL_OFFSET + 0.5).astype(jnp.int32), 0,
                 jnp.array([W - 1, H - 1]))
    i_r, i_g = index[r[0], r[1]], index[g[0], g[1]]
    return jnp.where(i_r >= 0, i_r, jnp.maximum(i_g, 0))


def _plan(tables: PathTables, loc, target_cell, key) -> Controller:
    import jax
    import jax.numpy as jnp

    cells = jnp.asarray(tables.cells, jnp.float32)
    index = jnp.asarray(tables.index)
    t = target_cell.astype(jnp.int32)
    g = jnp.maximum(index[t[0], t[1]], 0)
    s = _start_cell(tables, loc)
    seq = jnp.asarray(tables.path)[g, s]                       # [L]
    n = jnp.asarray(tables.length)[g, s]
    L = seq.shape[0]
    jitter = jax.random.uniform(key, (L, 2)) * WAYPOINT_JITTER
    last = jnp.arange(L) >= n - 1                              # the target waypoint: exact
    wps = cells[seq] - jnp.where(last[:, None], 0.0, jitter)
    return Controller(wps, n, jnp.int32(0), target_cell, jnp.round(loc))


def controller_act(tables: PathTables, c: Controller, loc, vel, target, key):
    """(action [2], solved [] bool, new controller state) for one ball at position `loc`,
    velocity `vel`, heading for `target` (a position; its cell is what gets planned to)."""
    import jax
    import jax.numpy as jnp

    target_cell = jnp.round(target)
    replan = jnp.linalg.norm(c.target - target_cell) > 1e-3
    c = jax.tree_util.tree_map(lambda a, b: jnp.where(replan, a, b),
                               _plan(tables, loc, target_cell, key), c)
    dist = jnp.linalg.norm(loc - c.target)
    moved = jnp.linalg.norm(c.prev_loc - loc)
    not_solved = (dist >= SOLVE_THRESH) | (moved >= VEL_THRESH)
    wp = jnp.where(not_solved, c.waypoints[c.idx], c.target)
    action = P_GAIN * (wp - loc) + D_GAIN * vel
    advance = not_solved & (jnp.linalg.norm(loc - wp) < SOLVE_THRESH) & (moved < VEL_THRESH)
    idx = jnp.minimum(c.idx + advance.astype(jnp.int32), c.count - 1)
    c = c._replace(idx=idx, prev_loc=loc)
    return jnp.clip(action, -1.0, 1.0), ~not_solved, c


def _random_goal(layout: maze.Layout, key):
    import jax
    import jax.numpy as jnp

    k1, k2 = jax.random.split(key)
    free = jnp.asarray(layout.free, jnp.float32)
    return free[jax.random.randint(k1, (), 0, free.shape[0])] + jax.random.uniform(
        k2, (2,), minval=-0.1, maxval=0.1)


def make_generator(env, num_envs: int, num_steps: int, episode_length: int,
                   noise: float = ACTION_NOISE, reward_on: str = "observation"):
    """A jitted generate(key) -> dict of [B, T, ...] numpy-able arrays (observations, actions,
    rewards, next_observations, ends, goals): B = num_envs D4RL streams of T steps."""
    import jax
    import jax.numpy as jnp

    if reward_on not in REWARD_ON:
        raise ValueError(f"reward_on: expected one of {', '.join(REWARD_ON)}, got {reward_on!r}")
    layout = env.layout
    tables = path_tables(layout)
    goal_fixed = env.goal

    def one(key):
        k_goal, k_reset, key = jax.random.split(key, 3)
        carry0 = (env.reset(k_reset), controller_init(tables), _random_goal(layout, k_goal),
                  jnp.int32(0), key)

        def body(carry, _):
            state, ctrl, goal, ts, key = carry
            key, k_plan, k_noise, k_goal = jax.random.split(key, 4)
            s = state.obs
            act, solved, ctrl = controller_act(tables, ctrl, s[:2], s[2:], goal, k_plan)
            act = jnp.clip(act + noise * jax.random.normal(k_noise, (2,)), -1.0, 1.0)
            done = solved | (ts >= episode_length)
            nstate = env.step(state, act)
            rew = (maze.reward_of(s[:2], goal_fixed, env.reward_type) if reward_on == "observation"
                   else nstate.reward)
            out = {"observations": s, "actions": act, "rewards": rew,
                   "next_observations": nstate.obs, "ends": done, "goals": goal}
            goal = jnp.where(done, _random_goal(layout, k_goal), goal)
            return (nstate, ctrl, goal, jnp.where(done, 0, ts + 1), key), out

        return jax.lax.scan(body, carry0, None, length=num_steps)[1]

    return jax.jit(lambda key: jax.vmap(one)(jax.random.split(key, num_envs)))


def cut_streams(out: dict, n: int) -> dict[str, np.ndarray]:
    """[B, T, ...] streams -> the first n transitions of the streams back to back, as D4RL
    arrays: timeouts at every goal re-draw and at each stream's last transition (and the
    last kept one), terminals all 0, the controller goals as `infos/goal`."""
    out = {k: np.asarray(v) for k, v in out.items()}
    b, t = out["ends"].shape
    ends = out["ends"].astype(bool).copy()
    ends[:, -1] = True
    flat = {k: v.reshape((b * t,) + v.shape[2:])[:n] for k, v in out.items()}
    timeouts = ends.reshape(-1)[:n].copy()
    timeouts[-1] = True
    return {"observations": flat["observations"].astype(np.float32),
            "actions": flat["actions"].astype(np.float32),
            "rewards": flat["rewards"].astype(np.float32),
            "next_observations": flat["next_observations"].astype(np.float32),
            "terminals": np.zeros(len(timeouts), bool), "timeouts": timeouts,
            "infos/goal": flat["goals"].astype(np.float32)}


def make_scorer(env, episodes: int, episode_length: int, level: str):
    """A jitted score(key) -> (returns [episodes], lengths [episodes]): the noise-free planner
    heading for the layout's goal ("expert") or uniform-random actions ("random"), from the
    env's reset, full episodes (the env never terminates). Also returns the positions
    [episodes, T, 2] reached (for the dense reward and tests)."""
    import jax
    import jax.numpy as jnp

    if level not in ("expert", "random"):
        raise ValueError(f"--level: expected expert or random for a maze2d env, got {level!r}")
    tables = path_tables(env.layout)
    goal = jnp.asarray(env.goal)

    def one(key):
        k_reset, key = jax.random.split(key)

        def body(carry, _):
            state, ctrl, key = carry
            key, k_plan, k_act = jax.random.split(key, 3)
            s = state.obs
            if level == "expert":
                act, _, ctrl = controller_act(tables, ctrl, s[:2], s[2:], goal, k_plan)
            else:
                act = jax.random.uniform(k_act, (2,), minval=-1.0, maxval=1.0)
            nstate = env.step(state, act)
            return (nstate, ctrl, key), (nstate.reward, nstate.obs[:2])

        carry0 = (env.reset(k_reset), controller_init(tables), key)
        rew, pos = jax.lax.scan(body, carry0, None, length=episode_length)[1]
        return rew.sum(), jnp.float32(episode_length), pos

    return jax.jit(lambda key: jax.vmap(one)(jax.random.split(key, episodes)))


# ---------------------------------------------------------------------------------------------
# CLI


def wants(argv: Sequence[str]) -> bool:
    """Does a collect command line name a maze2d env (--env maze2d-...)?"""
    for i, s in enumerate(argv):
        v = argv[i + 1] if s == "--env" and i + 1 < len(argv) else (
            s.split("=", 1)[1] if s.startswith("--env=") else None)
        if v is not None:
            return isinstance(v, str) and v.startswith("maze2d")
    return False


def _check_env(p: argparse.ArgumentParser, env: str):
    from order_jax import envs

    if not maze.is_maze(env):
        p.error(f"--env: unknown maze2d environment {env!r}; known: "
                f"{', '.join(n for n in sorted(envs.ENV_SPECS) if maze.is_maze(n))}")
    return envs.get_spec(env)


def record(env_name: str, out: str, transitions: int | None = None, *, seed: int = 0,
           num_envs: int = 64, noise: float = ACTION_NOISE, reward_on: str = "observation",
           command: str | None = None, log: Callable[[str], None] = print) -> dict:
    """Generates and writes the planner dataset; returns its metadata."""
    import jax

    from order_jax import envs
    from order_jax.data import ppo, recording
    from order_jax.data.formats import write_dataset

    spec = envs.get_spec(env_name)
    layout, _ = maze.env_name_parts(env_name)
    n = DATASET_SIZES[layout] if transitions is None else int(transitions)
    if n < 2 or num_envs < 1 or noise < 0:
        raise ValueError(f"--transitions must be >= 2, --num-envs >= 1 and --noise >= 0; got "
                         f"{n}, {num_envs}, {noise}")
    num_envs = min(num_envs, n)
    steps = -(-n // num_envs)
    env = envs.make_env(env_name)
    t0 = time.time()
    gen = make_generator(env, num_envs, steps, spec.episode_length, noise, reward_on)
    raw = jax.device_get(gen(jax.random.PRNGKey(seed)))
    dt = time.time() - t0
    log(f"[maze] generated {num_envs} streams x {steps} steps in {dt:.1f} s "
        f"({num_envs * steps / dt:.0f} env-steps/s, compile included)")
    arrays = cut_streams(raw, n)
    for k in ("observations", "next_observations", "actions"):
        if not np.all(np.isfinite(arrays[k])):
            raise FloatingPointError(f"{env_name}: non-finite {k} in the generated stream")
    rets, lens = recording.episode_returns(arrays["rewards"], arrays["terminals"],
                                         arrays["timeouts"], 1)
    meta = {
        "env": env_name, "level": "planner", "physics": spec.physics.as_dict(),
        "episode_length": spec.episode_length, "obs_dim": spec.obs_dim, "act_dim": spec.act_dim,
        "factor_names": list(spec.factor_names),
        "d4rl_ref": {"random": spec.d4rl_random, "expert": spec.d4rl_expert,
                     "source": spec.reference, "d4rl_published": spec.d4rl_published},
        "version": {"collect": ppo.COLLECT_VERSION, "maze_planner": 1},
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": command,
        "behaviour": {"policy": "D4RL waypoint controller (BFS path, PD gains 10 / -1)",
                      "action_noise_std": noise, "segments": int(len(rets)),
                      "mean_segment_return": float(np.mean(rets)),
                      "mean_segment_length": float(np.mean(lens)),
                      "returns_over": "every segment (goal re-draws, stream ends)"},
        "collection": {"seed": seed, "num_envs": num_envs, "steps_per_env": steps,
                       "transitions": n, "reward_on": reward_on, "wall_s": round(dt, 1),
                       "episodes": "cut at every goal re-draw (solved or episode_length steps) "
                                   "and at each stream's end; written as timeouts",
                       "goal_redraw": "random free cell + U(-0.1, 0.1)^2"},
    }
    write_dataset(out, arrays, meta)
    log(f"[maze] wrote {out}: {n} transitions, {len(rets)} episodes (mean length "
        f"{np.mean(lens):.1f}, mean return {np.mean(rets):.2f})")
    return meta


def score(env_name: str, level: str, episodes: int, seed: int = 0):
    """(returns [episodes] float64, positions [episodes, T, 2]) of full episodes."""
    import jax

    from order_jax import envs

    spec = envs.get_spec(env_name)
    f = make_scorer(envs.make_env(env_name), episodes, spec.episode_length, level)
    rets, _, pos = jax.device_get(f(jax.random.PRNGKey(seed)))
    return np.asarray(rets, np.float64), np.asarray(pos)


def _score_main(argv: Sequence[str]) -> int:
    from order_jax import envs, revision
    from order_jax.data import behaviour

    p = argparse.ArgumentParser(prog="python -m order_jax.data.collect score",
                                description="Score the maze2d planner (expert, noise-free) or "
                                            "the uniform-random policy over full episodes.")
    p.add_argument("--env", required=True)
    p.add_argument("--level", required=True, choices=("expert", "random"))
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    spec = _check_env(p, a.env)
    if a.episodes < 2:
        p.error(f"--episodes must be >= 2 (a standard error needs two), got {a.episodes}")
    revision = revision.git_revision()
    t0 = time.time()
    rets, _ = score(a.env, a.level, a.episodes, a.seed)
    summary = behaviour.score_summary(a.env, rets)
    lo, hi = spec.d4rl_published
    d4rl = 100.0 * (rets - lo) / (hi - lo)
    summary.update(level=a.level, seed=a.seed, mean_length=float(spec.episode_length),
                   policy="D4RL waypoint controller, no action noise" if a.level == "expert"
                   else "uniform random actions in [-1, 1]^2",
                   reference=spec.reference, references=[spec.d4rl_random, spec.d4rl_expert],
                   d4rl_published=list(spec.d4rl_published),
                   normalized_d4rl=float(d4rl.mean()),
                   normalized_d4rl_stderr=float(d4rl.std(ddof=1) / np.sqrt(len(d4rl))),
                   wall_s=round(time.time() - t0, 1),
                   command=" ".join(["python -m order_jax.data.collect score"] + list(argv)),
                   git_revision=revision, returns=[float(r) for r in rets])
    if a.json:
        atomic.write_json(a.json, summary, indent=1)
    print(f"[score] {a.env}-{a.level}: with D4RL's published references "
          f"{summary['normalized_d4rl']:.1f} ± {summary['normalized_d4rl_stderr']:.1f}", flush=True)
    print(behaviour.score_line(summary), flush=True)
    return 0


def _references_main(argv: Sequence[str]) -> int:
    from order_jax import revision
    from order_jax.revision import command_line

    p = argparse.ArgumentParser(prog="python -m order_jax.data.maze_planner references",
                                description="Random-policy and planner returns of every maze2d "
                                            "env (sparse and dense rewards from the same episodes).")
    p.add_argument("--episodes", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--layouts", default=",".join(maze.LAYOUTS))
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    from order_jax import envs

    revision = revision.git_revision()    # of the code that runs, before anything can change
    rows = []
    for layout in a.layouts.split(","):
        name = f"maze2d-{layout}"
        spec = envs.get_spec(name)
        goal = np.asarray(maze.parse_layout(layout).goal, np.float64)
        row = {"layout": layout, "episode_length": spec.episode_length}
        for level in ("random", "expert"):
            t0 = time.time()
            rets, pos = score(name, level, a.episodes, a.seed)
            d = np.linalg.norm(pos.astype(np.float64) - goal, axis=-1)
            for reward, r in (("sparse", (d <= maze.GOAL_RADIUS).sum(-1)), ("dense", np.exp(-d).sum(-1))):
                row[f"{level}_{reward}"] = {"mean": float(r.mean()),
                                            "stderr": float(r.std(ddof=1) / np.sqrt(len(r)))}
            # the sim's own sparse reward must equal the one recomputed from positions
            if not np.allclose(rets, (d <= maze.GOAL_RADIUS).sum(-1)):
                raise AssertionError(f"{name}: env reward differs from the layout's goal test")
            row[f"{level}_wall_s"] = round(time.time() - t0, 1)
            print(json.dumps({"env": name, "level": level, **{k: v for k, v in row.items()
                                                               if k.startswith(level)}}), flush=True)
        row["d4rl_published"] = {"sparse": envs.get_spec(name).d4rl_published,
                                 "dense": envs.get_spec(name + "-dense").d4rl_published}
        rows.append(row)
    out = {"command": command_line("python -m order_jax.data.maze_planner references", argv),
           "git_revision": revision, "episodes": a.episodes, "seed": a.seed,
           "physics": {r["layout"]: envs.get_spec(f"maze2d-{r['layout']}").physics.as_dict()
                       for r in rows}, "rows": rows}
    if a.json:
        atomic.write_json(a.json, out, indent=1)
    return 0


def dataset_stats(path: str, arrays: dict, meta: dict) -> dict:
    """A maze2d dataset's row for docs/DATASETS.md (`collect stats` calls this for maze2d
    files), recomputed from its arrays: episodes (segments between goal re-draws), their
    lengths and returns, the share of rows at the goal, plus what the metadata says about how
    it was made."""
    from order_jax.data import recording

    rets, lens = recording.episode_returns(arrays["rewards"], arrays["terminals"],
                                         arrays["timeouts"], 1)
    col = meta.get("collection", {})
    full = meta.get("episode_length", 0) + 1
    return {"file": path.rsplit("/", 1)[-1], "env": meta.get("env"),
            "transitions": int(arrays["rewards"].shape[0]), "episodes": int(len(rets)),
            "mean_length": float(np.mean(lens)),
            "episodes_at_limit": int(np.sum(lens >= full)),
            "mean_return": float(np.mean(rets)),
            "stderr_return": float(np.std(rets, ddof=1) / np.sqrt(len(rets))),
            "max_return": float(np.max(rets)), "zero_return_share": float(np.mean(rets == 0)),
            "reward_mean": float(np.mean(arrays["rewards"])),
            "num_envs": col.get("num_envs"), "seed": col.get("seed"),
            "action_noise_std": meta.get("behaviour", {}).get("action_noise_std"),
            "reward_on": col.get("reward_on"), "recording_wall_s": col.get("wall_s"),
            "command": meta.get("command")}


def main(argv: Sequence[str] | None = None) -> int:
    """`collect --env maze2d-...` (record), `collect score --env maze2d-...`, `references`."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "score":
        return _score_main(argv[1:])
    if argv and argv[0] == "references":
        return _references_main(argv[1:])
    p = argparse.ArgumentParser(
        prog="python -m order_jax.data.collect",
        description="Record a maze2d dataset as D4RL does: the waypoint controller with action "
                    "noise, goals re-drawn when reached, long streams cut into episodes.")
    p.add_argument("--env", required=True, help="maze2d-umaze|medium|large[-dense]")
    p.add_argument("--out", required=True, help="output HDF5 file (written atomically)")
    p.add_argument("--transitions", type=int, default=None,
                   help="transitions (default D4RL's: umaze 1M, medium 2M, large 4M)")
    p.add_argument("--level", default=None, choices=("planner",),
                   help="maze2d has one dataset kind, the planner's (optional)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-envs", type=int, default=64, help="parallel streams")
    p.add_argument("--noise", type=float, default=ACTION_NOISE,
                   help="std of the Gaussian action noise (D4RL --noisy: 0.5)")
    p.add_argument("--reward-on", choices=REWARD_ON, default="observation",
                   help="observation: D4RL's relabelling r_t = r(s_t); next: r(s_{t+1}), the "
                        "env's step reward")
    p.add_argument("--devices", type=int, default=None, help="ignored (one program)")
    a = p.parse_args(argv)
    _check_env(p, a.env)
    try:
        record(a.env, a.out, a.transitions, seed=a.seed, num_envs=a.num_envs, noise=a.noise,
               reward_on=a.reward_on,
               command=" ".join(["python -m order_jax.data.collect"] + list(argv)),
               log=lambda s: print(s, flush=True))
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

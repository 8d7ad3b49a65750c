"""MJX environments (brax, backend="mjx"): specs, physics options, normalised scores.

Holds:
  PhysicsOptions   solver iterations / line-search iterations of the MJX constraint solver.
  EnvSpec          one environment's identity: sizes, factor names (one factor per
                   observation dimension), episode length, termination rule, D4RL reference
                   returns and the physics options used for data collection AND evaluation.
  ENV_SPECS        hopper, walker2d, halfcheetah; maze2d-{umaze,medium,large}[-dense]
                   (order_jax.maze, normalised by our own measured references).
  get_spec(name), make_env(name, physics=None), make_training_env(...), physics_of(env),
  normalized_score(name, returns), reset_step_fns(env).

The physics options are part of an environment's identity: a dataset recorded under one
setting and evaluated under another is a different task. Every dataset and result records
`spec.physics.as_dict()`.

`make_env` returns the raw brax environment (no EpisodeWrapper, no AutoResetWrapper): the
evaluator and the collector carry their own done masks / step counters inside `lax.scan`.
brax PPO wants its own training wrappers; `ppo.train(wrap_env=True, episode_length=1000)` adds
them, and `make_training_env` gives the same wrapped env for code that needs it directly.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
from typing import Any, Mapping

import numpy as np

# mujoco's compiled defaults; brax's XMLs set iterations="4" for all three envs, and leave
# ls_iterations at MuJoCo's default of 50.
DEFAULT_ITERATIONS = 4
DEFAULT_LS_ITERATIONS = 50


@dataclasses.dataclass(frozen=True)
class PhysicsOptions:
    """MJX constraint-solver options written into `sys.opt` (mjx.Model.opt)."""

    iterations: int = DEFAULT_ITERATIONS
    ls_iterations: int = DEFAULT_LS_ITERATIONS

    def __post_init__(self):
        for field in ("iterations", "ls_iterations"):
            v = getattr(self, field)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"PhysicsOptions.{field} must be an int >= 1, got {v!r}")

    def as_dict(self) -> dict[str, int]:
        return {"iterations": int(self.iterations), "ls_iterations": int(self.ls_iterations)}

    @classmethod
    def from_any(cls, value: Any) -> "PhysicsOptions":
        """Accepts a PhysicsOptions, a dict with iterations/ls_iterations, or 'default'."""
        if isinstance(value, PhysicsOptions):
            return value
        if isinstance(value, str):
            if value == "default":
                return cls()
            raise ValueError(f"unknown physics preset {value!r}; expected 'default', a dict "
                             "{'iterations': int, 'ls_iterations': int} or PhysicsOptions")
        if isinstance(value, Mapping):
            unknown = set(value) - {"iterations", "ls_iterations"}
            if unknown:
                raise ValueError(f"unknown physics option(s) {sorted(unknown)}; expected "
                                 "'iterations' and/or 'ls_iterations'")
            return cls(**{k: int(v) for k, v in value.items()})
        raise TypeError(f"physics must be PhysicsOptions, dict or 'default', got {type(value)}")


MJX_DEFAULT = PhysicsOptions()
# 1 solver iteration / 4 line-search iterations: ~4x faster per env step on this CPU
# (docs/ENVS.md), and a hopper policy trained under it keeps its
# return under the default options. Not safe everywhere: halfcheetah went NaN in PPO with it.
FAST = PhysicsOptions(iterations=1, ls_iterations=4)


def _factor_names(nq: int, nv: int) -> tuple[str, ...]:
    # All three envs drop qpos[0] (root x) from the observation; obs = qpos[1:] ++ qvel.
    # For hopper/walker2d brax puts the torso's world z in slot qpos[1] (same as gym).
    return tuple(f"qpos[{i}]" for i in range(1, nq)) + tuple(f"qvel[{i}]" for i in range(nv))


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """Everything that identifies one environment in this project."""

    name: str                      # our name, also the brax registry name
    obs_dim: int
    act_dim: int
    factor_names: tuple[str, ...]  # one per observation dimension, in observation order
    joint_names: tuple[str, ...]   # MuJoCo joint of each factor (for plot labels)
    termination: str               # human-readable termination rule (brax's code)
    d4rl_random: float             # D4RL reference returns for normalised scores
    d4rl_expert: float
    physics: PhysicsOptions        # options used for collection and evaluation
    physics_note: str              # why this setting
    episode_length: int = 1000     # truncation (timeout) limit
    dt: float = 0.008              # control step = frame_skip * timestep
    # where d4rl_random / d4rl_expert come from: "d4rl" (D4RL's published references) or
    # "measured" (our own simulator's random-policy / planner returns, docs/ENVS.md); for
    # "measured", D4RL's published pair is kept in d4rl_published for comparison only.
    reference: str = "d4rl"
    d4rl_published: tuple | None = None

    def __post_init__(self):
        if len(self.factor_names) != self.obs_dim or len(self.joint_names) != self.obs_dim:
            raise ValueError(f"{self.name}: factor/joint names must have obs_dim entries")

    @property
    def num_factors(self) -> int:
        return self.obs_dim

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["physics"] = self.physics.as_dict()
        d["factor_names"] = list(self.factor_names)
        d["joint_names"] = list(self.joint_names)
        return d


_HOPPER_JOINTS = ("rootz", "rooty", "thigh_joint", "leg_joint", "foot_joint")
_WALKER_JOINTS = _HOPPER_JOINTS + ("thigh_left_joint", "leg_left_joint", "foot_left_joint")
_CHEETAH_JOINTS = ("rootz", "rooty", "bthigh", "bshin", "bfoot", "fthigh", "fshin", "ffoot")


def _joints(pos_joints: tuple[str, ...]) -> tuple[str, ...]:
    return pos_joints + ("rootx",) + pos_joints


ENV_SPECS: dict[str, EnvSpec] = {
    "hopper": EnvSpec(
        name="hopper", obs_dim=11, act_dim=3,
        factor_names=_factor_names(6, 6), joint_names=_joints(_HOPPER_JOINTS),
        termination=("terminates when unhealthy: healthy iff torso z > 0.7, |qpos[2]| < 0.2 "
                     "and every |qpos[2:]|, |qvel| < 100 (healthy reward 1 also paid on the "
                     "terminal step); truncated at 1000 steps"),
        d4rl_random=-20.272305, d4rl_expert=3234.3,
        physics=FAST,
        physics_note=("iterations 1 / ls 4: ~4x faster; a PPO policy trained under it "
                      "scores the same under default MJX options (docs/ENVS.md)"),
        dt=0.008,
    ),
    "walker2d": EnvSpec(
        name="walker2d", obs_dim=17, act_dim=6,
        factor_names=_factor_names(9, 9), joint_names=_joints(_WALKER_JOINTS),
        termination=("terminates when unhealthy: healthy iff 0.8 < torso z < 2.0 and "
                     "-1 < qpos[2] < 1; truncated at 1000 steps"),
        d4rl_random=1.629008, d4rl_expert=4592.3,
        physics=MJX_DEFAULT,
        physics_note=("default MJX options (iterations 4 / ls 50): SAC under iterations 1 / "
                      "ls 4 stayed at 4-8 normalised for 300k steps; under these a SAC run "
                      "reached D4RL's medium level (docs/DATASETS.md)"),
        dt=0.008,
    ),
    "halfcheetah": EnvSpec(
        name="halfcheetah", obs_dim=17, act_dim=6,
        factor_names=_factor_names(9, 9), joint_names=_joints(_CHEETAH_JOINTS),
        termination="never terminates; truncated at 1000 steps",
        d4rl_random=-280.178953, d4rl_expert=12135.0,
        physics=MJX_DEFAULT,
        physics_note=("default MJX options (iterations 4 / ls 50): PPO under iterations 1 / "
                      "ls 4 went NaN within 256k steps"),
        dt=0.05,
    ),
}


def _maze_specs() -> dict[str, EnvSpec]:
    """maze2d-{umaze,medium,large}[-dense] (order_jax.maze). Normalisation: our own measured
    uniform-random and waypoint-planner returns (docs/results/maze-references.json); D4RL's
    v1 references (d4rl/pointmaze/__init__.py) beside them in d4rl_published."""
    # (episode length, measured random / planner returns sparse, dense, D4RL's sparse, dense)
    table = {
        "umaze": (300, MAZE_REFS["umaze"], (23.85, 161.86), (68.537689, 193.66285642381482)),
        "medium": (600, MAZE_REFS["medium"], (13.13, 277.39), (44.264742, 297.4552547777125)),
        "large": (800, MAZE_REFS["large"], (6.7, 273.99), (30.569041, 303.4857382709002)),
    }
    out = {}
    for layout, (length, ours, d4rl_sparse, d4rl_dense) in table.items():
        for reward, published in (("sparse", d4rl_sparse), ("dense", d4rl_dense)):
            name = f"maze2d-{layout}" + ("-dense" if reward == "dense" else "")
            lo, hi = ours[reward]
            out[name] = EnvSpec(
                name=name, obs_dim=4, act_dim=2, factor_names=("x", "y", "vx", "vy"),
                joint_names=("ball_x", "ball_y", "ball_x", "ball_y"),
                termination=f"never terminates; truncated at {length} steps",
                d4rl_random=lo, d4rl_expert=hi, physics=MAZE_PHYSICS,
                physics_note=("default MJX options (iterations 4 / ls 50): the conservative "
                              "choice (D4RL asks for 20 iterations); 1 / 4 not measured here"),
                episode_length=length, dt=0.01, reference="measured",
                d4rl_published=published)
    return out


#: measured (random, planner) returns per layout and reward: docs/results/maze-references.json
MAZE_REFS = {
    "umaze": {"sparse": (27.678, 222.718), "dense": (72.190611, 235.036385)},
    "medium": {"sparse": (19.207, 421.897), "dense": (45.036082, 436.784733)},
    "large": {"sparse": (13.477, 557.758), "dense": (41.48772, 578.076541)},
}
MAZE_PHYSICS = MJX_DEFAULT
ENV_SPECS.update(_maze_specs())


def get_spec(name: str) -> EnvSpec:
    """The EnvSpec of `name`; unknown names raise ValueError listing the known ones."""
    try:
        return ENV_SPECS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown environment {name!r}; known environments: "
                         f"{', '.join(sorted(ENV_SPECS))}") from None


def with_physics(env, physics: PhysicsOptions):
    """Writes solver options into the env's mjx model (brax System subclasses mjx.Model)."""
    sys = env.sys.tree_replace({
        "opt.iterations": int(physics.iterations),
        "opt.ls_iterations": int(physics.ls_iterations),
    })
    # brax keeps a copy of the solver iteration count for its own backends; keep them in step.
    sys = sys.replace(solver_iterations=int(physics.iterations))
    env.unwrapped.sys = sys
    return env


def physics_of(env) -> PhysicsOptions:
    """The solver options an env will actually step with (read back from its mjx model)."""
    opt = env.unwrapped.sys.opt
    return PhysicsOptions(iterations=int(opt.iterations), ls_iterations=int(opt.ls_iterations))


def make_env(name: str, physics: Any = None, *, terminate: bool = True):
    """The raw brax env `name` with backend="mjx" and physics options applied.

    physics: None -> the spec's setting; or PhysicsOptions / dict / 'default'.
    terminate=False (benchmarks only, hopper / walker2d): brax's terminate_when_unhealthy off,
    so every episode runs its full length (and the healthy reward is paid only while healthy)
    — not the task the datasets and results are for.
    No episode or auto-reset wrapper: `env.reset(key) -> State`, `env.step(state, action)
    -> State` (State.obs [obs_dim], .reward, .done). Callers count the 1000-step limit.
    """
    spec = get_spec(name)
    opts = spec.physics if physics is None else PhysicsOptions.from_any(physics)
    if not terminate and name not in ("hopper", "walker2d"):
        raise ValueError(f"make_env: terminate=False applies to hopper and walker2d, not {name!r}")
    from order_jax import maze

    with _models_on_local_device():
        if maze.is_maze(name):
            return with_physics(maze.MazeEnv(*maze.env_name_parts(name)), opts)
        from brax import envs as brax_envs  # heavy import (~3 s); keep module import light

        kwargs = {} if terminate else {"terminate_when_unhealthy": False}
        env = brax_envs.get_environment(name, backend="mjx", **kwargs)
        return with_physics(env, opts)


@contextlib.contextmanager
def _models_on_local_device():
    """Under jax.distributed, mjx.put_model with no device places the model on
    jax.devices()[0], which is process 0's: another process holds no data of it and cannot
    close over it in a program. While an env is built, put_model gets this process's first
    device instead. One process: nothing changes."""
    import jax

    if jax.process_count() == 1:
        yield
        return
    from unittest import mock

    from mujoco import mjx

    put_model = functools.partial(mjx.put_model, device=jax.local_devices()[0])
    with mock.patch.object(mjx, "put_model", put_model):
        yield


def make_training_env(name: str, physics: Any = None, episode_length: int | None = None):
    """The env wrapped as brax training code wants it: EpisodeWrapper(1000) + AutoReset +
    vmap. brax's PPO does this itself when given `make_env(...)` and wrap_env=True."""
    from brax.envs.wrappers import training as brax_training

    spec = get_spec(name)
    env = make_env(name, physics)
    return brax_training.wrap(env, episode_length=episode_length or spec.episode_length,
                              action_repeat=1)


def frame_skip(env) -> int:
    """Physics steps per env step (brax's `dt` over the physics timestep)."""
    base = getattr(env, "unwrapped", env)
    return int(round(float(base.dt) / float(base.sys.opt.timestep)))


def reset_step_fns(env):
    """(reset(key [B,2]) -> State[B], step(State[B], action [B,A]) -> State[B]), vmapped, not
    jitted, so they can be used inside a caller's jit / lax.scan."""
    import jax

    return jax.vmap(env.reset), jax.vmap(env.step)


def normalized_score(name: str, returns):
    """D4RL normalised score 100 * (R - random) / (expert - random), any array shape."""
    spec = get_spec(name)
    # jax arrays stay jax arrays (usable inside jit); lists/scalars become float64 numpy.
    r = returns if hasattr(returns, "dtype") else np.asarray(returns, dtype=np.float64)
    return 100.0 * (r - spec.d4rl_random) / (spec.d4rl_expert - spec.d4rl_random)

"""maze2d in MJX: D4RL's force-actuated point mass in the umaze / medium / large layouts.

Holds:
  LAYOUTS                  the three D4RL layouts ('#' wall, 'O' free, 'G' the goal cell).
  Layout, parse_layout(name)   walls [W, H] bool, free cells, the goal cell.
  WALL_OFFSET, cell_of(layout, xy), in_wall(layout, xy, radius)   geometry in qpos coordinates.
  maze_xml(layout)         the MJCF model: one slide-x / slide-y ball, one box per wall cell.
  MazeEnv(name, reward)    a brax PipelineEnv (backend "mjx"): reset(key) / step(state, action),
                           obs (x, y, vx, vy), no termination.
  reward_of(xy, goal, reward)   sparse 1[|xy - goal| <= 0.5] or dense exp(-|xy - goal|).
  env_name_parts(name), is_maze(name)   'maze2d-medium-dense' -> ('medium', 'dense').

Facts taken from D4RL (d4rl/pointmaze/maze_model.py, __init__.py): a sphere of radius 0.1 and
density 1000 (mass 4.19) on two slide joints with damping 1, no gravity, motors of gear 100
with ctrl in [-1, 1], timestep 0.01 with the Euler integrator and frame skip 1, frictionless
contacts (condim 1, margin 0.002); qvel clipped to [-5, 5] before every step; reset to a free
cell (goal cell included) + U(-0.1, 0.1) with qvel ~ N(0, 0.1^2); the goal is the layout's 'G'
cell, fixed.

Coordinates: D4RL puts the ball's body at (1.2, 1.2) and the wall of cell (w, h) at world
(w + 1, h + 1); the observation is the slide joints' qpos. In qpos coordinates the wall of
cell (w, h) is therefore centred at (w - 0.2, h - 0.2) (WALL_OFFSET), while the goal, the reset
locations and the waypoint controller use the integer cell centres (w, h). We build the model
directly in qpos coordinates (ball body at the origin, walls shifted by WALL_OFFSET): the same
geometry as D4RL's, seen from the observation. Cell index w is the layout's row, h its column.
D4RL's ground plane is left out: with no gravity and no z joint its contact never acts.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

LAYOUTS: dict[str, tuple[str, ...]] = {
    "umaze": (
        "#####",
        "#GOO#",
        "###O#",
        "#OOO#",
        "#####",
    ),
    "medium": (
        "########",
        "#OO##OO#",
        "#OO#OOO#",
        "##OOO###",
        "#OO#OOO#",
        "#O#OO#O#",
        "#OOO#OG#",
        "########",
    ),
    "large": (
        "############",
        "#OOOO#OOOOO#",
        "#O##O#O#O#O#",
        "#OOOOOO#OOO#",
        "#O####O###O#",
        "#OO#O#OOOOO#",
        "##O#O#O#O###",
        "#OO#OOO#OGO#",
        "############",
    ),
}

#: wall centres in qpos coordinates sit at cell - 0.2 (D4RL's body at 1.2, walls at cell + 1)
WALL_OFFSET = -0.2
BALL_RADIUS = 0.1
VELOCITY_CLIP = 5.0
GOAL_RADIUS = 0.5
REWARDS = ("sparse", "dense")


@dataclasses.dataclass(frozen=True)
class Layout:
    name: str
    walls: np.ndarray            # [W, H] bool, walls[w, h] for row w, column h
    free: np.ndarray             # [C, 2] int free cells (goal included), sorted (w, h)
    goal: tuple[int, int]

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.walls.shape)


def parse_layout(name: str) -> Layout:
    """The named layout; unknown names raise ValueError listing the known ones."""
    if name not in LAYOUTS:
        raise ValueError(f"unknown maze layout {name!r}; known: {', '.join(LAYOUTS)}")
    rows = LAYOUTS[name]
    walls = np.array([[c == "#" for c in r] for r in rows], bool)
    goals = [(w, h) for w, r in enumerate(rows) for h, c in enumerate(r) if c == "G"]
    if len(goals) != 1 or any(c not in "#OG" for r in rows for c in r):
        raise ValueError(f"maze layout {name!r}: expected '#', 'O' and exactly one 'G'")
    free = np.argwhere(~walls)     # row-major: sorted by (w, h), as D4RL sorts its cells
    return Layout(name, walls, free.astype(np.int32), goals[0])


def cell_of(layout: Layout, xy) -> np.ndarray:
    """The grid cell [.., 2] (int) that contains qpos position xy, from the wall geometry
    (cell (w, h) spans [w - 0.7, w + 0.3) x [h - 0.7, h + 0.3)); numpy, for tests/analysis."""
    return np.floor(np.asarray(xy, np.float64) - WALL_OFFSET + 0.5).astype(np.int64)


def in_wall(layout: Layout, xy, radius: float = 0.0) -> np.ndarray:
    """[..] bool: a disc of `radius` at xy overlaps a wall cell (or lies outside the grid);
    computed from the layout alone (numpy), independent of the simulator."""
    xy = np.asarray(xy, np.float64)
    W, H = layout.shape
    hit = np.zeros(xy.shape[:-1], bool)
    for w, h in np.argwhere(layout.walls):
        c = np.array([w, h], np.float64) + WALL_OFFSET
        gap = np.abs(xy - c) - 0.5                      # per-axis distance to the square
        if radius > 0:
            d = np.maximum(gap, 0.0)
            hit |= np.hypot(d[..., 0], d[..., 1]) < radius
        else:
            hit |= np.all(gap < 0, axis=-1)
    cells = cell_of(layout, xy)
    hit |= (cells[..., 0] < 0) | (cells[..., 0] >= W) | (cells[..., 1] < 0) | (cells[..., 1] >= H)
    return hit


def _touchable_walls(layout: Layout) -> list[tuple[int, int]]:
    """Wall cells with a free 4-neighbour: the only ones the ball can touch (a corner-only
    neighbour is shielded by the two walls beside it)."""
    W, H = layout.shape
    out = []
    for w, h in np.argwhere(layout.walls):
        for dw, dh in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            a, b = w + dw, h + dh
            if 0 <= a < W and 0 <= b < H and not layout.walls[a, b]:
                out.append((int(w), int(h)))
                break
    return out


def maze_xml(layout: Layout, iterations: int = 4, ls_iterations: int = 50) -> str:
    """The MJCF model in qpos coordinates (see the module docstring)."""
    walls = "\n".join(
        f'    <geom name="wall_{w}_{h}" type="box" pos="{w + WALL_OFFSET:.6g} '
        f'{h + WALL_OFFSET:.6g} 0" size="0.5 0.5 0.2" contype="2" conaffinity="1"/>'
        for w, h in _touchable_walls(layout))
    return f"""<mujoco model="point_maze_{layout.name}">
  <compiler inertiafromgeom="true" angle="radian" coordinate="local"/>
  <option timestep="0.01" gravity="0 0 0" integrator="Euler" iterations="{iterations}"
          ls_iterations="{ls_iterations}"/>
  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0.002" condim="1" contype="2"
          conaffinity="1"/>
  </default>
  <worldbody>
    <body name="particle" pos="0 0 0">
      <geom name="particle_geom" type="sphere" size="{BALL_RADIUS}" contype="1"/>
      <joint name="ball_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="ball_y" type="slide" pos="0 0 0" axis="0 1 0"/>
    </body>
{walls}
  </worldbody>
  <actuator>
    <motor joint="ball_x" ctrlrange="-1 1" ctrllimited="true" gear="100"/>
    <motor joint="ball_y" ctrlrange="-1 1" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>
"""


def reward_of(xy, goal, reward: str):
    """sparse: 1 within GOAL_RADIUS of the goal (inclusive, as D4RL), else 0; dense:
    exp(-distance). jax or numpy arrays [.., 2]."""
    import jax.numpy as jnp

    d = jnp.linalg.norm(jnp.asarray(xy) - jnp.asarray(goal, jnp.float32), axis=-1)
    if reward == "sparse":
        return (d <= GOAL_RADIUS).astype(jnp.float32)
    if reward == "dense":
        return jnp.exp(-d)
    raise ValueError(f"unknown maze reward {reward!r}; expected one of {', '.join(REWARDS)}")


def _pipeline_env_base():
    from brax.envs.base import PipelineEnv

    return PipelineEnv


class MazeEnv(_pipeline_env_base()):
    """maze2d point mass as a brax env (backend "mjx"): obs (x, y, vx, vy), action a 2-D force
    command in [-1, 1]^2, reward w.r.t. the layout's goal, never done. No episode counter: the
    callers count spec.episode_length, as for the locomotion envs."""

    def __init__(self, layout: str, reward: str = "sparse"):
        import mujoco
        from brax.io import mjcf

        if reward not in REWARDS:
            raise ValueError(f"unknown maze reward {reward!r}; expected one of {', '.join(REWARDS)}")
        self.layout = parse_layout(layout)
        self.reward_type = reward
        sys = mjcf.load_model(mujoco.MjModel.from_xml_string(maze_xml(self.layout)))
        super().__init__(sys=sys, backend="mjx", n_frames=1)

    @property
    def goal(self) -> np.ndarray:
        return np.asarray(self.layout.goal, np.float32)

    def reset(self, rng):
        import jax
        import jax.numpy as jnp
        from brax.envs.base import State

        k_cell, k_pos, k_vel = jax.random.split(rng, 3)
        free = jnp.asarray(self.layout.free, jnp.float32)
        cell = free[jax.random.randint(k_cell, (), 0, free.shape[0])]
        q = cell + jax.random.uniform(k_pos, (2,), minval=-0.1, maxval=0.1)
        qd = 0.1 * jax.random.normal(k_vel, (2,))
        ps = self.pipeline_init(q, qd)
        obs = jnp.concatenate([ps.qpos, ps.qvel])
        zero = jnp.zeros((), jnp.float32)
        return State(ps, obs, zero, zero, {}, {})

    def step(self, state, action):
        import jax.numpy as jnp

        ps = state.pipeline_state
        qd = jnp.clip(ps.qvel, -VELOCITY_CLIP, VELOCITY_CLIP)   # D4RL clips before stepping
        ps = ps.replace(qvel=qd, qd=qd)
        ps = self.pipeline_step(ps, jnp.clip(action, -1.0, 1.0))
        obs = jnp.concatenate([ps.qpos, ps.qvel])
        reward = reward_of(obs[:2], self.goal, self.reward_type)
        return state.replace(pipeline_state=ps, obs=obs, reward=reward,
                             done=jnp.zeros((), jnp.float32))


def env_name_parts(name: str) -> tuple[str, str] | None:
    """'maze2d-umaze' -> ('umaze', 'sparse'), 'maze2d-medium-dense' -> ('medium', 'dense');
    None for a name that is not a maze2d env."""
    if not isinstance(name, str) or not name.startswith("maze2d-"):
        return None
    rest = name[len("maze2d-"):]
    reward = "sparse"
    if rest.endswith("-dense"):
        rest, reward = rest[: -len("-dense")], "dense"
    return (rest, reward) if rest in LAYOUTS else None


def is_maze(name: Any) -> bool:
    return env_name_parts(name) is not None

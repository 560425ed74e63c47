"""Regenerate a D4RL maze2d-umaze-v1-style dataset with MuJoCo (the D4RL recipe).

The recipe follows D4RL (Fu et al. 2021), `d4rl/pointmaze/maze_model.py`,
`waypoint_controller.py`, `q_iteration.py` and `scripts/generation/generate_maze2d_datasets.py`:

- Point mass: a sphere of radius 0.1 (density 1000, so 4.19 kg) on two slide joints (damping 1),
  body at (1.2, 1.2), motors with gear 100 and ctrlrange [-1, 1]; no gravity; Euler integrator,
  timestep 0.01 s, one simulator step per env step; qvel clipped to [-5, 5] before every step.
  Maze cell (i, j) of the string (row i, column j) is a wall box at world (i + 1, j + 1), so in
  qpos coordinates (x = row, y = column) cell (i, j) spans [i - 0.7, i + 0.3] x [j - 0.7, j + 0.3].
- Controller: Q-iteration (50 iterations, discount 0.99, reward 1 on the target cell, five
  actions noop/up/down/left/right, illegal moves stay) on the grid gives a cell path; every
  waypoint but the last is the cell minus U(0, 0.2) per coordinate; PD control
  `a = 10 (wp - pos) - 1 * vel`, clipped to [-1, 1]. A waypoint counts as reached within 0.1
  with a per-step displacement under 0.1; the task is solved within 0.1 of the target cell.
- Episodes: when solved (or after 300 steps) the step is marked as a timeout, a new random goal
  (a free cell + U(-0.1, 0.1)) is drawn, and the point mass carries on without a reset.
- Rewards in the file are D4RL's sparse relabelling against the fixed evaluation goal (1, 1):
  1 within 0.5 of it, else 0 (`relabel_maze2d_rewards.py`). `terminals` are all false.

One deliberate difference: D4RL's script records the previous observation again at the first
step after each goal change (it skips `s = ns` on `done`); here every step records the state the
action was computed from, so `observations[:, :2] == infos/qpos` always holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from strl.errors import ConfigError
from strl.files import atomic_path, write_hdf5
from strl.memory import require_memory

__all__ = [
    "U_MAZE",
    "TIMESTEP_S",
    "MAX_EPISODE_STEPS",
    "parse_maze",
    "free_cells",
    "maze_xml",
    "require_mujoco",
    "PointMass",
    "WaypointController",
    "q_iteration",
    "generate",
    "write_d4rl",
]

# D4RL maze_model.U_MAZE; rows separated by "/". 'G' is the evaluation goal of maze2d-umaze-v1.
U_MAZE = "#####/#GOO#/###O#/#OOO#/#####"
TIMESTEP_S = 0.01  # MuJoCo option timestep in D4RL's point_maze()
MAX_EPISODE_STEPS = 300  # gym registration of maze2d-umaze-v1
GEAR = 100.0
QVEL_LIMIT = 5.0  # MazeEnv.clip_velocity
BODY_OFFSET = 1.2  # particle body position; walls sit at cell index + 1
SPARSE_RADIUS = 0.5  # MazeEnv sparse reward: 1 within 0.5 of the target
P_GAIN, D_GAIN = 10.0, -1.0  # WaypointController defaults
SOLVE_THRESH, VEL_THRESH = 0.1, 0.1
# Q-iteration actions in D4RL gridcraft order: noop, up, down, left, right as (d_row, d_col).
GRID_MOVES = ((0, 0), (0, -1), (0, 1), (-1, 0), (1, 0))


def parse_maze(spec: str = U_MAZE) -> np.ndarray:
    """Maze string -> (rows, cols) array of characters '#', 'O', 'G'."""
    rows = spec.strip().replace("\\", "/").split("/")
    if len({len(r) for r in rows}) != 1:
        raise ConfigError(f"maze rows differ in length: {spec!r}")
    arr = np.array([list(r) for r in rows])
    bad = set(arr.ravel()) - {"#", "O", "G"}
    if bad:
        raise ConfigError(f"unknown maze tiles {sorted(bad)} in {spec!r}")
    return arr


def free_cells(spec: str = U_MAZE) -> list[tuple[int, int]]:
    """D4RL's `empty_and_goal_locations`: sorted empty cells, then the goal cell(s)."""
    arr = parse_maze(spec)
    empty = sorted(zip(*np.where(arr == "O")))
    goal = list(zip(*np.where(arr == "G")))
    return [(int(i), int(j)) for i, j in empty + goal]


def goal_cell(spec: str = U_MAZE) -> tuple[int, int]:
    goals = list(zip(*np.where(parse_maze(spec) == "G")))
    if len(goals) != 1:
        raise ConfigError(f"maze needs exactly one goal 'G', has {len(goals)}")
    return int(goals[0][0]), int(goals[0][1])


def maze_xml(spec: str = U_MAZE) -> str:
    """The MJCF of D4RL's point_maze() (textures and sites left out: they do not simulate)."""
    arr = parse_maze(spec)
    walls = "\n".join(
        f'    <geom name="wall_{i}_{j}" type="box" conaffinity="1" pos="{i + 1.0} {j + 1.0} 0" size="0.5 0.5 0.2"/>'
        for i in range(arr.shape[0]) for j in range(arr.shape[1]) if arr[i, j] == "#"
    )
    return f"""<mujoco model="point_maze">
  <compiler inertiafromgeom="true" angle="radian"/>
  <option timestep="{TIMESTEP_S}" gravity="0 0 0" iterations="20" integrator="Euler"/>
  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0.002" condim="1" contype="2" conaffinity="1"/>
  </default>
  <worldbody>
    <geom name="ground" size="40 40 0.25" pos="0 0 -0.1" type="plane" contype="1" conaffinity="0"/>
    <body name="particle" pos="{BODY_OFFSET} {BODY_OFFSET} 0">
      <geom name="particle_geom" type="sphere" size="0.1" contype="1"/>
      <joint name="ball_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="ball_y" type="slide" pos="0 0 0" axis="0 1 0"/>
    </body>
{walls}
  </worldbody>
  <actuator>
    <motor joint="ball_x" ctrlrange="-1 1" ctrllimited="true" gear="{GEAR}"/>
    <motor joint="ball_y" ctrlrange="-1 1" ctrllimited="true" gear="{GEAR}"/>
  </actuator>
</mujoco>
"""


def require_mujoco() -> Any:
    """Import mujoco, or raise one clear line saying how to install it."""
    try:
        import mujoco
    except ImportError:
        raise ImportError("maze2d generation and evaluation need MuJoCo: pip install 'strl[maze2d]' "
                          "(or pip install mujoco)") from None
    return mujoco


class PointMass:
    """The maze2d point mass in MuJoCo: `reset(pos, vel)`, `step(action) -> (pos, vel)`."""

    def __init__(self, spec: str = U_MAZE) -> None:
        mj = require_mujoco()
        self._mj = mj
        self.model = mj.MjModel.from_xml_string(maze_xml(spec))
        self.data = mj.MjData(self.model)
        self.spec = spec

    def reset(self, pos: tuple[float, float], vel: tuple[float, float]) -> None:
        self._mj.mj_resetData(self.model, self.data)
        self.data.qpos[:] = pos
        self.data.qvel[:] = vel
        self._mj.mj_forward(self.model, self.data)

    @property
    def pos(self) -> tuple[float, float]:
        return float(self.data.qpos[0]), float(self.data.qpos[1])

    @property
    def vel(self) -> tuple[float, float]:
        return float(self.data.qvel[0]), float(self.data.qvel[1])

    def step(self, action: tuple[float, float]) -> None:
        """One env step: clip qvel to +-5, set ctrl (clipped to [-1, 1]), one mj_step of 0.01 s."""
        d = self.data
        np.clip(d.qvel, -QVEL_LIMIT, QVEL_LIMIT, out=d.qvel)
        d.ctrl[0] = min(1.0, max(-1.0, action[0]))
        d.ctrl[1] = min(1.0, max(-1.0, action[1]))
        self._mj.mj_step(self.model, d)


def q_iteration(spec: str, target: tuple[int, int], iterations: int = 50, discount: float = 0.99) -> np.ndarray:
    """Tabular Q-iteration on the grid (D4RL q_iteration with ent_wt 0): Q[row, col, action].

    Reward 1 for acting from the target cell, 0 elsewhere; a move into a wall stays put."""
    arr = parse_maze(spec)
    h, w = arr.shape
    nxt = np.zeros((h, w, len(GRID_MOVES), 2), np.int64)
    for i in range(h):
        for j in range(w):
            for a, (di, dj) in enumerate(GRID_MOVES):
                ni, nj = i + di, j + dj
                ok = 0 <= ni < h and 0 <= nj < w and arr[ni, nj] != "#"
                nxt[i, j, a] = (ni, nj) if ok else (i, j)
    reward = np.zeros((h, w, 1))
    reward[target] = 1.0
    q = np.zeros((h, w, len(GRID_MOVES)))
    for _ in range(iterations):
        v = q.max(-1)
        q = reward + discount * v[nxt[..., 0], nxt[..., 1]]
    return q


class WaypointController:
    """D4RL's WaypointController: grid waypoints from Q-iteration, PD control to the next one."""

    def __init__(self, spec: str, rng: np.random.Generator) -> None:
        self.spec = spec
        self._grid = parse_maze(spec)
        self.rng = rng
        self.target: tuple[int, int] | None = None
        self.waypoints: list[tuple[float, float]] = []
        self.index = 0
        self.prev = (0.0, 0.0)
        self._q: dict[tuple[int, int], np.ndarray] = {}

    def _new_target(self, pos: tuple[float, float], target: tuple[int, int]) -> None:
        if target not in self._q:  # Q-values depend on the target cell only; the waypoint noise is drawn per call
            self._q[target] = q_iteration(self.spec, target)
        q = self._q[target]
        start = cell = (int(round(pos[0])), int(round(pos[1])))
        waypoints = []
        for _ in range(100):  # D4RL's max_ts for the grid rollout
            di, dj = GRID_MOVES[int(np.argmax(q[cell]))]
            ni, nj = cell[0] + di, cell[1] + dj
            if self._grid[ni, nj] != "#":
                cell = (ni, nj)
            if cell == target:
                waypoints.append((float(cell[0]), float(cell[1])))
                break
            u = self.rng.uniform(size=2) * 0.2
            waypoints.append((cell[0] - float(u[0]), cell[1] - float(u[1])))
        # D4RL sets the previous location to the gridified start, so the first step counts as moving
        self.waypoints, self.index, self.prev, self.target = waypoints, 0, (float(start[0]), float(start[1])), target

    def action(self, pos: tuple[float, float], vel: tuple[float, float],
               goal: tuple[float, float]) -> tuple[tuple[float, float], bool]:
        """(clipped action, solved) for the current position, velocity and goal."""
        cell = (int(round(goal[0])), int(round(goal[1])))
        if self.target != cell:
            self._new_target(pos, cell)
        tx, ty = self.target  # type: ignore[misc]
        dist = math.hypot(pos[0] - tx, pos[1] - ty)
        moved = math.hypot(self.prev[0] - pos[0], self.prev[1] - pos[1])
        not_solved = dist >= SOLVE_THRESH or moved >= VEL_THRESH
        wx, wy = self.waypoints[self.index] if not_solved else (float(tx), float(ty))
        ax = P_GAIN * (wx - pos[0]) + D_GAIN * vel[0]
        ay = P_GAIN * (wy - pos[1]) + D_GAIN * vel[1]
        if not_solved and math.hypot(pos[0] - wx, pos[1] - wy) < SOLVE_THRESH and moved < VEL_THRESH:
            self.index = min(self.index + 1, len(self.waypoints) - 1)
        self.prev = pos
        return (min(1.0, max(-1.0, ax)), min(1.0, max(-1.0, ay))), not not_solved


@dataclass(frozen=True)
class _Draw:
    rng: np.random.Generator
    cells: list[tuple[int, int]]

    def location(self) -> tuple[float, float]:
        i, j = self.cells[int(self.rng.integers(len(self.cells)))]
        u = self.rng.uniform(-0.1, 0.1, size=2)
        return i + float(u[0]), j + float(u[1])


# What one step costs in the arrays below: observations 16, actions 8, goals 8, rewards 4, the
# qpos/qvel copies 16, timeouts and terminals 2 bytes; twice that while the HDF5 file is written.
BYTES_PER_STEP = 2 * (16 + 8 + 8 + 4 + 16 + 2)


def generate(steps: int, seed: int = 0, spec: str = U_MAZE, progress: bool = False) -> dict[str, np.ndarray]:
    """Run the recipe for `steps` env steps; arrays in the D4RL maze2d schema (keys as in the file)."""
    if steps < 1:
        raise ConfigError(f"steps must be >= 1, got {steps}")
    require_memory(steps * BYTES_PER_STEP, f"--steps {steps}")
    rng = np.random.default_rng(seed)
    draw = _Draw(rng, free_cells(spec))
    sim = PointMass(spec)
    ctrl = WaypointController(spec, rng)
    eval_goal = goal_cell(spec)
    goal = draw.location()
    start = draw.location()
    sim.reset(start, tuple(float(v) for v in rng.standard_normal(2) * 0.1))
    obs = np.zeros((steps, 4), np.float32)
    act = np.zeros((steps, 2), np.float32)
    goals = np.zeros((steps, 2), np.float32)
    timeouts = np.zeros(steps, bool)
    bar = _bar(steps, progress)
    ts = 0
    for t in range(steps):
        pos, vel = sim.pos, sim.vel
        a, done = ctrl.action(pos, vel, goal)
        done = done or ts >= MAX_EPISODE_STEPS
        obs[t] = (pos[0], pos[1], vel[0], vel[1])
        act[t], goals[t], timeouts[t] = a, goal, done
        sim.step(a)
        ts += 1
        if done:
            goal, ts = draw.location(), 0
        if bar is not None and (t + 1) % 10_000 == 0:
            bar.update(10_000)
    if bar is not None:
        bar.update(steps - bar.n)
        bar.close()
    rewards = (np.hypot(obs[:, 0] - eval_goal[0], obs[:, 1] - eval_goal[1]) <= SPARSE_RADIUS).astype(np.float32)
    return {
        "observations": obs, "actions": act, "rewards": rewards, "terminals": np.zeros(steps, bool),
        "timeouts": timeouts,
        "infos/goal": goals, "infos/qpos": obs[:, :2].copy(), "infos/qvel": obs[:, 2:].copy(),
    }


def _bar(total: int, enabled: bool):
    if not enabled:
        return None
    from strl.progress import bar

    return bar(total=total, desc="maze2d", unit="step", unit_scale=True)  # a log gets lines (strl.progress)


def write_d4rl(path: Path, data: dict[str, np.ndarray], attrs: dict[str, Any] | None = None) -> None:
    """Write arrays as a D4RL HDF5 file (gzip, as D4RL does), atomically (`strl.files`)."""
    def build(buf: Any) -> None:
        with h5py.File(buf, "w") as f:
            for key, value in data.items():
                f.create_dataset(key, data=value, compression="gzip")
            for key, value in (attrs or {}).items():
                f.attrs[key] = value

    with atomic_path(path) as tmp:
        write_hdf5(tmp, build)  # built in memory: a full disk is an OSError, not a crash inside libhdf5

"""Navigation controllers that need no learning: the baselines beside a learnt policy.

Each `make_*(env)` returns `act(state, key) -> action` over a batch of navigation env States
([n] leading axis; actions [n, 2] in the env's [-1, 1]^2 convention), jittable. They read what
a classical robot stack has: the pose (the physics state's qpos: x, y, yaw) and, for the
planner, the map.

- `straight_line`: turn toward the goal and drive at it (proportional heading control,
  slowing down while the heading error is large).
- `path_follower`: the shortest path on the map grid in the robot's configuration space,
  followed by pure pursuit (Coulter 1992). The path is the task's reference path
  (`NavTask.path`, computed in `tasks.barn` by an exact shortest-path search over the
  8-connected C-space grid, so it is the path A* with an admissible heuristic returns), from
  the start through the path's cell centres to the goal; the two legs outside the field (start
  to the first cell, last cell to the goal) are straight segments resampled into points as
  close as the cells, so the pursuit target is never further than needed on them either. Pure
  pursuit steers along the arc to the first path point at least `lookahead` metres away after
  the point nearest the robot; it turns on the spot when that point is behind.

Neither library we use (MJX, brax) has these; they are a few lines of geometry.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from gacl_jax.tasks import barn

CONTROLLERS = ("straight_line", "path_follower")
# points on each leg outside the field: its longest, last cell to goal, is 22 cells long at
# BARN's start and goal (barn.START_POSE, GOAL_XY), so this spaces them about a cell apart
LEG_POINTS = 24


def _to_action(env, v: jax.Array, omega: jax.Array) -> jax.Array:
    """(v m/s, omega rad/s) [n] -> actions [n, 2] (inverse of the env's command mapping)."""
    cfg = env.config
    a0 = 2.0 * (jnp.clip(v, cfg.v_min, cfg.v_max) - cfg.v_min) / (cfg.v_max - cfg.v_min) - 1.0
    a1 = jnp.clip(omega / cfg.omega_max, -1.0, 1.0)
    return jnp.stack([a0, a1], -1)


def _wrap(angle: jax.Array) -> jax.Array:
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def _steer(env, heading_error: jax.Array, curvature: jax.Array, speed: float) -> jax.Array:
    """Drive along `curvature` (1/m) at up to `speed`, slower while the heading error is large,
    on the spot (v = 0) while the target is behind; omega is capped at the env's limit and v
    lowered with it so that the arc is kept."""
    cfg = env.config
    v = speed * jnp.clip(jnp.cos(heading_error), 0.0, 1.0)
    omega = v * curvature
    too_fast = jnp.abs(omega) > cfg.omega_max
    v = jnp.where(too_fast, cfg.omega_max / jnp.maximum(jnp.abs(curvature), 1e-6), v)
    omega = jnp.where(too_fast, jnp.sign(curvature) * cfg.omega_max, omega)
    behind = jnp.abs(heading_error) > 0.5 * jnp.pi
    omega = jnp.where(behind, jnp.sign(heading_error) * cfg.omega_max, omega)
    return _to_action(env, jnp.where(behind, 0.0, v), omega)


def make_straight_line(env, speed: float = 1.0, gain: float = 2.0) -> Callable:
    """Heading control at the goal: an arc of curvature gain * heading error (1/m per rad)."""

    def act(state, key=None):
        pose = state.data.qpos[:, :3]
        to_goal = state.task.goal - pose[:, :2]
        error = _wrap(jnp.arctan2(to_goal[:, 1], to_goal[:, 0]) - pose[:, 2])
        return _steer(env, error, gain * error, speed)

    return act


def path_points(task: barn.NavTask, leg_points: int = LEG_POINTS) -> jax.Array:
    """The planned path of one task as points [MAX_PATH + 2 * leg_points + 2, 2] (metres), in
    order: the start, `leg_points` points evenly spaced on the segment from the start to the
    reference path's first cell centre, the cell centres (unused path slots repeat the last
    one), `leg_points` points evenly spaced on the segment from the last cell centre to the
    goal, the goal. A task without a path (path_length 0) gives the segment from start to goal."""
    used = jnp.arange(barn.MAX_PATH) < task.path_length
    cells = barn.cell_centre(task.path)
    start, goal = task.start[:2], task.goal
    first = jnp.where(task.path_length > 0, cells[0], goal)
    last = jnp.where(task.path_length > 0, cells[jnp.maximum(task.path_length - 1, 0)], goal)
    centres = jnp.where(used[:, None], cells, last)
    t = (jnp.arange(1, leg_points + 1, dtype=jnp.float32) / (leg_points + 1))[:, None]
    return jnp.concatenate([start[None], start + t * (first - start), centres, last + t * (goal - last),
                            goal[None]], 0)


def make_path_follower(env, speed: float = 1.0, lookahead: float = 0.45) -> Callable:
    """Pure pursuit along `path_points` with a fixed `lookahead` (metres)."""

    def one(pose, task):
        points = path_points(task)
        distance = jnp.linalg.norm(points - pose[:2], axis=-1)
        nearest = jnp.argmin(distance)
        index = jnp.arange(points.shape[0])
        ahead = (index > nearest) & (distance >= lookahead)
        target = points[jnp.where(jnp.any(ahead), jnp.argmax(ahead), points.shape[0] - 1)]
        to_target = target - pose[:2]
        error = _wrap(jnp.arctan2(to_target[1], to_target[0]) - pose[2])
        # pure pursuit: the arc through the robot, tangent to its heading, that meets the target
        curvature = 2.0 * jnp.sin(error) / jnp.maximum(jnp.linalg.norm(to_target), 1e-6)
        return error, curvature

    def act(state, key=None):
        error, curvature = jax.vmap(one)(state.data.qpos[:, :3], state.task)
        return _steer(env, error, curvature, speed)

    return act


def make(name: str, env) -> Callable:
    """The controller `name` (one of CONTROLLERS) for the navigation env `env`."""
    if name == "straight_line":
        return make_straight_line(env)
    if name == "path_follower":
        return make_path_follower(env)
    raise ValueError(f"controller must be one of {CONTROLLERS}, got {name!r}")

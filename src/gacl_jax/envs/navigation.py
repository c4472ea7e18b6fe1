"""Wheeled robot in BARN maps (MJX) with a 720-beam 270-degree LiDAR.

World (shared with `gacl_jax.tasks.barn`): cell (r, c) of the 30 x 30 map is centred at
x = (c + 0.5) * 0.15, y = (r + 0.5) * 0.15; the field spans x, y in [0, 4.5]; rows 0 and 29 are
walls (always, whatever the grid says); a walled entry corridor continues those walls over
x in [-5, 0] and is closed behind the start; past the field the space is open. The robot starts
at `task.start` (BARN: (-2.25, 2.25, yaw 0)) and succeeds within `goal_radius` of `task.goal`.

Design. Everything that collides is ONE MuJoCo heightfield over corridor and field, written per
env from the task grid into `hfield_data` (a model field, so tasks change without recompiling).
The grid is upsampled to `u = hfield_upsample` vertices per cell at cell_origin + (i + 0.5) * s,
s = 0.15 / u; obstacle vertices are high (1), free ones low (0), and one low vertex ring pads the
heightfield. The triangulated surface then crosses half height exactly on the cell edges, with
45-degree chamfers of s / 2 at some corners (u = 2: 3.75 cm). The corridor's closing wall sits on
the nearest vertex boundary at or behind x = -5 (u = 2: x = -5.025). The robot's chassis is a
horizontal capsule (0.42 x 0.31 m footprint) at the heightfield's half height, colliding with
the heightfield only (with collision="mjx": MJX collides heightfields with spheres, capsules and
boxes; the capsule costs 7 x 7 grid squares per check at u = 2). The LiDAR scans in the same
plane, exactly against the half-height level set of the same triangulated heightfield
(`gacl_jax.envs.lidar`), so what it sees is what collides. Obstacle sides are steep (1 m rise over s), so the capsule touches them
within 0.5 mm of where a vertical wall on the cell edge would be.

Dynamics: planar joints (slide x, slide y, hinge yaw) with velocity actuators; a command
(v, omega) drives the robot as a unicycle: every physics substep sets the world-frame velocity
targets (v cos yaw, v sin yaw, omega). One env step is `control_dt` = 0.2 s of `substeps`
(default 5, 0.04 s) MJX substeps; each substep ends with the position stage of the next one
(kinematics and collision), so every substep's end pose is checked for contact and the step's
data is consistent with its final pose. At 2 m/s the robot moves 8 cm per substep, far less than
the 0.15 m + 0.42 m it takes to pass an obstacle, so collisions cannot tunnel.
Collision test (`collision`): by default ("scene") the chassis capsule's distance to the
half-height level set that the LiDAR scans (the cached scene; `lidar.clearance`), with MJX then
computing no contacts at all; "mjx" uses MuJoCo's capsule-heightfield contacts instead. An
episode ends at its first contact, so no contact force is ever used, and with the field's steep
sides the two tests agree to within about 0.5 mm (the capsule's widest section is at the level
set's height; tested against MJX on real maps); a collision step's final pose then lacks MJX's
small push back. "scene" is the default because the heightfield contacts were nearly all of the
physics: on one H100 the env ran 2.0-2.5x and the whole GACL loop 2.07x faster with it
(benchmarks/RESULTS.md, 2026-12-14).

Actions are in [-1, 1]^2 (clipped): v = v_min + (a0 + 1) / 2 * (v_max - v_min) (default [-1, 2]
m/s, so a0 = 0 is 0.5 m/s) and omega = a1 * omega_max (default 3.14 rad/s). A NaN entry is
replaced by the action that commands zero for that component (a0 = -1/3 by default, a1 = 0),
and the steps with any NaN are counted in metrics['nan_actions'].

Observation (one frame; `frame_stack` frames, newest first): 720 LiDAR ranges scaled to [-1, 1]
(-1 = 0 m, 1 = lidar_range), x / 10, y / 10, cos yaw, sin yaw, goal distance / 10, cos and sin of
the goal's bearing in the robot frame, and the (repaired, clipped) action of the last step.

Reward: progress_reward * (decrease of the distance to the goal) - time_penalty per step,
- collision_penalty at a collision, + success_reward on success. The episode ends on success,
at the first collision or after episode_length steps (truncation).

Metrics (float32 [], valid when `done`): success, collision, timeout (0/1); return; length
(steps); speed (mean planar speed at the ends of the steps, m/s); progress (the largest share
of the reference path reached: the position projected onto the polyline of the path's cell
centres; 1 on success); nan_actions (steps with a NaN action); overflow (LiDAR segments of the
map beyond the `lidar_segments` budget, which the scan then misses; 0 on all real BARN maps).

Cost note: building a map's LiDAR scene (its level-set segments) costs about as much as a scan,
so it is built once per task, not per step: `state.info` caches the current task's scene and,
for `state.next_task`, its scene and the first observation of an episode on it (the start is
deterministic). A step then casts one scan and builds no scene, although under vmap the
auto-reset branch is computed for every env. A caller may still replace `next_task` directly
(base.py): a step finds the cache stale (the task differs from the one it was built for) and
rebuilds it inside a `lax.while_loop` that, under vmap, runs once if any env is stale and not
at all otherwise.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import pathlib
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from gacl_jax import validation as v
from gacl_jax.envs._mujoco import mjx, mujoco
from gacl_jax.envs import lidar
from gacl_jax.envs.base import (State, auto_reset, check_step_input, check_task_fields, episode_totals,
                                 render_poses)
from gacl_jax.tasks import barn

ASSET = pathlib.Path(__file__).parent / "assets" / "nav_jackal.xml"
SCAN_HEIGHT = 0.2  # metres: robot body, chassis capsule and LiDAR plane
HFIELD_HEIGHT = 1.0  # metres from low to high vertices
HFIELD_BASE = 0.1  # MuJoCo's base depth below the low vertices
POSITION_SCALE = 0.1  # observation scale of metres
COLLISION_CHECKS = ("mjx", "scene")
LIDAR_SCANS = {"spans": lidar.scan, "reference": lidar.scan_reference}  # equal ranges; see NavEnvConfig.lidar_scan
ACTUATOR_TIME_CONSTANT = 0.05  # seconds: mass / kv of the velocity actuators (nav_jackal.xml)
FRAME_SIZE = lidar.NUM_BEAMS + 9


@dataclasses.dataclass(frozen=True)
class NavEnvConfig:
    """The navigation environment."""

    episode_length: int = 400
    lidar_range: float = 5.0
    control_dt: float = 0.2  # seconds per env step
    substeps: int = 5  # physics substeps per env step
    collision: str = "scene"  # "scene" (the chassis vs the LiDAR's level set) or "mjx" (MJX contacts); see NavEnv
    hfield_upsample: int = 2  # heightfield vertices per map cell and axis
    lidar_segments: int = 768  # budget of level-set segments of the field (real maps: 77-435)
    # "spans" (lidar.scan) or "reference" (lidar.scan_reference, the brute-force scan it is tested
    # against): the same ranges; the reference is there to measure the fast one against
    lidar_scan: str = "spans"
    frame_stack: int = 1
    v_min: float = -1.0
    v_max: float = 2.0
    omega_max: float = 3.14
    goal_radius: float = 0.4
    progress_reward: float = 1.0  # per metre of decrease of the distance to the goal
    time_penalty: float = 0.01  # per step
    collision_penalty: float = 1.0
    success_reward: float = 20.0

    # Fields added since runs were first saved: name -> the value every run before it ran with
    # (Config.from_dict fills it into an older config.json; see config.upgrade_fields).
    ADDED: ClassVar[dict[str, str]] = {"lidar_scan": "reference"}

    def __post_init__(self):
        v.positive("nav.episode_length", self.episode_length, integer=True)
        v.require(isinstance(self.lidar_range, (int, float)) and 0 < self.lidar_range <= 30.0, "nav.lidar_range",
                  f"must be in (0, 30] m, got {self.lidar_range!r}")
        v.positive("nav.control_dt", self.control_dt)
        v.positive("nav.substeps", self.substeps, integer=True)
        v.one_of("nav.collision", self.collision, COLLISION_CHECKS)
        v.require(self.control_dt / self.substeps <= ACTUATOR_TIME_CONSTANT + 1e-9, "nav.substeps",
                  f"control_dt / substeps must be <= {ACTUATOR_TIME_CONSTANT} s (explicit Euler with the "
                  f"velocity actuators), got {self.control_dt / self.substeps:.3g} s")
        v.positive("nav.hfield_upsample", self.hfield_upsample, integer=True)
        v.positive("nav.lidar_segments", self.lidar_segments, integer=True)
        v.one_of("nav.lidar_scan", self.lidar_scan, tuple(LIDAR_SCANS))
        v.positive("nav.frame_stack", self.frame_stack, integer=True)
        for name in ("v_min", "v_max", "omega_max", "goal_radius", "progress_reward", "time_penalty",
                     "collision_penalty", "success_reward"):
            value = getattr(self, name)
            v.require(isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value),
                      f"nav.{name}", f"must be a finite number, got {value!r}")
        v.require(self.v_min <= 0 < self.v_max, "nav.v_min", f"must satisfy v_min <= 0 < v_max, got "
                  f"v_min={self.v_min!r}, v_max={self.v_max!r}")
        v.positive("nav.omega_max", self.omega_max)
        v.positive("nav.goal_radius", self.goal_radius)
        for name in ("progress_reward", "time_penalty", "collision_penalty", "success_reward"):
            v.non_negative(f"nav.{name}", getattr(self, name))


@dataclasses.dataclass(frozen=True)
class _Layout:
    """Where the heightfield's vertices lie (numpy, fixed by the upsampling factor u).

    Vertex (i, j) of the heightfield is at x = (j + j0 + 0.5) s, y = (i - 1 + 0.5) s: the map's
    vertices are rows 1 .. 30u, columns -j0 .. -j0 + 30u - 1; column `field_col - 1` is the last
    corridor column, column 1 the closing wall, columns 0 and -1 and rows 0 and -1 the low ring.
    """

    u: int
    spacing: float
    nrow: int
    ncol: int
    field_col: int  # heightfield column of the map's first vertex column

    @classmethod
    def build(cls, u: int) -> "_Layout":
        s = barn.CELL_SIZE / u
        corridor = math.ceil(barn.CORRIDOR_LENGTH / s - 1e-6)  # free corridor vertex columns
        field_col = corridor + 2  # ring, closing wall, corridor
        return cls(u=u, spacing=s, nrow=barn.GRID_SIZE * u + 2, ncol=field_col + barn.GRID_SIZE * u + 1,
                   field_col=field_col)

    @property
    def origin(self) -> tuple[float, float]:
        """World (x, y) of vertex (0, 0)."""
        return ((-self.field_col + 0.5) * self.spacing, -0.5 * self.spacing)

    @property
    def wall_end(self) -> float:
        """x of the corridor's closing wall face."""
        return -(self.field_col - 2) * self.spacing

    def corridor_high(self) -> np.ndarray:
        """bool [nrow, field_col]: the fixed vertices left of the map (ring, closing wall, corridor)."""
        u = self.u
        high = np.zeros((self.nrow, self.field_col), bool)
        high[1:1 + u, 1:] = True
        high[-1 - u:-1, 1:] = True
        high[1:-1, 1] = True
        return high


class NavEnv:
    """The navigation environment (Brax-style pure `reset` / `step` over `State`, see base.py)."""

    action_size = 2
    xml_path = str(ASSET)  # the MJCF the model is compiled from

    def __init__(self, config: NavEnvConfig | None = None, barn_config: barn.BarnConfig | None = None):
        self.config = config = NavEnvConfig() if config is None else config
        v.require(isinstance(config, NavEnvConfig), "nav", f"must be a NavEnvConfig, got {type(config).__name__}")
        self.barn_config = barn.BarnConfig() if barn_config is None else barn_config
        v.require(isinstance(self.barn_config, barn.BarnConfig), "barn",
                  f"must be a BarnConfig, got {type(self.barn_config).__name__}")
        self.layout = layout = _Layout.build(config.hfield_upsample)
        self.mj_model = _build_model(layout, config.control_dt / config.substeps)
        chassis = mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, "chassis_collision")
        self._chassis_radius, self._chassis_half_length = (float(x) for x in self.mj_model.geom_size[chassis, :2])
        if config.collision == "scene":  # MJX computes no contacts at all; `step` checks the capsule itself
            self.mj_model.geom_contype[chassis] = 0
        # this process's first device, not jax.devices()[0]: under jax.distributed that one
        # belongs to host 0, and closing over it fails on every other host
        self.sys = mjx.put_model(self.mj_model, device=jax.local_devices()[0])
        self.n_substeps = config.substeps
        self.observation_size = FRAME_SIZE * config.frame_stack
        self._corridor_high = jnp.asarray(layout.corridor_high())
        corridor = jax.jit(functools.partial(lidar.hfield_cross_section, origin=layout.origin, spacing=layout.spacing,
                                             max_segments=64))(layout.corridor_high())
        keep = np.asarray(corridor.valid)
        rows = {f: np.asarray(getattr(corridor, f))[keep] for f in ("kind", "offset", "lo", "hi", "valid")}
        self._corridor_scene = lidar.Scene(**rows, dropped=np.int32(0))
        at_rest = mujoco.MjData(self.mj_model)  # at the origin of the empty heightfield: no contact
        mujoco.mj_forward(self.mj_model, at_rest)
        self._data_template = mjx.put_data(self.mj_model, at_rest, device=jax.local_devices()[0])

    # ---- the world of a task ----------------------------------------------------------------

    def hfield_high(self, grid: jax.Array) -> jax.Array:
        """bool [nrow, ncol]: which heightfield vertices are high for the map `grid` (uint8 [30, 30],
        nonzero = obstacle; rows 0 and 29 are walls whatever they hold). Jittable."""
        u, n = self.layout.u, barn.GRID_SIZE
        cells = jnp.asarray(grid) != 0
        cells = cells.at[0].set(True).at[n - 1].set(True)
        field = jnp.repeat(jnp.repeat(cells, u, axis=0), u, axis=1)
        field = jnp.pad(field, ((1, 1), (0, 1)))
        return jnp.concatenate([self._corridor_high, field], axis=1)

    def hfield_data(self, grid: jax.Array) -> jax.Array:
        """float32 [nrow * ncol]: `hfield_data` of the map, MuJoCo's layout (row-major, rows along y)."""
        return self.hfield_high(grid).astype(jnp.float32).ravel()

    def chassis_clearance(self, high: jax.Array, scene: lidar.Scene, pose: jax.Array) -> jax.Array:
        """float32 []: signed distance (m) of the chassis capsule at `pose` (x, y, yaw) from the
        obstacles of a map (`high`: its `hfield_high`; `scene`: its level set), negative when it
        overlaps one: `collision="scene"`'s contact test. A capsule clear of every segment counts
        as inside when the heightfield vertex nearest its centre is high (it is then at least a
        radius from the boundary, where the nearest vertex, 0.053 m away at most, lies on its
        side)."""
        heading = jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])]) * self._chassis_half_length
        outside = lidar.clearance(scene, pose[:2] - heading, pose[:2] + heading, self._chassis_radius)
        x0, y0 = self.layout.origin
        col = jnp.clip(jnp.round((pose[0] - x0) / self.layout.spacing).astype(jnp.int32), 0, self.layout.ncol - 1)
        row = jnp.clip(jnp.round((pose[1] - y0) / self.layout.spacing).astype(jnp.int32), 0, self.layout.nrow - 1)
        inside = high[row, col]
        return jnp.where(inside, -outside - 2 * self._chassis_radius, outside)

    def model_for_task(self, task: barn.NavTask) -> mjx.Model:
        """The MJX model with this task's map in its heightfield. Jittable, vmappable."""
        return self.sys.replace(hfield_data=self.hfield_data(task.grid))

    def scene(self, grid: jax.Array) -> lidar.Scene:
        """The LiDAR's geometry for a map: fixed corridor segments + the field's level set. Jittable."""
        high = self.hfield_high(grid)
        first = self.layout.field_col - 1  # one corridor column, so squares at x = 0 are included
        x0, y0 = self.layout.origin
        field = lidar.hfield_cross_section(high[:, first:], (x0 + first * self.layout.spacing, y0),
                                           self.layout.spacing, self.config.lidar_segments)
        corridor = jax.tree.map(jnp.asarray, self._corridor_scene)
        return lidar.union(corridor, field)

    # ---- reset / step -------------------------------------------------------------------------

    def reset(self, key: jax.Array, task: barn.NavTask) -> State:
        """Start an episode on `task` (one NavTask, no batch axis; vmap for a batch)."""
        _check_task(task)
        data = self._start_data(task)
        scene, obs = self._episode_start(task)
        zero = jnp.float32(0.0)
        metrics = _fresh_metrics(scene.dropped, self._progress(task, data.qpos[:2]))
        info = {"truncation": zero, "final_obs": obs, "steps": jnp.int32(0), "rng": key, "scene": scene,
                "next_scene": scene, "next_obs": obs, "next_cached_for": task}
        return State(data=data, obs=obs, reward=zero, done=zero, metrics=metrics, info=info, task=task,
                     next_task=task)

    def step(self, state: State, action: jax.Array) -> State:
        """One env step (`control_dt` seconds); auto-resets to `state.next_task` when done."""
        cfg = self.config
        check_step_input(state, action, self.observation_size, self.action_size)
        action, nan_action = self._repair_action(action)
        v_cmd, omega = self._command(action)
        task = state.task
        model = self.model_for_task(task)
        start_pose = state.data.qpos
        high = self.hfield_high(task.grid) if cfg.collision == "scene" else None  # once, not per substep

        def substep(data, _):
            yaw = data.qpos[2]
            data = data.replace(ctrl=jnp.stack([v_cmd * jnp.cos(yaw), v_cmd * jnp.sin(yaw), omega]))
            data = _advance(model, data)
            return data, jnp.min(_contact(data).dist) if cfg.collision == "mjx" else data.qpos

        data, per_substep = jax.lax.scan(substep, state.data, None, length=cfg.substeps)
        if cfg.collision == "scene":  # every substep's end pose against the scene, after the loop:
            # the physics never reads the test, and one pass over the scene for all poses reads
            # it once per env step instead of once per substep
            per_substep = jax.vmap(self.chassis_clearance, in_axes=(None, None, 0))(
                high, state.info["scene"], per_substep)
        pose = data.qpos
        collision = jnp.min(per_substep) < 0
        before = jnp.linalg.norm(task.goal - start_pose[:2])
        after = jnp.linalg.norm(task.goal - pose[:2])
        success = (after < cfg.goal_radius) & ~collision
        steps = state.info["steps"] + 1
        terminated = collision | success
        truncated = (steps >= cfg.episode_length) & ~terminated
        done = terminated | truncated
        reward = (cfg.progress_reward * (before - after) - cfg.time_penalty - cfg.collision_penalty * collision
                  + cfg.success_reward * success).astype(jnp.float32)

        # This step's observation: one scan of the cached scene (see the cost note above).
        scene = state.info["scene"]
        frame = self._frame(scene, pose, task.goal, action)
        obs = jnp.concatenate([frame, state.obs[:FRAME_SIZE * (cfg.frame_stack - 1)]])
        next_task = state.next_task
        next_scene, next_obs = self._next_episode_start(state)

        prev = jax.tree.map(lambda m, f: jnp.where(state.done > 0, f, m), state.metrics,
                            _fresh_metrics(scene.dropped, jnp.float32(0.0)))
        episode_return, length = episode_totals(state, reward)
        speed = jnp.linalg.norm(data.qvel[:2])
        metrics = {
            "return": episode_return,
            "length": length,
            "speed": prev["speed"] + (speed - prev["speed"]) / length,
            "progress": jnp.where(success, 1.0, jnp.maximum(prev["progress"], self._progress(task, pose[:2]))),
            "success": success.astype(jnp.float32),
            "collision": collision.astype(jnp.float32),
            "timeout": truncated.astype(jnp.float32),
            "nan_actions": prev["nan_actions"] + nan_action,
            "overflow": scene.dropped.astype(jnp.float32),
        }

        key, _ = jax.random.split(state.info["rng"])
        info = {"truncation": truncated.astype(jnp.float32), "final_obs": obs, "steps": steps, "rng": key,
                "scene": scene, "next_scene": next_scene, "next_obs": next_obs, "next_cached_for": next_task}
        stepped = State(data=data, obs=obs, reward=reward, done=done.astype(jnp.float32), metrics=metrics, info=info,
                        task=task, next_task=next_task)
        # the auto-reset's hook: the next episode's start from the cache (its scene and first
        # observation), not `reset(next_task)`, which would build the scene and scan it again
        fresh = stepped.replace(data=self._start_data(next_task), obs=next_obs, task=next_task,
                                info=dict(info, steps=jnp.int32(0), scene=next_scene))
        return auto_reset(stepped.done, stepped, fresh)

    # ---- pieces -------------------------------------------------------------------------------

    def _episode_start(self, task: barn.NavTask) -> tuple[lidar.Scene, jax.Array]:
        """(the task's LiDAR scene, the first observation float32 [obs_size] of an episode on it)."""
        scene = self.scene(task.grid)
        frame = self._frame(scene, self._start_data(task).qpos, task.goal, self._neutral_action())
        return scene, jnp.tile(frame, self.config.frame_stack)

    def _next_episode_start(self, state: State) -> tuple[lidar.Scene, jax.Array]:
        """`_episode_start(state.next_task)` from the cache in `state.info`, rebuilt when stale
        (`next_task` replaced since the cache was made). The rebuild sits in a while loop, not a
        cond: under vmap a cond computes both branches for every env, whereas a while loop runs
        its body only while some env needs it, so a batch with no stale env pays one compare.
        The body reads the task through the loop's flag: a body that only reads loop-invariant
        values is hoisted out of the loop by XLA's invariant code motion and then runs every
        step whether any env is stale or not (it did: 2.7x the cost of the step's own scan)."""
        info = state.info
        stale = jnp.any(jnp.stack([jnp.any(a != b) for a, b in zip(jax.tree.leaves(state.next_task),
                                                                     jax.tree.leaves(info["next_cached_for"]))]))

        def rebuild(carry):
            needed = carry[0]  # loop-variant, True here: keeps the rebuild inside the loop
            task = jax.tree.map(lambda x: jnp.where(needed, x, jnp.zeros_like(x)), state.next_task)
            return jnp.bool_(False), self._episode_start(task)

        _, (scene, obs) = jax.lax.while_loop(lambda carry: carry[0], rebuild,
                                             (stale, (info["next_scene"], info["next_obs"])))
        return scene, obs

    def _start_data(self, task: barn.NavTask):
        """MJX data at the task's start, at rest, without running MJX's position stage: that is
        C MuJoCo's at the origin of the empty map (no contact). For this planar robot (joints
        at its centre of mass, no gravity) mass matrix, actuator moments and dof frames do not
        depend on the pose, and the first substep redoes kinematics and collision at its end
        pose; only the geometry poses (xpos, geom_xpos) stay the template's until then. This
        keeps a second copy of the heightfield collision out of `step` (its auto-reset)."""
        start = jnp.asarray(task.start, jnp.float32)
        return self._data_template.replace(qpos=start, qvel=jnp.zeros(3, jnp.float32))

    def _neutral_action(self) -> jax.Array:
        """The action that commands v = 0, omega = 0."""
        cfg = self.config
        return jnp.array([-1.0 - 2.0 * cfg.v_min / (cfg.v_max - cfg.v_min), 0.0], jnp.float32)

    def _repair_action(self, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(action clipped to [-1, 1] with NaN entries made neutral, 1.0 if it held a NaN)."""
        action = jnp.asarray(action, jnp.float32)
        nan = jnp.isnan(action)
        action = jnp.clip(jnp.where(nan, self._neutral_action(), action), -1.0, 1.0)
        return action, jnp.any(nan).astype(jnp.float32)

    def _command(self, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        cfg = self.config
        v_cmd = cfg.v_min + 0.5 * (action[0] + 1.0) * (cfg.v_max - cfg.v_min)
        return v_cmd, action[1] * cfg.omega_max

    def _frame(self, scene: lidar.Scene, pose: jax.Array, goal: jax.Array, action: jax.Array) -> jax.Array:
        """One observation frame, float32 [FRAME_SIZE]."""
        ranges = LIDAR_SCANS[self.config.lidar_scan](scene, pose, self.config.lidar_range)
        to_goal = goal - pose[:2]
        bearing = jnp.arctan2(to_goal[1], to_goal[0]) - pose[2]
        return jnp.concatenate([
            2.0 * ranges / self.config.lidar_range - 1.0,
            POSITION_SCALE * pose[:2], jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])]),
            jnp.stack([POSITION_SCALE * jnp.linalg.norm(to_goal), jnp.cos(bearing), jnp.sin(bearing)]),
            action,
        ]).astype(jnp.float32)

    def _progress(self, task: barn.NavTask, xy: jax.Array) -> jax.Array:
        """Share of the reference path (polyline of cell centres) up to the projection of `xy`."""
        points = barn.cell_centre(task.path)
        a, b = points[:-1], points[1:]
        used = jnp.arange(a.shape[0]) < task.path_length - 1
        ab = b - a
        length = jnp.linalg.norm(ab, axis=-1)
        t = jnp.clip(jnp.sum((xy - a) * ab, -1) / jnp.maximum(length ** 2, 1e-12), 0.0, 1.0)
        dist = jnp.linalg.norm(a + t[:, None] * ab - xy, axis=-1)
        length = jnp.where(used, length, 0.0)
        before = jnp.cumsum(length) - length
        nearest = jnp.argmin(jnp.where(used, dist, jnp.inf))
        total = jnp.sum(length)
        return jnp.where(total > 0, (before[nearest] + t[nearest] * length[nearest]) / jnp.maximum(total, 1e-12),
                         0.0).astype(jnp.float32)

    # ---- for the curriculum and the benchmarks --------------------------------------------------

    def return_range(self, task: barn.NavTask) -> tuple[jax.Array, jax.Array]:
        """(low [], high []) episode returns for the teacher's normalisation. Jittable.

        high: an upper bound reached by driving straight to the goal at v_max: the progress
        reward of the whole start-to-goal distance, the success bonus, less the time penalty of
        the fewest steps that can get within the goal radius.
        low: the worse of colliding at once and timing out where it started, i.e.
        -(collision_penalty + time_penalty * episode_length). Returns below `low` take many steps
        of driving away from the goal (the corridor is closed behind the start).
        """
        cfg = self.config
        distance = jnp.linalg.norm(jnp.asarray(task.goal, jnp.float32) - jnp.asarray(task.start, jnp.float32)[:2])
        steps = jnp.maximum(jnp.ceil((distance - cfg.goal_radius) / (cfg.v_max * cfg.control_dt)), 1.0)
        high = cfg.progress_reward * distance + cfg.success_reward - cfg.time_penalty * steps
        low = -(cfg.collision_penalty + cfg.time_penalty * cfg.episode_length)
        return jnp.float32(low), high.astype(jnp.float32)

    def sample_target_tasks(self, key: jax.Array, n: int) -> barn.NavTask:
        """`n` BARN-style tasks from the map generator with this env's `barn_config` (leading axis n)."""
        return barn.generate(key, n, self.barn_config)

    def render(self, states_or_data, task: barn.NavTask, *, width: int = 640, height: int = 480,
               camera: mujoco.MjvCamera | str | None = None) -> np.ndarray:
        """uint8 [T, height, width, 3] frames of the robot on `task`'s map (one task, no batch axis).

        `states_or_data`: a State or mjx Data with a leading time axis (or without: one frame),
        or qpos float [T, 3]. `camera`: a camera name, an MjvCamera, or None for an overview of
        corridor and field. Offscreen through `mujoco.Renderer` (on a headless CPU use
        MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa, or egl on a GPU).
        """
        data = states_or_data.data if isinstance(states_or_data, State) else states_or_data
        qpos = np.asarray(getattr(data, "qpos", data), np.float64).reshape(-1, 3)
        model = _build_model(self.layout, self.config.control_dt / self.config.substeps)
        model.hfield_data[:] = np.asarray(self.hfield_data(task.grid))
        if camera is None:
            camera = mujoco.MjvCamera()
            camera.lookat[:] = (0.5 * (self.layout.wall_end + barn.GRID_SIZE * barn.CELL_SIZE) + 1.0, 2.25, 0.0)
            camera.distance, camera.elevation, camera.azimuth = 11.0, -65.0, 90.0
        return render_poses(model, qpos, height, width, camera)


def _build_model(layout: _Layout, timestep: float) -> mujoco.MjModel:
    """The MjModel of nav_jackal.xml with the heightfield sized and placed for `layout`."""
    spec = mujoco.MjSpec.from_file(str(ASSET))
    hfield = spec.hfield("map")
    hfield.nrow, hfield.ncol = layout.nrow, layout.ncol
    half_x, half_y = 0.5 * (layout.ncol - 1) * layout.spacing, 0.5 * (layout.nrow - 1) * layout.spacing
    hfield.size = [half_x, half_y, HFIELD_HEIGHT, HFIELD_BASE]
    hfield.userdata = np.zeros(layout.nrow * layout.ncol).tolist()
    x0, y0 = layout.origin
    spec.geom("map").pos = [x0 + half_x, y0 + half_y, SCAN_HEIGHT - 0.5 * HFIELD_HEIGHT]
    spec.body("robot").pos = [0.0, 0.0, SCAN_HEIGHT]
    model = spec.compile()
    model.opt.timestep = timestep
    return model


def _advance(model: mjx.Model, data):
    """One physics substep: mjx.step's stages, with the position stage (kinematics, collision)
    moved to the end so that the returned data's contacts belong to its pose. As in
    `mjx.forward`, a model without constraint rows (collision="scene": no contacts) skips the
    constraint solver: `mjx.solve` would still run its Newton iterations and line search on
    zero rows (2.7x the XLA ops of a plain `mjx.step` per substep, measured on the CPU)."""
    data = mjx.fwd_velocity(model, data)
    data = mjx.fwd_actuation(model, data)
    data = mjx.fwd_acceleration(model, data)
    if _constraint_rows(data) == 0:
        data = data.replace(qacc=data.qacc_smooth)
    else:
        data = mjx.solve(model, data)
    data = mjx.euler(model, data)
    return mjx.fwd_position(model, data)


def _constraint_rows(data) -> int:
    """Rows of the constraint Jacobian (a static shape)."""
    return int(_data_field(data, "efc_J").shape[0])


def _contact(data):
    """The MJX contact struct."""
    return _data_field(data, "contact")


def _data_field(data, name: str):
    """A field of MJX's Data that newer MJX keeps in `Data._impl` (older: on Data itself)."""
    impl = getattr(data, "_impl", None)
    return getattr(impl, name) if impl is not None and hasattr(impl, name) else getattr(data, name)


def _fresh_metrics(dropped: jax.Array, progress: jax.Array) -> dict:
    zero = jnp.float32(0.0)
    return {"return": zero, "length": zero, "speed": zero, "progress": jnp.asarray(progress, jnp.float32),
            "success": zero, "collision": zero, "timeout": zero, "nan_actions": zero,
            "overflow": jnp.asarray(dropped, jnp.float32)}


def _check_task(task) -> None:
    """TaskError for a malformed task given outside jit (traced values are not checked)."""
    fields = {"grid": (barn.GRID_SIZE, barn.GRID_SIZE), "start": (3,), "goal": (2,), "path": (barn.MAX_PATH, 2),
              "path_length": ()}
    if not check_task_fields(task, barn.NavTask, fields):
        return
    for name in fields:
        value = np.asarray(getattr(task, name))
        if name == "grid":
            barn.check_grids(value)
        elif name in ("path", "path_length"):
            if not np.issubdtype(value.dtype, np.integer):
                raise v.TaskError(f"task.{name}: expected an integer dtype, got {value.dtype}")
        elif not np.all(np.isfinite(value)):
            raise v.TaskError(f"task.{name}: must be finite, got {value.tolist()}")
    length = int(np.asarray(task.path_length))
    if not 0 <= length <= barn.MAX_PATH:
        raise v.TaskError(f"task.path_length: must be in [0, {barn.MAX_PATH}], got {length}")

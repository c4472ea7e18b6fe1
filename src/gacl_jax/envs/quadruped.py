"""Torque-controlled quadruped walking through rugged terrain under a ceiling (MJX).

The scene is the robot of `assets/quadruped.xml` (Go1-sized, 12 torque motors) in a corridor of
two heightfields on the task grid (`gacl_jax.tasks.terrain`):
  floor:   an ordinary heightfield; heights floor_range[0] + data * span.
  ceiling: the same grid turned upside down by a 180 degree rotation about the horizontal axis
           (1, 1, 0)/sqrt(2) (quat (0, 1/sqrt2, 1/sqrt2, 0)): it swaps x and y and flips z, so
           the ceiling's local rows run along world x and, unlike a flip about x or y, it
           triangulates every grid cell along the same diagonal as the floor. The vertical gap
           between the two surfaces is then smallest at a vertex, where the task sets it.
           Heights: ceiling_range[1] - data * span.
Each env gets its task's heights through `model_for_task(task)`, which writes the normalised
[0, 1] elevations into `mjx.Model.hfield_data` (vmapped over envs like any other input).

Control at 50 Hz (`control_dt`), physics at the model's 4 ms timestep: `n_substeps` = 5.
  control="torque" (the paper): torque = action * limit (23.7 Nm hips and thighs, 35.55 Nm knees).
  control="pd":     target = default pose + pd_action_scale * action; torque =
                    kp * (target - q) - kd * qdot, recomputed every substep, clipped to the limits
                    (defaults kp = 40 Nm/rad, kd = 1 Nm s/rad, 0.5 rad per unit action: the robot
                    stands at about 0.255 m with zero action).
Actions are clipped to [-1, 1]; NaN actions count as 0.

Observation (float32 [510]), in the body frame unless noted:
  [0:3] projected gravity, [3:6] base linear velocity (m/s), [6:9] base angular velocity * 0.25,
  [9:21] joint angles - default pose, [21:33] joint velocities * 0.05, [33:45] previous action,
  [45:48] goal direction in the heading frame (unit x, y) and distance / corridor length,
  [48:279] floor heights and [279:510] ceiling heights minus the base height, clipped to
  [-1, 1] m, bilinear on the task grid at 21 x 11 points 0.1 m apart centred on the base and
  turned with its heading (index = 11 * ix + iy, ix along the heading, iy to its left).

Reward per step: progress_weight * (forward base displacement, m) + success_bonus on success
- fall_penalty on a fall - collision_penalty if the trunk or a thigh touches floor or ceiling
(contacts="feet": the trunk touches the ceiling)
- torque_penalty * mean((torque / limit)^2) - action_rate_penalty * mean((a - a_prev)^2).
An episode ends on success (base x >= goal x), a fall (base below fall_height above the floor
under it, tilt beyond max_tilt, leaving the corridor, or a non-finite physics state), or the
time limit (`truncation`). Then the env resets to `state.next_task` (base.py). A reset sets only
qpos/qvel of `state.data` (the start pose, at rest); `mjx.step` derives everything else, so
derived fields (xpos, contacts) of a just-reset state are refreshed by its next step.
"""
from __future__ import annotations

import dataclasses
import functools
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from gacl_jax import validation as v
from gacl_jax.envs._mujoco import brax_math as bmath
from gacl_jax.envs._mujoco import mjx, mujoco
from gacl_jax.envs.base import (State, auto_reset, check_step_input, check_task_fields, episode_totals,
                                 render_poses)
from gacl_jax.tasks import terrain
from gacl_jax.tasks.terrain import TerrainConfig, TerrainTask

ASSET = pathlib.Path(__file__).parent / "assets" / "quadruped.xml"
DEFAULT_POSE = np.array([0.0, 0.9, -1.8] * 4, np.float32)  # (abduction, hip, knee) for FR, FL, RR, RL
FEET = ("FR_foot", "FL_foot", "RR_foot", "RL_foot")
BUMPERS = ("trunk_front", "trunk_rear", "FR_thigh", "FL_thigh", "RR_thigh", "RL_thigh")
CONTACT_SETS = ("full", "feet")
_HFIELD_BASE = 0.1  # depth of the heightfield prisms below their surface (m)


@dataclasses.dataclass(frozen=True)
class QuadrupedEnvConfig:
    """The quadruped environment."""

    episode_length: int = 1000  # control steps (20 s at 50 Hz)
    control: str = "torque"  # "torque" (the paper) or "pd"
    contacts: str = "full"  # "full" (20 geom pairs) or "feet" (6; see build_mj_model)
    solver_iterations: int = 4  # Newton iterations per physics step (MuJoCo Playground's Go1: 1)
    ls_iterations: int = 8  # line-search steps per Newton iteration (Playground's Go1: 5)
    control_dt: float = 0.02  # 50 Hz; a whole number of 4 ms physics steps
    kp: float = 40.0  # PD gains of control="pd" (Nm/rad, Nm s/rad)
    kd: float = 1.0
    pd_action_scale: float = 0.5  # rad of target offset per unit action
    base_height: float = 0.30  # spawn height of the base above the floor
    init_noise: float = 0.05  # uniform joint-angle noise at reset (rad)
    fall_height: float = 0.10  # base this close to the floor below it: a fall
    max_tilt: float = 1.0  # rad between body up and world up: a fall
    contact_distance: float = 1e-3  # a contact this close (m) counts as touching
    scan_shape: tuple = (21, 11)  # height samples along heading x across
    scan_spacing: float = 0.1
    progress_weight: float = 10.0
    success_bonus: float = 10.0
    fall_penalty: float = 10.0
    collision_penalty: float = 0.05
    torque_penalty: float = 0.005
    action_rate_penalty: float = 0.005

    def __post_init__(self):
        v.positive("quadruped.episode_length", self.episode_length, integer=True)
        v.one_of("quadruped.control", self.control, ("torque", "pd"))
        v.one_of("quadruped.contacts", self.contacts, CONTACT_SETS)
        v.positive("quadruped.solver_iterations", self.solver_iterations, integer=True)
        v.positive("quadruped.ls_iterations", self.ls_iterations, integer=True)
        for name in ("control_dt", "kp", "pd_action_scale", "base_height", "fall_height", "max_tilt",
                     "scan_spacing"):
            v.positive(f"quadruped.{name}", getattr(self, name))
        for name in ("kd", "init_noise", "contact_distance", "progress_weight", "success_bonus", "fall_penalty",
                     "collision_penalty", "torque_penalty", "action_rate_penalty"):
            v.non_negative(f"quadruped.{name}", getattr(self, name))
        v.require(self.fall_height < self.base_height, "quadruped.fall_height", "must be below quadruped.base_height")
        s = self.scan_shape
        v.require(isinstance(s, tuple) and len(s) == 2 and all(isinstance(n, int) and n >= 1 for n in s),
                  "quadruped.scan_shape", f"must be two ints >= 1, got {s!r}")


def build_mj_model(terrain_config: TerrainConfig = TerrainConfig(), contacts: str = "full") -> mujoco.MjModel:
    """The C MuJoCo model: the robot plus floor and ceiling heightfields on the task grid.

    contacts="full": the asset's filtering, 20 geom pairs (feet and calves with the floor,
      trunk capsules and thighs with floor and ceiling).
    contacts="feet": 6 pairs, as MuJoCo Playground's legged robots use: the feet with the floor
      and the two trunk capsules with the ceiling. Calves and thighs pass through floor and
      ceiling, and the trunk through the floor (a trunk that low is a fall anyway: fall_height
      0.10 m > the trunk radius 0.057 m). Cheaper physics at some loss of fidelity on rough
      floors and low ceilings; the README lists it with the deviations.
    """
    v.one_of("quadruped.contacts", contacts, CONTACT_SETS)
    spec = mujoco.MjSpec.from_file(str(ASSET))
    if contacts == "feet":
        for geom in spec.geoms:
            if geom.name.endswith(("calf", "thigh")):
                geom.contype = 0
    nx, ny = terrain_config.grid_shape
    length, width = terrain_config.length, terrain_config.width
    lo, hi = terrain_config.floor_range
    c_lo, c_hi = terrain_config.ceiling_range
    spec.add_hfield(name="floor", nrow=ny, ncol=nx, size=[length / 2, width / 2, hi - lo, _HFIELD_BASE],
                    userdata=[0.0] * (nx * ny))
    spec.add_hfield(name="ceiling", nrow=nx, ncol=ny, size=[width / 2, length / 2, c_hi - c_lo, _HFIELD_BASE],
                    userdata=[0.0] * (nx * ny))
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="floor",
                            pos=[length / 2, 0.0, lo], contype=0, conaffinity=3 if contacts == "full" else 1,
                            condim=3, friction=[1.0, 0.02, 0.01], rgba=[0.55, 0.5, 0.42, 1])
    r = np.sqrt(0.5)
    spec.worldbody.add_geom(name="ceiling", type=mujoco.mjtGeom.mjGEOM_HFIELD, hfieldname="ceiling",
                            pos=[length / 2, 0.0, c_hi], quat=[0.0, r, r, 0.0], contype=0, conaffinity=2,
                            condim=3, rgba=[0.4, 0.45, 0.6, 0.5])
    return spec.compile()


def hfield_elevations(task: TerrainTask, terrain_config: TerrainConfig = TerrainConfig()) -> jax.Array:
    """float32 [2 * nx * ny]: the task as the model's normalised hfield data (floor, then ceiling)."""
    for name in ("floor", "ceiling"):
        shape = tuple(jnp.shape(getattr(task, name)))
        if shape != tuple(terrain_config.grid_shape):
            raise v.TaskError(f"{name}: one task's heightmap must have shape {tuple(terrain_config.grid_shape)} "
                              f"(vmap over batches), got {shape}")
    lo, hi = terrain_config.floor_range
    c_lo, c_hi = terrain_config.ceiling_range
    floor = jnp.clip((task.floor - lo) / (hi - lo), 0.0, 1.0)
    ceiling = jnp.clip((c_hi - task.ceiling) / (c_hi - c_lo), 0.0, 1.0)
    # floor rows run along y (row-major [ny, nx]); the rotated ceiling's rows run along x ([nx, ny])
    return jnp.concatenate([floor.T.reshape(-1), ceiling.reshape(-1)]).astype(jnp.float32)


class QuadrupedEnv:
    """`gj.envs.make("quadruped")`: pure reset/step over `State` (see `gacl_jax.envs.base`)."""

    action_size = 12
    xml_path = str(ASSET)  # the MJCF the model is compiled from

    def __init__(self, config: QuadrupedEnvConfig | None = None, terrain_config: TerrainConfig | None = None):
        self.config = config if config is not None else QuadrupedEnvConfig()
        self.terrain_config = terrain_config if terrain_config is not None else TerrainConfig()
        self.mj_model = build_mj_model(self.terrain_config, self.config.contacts)
        self.mj_model.opt.iterations = self.config.solver_iterations
        self.mj_model.opt.ls_iterations = self.config.ls_iterations
        # this process's first device (under jax.distributed, jax.devices()[0] is host 0's)
        self.sys = mjx.put_model(self.mj_model, impl="jax", device=jax.local_devices()[0])
        steps = self.config.control_dt / self.mj_model.opt.timestep
        v.require(abs(steps - round(steps)) < 1e-6, "quadruped.control_dt",
                  f"must be a multiple of the physics timestep {self.mj_model.opt.timestep}")
        self.n_substeps = int(round(steps))
        self.torque_limit = jnp.asarray(self.mj_model.actuator_ctrlrange[:, 1], jnp.float32)
        self.default_pose = jnp.asarray(DEFAULT_POSE)
        self._data0 = mjx.make_data(self.sys, device=jax.local_devices()[0])
        self.n_contacts = int(self._data0._impl.contact.dist.shape[0])
        gid = functools.partial(mujoco.mj_name2id, self.mj_model, mujoco.mjtObj.mjOBJ_GEOM)
        self._feet = jnp.array([gid(f) for f in FEET])
        self._bumpers = jnp.array([gid(b) for b in BUMPERS])
        self._floor = jnp.array([gid("floor")])
        self._surfaces = jnp.array([gid("floor"), gid("ceiling")])
        sx, sy = self.config.scan_shape
        h = self.config.scan_spacing
        gx, gy = np.meshgrid((np.arange(sx) - (sx - 1) / 2) * h, (np.arange(sy) - (sy - 1) / 2) * h, indexing="ij")
        self._scan_offsets = jnp.asarray(np.stack([gx.ravel(), gy.ravel()], -1), jnp.float32)  # [sx*sy, 2]
        self.observation_size = 48 + 2 * sx * sy

    # ---- tasks -------------------------------------------------------------------------------

    def sample_target_tasks(self, key: jax.Array, n: int, level=None) -> TerrainTask:
        """`n` corridors from `terrain.generate`, with levels drawn from U(0, 1) or, given
        `level` (a number in [0, 1]), all at that difficulty level."""
        return terrain.generate(key, n, self.terrain_config, level=level)

    def model_for_task(self, task: TerrainTask) -> mjx.Model:
        """The MJX model with this task's floor and ceiling in `hfield_data`."""
        return self.sys.replace(hfield_data=hfield_elevations(task, self.terrain_config))

    def return_range(self, task: TerrainTask) -> tuple:
        """(low [], high []) episode return bounds on `task` (jittable).

        high: walking straight from the start to the goal with no penalty,
              progress_weight * (goal_x - start_x) + success_bonus (exact but for the last
              step's overshoot past the goal).
        low:  every term at its worst: walking back to x = 0 (where the corridor ends: a fall),
              the fall penalty, and the full collision, torque and action-rate penalties at
              every step of a full-length episode. A guaranteed bound, well below what
              policies reach in practice.
        """
        c = self.config
        start_x, goal_x = task.start[..., 0], task.goal[..., 0]
        high = c.progress_weight * (goal_x - start_x) + c.success_bonus
        per_step = c.collision_penalty + c.torque_penalty + 4.0 * c.action_rate_penalty
        low = -c.progress_weight * start_x - c.fall_penalty - c.episode_length * per_step
        return low, high

    # ---- reset / step ------------------------------------------------------------------------

    def reset(self, key: jax.Array, task: TerrainTask) -> State:
        """A new episode on `task` (one TerrainTask, no batch axis; vmap for a batch) at its start
        pose (joint angles jittered by init_noise)."""
        grid = tuple(self.terrain_config.grid_shape)
        check_task_fields(task, TerrainTask, {"floor": grid, "ceiling": grid, "start": (3,), "goal": (2,)})
        key, k_noise = jax.random.split(key)
        data = self._initial_data(k_noise, task)
        zeros = jnp.zeros(self.action_size, jnp.float32)
        obs = self._observe(data.qpos, data.qvel, zeros, task)
        z = jnp.float32(0.0)
        info = {"truncation": z, "final_obs": obs, "steps": jnp.int32(0), "rng": key, "prev_action": zeros,
                "start_x": data.qpos[0], "episode_feet3": z, "episode_collisions": z}
        metrics = {"success": z, "distance": z, "footstep_efficiency": z, "return": z, "length": z,
                   "trunk_collisions": z}
        return State(data=data, obs=obs, reward=z, done=z, metrics=metrics, info=info, task=task, next_task=task)

    def step(self, state: State, action: jax.Array) -> State:
        """One 50 Hz control step: `n_substeps` physics steps, reward, metrics, auto-reset."""
        c = self.config
        check_step_input(state, action, self.observation_size, self.action_size)
        action = jnp.clip(jnp.nan_to_num(jnp.asarray(action, jnp.float32)), -1.0, 1.0)
        model = self.model_for_task(state.task)
        data, effort, collided = self._physics(model, state.data, action)
        qpos, qvel = data.qpos, data.qvel
        x_prev = state.data.qpos[0]
        base = qpos[:3]
        up_z = bmath.rotate(jnp.array([0.0, 0.0, 1.0]), qpos[3:7])[2]
        floor_below = terrain.interpolate(state.task.floor, base[:2], self.terrain_config)
        half_width = self.terrain_config.width / 2
        finite = jnp.all(jnp.isfinite(qpos)) & jnp.all(jnp.isfinite(qvel))
        fell = ((base[2] - floor_below < c.fall_height) | (up_z < jnp.cos(c.max_tilt))
                | (jnp.abs(base[1]) > half_width) | (base[0] < 0.0) | ~finite)
        success = (base[0] >= state.task.goal[0]) & ~fell
        feet = self._touching(data, self._feet, self._floor)  # [4]
        reward = (c.progress_weight * (base[0] - x_prev) + c.success_bonus * success - c.fall_penalty * fell
                  - c.collision_penalty * collided - c.torque_penalty * effort
                  - c.action_rate_penalty * jnp.mean((action - state.info["prev_action"]) ** 2))
        reward = jnp.where(finite, reward, -c.fall_penalty).astype(jnp.float32)
        terminated = success | fell
        steps = state.info["steps"] + 1
        truncated = (steps >= c.episode_length) & ~terminated
        done = (terminated | truncated).astype(jnp.float32)
        obs = self._observe(qpos, qvel, action, state.task)
        obs = jnp.where(finite, obs, 0.0)
        ep_return, length = episode_totals(state, reward)
        ep_feet3 = state.info["episode_feet3"] + (jnp.sum(feet) >= 3)
        ep_collisions = state.info["episode_collisions"] + collided
        distance = jnp.where(finite, base[0], x_prev) - state.info["start_x"]
        metrics = {"success": success.astype(jnp.float32), "distance": distance,
                   "footstep_efficiency": ep_feet3 / length, "return": ep_return, "length": length,
                   "trunk_collisions": ep_collisions}
        info = dict(state.info, truncation=truncated.astype(jnp.float32), final_obs=obs, steps=steps,
                    prev_action=action, episode_feet3=ep_feet3, episode_collisions=ep_collisions)
        stepped = state.replace(data=data, obs=obs, reward=reward, done=done, metrics=metrics, info=info)
        return auto_reset(done, stepped, self.reset(state.info["rng"], state.next_task))

    # ---- pieces ------------------------------------------------------------------------------

    def _initial_data(self, key: jax.Array, task: TerrainTask) -> mjx.Data:
        """Data at the start pose. Only qpos/qvel are set: `mjx.step` derives the rest."""
        x, y, yaw = task.start[0], task.start[1], task.start[2]
        z = terrain.interpolate(task.floor, task.start[:2], self.terrain_config) + self.config.base_height
        quat = jnp.array([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)])
        noise = jax.random.uniform(key, (12,), minval=-self.config.init_noise, maxval=self.config.init_noise)
        qpos = jnp.concatenate([jnp.stack([x, y, z]), quat, self.default_pose + noise])
        return self._data0.replace(qpos=qpos.astype(jnp.float32), qvel=jnp.zeros(self.sys.nv, jnp.float32))

    def _physics(self, model: mjx.Model, data: mjx.Data, action: jax.Array) -> tuple:
        """Run the substeps. Returns (data, mean squared normalised torque, 1.0 if a bumper touched)."""
        c = self.config

        def substep(carry, _):
            d, collided = carry
            if c.control == "torque":
                torque = action * self.torque_limit
            else:
                target = self.default_pose + c.pd_action_scale * action
                torque = c.kp * (target - d.qpos[7:]) - c.kd * d.qvel[6:]
                torque = jnp.clip(torque, -self.torque_limit, self.torque_limit)
            d = mjx.step(model, d.replace(ctrl=torque))
            bumped = jnp.any(self._touching(d, self._bumpers, self._surfaces))
            collided = jnp.maximum(collided, bumped.astype(jnp.float32))
            return (d, collided), jnp.mean((torque / self.torque_limit) ** 2)

        (data, collided), effort = jax.lax.scan(substep, (data, jnp.float32(0.0)), None, length=self.n_substeps)
        return data, jnp.mean(effort), collided

    def _touching(self, data: mjx.Data, geoms: jax.Array, surfaces: jax.Array) -> jax.Array:
        """bool [len(geoms)]: whether each geom has a contact closer than contact_distance with
        one of `surfaces` (MJX contact slots are static, so the geom ids fold to constants)."""
        contact = data._impl.contact
        g1, g2 = contact.geom[:, 0], contact.geom[:, 1]
        on_surface = jnp.isin(g1, surfaces) | jnp.isin(g2, surfaces)
        close = on_surface & (contact.dist < self.config.contact_distance)
        mine = (g1[None, :] == geoms[:, None]) | (g2[None, :] == geoms[:, None])
        return jnp.any(mine & close[None, :], axis=-1)

    def _observe(self, qpos: jax.Array, qvel: jax.Array, prev_action: jax.Array, task: TerrainTask) -> jax.Array:
        """float32 [observation_size] from the generalised coordinates (layout in the module doc)."""
        base, quat = qpos[:3], qpos[3:7]
        gravity = bmath.inv_rotate(jnp.array([0.0, 0.0, -1.0]), quat)
        lin_vel = bmath.inv_rotate(qvel[:3], quat)
        ang_vel = qvel[3:6]  # a free joint's angular velocity is already in the body frame
        forward = bmath.rotate(jnp.array([1.0, 0.0, 0.0]), quat)
        yaw = jnp.arctan2(forward[1], forward[0])
        cos, sin = jnp.cos(yaw), jnp.sin(yaw)
        to_world = jnp.array([[cos, -sin], [sin, cos]])
        to_goal = to_world.T @ (task.goal - base[:2])
        dist = jnp.linalg.norm(to_goal)
        goal = jnp.concatenate([to_goal / jnp.maximum(dist, 1e-6), dist[None] / self.terrain_config.length])
        points = base[:2] + self._scan_offsets @ to_world.T
        floor = terrain.interpolate(task.floor, points, self.terrain_config) - base[2]
        ceiling = terrain.interpolate(task.ceiling, points, self.terrain_config) - base[2]
        return jnp.concatenate([
            gravity, lin_vel, 0.25 * ang_vel, qpos[7:] - self.default_pose, 0.05 * qvel[6:], prev_action, goal,
            jnp.clip(floor, -1.0, 1.0), jnp.clip(ceiling, -1.0, 1.0),
        ]).astype(jnp.float32)

    # ---- rendering ---------------------------------------------------------------------------

    def render(self, trajectory, task: TerrainTask, height: int = 240, width: int = 320,
               camera: str = "track") -> np.ndarray:
        """Frames uint8 [T, height, width, 3] of one env's trajectory with mujoco.Renderer.

        trajectory: a `State` with a leading time axis, or qpos float [T, nq] (or [nq]).
        task: the unbatched task the trajectory ran on. Offscreen GL is needed: on a CPU
        machine `MUJOCO_GL=egl` (Mesa) or `MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa`.
        """
        qpos = np.asarray(trajectory.data.qpos if isinstance(trajectory, State) else trajectory, np.float64)
        qpos = qpos.reshape(-1, self.mj_model.nq)
        model = build_mj_model(self.terrain_config)
        model.hfield_data[:] = np.asarray(hfield_elevations(task, self.terrain_config))
        return render_poses(model, qpos, height, width, camera)

"""The navigation env: physics against C MuJoCo, no tunnelling, rewards, metrics, auto-reset, errors.

Every test runs the same jitted, vmapped reset / step on batches of B tasks (one compile each).
"""
import functools
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gacl_jax as gj
from gacl_jax.envs import lidar, navigation
from gacl_jax.tasks import barn

B = 4
START = barn.START_POSE
GOAL = barn.GOAL_XY
RADIUS, HALF_LENGTH = 0.155, 0.055  # the chassis capsule of nav_jackal.xml


def walls_only():
    grid = np.zeros((barn.GRID_SIZE, barn.GRID_SIZE), np.uint8)
    grid[[0, -1]] = 1
    return grid


def straight_path(row=15):
    return np.array([[row, c] for c in range(barn.GRID_SIZE)])


def make_task(grid, path, start=START, goal=GOAL):
    """A NavTask from a grid and a reference path of (row, col) cells."""
    padded = np.full((barn.MAX_PATH, 2), -1, np.int32)
    padded[:len(path)] = path
    return barn.NavTask(grid=jnp.asarray(grid, jnp.uint8), start=jnp.asarray(start, jnp.float32),
                        goal=jnp.asarray(goal, jnp.float32), path=jnp.asarray(padded),
                        path_length=jnp.int32(len(path)))


def stack(tasks):
    return jax.tree.map(lambda *x: jnp.stack(x), *tasks)


def pose_of(obs):
    """(x, y, yaw) float64 [..., 3] from observation frames."""
    obs = np.asarray(obs, np.float64)
    n = lidar.NUM_BEAMS
    return np.stack([obs[..., n] / navigation.POSITION_SCALE, obs[..., n + 1] / navigation.POSITION_SCALE,
                     np.arctan2(obs[..., n + 3], obs[..., n + 2])], axis=-1)


@pytest.fixture(scope="module")
def nav():
    env = gj.envs.make("nav")
    return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


def run(step, state, actions, n):
    """n steps with fixed actions [B, 2]; returns the list of states after each step."""
    states = []
    for _ in range(n):
        state = step(state, actions)
        states.append(state)
    return states


def c_mujoco_rollout(env, grid, start, action, n):
    """Reference: the same unicycle commands in C MuJoCo (mj_step per substep). Returns the poses
    [n, 3] and planar speeds [n] at the end of each env step."""
    model = navigation._build_model(env.layout, env.mj_model.opt.timestep)
    model.hfield_data[:] = np.asarray(env.hfield_data(grid))
    data = mujoco.MjData(model)
    data.qpos[:] = start
    cfg = env.config
    v = cfg.v_min + 0.5 * (action[0] + 1.0) * (cfg.v_max - cfg.v_min)
    omega = action[1] * cfg.omega_max
    poses, speeds = [], []
    for _ in range(n):
        for _ in range(env.n_substeps):
            data.ctrl[:] = [v * np.cos(data.qpos[2]), v * np.sin(data.qpos[2]), omega]
            mujoco.mj_step(model, data)
        poses.append(data.qpos.copy())
        speeds.append(np.linalg.norm(data.qvel[:2]))
    return np.array(poses), np.array(speeds)


def polyline_progress(path, xy):
    """Reference progress: nearest point of a densely sampled polyline of cell centres (NumPy)."""
    points = (np.asarray(path, np.float64)[:, ::-1] + 0.5) * barn.CELL_SIZE
    dense, arc, total = [], [], 0.0
    for a, b in zip(points[:-1], points[1:]):
        t = np.linspace(0.0, 1.0, 2001)[:, None]
        dense.append(a + t * (b - a))
        arc.append(total + t[:, 0] * np.linalg.norm(b - a))
        total += np.linalg.norm(b - a)
    dense, arc = np.concatenate(dense), np.concatenate(arc)
    return arc[np.argmin(np.linalg.norm(dense - xy, axis=1))] / total


def test_episodes_in_the_walled_world_match_c_mujoco(nav, barn_real):
    """Straight to the goal (success), a left curve (into the wall), backwards (into the closing
    wall), and NaN actions (stand still): poses against C MuJoCo, rewards, metrics, auto-reset."""
    env, reset, step = nav
    cfg = env.config
    real_path = barn_real["paths"][0][:barn_real["path_lengths"][0]]
    tasks = stack([make_task(walls_only(), straight_path()), make_task(walls_only(), real_path),
                   make_task(walls_only(), straight_path()), make_task(walls_only(), straight_path())])
    actions = jnp.array([[1.0, 0.0], [0.5, 0.1], [-1.0, 0.0], [np.nan, np.nan]], jnp.float32)
    first = reset(jax.random.split(jax.random.key(0), B), tasks)
    states = run(step, first, actions, 30)
    done = np.array([np.asarray(s.done) for s in states])  # [T, B]
    ends = [int(np.argmax(done[:, b])) if done[:, b].any() else None for b in range(B)]
    assert ends[3] is None and all(e is not None for e in ends[:3])
    poses = np.array([pose_of(s.info["final_obs"][:, :navigation.FRAME_SIZE]) for s in states])  # [T, B, 3]
    low, high = jax.vmap(env.return_range)(tasks)

    for b in range(3):
        end = ends[b]
        ref_poses, ref_speeds = c_mujoco_rollout(env, walls_only(), START, np.asarray(actions[b]), end + 1)
        # up to a contact MJX and C MuJoCo agree (their heightfield contact responses differ)
        agree = end + 1 if b == 0 else end
        np.testing.assert_allclose(poses[:agree, b], ref_poses[:agree], atol=2e-3)
        m = jax.tree.map(lambda x: float(x[b]), states[end].metrics)
        rewards = np.array([float(s.reward[b]) for s in states[:end + 1]])
        dist = np.linalg.norm(np.vstack([START[:2], poses[:end + 1, b, :2]]) - GOAL, axis=1)
        expected = cfg.progress_reward * (dist[:-1] - dist[1:]) - cfg.time_penalty
        expected[-1] += cfg.success_reward if b == 0 else -cfg.collision_penalty
        np.testing.assert_allclose(rewards, expected, atol=5e-3)
        assert m["length"] == end + 1 and m["timeout"] == 0 and m["nan_actions"] == 0 and m["overflow"] == 0
        assert m["return"] == pytest.approx(rewards.sum(), abs=1e-3)
        assert m["speed"] == pytest.approx(ref_speeds.mean(), abs=1e-2 if b == 0 else 0.1)
        assert float(low[b]) <= m["return"] <= float(high[b])
        path = np.asarray(tasks.path[b][:int(tasks.path_length[b])])
        ref_progress = max(polyline_progress(path, p[:2]) for p in poses[:end + 1, b])
        assert m["progress"] == pytest.approx(1.0 if b == 0 else ref_progress, abs=2e-3)
        # auto-reset: the next episode starts on the same task
        after = jax.tree.map(lambda x: x[b], states[end])
        np.testing.assert_allclose(after.data.qpos, START, atol=1e-6)
        np.testing.assert_allclose(after.obs, first.obs[b], atol=1e-5)
        assert int(after.info["steps"]) == 0 and float(after.info["truncation"]) == 0
    m0 = jax.tree.map(lambda x: float(x[0]), states[ends[0]].metrics)
    assert m0["success"] == 1 and m0["collision"] == 0 and m0["return"] > float(high[0]) - 0.5
    for b in (1, 2):
        m = jax.tree.map(lambda x: float(x[b]), states[ends[b]].metrics)
        assert m["collision"] == 1 and m["success"] == 0
    # backwards into the closing wall: detected within the step its rear end reaches the wall face
    rear = poses[:, 2, 0] - (RADIUS + HALF_LENGTH)
    assert rear[ends[2]] < env.layout.wall_end + 1e-3 < rear[ends[2] - 1]
    # NaN actions: neutral command (stand still), counted, everything finite
    np.testing.assert_allclose(poses[:, 3], np.tile(START, (30, 1)), atol=1e-5)
    assert float(states[-1].metrics["nan_actions"][3]) == 30
    assert np.isfinite(np.asarray(states[-1].obs)).all()
    np.testing.assert_allclose([float(s.reward[3]) for s in states], -cfg.time_penalty, atol=1e-6)


def capsule_clearance(scene_segments, pose):
    """Distance (m) from the chassis capsule's axis to the nearest level-set segment, minus its
    radius (NumPy float64 reference; < 0 means the capsule overlaps the geometry)."""
    x, y, yaw = pose
    axis = np.array([[x - HALF_LENGTH * np.cos(yaw), y - HALF_LENGTH * np.sin(yaw)],
                     [x + HALF_LENGTH * np.cos(yaw), y + HALF_LENGTH * np.sin(yaw)]])
    best = np.inf
    for seg in np.asarray(scene_segments, np.float64).reshape(-1, 2, 2):
        best = min(best, segment_distance(axis[0], axis[1], seg[0], seg[1]))
    return best - RADIUS


def segment_distance(p0, p1, q0, q1):
    """Distance between two 2D segments (sampled ends plus exact point-segment distances)."""
    def point_segment(p, a, b):
        ab = b - a
        t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-18), 0.0, 1.0)
        return np.linalg.norm(a + t * ab - p)
    d1, d2 = p1 - p0, q1 - q0
    denom = d1[0] * d2[1] - d1[1] * d2[0]
    if abs(denom) > 1e-12:  # proper crossing
        r = q0 - p0
        t, u = (r[0] * d2[1] - r[1] * d2[0]) / denom, (r[0] * d1[1] - r[1] * d1[0]) / denom
        if 0 <= t <= 1 and 0 <= u <= 1:
            return 0.0
    return min(point_segment(p0, q0, q1), point_segment(p1, q0, q1), point_segment(q0, p0, p1),
               point_segment(q1, p0, p1))


@settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(offsets=st.lists(st.floats(-0.2, 0.2), min_size=B, max_size=B),
       gaps=st.lists(st.floats(0.3, 1.2), min_size=B, max_size=B))
def test_driving_at_full_speed_into_one_obstacle_always_collides(nav, offsets, gaps):
    """2 m/s straight at a single 0.15 m obstacle, lateral offsets up to 0.2 m: always a collision,
    and never before the capsule touches the obstacle's cross section."""
    env, reset, step = nav
    grid = walls_only()
    grid[15, 10] = 1
    cx, cy = (10 + 0.5) * barn.CELL_SIZE, (15 + 0.5) * barn.CELL_SIZE
    starts = [(cx - 0.075 - RADIUS - HALF_LENGTH - g, cy + o, 0.0) for o, g in zip(offsets, gaps)]
    tasks = stack([make_task(grid, straight_path(), start=s) for s in starts])
    state = reset(jax.random.split(jax.random.key(1), B), tasks)
    state = state.replace(data=state.data.replace(qvel=jnp.tile(jnp.array([2.0, 0.0, 0.0]), (B, 1))))
    states = run(step, state, jnp.tile(jnp.array([1.0, 0.0]), (B, 1)), 5)
    scene = env.scene(jnp.asarray(grid))
    obstacle = np.asarray(scene.endpoints())[np.asarray(scene.valid)]
    obstacle = obstacle[np.all(np.abs(obstacle.reshape(-1, 2, 2) - [cx, cy]) < 0.1, axis=(1, 2))]
    for b in range(B):
        done = [float(s.done[b]) for s in states]
        assert 1.0 in done, f"no collision at offset {offsets[b]:.3f}, gap {gaps[b]:.3f}"
        end = done.index(1.0)
        assert float(states[end].metrics["collision"][b]) == 1
        before = pose_of(states[end - 1].obs[b, :navigation.FRAME_SIZE]) if end > 0 else np.array(starts[b])
        assert capsule_clearance(obstacle, before) > -1e-3


def _real_task(barn_real, m):
    n = int(barn_real["path_lengths"][m])
    return make_task(barn_real["grids"][m], barn_real["paths"][m][:n])


@pytest.fixture(scope="module")
def mjx_collision_env():
    """The nav env with collision="mjx" (MuJoCo's contacts), the default's independent reference."""
    env = navigation.NavEnv(navigation.NavEnvConfig(collision="mjx"))
    return env, jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))


def test_scene_clearance_matches_numpy_and_mjx_contacts(nav, mjx_collision_env, barn_real):
    """The default collision="scene" test at random poses near the obstacles of real maps:
    `lidar.clearance` equals the float64 NumPy reference, and `chassis_clearance` (which adds a
    capsule wholly inside an obstacle) has the sign of MJX's capsule-heightfield contact wherever
    it is more than 1 mm from zero."""
    env, _, _ = nav
    assert env.config.collision == "scene"
    mjx_env, _, _ = mjx_collision_env
    rng = np.random.default_rng(0)
    contact_dist = jax.jit(jax.vmap(lambda model, qpos: jnp.min(navigation._contact(
        mjx.fwd_position(model, mjx_env._data_template.replace(qpos=qpos))).dist), in_axes=(None, 0)))
    def capsule_axis(pose):
        heading = jnp.stack([jnp.cos(pose[2]), jnp.sin(pose[2])]) * HALF_LENGTH
        return pose[:2] - heading, pose[:2] + heading

    clearance = jax.jit(jax.vmap(lambda scene, pose: lidar.clearance(scene, *capsule_axis(pose), RADIUS),
                                 in_axes=(None, 0)))
    signed = jax.jit(jax.vmap(env.chassis_clearance, in_axes=(None, None, 0)))
    signs = []
    for m in rng.choice(len(barn_real["grids"]), 3, replace=False):
        task = _real_task(barn_real, m)
        scene = env.scene(task.grid)
        ends = np.asarray(scene.endpoints())[np.asarray(scene.valid)]
        picked = ends[rng.integers(len(ends), size=64)]
        centres = (picked[:, :2] + picked[:, 2:]) / 2 + rng.uniform(-0.5, 0.5, (64, 2))
        poses = np.concatenate([centres, rng.uniform(-np.pi, np.pi, (64, 1))], axis=1).astype(np.float32)
        ours = np.asarray(clearance(scene, jnp.asarray(poses)))
        reference = np.array([capsule_clearance(ends, p) for p in poses.astype(np.float64)])
        np.testing.assert_allclose(ours, reference, atol=1e-5)
        mjx_dist = np.asarray(contact_dist(mjx_env.model_for_task(task), jnp.asarray(poses)))
        env_test = np.asarray(signed(env.hfield_high(task.grid), scene, jnp.asarray(poses)))
        assert np.all(env_test[ours < 0] < 0)  # touching a segment is a contact, inside or out
        clear = np.abs(env_test) > 1e-3
        np.testing.assert_array_equal((env_test < 0)[clear], (mjx_dist < 0)[clear])
        signs.extend(env_test[clear] < 0)
    assert 0.1 < np.mean(signs) < 0.9, "the sample holds both contacts and clear poses"


def test_scene_collision_env_steps_like_the_mjx_env(nav, mjx_collision_env, barn_real):
    """The default collision="scene": no MJX contacts at all, and the same episodes (poses,
    collisions, rewards, auto-resets) as the collision="mjx" env under the same random actions
    on real maps."""
    env, reset, step = mjx_collision_env
    scene_env, scene_reset, scene_step = nav
    assert navigation._contact(scene_env._data_template).dist.shape[0] == 0
    assert navigation._contact(env._data_template).dist.shape[0] > 0
    # env 0 backs into the corridor's closing wall, env 1 turns into the side wall of the open
    # world; the others drive at random through real maps
    tasks = stack([make_task(walls_only(), straight_path()), make_task(walls_only(), straight_path())]
                  + [_real_task(barn_real, m) for m in range(B - 2)])
    keys = jax.random.split(jax.random.key(3), B)
    actions = jax.random.uniform(jax.random.key(4), (30, B, 2), minval=-0.5, maxval=1.0)
    actions = actions.at[:, 0].set(jnp.array([-1.0, 0.0])).at[:, 1].set(jnp.array([0.5, 0.1]))
    runs = []
    for e, (e_reset, e_step) in ((env, (reset, step)),
                                 (scene_env, (scene_reset, scene_step))):
        state, trace = e_reset(keys, tasks), []
        for a in actions:
            state = e_step(state, a)
            trace.append((np.asarray(state.data.qpos), np.asarray(state.done), np.asarray(state.metrics["collision"]),
                          np.asarray(state.reward)))
        runs.append(trace)
    for (q0, d0, c0, r0), (q1, d1, c1, r1) in zip(*runs):
        np.testing.assert_array_equal(d0, d1)
        np.testing.assert_array_equal(c0 * d0, c1 * d1)
        np.testing.assert_allclose(q0, q1, atol=1e-5)
        # a collision step's progress differs by MJX's contact push in its last substep
        hit = (c0 * d0) > 0
        np.testing.assert_allclose(r0[~hit], r1[~hit], atol=1e-5)
        np.testing.assert_allclose(r0[hit], r1[hit], atol=0.05)
    collided = np.array([c * d for _, d, c, _ in runs[0]])  # [T, B]
    assert collided[:, :2].any(axis=0).all() and collided[:, 2:].sum() >= 1, "walls and obstacles are hit"


def test_truncation_next_task_and_overflow(nav, barn_real):
    """The time limit truncates (not terminates); the auto-reset starts `next_task`; a map that
    needs more LiDAR segments than the budget reports overflow."""
    env, reset, step = nav
    checker = (np.indices((barn.GRID_SIZE, barn.GRID_SIZE)).sum(0) % 2).astype(np.uint8)
    made = barn.make_tasks(jnp.asarray(barn_real["grids"][[3, 77, 150]]))
    real = [jax.tree.map(lambda x: x[i], made) for i in range(3)]
    tasks = stack([make_task(walls_only(), straight_path()), *real])
    state = reset(jax.random.split(jax.random.key(2), B), tasks)
    others = stack([real[0], make_task(checker, straight_path(), start=(-1.0, 2.0, 0.3)), real[2], real[1]])
    fresh = reset(jax.random.split(jax.random.key(3), B), others)
    assert float(fresh.metrics["overflow"][1]) > 0 and float(jnp.sum(fresh.metrics["overflow"])) == float(
        fresh.metrics["overflow"][1])

    last = state.info["steps"] + env.config.episode_length - 1
    state = state.replace(next_task=others, info={**state.info, "steps": last})
    neutral = jnp.tile(env._neutral_action(), (B, 1))
    out = step(state, neutral)
    np.testing.assert_array_equal(np.asarray(out.done), 1.0)
    np.testing.assert_array_equal(np.asarray(out.info["truncation"]), 1.0)
    np.testing.assert_array_equal(np.asarray(out.metrics["timeout"]), 1.0)
    np.testing.assert_array_equal(np.asarray(out.metrics["collision"]), 0.0)
    np.testing.assert_array_equal(np.asarray(out.task.grid), np.asarray(others.grid))
    np.testing.assert_allclose(np.asarray(out.obs), np.asarray(fresh.obs), atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.data.qpos), np.asarray(others.start), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(out.info["steps"]), 0)
    # the episode after runs on the new task, with fresh metrics
    again = step(out, neutral)
    np.testing.assert_array_equal(np.asarray(again.metrics["length"]), 1.0)
    np.testing.assert_array_equal(np.asarray(again.metrics["overflow"]), np.asarray(fresh.metrics["overflow"]))


def test_next_episode_cache_follows_a_replaced_next_task(nav, barn_real):
    """The cached next-episode start (scene, first observation) is rebuilt exactly for the envs
    whose `next_task` a caller replaced, and kept for the others: after the auto-reset every env
    observes what a fresh reset on its next task observes, and the cache matches the new task."""
    env, reset, step = nav
    made = barn.make_tasks(jnp.asarray(barn_real["grids"][[5, 40, 90, 200]]))
    state = reset(jax.random.split(jax.random.key(4), B), made)
    changed = np.array([False, True, False, True])
    other = barn.make_tasks(jnp.asarray(barn_real["grids"][[6, 41, 91, 201]]))
    next_tasks = jax.tree.map(lambda o, m: jnp.where(changed.reshape((-1,) + (1,) * (o.ndim - 1)), o, m),
                              other, made)
    fresh = reset(jax.random.split(jax.random.key(5), B), next_tasks)
    last = state.info["steps"] + env.config.episode_length - 1
    state = state.replace(next_task=next_tasks, info={**state.info, "steps": last})
    out = step(state, jnp.tile(env._neutral_action(), (B, 1)))
    np.testing.assert_array_equal(np.asarray(out.done), 1.0)
    np.testing.assert_allclose(np.asarray(out.obs), np.asarray(fresh.obs), atol=1e-5)
    for name in ("scene", "next_scene"):
        for a, b in zip(jax.tree.leaves(out.info[name]), jax.tree.leaves(fresh.info["scene"])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(out.info["next_cached_for"].grid), np.asarray(next_tasks.grid))


def test_step_keeps_the_state_types(nav):
    """reset and step give identical pytrees (shapes, dtypes, weak types): a lax.scan can carry them."""
    env = nav[0]
    state = jax.eval_shape(env.reset, jax.random.key(0), make_task(walls_only(), straight_path()))
    after = jax.eval_shape(env.step, state, jax.ShapeDtypeStruct((env.action_size,), jnp.float32))
    assert jax.tree.structure(after) == jax.tree.structure(state)
    assert jax.tree.leaves(after) == jax.tree.leaves(state)
    assert state.obs.shape == (env.observation_size,)
    with pytest.raises(ValueError, match=r"step: action must have shape \(2,\) per env"):
        jax.eval_shape(env.step, state, jax.ShapeDtypeStruct((3,), jnp.float32))


def test_return_range_bounds(nav, barn_real):
    env = nav[0]
    cfg = env.config
    tasks = stack([make_task(barn_real["grids"][i], straight_path(), start=(-2.25 + i * 0.01, 2.25, 0.0))
                   for i in range(B)])
    low, high = jax.jit(jax.vmap(env.return_range))(tasks)
    distance = np.linalg.norm(np.asarray(tasks.goal) - np.asarray(tasks.start)[:, :2], axis=1)
    steps = np.ceil((distance - cfg.goal_radius) / (cfg.v_max * cfg.control_dt))
    np.testing.assert_allclose(high, distance + cfg.success_reward - cfg.time_penalty * steps, rtol=1e-6)
    np.testing.assert_allclose(low, -(cfg.collision_penalty + cfg.time_penalty * cfg.episode_length))


@pytest.mark.parametrize("change, message", [
    (lambda t: t.replace(grid=t.grid[:29]), r"task.grid: expected shape \(30, 30\), got \(29, 30\)"),
    (lambda t: t.replace(grid=t.grid.astype(jnp.float32)), "dtype must be integer or bool"),
    (lambda t: t.replace(grid=t.grid.astype(jnp.float32).at[0, 0].set(jnp.nan)), "NaN"),
    (lambda t: t.replace(grid=t.grid.at[3, 3].set(2)), "values must be 0"),
    (lambda t: t.replace(path=t.path.astype(jnp.float32)), "task.path: expected an integer dtype"),
    (lambda t: t.replace(start=t.start.at[0].set(jnp.nan)), "task.start: must be finite"),
    (lambda t: t.replace(path_length=jnp.int32(500)), "task.path_length"),
    (lambda t: stack([t, t]), "vmap it over a batch"),
])
def test_reset_rejects_malformed_tasks(nav, change, message):
    env = nav[0]
    with pytest.raises(gj.TaskError, match=message):
        env.reset(jax.random.key(0), change(make_task(walls_only(), straight_path())))


@pytest.mark.parametrize("field, value", [("episode_length", 0), ("lidar_range", 0.0), ("lidar_range", 31.0),
                                          ("lidar_range", float("nan")), ("substeps", 2), ("v_min", 0.5),
                                          ("hfield_upsample", 0), ("lidar_segments", -1), ("frame_stack", 0),
                                          ("time_penalty", -0.1), ("collision", "analytic")])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(gj.ConfigError, match=f"nav.{field}"):
        navigation.NavEnvConfig(**{field: value})


@pytest.mark.slow  # compiles barn.generate (tested in test_barn.py); here only the wiring
def test_sample_target_tasks(nav):
    if not hasattr(barn, "generate"):
        pytest.skip("gacl_jax.tasks.barn.generate is not there yet")
    env, reset, _ = nav
    tasks = env.sample_target_tasks(jax.random.key(4), B)
    assert tasks.grid.shape == (B, barn.GRID_SIZE, barn.GRID_SIZE)
    state = reset(jax.random.split(jax.random.key(5), B), tasks)
    assert np.isfinite(np.asarray(state.obs)).all()


RENDER_SCRIPT = textwrap.dedent("""
    import numpy as np, jax.numpy as jnp, gacl_jax as gj
    from gacl_jax.tasks import barn
    grid = np.zeros((30, 30), np.uint8); grid[[0, -1]] = 1; grid[10:14, 5:8] = 1
    task = barn.NavTask(grid=jnp.asarray(grid), start=jnp.array([-2.25, 2.25, 0.0]), goal=jnp.array([7.75, 2.25]),
                        path=-jnp.ones((barn.MAX_PATH, 2), jnp.int32), path_length=jnp.int32(0))
    frames = gj.envs.make("nav").render(np.array([[-2.25, 2.25, 0.0], [1.5, 3.0, 1.0]]), task, width=96, height=72)
    assert frames.shape == (2, 72, 96, 3) and frames.dtype == np.uint8, (frames.shape, frames.dtype)
    assert frames.std() > 5 and np.abs(frames[0].astype(int) - frames[1]).mean() > 0.1
    print("RENDERED")
""")


def test_render_offscreen():
    """Frames through mujoco.Renderer (in a fresh process: MuJoCo picks its GL backend at import)."""
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", RENDER_SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0 and ("OSMesa" in proc.stderr or "GL" in proc.stderr.split("Error")[-1]):
        pytest.skip(f"no offscreen GL here: {proc.stderr.strip().splitlines()[-1]}")
    assert proc.returncode == 0 and "RENDERED" in proc.stdout, proc.stderr[-2000:]


@pytest.mark.slow
def test_frame_stack_keeps_the_newest_frame_first():
    env = gj.envs.make("nav", navigation.NavEnvConfig(frame_stack=3))
    task = make_task(walls_only(), straight_path())
    state = jax.jit(env.reset)(jax.random.key(0), task)
    assert state.obs.shape == (3 * navigation.FRAME_SIZE,)
    step = jax.jit(env.step)
    frames = [state.obs[:navigation.FRAME_SIZE]]
    for _ in range(3):
        state = step(state, jnp.array([1.0, 0.0]))
        frames.insert(0, state.obs[:navigation.FRAME_SIZE])
    np.testing.assert_allclose(state.obs, jnp.concatenate(frames[:3]))


def _while_loops(jaxpr) -> int:
    """`while` primitives in a jaxpr, nested ones included."""
    count = 0
    for eqn in jaxpr.eqns:
        count += eqn.primitive.name == "while"
        for value in eqn.params.values():
            for sub in value if isinstance(value, (tuple, list)) else (value,):
                inner = getattr(sub, "jaxpr", sub)  # a ClosedJaxpr or a Jaxpr
                if hasattr(inner, "eqns"):
                    count += _while_loops(inner)
    return count


def test_substep_runs_the_constraint_solver_only_where_there_are_constraint_rows(nav, mjx_collision_env):
    """collision="scene" leaves MJX no contacts, so a substep has no solver (its Newton and line
    search loops, as `mjx.forward` skips them), and qacc is the unconstrained one; with MJX's
    contacts the solver runs."""
    for env, solver_loops in ((nav[0], 0), (mjx_collision_env[0], 1)):
        task = make_task(walls_only(), straight_path())
        state = jax.jit(env.reset)(jax.random.key(0), task)
        model = env.model_for_task(task)
        data = state.data.replace(ctrl=jnp.array([1.0, 0.5, 0.3]))
        jaxpr = jax.make_jaxpr(functools.partial(navigation._advance, model))(data).jaxpr
        assert (_while_loops(jaxpr) > 0) == bool(solver_loops), env.config.collision
        if not solver_loops:
            out = jax.jit(navigation._advance)(model, data)
            np.testing.assert_array_equal(out.qacc, out.qacc_smooth)

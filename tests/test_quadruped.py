"""The quadruped: its MJCF in C MuJoCo, the heightfield scene, and the MJX environment.

An MJX env step takes about a minute of CPU to compile, so the default tests compile one
(control="torque", the paper's, batch 6) and one reset, and read the module-scope rollout below;
the PD mode's MJX tests are marked slow (its law is also checked in C MuJoCo by default).
"""
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import gacl_jax as gj
from gacl_jax import TaskError
from gacl_jax.envs import quadruped as Q
from gacl_jax.tasks import terrain as T

TC = T.TerrainConfig()
EP = 16  # episode length of the test envs (control steps)
STEPS = EP + 2
NX, NY = TC.grid_shape
X = np.linspace(0, TC.length, NX)
Y = np.linspace(-TC.width / 2, TC.width / 2, NY)
FR_FOOT_XY = (TC.start_x + 0.1881, -0.04675 - 0.08)  # under the front-right foot at the default pose
BUMP = 0.08
B = 6
ZERO, STAND, LOW, BUMPED, BEHIND, ROUGH = range(B)  # the rows of the test batch


def _task(floor, ceiling, start=(TC.start_x, 0.0, 0.0), goal=(TC.goal_x, 0.0)):
    return T.TerrainTask(floor=np.asarray(floor, np.float32), ceiling=np.asarray(ceiling, np.float32),
                         start=np.asarray(start, np.float32), goal=np.asarray(goal, np.float32))


def _test_tasks(targets):
    """The test batch; ROUGH is the steepest of the target tasks `targets`, started mid-corridor."""
    flat = np.zeros(TC.grid_shape)
    bump = flat.copy()
    bump[np.ix_(np.abs(X - FR_FOOT_XY[0]) < 0.2, np.abs(Y - FR_FOOT_XY[1]) < 0.12)] = BUMP
    gx, gy = np.gradient(np.asarray(targets.floor), *TC.spacing, axis=(1, 2))
    k = int(np.argmax(np.hypot(gx, gy).mean(axis=(1, 2))))
    tasks = [
        _task(flat, flat + TC.free_gap),  # ZERO: zero torque
        _task(flat, flat + TC.free_gap),  # STAND: constant standing torques
        _task(flat, flat + TC.min_clearance),  # LOW: ceiling below the trunk, even in the start area
        _task(bump, bump + TC.free_gap),  # BUMPED: a plateau under the front-right foot
        _task(flat, flat + TC.free_gap, goal=(TC.start_x - 0.2, 0.0)),  # BEHIND: goal behind the start
        _task(np.asarray(targets.floor)[k], np.asarray(targets.ceiling)[k], start=(3.0, 0.3, 0.6)),  # ROUGH, turned
    ]
    return jax.tree.map(lambda *a: jnp.stack(a), *tasks)


def _c_pd_standing_ctrl(kp, kd, seconds=2.0):
    """C MuJoCo: settle on a flat floor under the PD law; returns the final torques [12]."""
    m = Q.build_mj_model(TC)
    d = mujoco.MjData(m)
    d.qpos[:] = [0.5, 0, 0.3, 1, 0, 0, 0, *Q.DEFAULT_POSE]
    lim = m.actuator_ctrlrange[:, 1]
    for _ in range(int(seconds / m.opt.timestep)):
        d.ctrl[:] = np.clip(kp * (Q.DEFAULT_POSE - d.qpos[7:]) - kd * d.qvel[6:], -lim, lim)
        mujoco.mj_step(m, d)
    return d.qpos.copy(), d.ctrl.copy()


@pytest.fixture(scope="module")
def env():
    return Q.QuadrupedEnv(Q.QuadrupedEnvConfig(control="torque", episode_length=EP))


@pytest.fixture(scope="module")
def targets(env):
    return jax.jit(env.sample_target_tasks, static_argnums=1)(jax.random.key(3), 4)


@pytest.fixture(scope="module")
def tasks(targets):
    return _test_tasks(targets)


@pytest.fixture(scope="module")
def initial(env, tasks):
    """Reset states of the test batch."""
    return jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), B), tasks)


@pytest.fixture(scope="module")
def stand_action(env):
    """Normalised torques that hold the default pose for a while (from C MuJoCo's PD settle)."""
    _, ctrl = _c_pd_standing_ctrl(env.config.kp, env.config.kd)
    return (ctrl / env.mj_model.actuator_ctrlrange[:, 1]).astype(np.float32)


def _np(tree):
    """A pytree as NumPy arrays (PRNG keys as their key data)."""
    def leaf(a):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            return np.asarray(jax.random.key_data(a))
        return np.asarray(a)
    return jax.tree.map(leaf, tree)


def _rollout(env, state, actions):
    """Run jit(vmap(step)) over actions [T, B, 12]; returns the compiled step and the states (NumPy)."""
    step = jax.jit(jax.vmap(env.step))
    states = []
    for a in actions:
        state = step(state, a)
        states.append(_np(state))
    return step, states


@pytest.fixture(scope="module")
def run(env, initial, stand_action):
    """STEPS steps: zero torque on ZERO and BEHIND, the standing torques elsewhere."""
    actions = np.tile(stand_action, (STEPS, B, 1))
    actions[:, [ZERO, BEHIND]] = 0.0
    step, states = _rollout(env, initial, jnp.asarray(actions))
    return step, states, actions


def _pick(states, field):
    return np.stack([getattr(s, field) for s in states])


def _geom_z(env, states, name, b):
    """World z of a geom over the rollout (C MuJoCo forward kinematics from MJX qpos)."""
    m = env.mj_model
    d = mujoco.MjData(m)
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
    out = []
    for s in states:
        d.qpos[:] = s.data.qpos[b]
        mujoco.mj_kinematics(m, d)
        out.append(d.geom_xpos[g, 2])
    return np.array(out)


# ---- the MJCF in C MuJoCo ----------------------------------------------------------------------


def test_mjcf_robot():
    m = mujoco.MjModel.from_xml_path(str(Q.ASSET))
    assert (m.nq, m.nv, m.nu) == (19, 18, 12)
    assert 11.0 < mujoco.mj_getTotalmass(m) < 14.0
    np.testing.assert_allclose(m.actuator_ctrlrange[:, 1], [23.7, 23.7, 35.55] * 4)
    ranges = m.jnt_range[1:]
    np.testing.assert_allclose(ranges[0::3], [[-0.863, 0.863]] * 4)
    np.testing.assert_allclose(ranges[2::3], [[-2.818, -0.888]] * 4)
    assert np.all((ranges[:, 0] < Q.DEFAULT_POSE) & (Q.DEFAULT_POSE < ranges[:, 1]))
    for g in range(m.ngeom):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)
        kind = mujoco.mjtGeom.mjGEOM_SPHERE if name.endswith("foot") else mujoco.mjtGeom.mjGEOM_CAPSULE
        assert m.geom_type[g] == kind, name
        assert m.geom_conaffinity[g] == 0, "no robot self-collisions"
        bit = 2 if name.startswith("trunk") or name.endswith("thigh") else 1
        assert m.geom_contype[g] == bit, name


def test_scene_filters_contacts():
    m = Q.build_mj_model(TC)
    gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    floor, ceiling = gid("floor"), gid("ceiling")

    def collide(a, b):
        return bool((m.geom_contype[a] & m.geom_conaffinity[b]) | (m.geom_contype[b] & m.geom_conaffinity[a]))

    assert all(collide(gid(f), floor) and not collide(gid(f), ceiling) for f in Q.FEET)
    assert all(collide(gid(b), floor) and collide(gid(b), ceiling) for b in Q.BUMPERS)
    assert not collide(gid("FR_calf"), ceiling)


def test_feet_contact_set():
    """contacts="feet": feet with the floor and the trunk with the ceiling, nothing else; in C
    MuJoCo the robot still stands on its feet under PD and a low ceiling still pushes the trunk."""
    m = Q.build_mj_model(TC, contacts="feet")
    gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    floor, ceiling = gid("floor"), gid("ceiling")

    def collide(a, b):
        return bool((m.geom_contype[a] & m.geom_conaffinity[b]) | (m.geom_contype[b] & m.geom_conaffinity[a]))

    pairs = {(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g), s) for g in range(m.ngeom)
             for s, sid in (("floor", floor), ("ceiling", ceiling)) if g not in (floor, ceiling) and collide(g, sid)}
    assert pairs == {(f, "floor") for f in Q.FEET} | {("trunk_front", "ceiling"), ("trunk_rear", "ceiling")}

    def settle(gap):
        flat = np.zeros(TC.grid_shape, np.float32)
        m.hfield_data[:] = np.asarray(Q.hfield_elevations(_task(flat, flat + gap), TC))
        d = mujoco.MjData(m)
        d.qpos[:] = [0.5, 0, 0.3, 1, 0, 0, 0, *Q.DEFAULT_POSE]
        cfg, lim = Q.QuadrupedEnvConfig(), m.actuator_ctrlrange[:, 1]
        for _ in range(250):  # 1 s under the env's PD law
            d.ctrl[:] = np.clip(cfg.kp * (Q.DEFAULT_POSE - d.qpos[7:]) - cfg.kd * d.qvel[6:], -lim, lim)
            mujoco.mj_step(m, d)
        return d.qpos[2]

    open_z = settle(TC.free_gap)
    assert 0.22 < open_z < 0.33, "the feet alone carry the robot"
    assert settle(open_z + 0.02) < open_z - 0.03, "a ceiling below the trunk top pushes the trunk down"
    feet, full = (Q.QuadrupedEnv(Q.QuadrupedEnvConfig(contacts=c)).n_contacts for c in ("feet", "full"))
    assert feet < full / 3, (feet, full)


def test_solver_iterations_reach_the_mjx_model():
    env = Q.QuadrupedEnv(Q.QuadrupedEnvConfig(solver_iterations=1, ls_iterations=5))
    assert (env.mj_model.opt.iterations, env.mj_model.opt.ls_iterations) == (1, 5)
    assert (int(env.sys.opt.iterations), int(env.sys.opt.ls_iterations)) == (1, 5)
    for bad in ({"solver_iterations": 0}, {"ls_iterations": 1.5}, {"contacts": "none"}):
        with pytest.raises(gj.ConfigError, match=f"quadruped.{next(iter(bad))}"):
            Q.QuadrupedEnvConfig(**bad)


def test_c_mujoco_collapses_without_torque_and_stands_with_pd():
    m = Q.build_mj_model(TC)  # flat floor (zeros), ceiling at its highest
    d = mujoco.MjData(m)
    d.qpos[:] = [0.5, 0, 0.3, 1, 0, 0, 0, *Q.DEFAULT_POSE]
    for _ in range(500):  # 2 s without torque
        mujoco.mj_step(m, d)
    assert d.qpos[2] < 0.1, "zero torque should let the trunk drop to the floor"
    cfg = Q.QuadrupedEnvConfig()
    qpos, _ = _c_pd_standing_ctrl(cfg.kp, cfg.kd)
    assert qpos[2] > 0.22, "the env's PD law should hold the robot up"
    assert np.abs(qpos[7:] - Q.DEFAULT_POSE).max() < 0.3


def test_heightfields_match_the_task_in_c_mujoco(tasks):
    """Rays in C MuJoCo see the task's heights: vertices exactly, and cell centres on the shared
    diagonal (floor and ceiling are triangulated alike)."""
    task = jax.tree.map(lambda a: np.asarray(a)[ROUGH], tasks)
    m = Q.build_mj_model(TC)
    m.hfield_data[:] = np.asarray(Q.hfield_elevations(task, TC))
    d = mujoco.MjData(m)
    d.qpos[:3] = [-50.0, 0.0, 5.0]  # robot out of the way
    mujoco.mj_forward(m, d)
    rng = np.random.default_rng(0)
    geomid = np.zeros(1, np.int32)
    for _ in range(40):
        i, j = rng.integers(1, NX - 2), rng.integers(1, NY - 2)  # inside (rays on the rim may miss)
        for x, y, fl, ce in [
            (X[i], Y[j], task.floor[i, j], task.ceiling[i, j]),
            ((X[i] + X[i + 1]) / 2, (Y[j] + Y[j + 1]) / 2, (task.floor[i, j] + task.floor[i + 1, j + 1]) / 2,
             (task.ceiling[i, j] + task.ceiling[i + 1, j + 1]) / 2),
        ]:
            mid = (fl + ce) / 2
            down = mujoco.mj_ray(m, d, np.array([x, y, mid]), np.array([0, 0, -1.0]), None, 1, -1, geomid)
            assert geomid[0] == 0
            up = mujoco.mj_ray(m, d, np.array([x, y, mid]), np.array([0, 0, 1.0]), None, 1, -1, geomid)
            assert geomid[0] == 1
            np.testing.assert_allclose([mid - down, mid + up], [fl, ce], atol=2e-4)


# ---- the environment ---------------------------------------------------------------------------


def test_env_interface(env, initial):
    assert isinstance(gj.envs.make("quadruped"), Q.QuadrupedEnv)
    assert env.observation_size == 510 and env.action_size == 12 and env.n_substeps == 5
    assert initial.obs.shape == (B, 510) and initial.obs.dtype == jnp.float32
    for k in ("truncation", "final_obs", "steps", "rng"):
        assert k in initial.info
    np.testing.assert_array_equal(initial.info["final_obs"], initial.obs)
    m = env.model_for_task(jax.tree.map(lambda a: a[0], initial.task))
    assert m.hfield_data.shape == env.sys.hfield_data.shape
    floor = np.asarray(m.hfield_data[:NX * NY]).reshape(NY, NX).T * np.ptp(TC.floor_range) + TC.floor_range[0]
    np.testing.assert_allclose(floor, initial.task.floor[0], atol=1e-6)


def test_zero_torque_collapses(run):
    _, states, _ = run
    done = _pick(states, "done")[:, ZERO]
    first = int(np.argmax(done))
    assert done[first] == 1 and first < EP - 1, "zero torque should end in a fall before the time limit"
    ended = states[first]
    assert ended.info["truncation"][ZERO] == 0 and ended.metrics["success"][ZERO] == 0
    assert ended.reward[ZERO] < -0.5 * Q.QuadrupedEnvConfig().fall_penalty
    z = [s.data.qpos[ZERO, 2] for s in states[:first]]
    assert z[-1] < z[0] - 0.1
    # auto-reset: a fresh episode on the same task, the final observation kept for bootstrapping
    assert ended.info["steps"][ZERO] == 0 and ended.info["episode_feet3"][ZERO] == 0
    np.testing.assert_allclose(ended.data.qpos[ZERO, 2], Q.QuadrupedEnvConfig().base_height, atol=1e-5)
    assert not np.allclose(ended.info["final_obs"][ZERO], ended.obs[ZERO])
    assert ended.metrics["length"][ZERO] == first + 1


def test_torque_control_applies_scaled_actions(run, env):
    _, states, actions = run
    np.testing.assert_allclose(states[0].data.ctrl[STAND], actions[0, STAND] * np.asarray(env.torque_limit),
                               rtol=1e-6)


def test_time_limit_truncates_with_metrics(run, env):
    _, states, _ = run
    done = _pick(states, "done")[:, STAND]
    assert done[: EP - 1].sum() == 0 and done[EP - 1] == 1
    before = states[EP - 2]
    assert before.data.qpos[STAND, 2] > 0.2 and before.obs[STAND, 2] < -0.95, "upright under standing torques"
    end = states[EP - 1]
    assert end.info["truncation"][STAND] == 1 and end.metrics["length"][STAND] == EP
    assert end.metrics["success"][STAND] == 0
    moved = before.data.qpos[STAND, 0] - TC.start_x  # one step before the end
    np.testing.assert_allclose(end.metrics["distance"][STAND], moved, atol=0.03)
    assert end.metrics["footstep_efficiency"][STAND] > 0.7
    assert end.metrics["trunk_collisions"][STAND] == 0
    np.testing.assert_allclose(end.metrics["return"][STAND], _pick(states, "reward")[:EP, STAND].sum(), rtol=1e-5)
    assert end.info["steps"][STAND] == 0
    low, high = env.return_range(jax.tree.map(lambda a: a[STAND], states[0].task))
    assert low < end.metrics["return"][STAND] < high


def test_low_ceiling_collides(run):
    _, states, _ = run
    assert states[0].metrics["trunk_collisions"][LOW] == 1
    assert np.all(_pick(states, "reward")[:5, LOW] < _pick(states, "reward")[:5, STAND])
    assert max(s.metrics["trunk_collisions"][STAND] for s in states) == 0  # the open task never collides
    assert states[3].data.qpos[LOW, 2] < states[3].data.qpos[STAND, 2] - 0.03, "the ceiling pushes the trunk down"


def test_floor_bump_lifts_the_foot(run, env):
    _, states, _ = run
    window = states[3:EP - 1]
    lifted = _geom_z(env, window, "FR_foot", BUMPED) - _geom_z(env, window, "FR_foot", STAND)
    np.testing.assert_allclose(lifted, BUMP, atol=0.025)
    other = _geom_z(env, window, "RL_foot", BUMPED) - _geom_z(env, window, "RL_foot", STAND)
    assert np.abs(other).max() < 0.03


def test_success_ends_the_episode(run, env):
    _, states, _ = run
    for s in states[:3]:
        assert s.done[BEHIND] == 1 and s.metrics["success"][BEHIND] == 1 and s.metrics["length"][BEHIND] == 1
        assert s.reward[BEHIND] > env.config.success_bonus - 1.0
        assert s.info["truncation"][BEHIND] == 0


def _scan_reference(qpos, task, env):
    """Floor and ceiling heights of the obs from NumPy: bilinear at the yaw-turned scan grid."""
    w, x, y, z = qpos[3:7]
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    sx, sy = env.config.scan_shape
    h = env.config.scan_spacing
    ox, oy = np.meshgrid((np.arange(sx) - (sx - 1) / 2) * h, (np.arange(sy) - (sy - 1) / 2) * h, indexing="ij")
    px = qpos[0] + np.cos(yaw) * ox.ravel() - np.sin(yaw) * oy.ravel()
    py = qpos[1] + np.sin(yaw) * ox.ravel() + np.cos(yaw) * oy.ravel()
    dx, dy = TC.spacing

    def bilinear(hm):
        fx = np.clip(px / dx, 0, NX - 1)
        fy = np.clip((py + TC.width / 2) / dy, 0, NY - 1)
        i = np.minimum(np.floor(fx).astype(int), NX - 2)
        j = np.minimum(np.floor(fy).astype(int), NY - 2)
        tx, ty = fx - i, fy - j
        return ((1 - tx) * (1 - ty) * hm[i, j] + tx * (1 - ty) * hm[i + 1, j]
                + (1 - tx) * ty * hm[i, j + 1] + tx * ty * hm[i + 1, j + 1])

    return (np.clip(bilinear(task.floor.astype(np.float64)) - qpos[2], -1, 1),
            np.clip(bilinear(task.ceiling.astype(np.float64)) - qpos[2], -1, 1))


def test_height_scan_matches_numpy(run, env, initial):
    _, states, _ = run
    n = env.config.scan_shape[0] * env.config.scan_shape[1]
    first = _np(initial)
    for s in [first] + states[::5]:
        for b in (BUMPED, ROUGH):
            task = jax.tree.map(lambda a: a[b], s.task)
            floor, ceiling = _scan_reference(s.data.qpos[b].astype(np.float64), task, env)
            np.testing.assert_allclose(s.obs[b, 48:48 + n], floor, atol=1e-4)
            np.testing.assert_allclose(s.obs[b, 48 + n:], ceiling, atol=1e-4)
    assert np.ptp(first.obs[ROUGH, 48:]) > 0.05, "the rough task's scan should vary"
    # goal direction: a unit vector in the heading frame
    np.testing.assert_allclose(np.linalg.norm(first.obs[:, 45:47], axis=1), 1.0, atol=1e-5)
    yaw, to_goal = 0.6, np.array([TC.goal_x - 3.0, -0.3])
    c, s_ = np.cos(yaw), np.sin(yaw)
    expected = np.array([c * to_goal[0] + s_ * to_goal[1], -s_ * to_goal[0] + c * to_goal[1]])
    np.testing.assert_allclose(first.obs[ROUGH, 45:47], expected / np.linalg.norm(expected), atol=1e-5)


def _c_rollout(env, task, qpos0, actions_or_pd):
    """C MuJoCo from the same start: qpos [T, nq] after each control step."""
    m = Q.build_mj_model(TC)
    m.hfield_data[:] = np.asarray(Q.hfield_elevations(task, TC))
    d = mujoco.MjData(m)
    d.qpos[:] = qpos0
    cfg, lim = env.config, m.actuator_ctrlrange[:, 1]
    out = []
    for a in actions_or_pd:
        for _ in range(env.n_substeps):
            if a is None:  # the env's PD law toward the default pose
                d.ctrl[:] = np.clip(cfg.kp * (Q.DEFAULT_POSE - d.qpos[7:]) - cfg.kd * d.qvel[6:], -lim, lim)
            else:
                d.ctrl[:] = a * lim
            mujoco.mj_step(m, d)
        out.append(d.qpos.copy())
    return np.array(out)


def _mjx_vs_c(states, initial, env, b, actions):
    task = jax.tree.map(lambda a: np.asarray(a)[b], initial.task)
    ref = _c_rollout(env, task, np.asarray(initial.data.qpos)[b], actions)
    got = np.stack([s.data.qpos[b] for s in states[:len(ref)]])
    return np.abs(got[:, :3] - ref[:, :3]).max(), np.abs(got[:, 7:] - ref[:, 7:]).max()


def test_mjx_matches_c_mujoco(run, env, initial):
    """The first 10 control steps (0.2 s: dropping onto the floor, then standing or folding)
    agree with C MuJoCo; contacts are computed differently, so the match is not exact."""
    _, states, actions = run
    for b in (STAND, ZERO):
        base, joints = _mjx_vs_c(states, initial, env, b, actions[:10, b])
        print(f"MJX vs C, row {b}, 10 steps: base {base:.2e} m, joints {joints:.2e} rad")
        assert base < 1e-3 and joints < 1e-2


def test_nan_action_is_zero_and_bad_shapes_raise(run, initial, env):
    step, _, _ = run
    zeros = step(initial, jnp.zeros((B, 12)))
    nans = step(initial, jnp.full((B, 12), jnp.nan, jnp.float32))
    np.testing.assert_allclose(nans.obs, zeros.obs, atol=1e-6)
    with pytest.raises(ValueError, match="action must have shape"):
        jax.vmap(env.step)(initial, jnp.zeros((B, 11)))
    bad = jax.tree.map(lambda a: a[0], initial.task).replace(floor=jnp.zeros((60, 32)))
    with pytest.raises(TaskError, match="floor"):
        env.model_for_task(bad)


def test_sample_target_tasks_are_valid(targets):
    T.check_heightmaps(np.asarray(targets.floor), np.asarray(targets.ceiling), TC)
    assert targets.start.shape == (4, 3)


def test_return_range(env, tasks):
    low, high = env.return_range(_np(tasks))
    c = env.config
    np.testing.assert_allclose(high[0], c.progress_weight * (TC.goal_x - TC.start_x) + c.success_bonus, rtol=1e-6)
    assert np.all(low < -c.fall_penalty) and low.shape == (B,)


def test_config_errors_name_the_field():
    with pytest.raises(gj.ConfigError, match="quadruped.control"):
        Q.QuadrupedEnvConfig(control="velocity")
    with pytest.raises(gj.ConfigError, match="quadruped.fall_height"):
        Q.QuadrupedEnvConfig(fall_height=0.5)
    with pytest.raises(gj.ConfigError, match="quadruped.control_dt"):
        Q.QuadrupedEnv(Q.QuadrupedEnvConfig(control_dt=0.021))


_RENDER = """
import sys, numpy as np
try:
    import mujoco
    mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8).close()
except Exception as e:
    print("NO_GL", e); sys.exit(3)
from gacl_jax.envs import quadruped as Q
from gacl_jax.tasks import terrain as T
tc = T.TerrainConfig()
env = Q.QuadrupedEnv()
task = T.TerrainTask(floor=np.zeros(tc.grid_shape, np.float32), ceiling=np.full(tc.grid_shape, 0.6, np.float32),
                     start=np.array([0.5, 0, 0], np.float32), goal=np.array([7.5, 0], np.float32))
q = np.array([[0.5, 0, 0.3, 1, 0, 0, 0, *Q.DEFAULT_POSE], [0.8, 0, 0.3, 1, 0, 0, 0, *Q.DEFAULT_POSE]])
frames = env.render(q, task, height=48, width=64)
assert frames.shape == (2, 48, 64, 3) and frames.dtype == np.uint8, frames.shape
assert frames.std() > 1.0
print("OK")
"""


def test_render():
    for backend in ("egl", "osmesa"):
        env = dict(os.environ, MUJOCO_GL=backend, PYOPENGL_PLATFORM=backend, JAX_PLATFORMS="cpu")
        r = subprocess.run([sys.executable, "-c", _RENDER], env=env, capture_output=True, text=True,
                           cwd=pathlib.Path(__file__).parent, timeout=300)
        if r.returncode == 0:
            assert "OK" in r.stdout
            return
        assert r.returncode == 3, r.stderr[-2000:]
    pytest.skip("no offscreen GL (EGL or OSMesa) on this machine")


# ---- control="pd" in MJX (slow: a second env step to compile) ------------------------------------


@pytest.mark.slow
def test_pd_env_stands_and_matches_c_mujoco():
    pd_env = Q.QuadrupedEnv(Q.QuadrupedEnvConfig(control="pd", episode_length=60))
    flat = np.zeros(TC.grid_shape, np.float32)
    tasks = jax.tree.map(lambda a: jnp.asarray(a)[None], _task(flat, flat + TC.free_gap))
    initial = jax.jit(jax.vmap(pd_env.reset))(jax.random.split(jax.random.key(0), 1), tasks)
    _, states = _rollout(pd_env, initial, jnp.zeros((50, 1, 12)))
    assert _pick(states, "done").sum() == 0
    end = states[-1]
    assert 0.22 < end.data.qpos[0, 2] < 0.33 and end.obs[0, 2] < -0.97, "1 s standing upright"
    assert np.abs(end.data.qpos[0, 7:] - Q.DEFAULT_POSE).max() < 0.3
    base, joints = _mjx_vs_c(states, initial, pd_env, 0, [None] * 10)
    print(f"MJX vs C (PD), 10 steps: base {base:.2e} m, joints {joints:.2e} rad")
    assert base < 1e-3 and joints < 1e-2

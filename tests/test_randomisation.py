"""Physics randomisation (envs/randomisation.py): its config, the randomised model fields against
C MuJoCo's mj_setConst, per-env draws redrawn every episode, their physics against the cart's
closed form (tests/interop_envs.py), and bit-identity with unit scales.

One MJX program is compiled here (the randomised cart rollout); the plain cart rollout is the
one test_wrappers.py compiles (shared through interop_envs). The navigation check is slow.
"""
import copy
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import interop_envs as ie
import gacl_jax as gj
from gacl_jax import domains
from gacl_jax.envs import randomisation as rnd
from toy_env import PointMassEnv

DR = rnd.PhysicsRandomisation(friction=(0.5, 1.5), mass=(0.5, 2.0), motor=(0.5, 1.5))
NUM_ENVS, STEPS = 4, 14  # the shapes of test_wrappers.py's cart rollout (one compile for both)


# ---- config ---------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [(0.0, 1.0), (1.2, 1.1), (1.0,), (1.0, math.inf), (-1.0, 1.0), "0.5,2",
                                 (True, 1.0), [0.5, 2.0]])
@pytest.mark.parametrize("name", rnd.SCALES)
def test_config_rejects_bad_ranges(name, bad):
    with pytest.raises(gj.ConfigError, match=f"^physics.{name}:"):
        rnd.PhysicsRandomisation(**{name: bad})


def test_config_default_is_off_and_reads_the_command_line():
    assert not rnd.PhysicsRandomisation().active and not gj.Config().physics.active
    cfg = gj.Config.preset("quadruped", "tiny").override({"physics.mass": "0.5,2", "physics.motor": "0.8,1.2"})
    assert cfg.physics.mass == (0.5, 2.0) and cfg.physics.motor == (0.8, 1.2) and cfg.physics.active
    assert gj.Config.from_dict(cfg.to_dict()) == cfg


def test_config_keeps_nav_actuators_stable():
    """nav's explicit Euler needs substep <= mass / gain; the fastest randomised actuator too."""
    gj.Config.preset("nav", "tiny").override({"physics.mass": "1.0,3.0", "physics.motor": "0.5,1.25"})
    with pytest.raises(gj.ConfigError, match="^physics.motor:"):
        gj.Config.preset("nav", "tiny").override({"physics.motor": "1.0,1.5"})
    gj.Config.preset("quadruped", "tiny").override({"physics.motor": "1.0,1.5"})


def test_off_is_the_env_itself_and_on_wraps_make_trains_env():
    env = ie.adapter()
    assert rnd.randomised(env, rnd.PhysicsRandomisation()) is env
    cfg = gj.Config.preset("quadruped", "tiny", method="dr")
    domain = domains.Domain(cfg, env, env.sample_target_tasks(jax.random.PRNGKey(0), 4), lambda t: t.mass)
    assert gj.make_train(cfg, domain=domain).env is env
    on = cfg.override({"physics.mass": "0.5,2"})
    train = gj.make_train(on, domain=domains.Domain(on, env, domain.reference, domain.difficulty))
    assert isinstance(train.env, rnd.PhysicsRandomised) and train.env.env is env
    assert train.env.observation_size == env.observation_size  # forwarded


def test_needs_an_env_with_its_own_model():
    with pytest.raises(gj.ConfigError, match="^physics:"):
        rnd.PhysicsRandomised(PointMassEnv(), DR)


# ---- the model fields, against C MuJoCo ------------------------------------------------------


@pytest.fixture(scope="module", params=["nav", "quadruped"])
def model(request):
    env = gj.envs.make(request.param)
    return env.sys, env.mj_model, jax.jit(jax.vmap(rnd.randomised_model, in_axes=(None, 0)))


SCALE = st.floats(0.25, 4.0, allow_nan=False, width=32)


@settings(max_examples=5, deadline=None)
@given(st.lists(st.tuples(SCALE, SCALE, SCALE), min_size=3, max_size=3))
def test_randomised_fields_match_c_mujoco(model, scales):
    """Per env (vmapped): friction, mass and actuator fields as C MuJoCo has them after scaling
    its model the same way and running mj_setConst (which derives body_subtreemass)."""
    sys, mj_model, randomise = model
    f, k, s = (jnp.asarray(x, jnp.float32) for x in zip(*scales))
    out = randomise(sys, rnd.PhysicsParams(friction=f, mass=k, motor=s))
    for b in range(3):
        m = copy.deepcopy(mj_model)
        m.geom_friction[:, 0] *= float(f[b])
        m.body_mass[:] *= float(k[b])
        m.body_inertia[:] *= float(k[b])
        m.actuator_gainprm[:, :3] *= float(s[b])
        m.actuator_biasprm[:, :3] *= float(s[b])
        mujoco.mj_setConst(m, mujoco.MjData(m))
        for name in ("geom_friction", "body_mass", "body_inertia", "body_subtreemass", "actuator_gainprm",
                     "actuator_biasprm"):
            np.testing.assert_allclose(np.asarray(getattr(out, name))[b], getattr(m, name), rtol=1e-5, atol=1e-6,
                                       err_msg=f"env {b}: {name}")
    for name in ("hfield_data", "dof_damping", "actuator_ctrlrange", "body_invweight0"):
        np.testing.assert_array_equal(np.asarray(getattr(out, name))[0], np.asarray(getattr(sys, name)))


# ---- draws and physics on the cart ---------------------------------------------------------------


@pytest.fixture(scope="module")
def cart_runs():
    """The cart rollout of test_wrappers.py (plain) and the same with DR (same keys, tasks, actions)."""
    plain = ie.adapter()
    env = rnd.PhysicsRandomised(plain, DR)
    keys = jax.random.split(jax.random.PRNGKey(0), NUM_ENVS)
    tasks = ie.CartTask(mass=jnp.array([0.5, 1.0, 2.0, 0.7]))
    controls = np.array([1.0, 0.5, -0.8, 0.3])
    actions = jnp.broadcast_to(jnp.asarray(controls, jnp.float32)[None, :, None], (STEPS, NUM_ENVS, 1))
    first = ie.reset_batch(env, keys, tasks)
    return plain, env, keys, tasks, controls, actions, first, ie.run(env, first, actions)


def test_draws_are_per_env_in_range_and_new_every_episode(cart_runs):
    *_, first, s = cart_runs
    done = np.asarray(s.done)
    assert done.any(axis=0).all(), "every env needs an episode end"
    for name in rnd.SCALES:
        low, high = getattr(DR, name)
        p0 = np.asarray(getattr(first.info["physics"], name))
        p = np.asarray(getattr(s.info["physics"], name))
        assert np.all((low <= p0) & (p0 <= high)) and np.all((low <= p) & (p <= high)), name
        assert len(np.unique(p0)) == NUM_ENVS, f"{name}: envs share a draw"
        before = np.concatenate([p0[None], p[:-1]])
        np.testing.assert_array_equal(p[done == 0], before[done == 0], err_msg=f"{name} changed mid-episode")
        assert np.all(p[done > 0] != before[done > 0]), f"{name}: not redrawn at an episode end"


def test_physics_follows_the_draws(cart_runs):
    """Each episode moves as the closed form with mass = task mass x mass scale and actuator gain
    = motor scale of that episode's draw (the draw in the state before each step)."""
    _, _, _, tasks, controls, _, first, s = cart_runs
    x = np.asarray(s.info["final_obs"][..., 0])
    mass = np.concatenate([np.asarray(first.info["physics"].mass)[None], np.asarray(s.info["physics"].mass)[:-1]])
    motor = np.concatenate([np.asarray(first.info["physics"].motor)[None], np.asarray(s.info["physics"].motor)[:-1]])
    for b in range(NUM_ENVS):
        start = 0
        for t in range(STEPS):
            expected = ie.closed_form_x(controls[b], float(tasks.mass[b]) * mass[t, b], gain=motor[t, b],
                                              env_steps=t - start + 1)
            np.testing.assert_allclose(x[t, b], expected, rtol=1e-4, atol=1e-7, err_msg=f"cart {b} step {t}")
            start = t + 1 if s.done[t, b] else start
    heavy = np.asarray(first.info["physics"].mass * tasks.mass / first.info["physics"].motor)
    first_x = np.abs(x[0] / controls)  # per unit of control: the heavier (per unit of force), the slower
    assert np.all(np.argsort(heavy) == np.argsort(-first_x))


def test_unit_scales_are_bit_identical_to_the_plain_env(cart_runs):
    """Forced on with every scale 1, the hook changes nothing: the first episode of every env
    equals the plain env's bit for bit (later episodes redraw)."""
    plain, env, keys, tasks, _, actions, first, _ = cart_runs
    ones = jax.tree.map(jnp.ones_like, first.info["physics"])
    unit = ie.run(env, first.replace(info={**first.info, "physics": ones}), actions)
    ref = ie.run(plain, ie.reset_batch(plain, keys, tasks), actions)
    ended = np.asarray(ref.done).argmax(0)
    assert np.asarray(ref.done).any(0).all()
    for b in range(NUM_ENVS):
        for t in range(ended[b] + 1):
            for a, r in zip(jax.tree.leaves((unit.data, unit.obs, unit.reward, unit.done, unit.metrics)),
                            jax.tree.leaves((ref.data, ref.obs, ref.reward, ref.done, ref.metrics))):
                np.testing.assert_array_equal(np.asarray(a)[t, b], np.asarray(r)[t, b])


@pytest.mark.slow
def test_nav_robot_accelerates_as_its_randomised_actuators_say():
    """Navigation's velocity actuators (force = motor x kv x (command - velocity)) on a body of
    mass x 17 kg: a full-speed step follows the explicit Euler recursion of its five substeps.
    Checked on each episode's second step: NavEnv's reset skips the position stage, so the first
    substep of an episode still runs the nominal mass matrix of its data template (the motor
    scale acts from the first substep)."""
    cfg = rnd.PhysicsRandomisation(mass=(1.0, 3.0), motor=(0.6, 1.25))
    nav = gj.envs.make("nav")
    env = rnd.PhysicsRandomised(nav, cfg)
    task = jax.tree.map(lambda x: jnp.broadcast_to(x, (3,) + x.shape), ie.open_nav_task())
    full_speed = jnp.tile(jnp.array([1.0, 0.0]), (3, 1))

    @jax.jit
    def two_steps(keys):
        s0 = jax.vmap(env.reset)(keys, task)
        s1 = jax.vmap(env.step)(s0, full_speed)
        return s0, s1, jax.vmap(env.step)(s1, full_speed)

    s0, s1, s2 = two_steps(jax.random.split(jax.random.PRNGKey(0), 3))
    kv, body_mass = float(nav.mj_model.actuator_gainprm[0, 0]), float(nav.mj_model.body_mass[1])
    h = nav.config.control_dt / nav.config.substeps
    for b in range(3):
        rate = h * float(s0.info["physics"].motor[b]) * kv / (float(s0.info["physics"].mass[b]) * body_mass)
        vel, dx = float(s1.data.qvel[b, 0]), 0.0
        for _ in range(nav.config.substeps):
            vel += rate * (nav.config.v_max - vel)
            dx += h * vel
        np.testing.assert_allclose(s2.data.qpos[b, 0] - s1.data.qpos[b, 0], dx, rtol=1e-5)
        np.testing.assert_allclose(s2.data.qvel[b, 0], vel, rtol=1e-5)

"""Interop (envs/wrappers.py): our envs under brax's wrappers and trainers and as a Playground
MjxEnv, and a brax env as ours (TaskAdapter) against a closed-form cart.

Compile cost rules this file: brax's wrappers and the Playground adapter are driven on the pure
JAX point mass (tests/toy_env.py); the TaskAdapter on the one-joint MJX cart (tests/interop_envs.py,
whose jitted rollout test_randomisation.py shares); our MJX envs only build and reset. brax's PPO
trainer (a few iterations) and brax's own domain randomisation over the adapter are slow.
"""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.envs.wrappers import training
from mujoco import mjx

import interop_envs as ie
import gacl_jax as gj
from gacl_jax import domains
from gacl_jax.envs import wrappers
from gacl_jax.tasks import barn, terrain
from toy_env import PointMassEnv, PointTask

NUM_ENVS = 4
STEPS = 20


@pytest.fixture(scope="module")
def toy():
    env = PointMassEnv(episode_length=8, goal_radius=0.3)
    return env, env.sample_target_tasks(jax.random.PRNGKey(0), 5)


# ---- BraxTaskEnv under brax's training wrappers ---------------------------------------------


@pytest.fixture(scope="module")
def brax_rollout(toy):
    """training.wrap(BraxTaskEnv(toy)) for STEPS steps of random actions: (first state, states [T])."""
    env, tasks = toy
    wrapped = training.wrap(wrappers.BraxTaskEnv(env, tasks), episode_length=8)

    @jax.jit
    def go(key):
        k_reset, k_act = jax.random.split(key)
        first = wrapped.reset(jax.random.split(k_reset, NUM_ENVS))
        actions = jax.random.uniform(k_act, (STEPS, NUM_ENVS, 2), minval=-1.0, maxval=1.0)

        def step(s, a):
            s = wrapped.step(s, a)
            return s, s

        return first, jax.lax.scan(step, first, actions)[1], actions

    return go(jax.random.PRNGKey(1))


def test_brax_reset_draws_tasks_from_the_set(toy, brax_rollout):
    env, tasks = toy
    first, _, _ = brax_rollout
    index = np.asarray(first.info["task_index"])
    assert index.shape == (NUM_ENVS,) and np.all((0 <= index) & (index < 5))
    np.testing.assert_array_equal(first.pipeline_state.task.goal, np.asarray(tasks.goal)[index])
    np.testing.assert_array_equal(first.obs, first.pipeline_state.obs)
    assert wrappers.BraxTaskEnv(env, tasks).observation_size == env.observation_size


def test_brax_steps_are_our_steps_until_brax_resets(toy, brax_rollout):
    """Until an env's first episode end, brax's obs and reward are those of our env stepped
    directly from the same first state; our time limit ends as brax's truncation; brax then
    restores the first state (obs and task) and its episode sums equal our statistics."""
    env, _ = toy
    first, states, actions = brax_rollout
    ours = first.pipeline_state
    direct = []
    for t in range(STEPS):
        ours = jax.vmap(env.step)(ours, actions[t])
        direct.append(ours)
    done = np.asarray(states.done)
    assert done.any(), "no episode ended in the rollout"
    for b in range(NUM_ENVS):
        end = int(np.argmax(done[:, b])) if done[:, b].any() else STEPS - 1
        for t in range(end + 1):
            np.testing.assert_allclose(states.reward[t, b], direct[t].reward[b], rtol=1e-6)
            if t < end:
                np.testing.assert_allclose(states.obs[t, b], direct[t].obs[b], rtol=1e-6)
        if not done[:, b].any():
            continue
        ended = direct[end]
        truncated = float(ended.info["truncation"][b])
        assert float(states.info["truncation"][end, b]) == truncated
        assert float(ended.done[b]) == 1.0  # our env ended it too (termination or its own limit)
        np.testing.assert_array_equal(states.obs[end, b], first.obs[b])  # brax's auto-reset
        np.testing.assert_array_equal(states.pipeline_state.task.goal[end, b], first.pipeline_state.task.goal[b])
        sums = jax.tree.map(lambda x: x[end, b], states.info["episode_metrics"])
        np.testing.assert_allclose(sums["return"], ended.metrics["return"][b], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(sums["length"], ended.metrics["length"][b])  # brax's count, once
        np.testing.assert_allclose(sums["success"], ended.metrics["success"][b])


def test_brax_trainer_compat_gives_jax_back_as_it_was():
    had = hasattr(jax, "device_put_replicated")
    x = {"a": jnp.arange(3.0)}
    with wrappers.brax_trainer_compat():
        devices = jax.local_devices()
        y = jax.device_put_replicated(x, devices)
        assert y["a"].shape == (len(devices), 3)
        np.testing.assert_array_equal(np.asarray(y["a"])[0], x["a"])
    assert hasattr(jax, "device_put_replicated") == had


def test_brax_task_env_rejects_an_empty_task_set(toy):
    env, _ = toy
    with pytest.raises(gj.TaskError, match="tasks"):
        wrappers.BraxTaskEnv(env, PointTask(goal=jnp.zeros((0, 2))))


@pytest.mark.slow
def test_brax_ppo_trains_on_our_env(toy):
    """A few iterations of brax's own PPO trainer on BraxTaskEnv (through the jax shim)."""
    from brax.training.agents.ppo import train as brax_ppo

    env, tasks = toy
    benv = wrappers.BraxTaskEnv(env, tasks)
    with wrappers.brax_trainer_compat():
        make_policy, params, metrics = brax_ppo.train(
            benv, num_timesteps=1024, num_envs=8, episode_length=benv.episode_length, unroll_length=8,
            batch_size=8, num_minibatches=2, num_updates_per_batch=1, num_evals=2, num_eval_envs=8, seed=0)
    assert np.isfinite(metrics["eval/episode_reward"])
    np.testing.assert_allclose(metrics["eval/episode_return"], metrics["eval/episode_reward"], rtol=1e-4)
    assert 0 < metrics["eval/avg_episode_length"] <= benv.episode_length
    policy = make_policy(params, deterministic=True)
    action, _ = policy(jnp.zeros(env.observation_size), jax.random.PRNGKey(0))
    assert action.shape == (env.action_size,) and np.all(np.isfinite(action))


@pytest.mark.slow
def test_brax_domain_randomisation_reaches_our_physics():
    """training.wrap(..., randomization_fn) swaps `sys` per env through BraxTaskEnv: a cart
    (TaskAdapter, brax -> ours -> brax) with brax's per-env mass scale moves as the closed form."""
    adapter = ie.adapter()
    tasks = ie.CartTask(mass=jnp.ones(1))
    scales = jnp.array([0.5, 1.0, 2.0, 4.0])

    def randomization_fn(sys):
        masses = jax.vmap(lambda k: sys.body_mass.at[ie.CART_BODY].multiply(k))(scales)
        return sys.tree_replace({"body_mass": masses}), jax.tree.map(lambda _: None, sys).tree_replace(
            {"body_mass": 0})

    wrapped = training.wrap(wrappers.BraxTaskEnv(adapter, tasks), episode_length=ie.EPISODE_LENGTH,
                            randomization_fn=randomization_fn)
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(0), len(scales)))
    state = jax.jit(wrapped.step)(state, jnp.full((len(scales), 1), 0.5))
    expected = [ie.closed_form_x(0.5, float(k)) for k in scales]
    np.testing.assert_allclose(state.obs[:, 0], expected, rtol=1e-4)


# ---- PlaygroundEnv ----------------------------------------------------------------------------


def test_playground_env_steps_as_our_env(toy):
    """reset(rng) draws a task; step is our env's step on the same state, through episode ends."""
    env, tasks = toy
    penv = wrappers.PlaygroundEnv(env, tasks)

    @jax.jit
    def go(key, actions):
        first = penv.reset(key)

        def step(carry, a):
            ps, s = carry
            ps, s = penv.step(ps, a), env.step(s, a)
            return (ps, s), (ps, s)

        ours = env.reset(jax.random.split(key)[1], first.info["task"])
        return first, ours, jax.lax.scan(step, (first, ours), actions)[1]

    actions = jax.random.uniform(jax.random.PRNGKey(2), (STEPS, 2), minval=-1.0, maxval=1.0)
    first, ours, (ps, s) = go(jax.random.PRNGKey(3), actions)
    assert set(vars(first)) == {"data", "obs", "reward", "done", "metrics", "info"}
    assert np.any(np.all(np.asarray(tasks.goal) == np.asarray(first.info["task"].goal), axis=1))
    np.testing.assert_array_equal(first.obs, ours.obs)
    assert np.asarray(s.done).any(), "no episode ended"
    for name in ("obs", "reward", "done"):
        np.testing.assert_array_equal(getattr(ps, name), getattr(s, name))
    np.testing.assert_array_equal(ps.info["task"].goal, s.task.goal)
    np.testing.assert_array_equal(ps.info["final_obs"], s.info["final_obs"])
    np.testing.assert_array_equal(ps.data.pos, s.data.pos)


def test_playground_interface_of_the_nav_env():
    env = gj.envs.make("nav")
    tasks = jax.tree.map(lambda x: x[None], ie.open_nav_task())
    penv = wrappers.PlaygroundEnv(env, tasks)
    assert mujoco.MjModel.from_xml_path(penv.xml_path).nu == env.mj_model.nu
    assert penv.mj_model is env.mj_model and penv.mjx_model is env.sys
    assert penv.dt == pytest.approx(env.config.control_dt)
    assert penv.n_substeps == round(penv.dt / penv.sim_dt) == env.config.substeps
    assert (penv.action_size, penv.observation_size) == (env.action_size, env.observation_size)
    assert penv.unwrapped is penv
    state = jax.jit(penv.reset)(jax.random.PRNGKey(0))
    assert isinstance(state.data, mjx.Data) and state.obs.shape == (env.observation_size,)
    np.testing.assert_allclose(state.data.qpos, barn.START_POSE, atol=1e-6)


def test_playground_interface_of_the_quadruped_env():
    env = gj.envs.make("quadruped")
    nx, ny = env.terrain_config.grid_shape
    tasks = terrain.TerrainTask(floor=jnp.zeros((1, nx, ny)), ceiling=jnp.ones((1, nx, ny)), start=jnp.zeros((1, 3)),
                                goal=jnp.ones((1, 2)))
    penv = wrappers.PlaygroundEnv(env, tasks)
    assert mujoco.MjModel.from_xml_path(penv.xml_path).nu == env.action_size == penv.action_size
    assert penv.n_substeps == round(penv.dt / penv.sim_dt) == env.n_substeps
    assert penv.mjx_model is env.sys


# ---- TaskAdapter: a brax env as ours ----------------------------------------------------------


@pytest.fixture(scope="module")
def cart_rollout():
    """Four carts (mass tasks, constant controls) for 3 episodes' worth of steps; the next task
    (after the first episode end) is another mass."""
    env = ie.adapter()
    tasks = ie.CartTask(mass=jnp.array([0.5, 1.0, 2.0, 0.5]))
    next_tasks = ie.CartTask(mass=jnp.array([2.0, 0.5, 1.0, 4.0]))
    controls = np.array([1.0, 0.5, -0.8, 3.0])  # the last is clipped to 1
    first = ie.reset_batch(env, jax.random.split(jax.random.PRNGKey(0), 4), tasks)
    states = ie.run(env, first.replace(next_task=next_tasks),
                          jnp.broadcast_to(jnp.asarray(controls, jnp.float32)[None, :, None], (14, 4, 1)))
    return env, tasks, next_tasks, controls, first, states


def test_task_adapter_follows_the_env_contract(cart_rollout):
    env, tasks, _, _, first, _ = cart_rollout
    assert (env.observation_size, env.action_size) == (2, 1)
    np.testing.assert_array_equal(first.obs, np.zeros((4, 2)))
    assert set(first.info) == {"truncation", "final_obs", "steps", "rng"}
    assert set(first.metrics) == {"return", "length"}
    np.testing.assert_array_equal(first.task.mass, tasks.mass)
    np.testing.assert_array_equal(first.next_task.mass, tasks.mass)
    sampled = env.sample_target_tasks(jax.random.PRNGKey(1), 7)
    assert sampled.mass.shape == (7,) and np.all((sampled.mass >= 0.5) & (sampled.mass <= 2.0))
    low, high = env.return_range(jax.tree.map(lambda x: x[0], tasks))
    assert float(low) < float(high)


def test_task_adapter_physics_episodes_and_auto_reset(cart_rollout):
    """Every episode's positions follow the closed form for its task's mass; episodes end by
    termination (the rail's end) or the time limit (truncation), report their return and
    length, and the next starts at rest on `next_task`."""
    env, tasks, next_tasks, controls, _, s = cart_rollout
    x, done, trunc = np.asarray(s.info["final_obs"][..., 0]), np.asarray(s.done), np.asarray(s.info["truncation"])
    rewards = np.asarray(s.reward)
    for b in range(4):
        masses = [float(tasks.mass[b])] + [float(next_tasks.mass[b])] * 3
        episode, start = 0, 0
        kinds = set()
        for t in range(x.shape[0]):
            steps = t - start + 1
            np.testing.assert_allclose(x[t, b], ie.closed_form_x(controls[b], masses[episode], env_steps=steps),
                                       rtol=1e-4, atol=1e-7, err_msg=f"cart {b} step {t}")
            if done[t, b]:
                terminated = abs(x[t, b]) > ie.END
                assert trunc[t, b] == (not terminated) and (terminated or steps == env.episode_length)
                kinds.add("terminated" if terminated else "truncated")
                np.testing.assert_allclose(s.metrics["return"][t, b], rewards[start:t + 1, b].sum(), rtol=1e-5)
                assert s.metrics["length"][t, b] == steps
                np.testing.assert_array_equal(s.obs[t, b], [0.0, 0.0])
                assert s.info["steps"][t, b] == 0 and float(s.task.mass[t, b]) == masses[1]
                episode, start = episode + 1, t + 1
            else:
                assert s.info["steps"][t, b] == steps and not trunc[t, b]
                assert steps < env.episode_length
        assert episode >= 1, f"cart {b}: no episode ended"
    assert done.any(axis=0).all()
    assert (done * trunc).any() and (done * (1 - trunc)).any(), "need both ways of ending"


def test_task_adapter_input_errors():
    with pytest.raises(TypeError, match="unwrapped brax PipelineEnv"):
        wrappers.TaskAdapter(training.VmapWrapper(ie.Cart()), ie.apply_mass, ie.sample_masses)
    with pytest.raises(gj.ConfigError, match="^episode_length:"):
        wrappers.TaskAdapter(ie.Cart(), ie.apply_mass, ie.sample_masses, episode_length=0)
    no_range = wrappers.TaskAdapter(ie.Cart(), ie.apply_mass, ie.sample_masses)
    with pytest.raises(gj.ConfigError, match="^return_range:"):
        no_range.return_range(ie.CartTask(mass=jnp.float32(1.0)))



def test_auto_reset_and_episode_totals_keep_the_contract():
    """envs/base.py's shared auto-reset, which every env's step ends in: where done, the fresh
    episode's data, obs, task and info, with the step's reward, done, metrics, truncation and
    final obs; elsewhere the stepped state. The totals restart after a done."""
    from gacl_jax.envs.base import State, auto_reset, episode_totals

    def state(x, done, task):
        f = jnp.float32(x)
        return State(data={"q": f}, obs=jnp.full(2, f), reward=f, done=jnp.float32(done),
                     metrics={"return": f, "length": f}, info={"truncation": f, "final_obs": jnp.full(2, f),
                                                               "steps": jnp.int32(x)},
                     task=jnp.float32(task), next_task=jnp.float32(task + 1))

    stepped, fresh = state(3.0, 1.0, 10.0), state(0.0, 0.0, 11.0)
    for done in (0.0, 1.0):
        out = auto_reset(jnp.float32(done), stepped, fresh)
        pick = fresh if done else stepped
        for got, want in [(out.data, pick.data), (out.obs, pick.obs), (out.task, pick.task),
                          (out.info["steps"], pick.info["steps"]), (out.reward, stepped.reward),
                          (out.done, stepped.done), (out.metrics, stepped.metrics),
                          (out.next_task, stepped.next_task), (out.info["truncation"], stepped.info["truncation"]),
                          (out.info["final_obs"], stepped.info["final_obs"])]:
            jax.tree.map(np.testing.assert_array_equal, got, want)
    assert [float(x) for x in episode_totals(state(3.0, 0.0, 0.0), jnp.float32(0.5))] == [3.5, 4.0]
    assert [float(x) for x in episode_totals(state(3.0, 1.0, 0.0), jnp.float32(0.5))] == [0.5, 1.0]


def test_make_train_takes_a_custom_domain_only_for_its_methods():
    """A hand-made domain without a codec trains with base, manual and dr (test_sweep.py trains
    one); the methods that decode or write tasks through a codec are refused before anything is
    built."""
    env = ie.adapter()
    cfg = gj.Config.preset("nav", "tiny", method="gacl")
    domain = domains.Domain(cfg, env, env.sample_target_tasks(jax.random.PRNGKey(0), 4), lambda t: t.mass)
    with pytest.raises(gj.ConfigError, match="^method:"):
        gj.make_train(cfg, domain=domain)
    with pytest.raises(gj.ConfigError, match="^reference:"):
        gj.make_train(cfg.replace(method="base"), reference=domain.reference, domain=domain)
    train = gj.make_train(cfg.replace(method="dr"), domain=domain)
    assert train.env is env and train.network is not None

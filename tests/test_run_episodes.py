"""evaluation.run_episodes stops when every env has finished, and gives what the full-length
rollout gives: the first finished episode's metrics per env (reference: a plain Python loop
over all `episode_length` steps with the same per-step keys)."""
import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from gacl_jax.evaluation import run_episodes
from toy_env import PointMassEnv

ENV = PointMassEnv(episode_length=12)


def noisy_policy(scale):
    def act(states, key):  # heads for the goal, with noise, so episode ends differ per env
        return jnp.clip(3.0 * states.obs[:, :2], -1, 1) + scale * jax.random.normal(key, states.obs[:, :2].shape)
    return act


def reference(tasks, key, scale, horizon):
    n = tasks.goal.shape[0]
    k_reset, k_act = jax.random.split(key)
    state = jax.vmap(ENV.reset)(jax.random.split(k_reset, n), tasks)
    keys = jax.random.split(k_act, horizon)
    finished = np.zeros(n, bool)
    recorded = {k: np.zeros(n, np.float32) for k in state.metrics}
    for t in range(horizon):
        state = jax.vmap(ENV.step)(state, noisy_policy(scale)(state, keys[t]))
        first = (np.asarray(state.done) > 0) & ~finished
        for k in recorded:
            recorded[k] = np.where(first, np.asarray(state.metrics[k]), recorded[k])
        finished |= first
    return recorded, finished


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.sampled_from([0.0, 0.5, 2.0]), far=st.booleans())
def test_same_as_the_full_length_loop(seed, scale, far):
    key_tasks, key = jax.random.split(jax.random.key(seed))
    tasks = ENV.sample_target_tasks(key_tasks, 8)
    if far:  # unreachable goals: every episode runs into the time limit
        tasks = tasks.replace(goal=tasks.goal * 0 + 5.0)
    # a horizon longer than one episode: an env that finished must not be overwritten later
    horizon = 2 * ENV.episode_length
    ours = jax.jit(lambda t, k: run_episodes(ENV, noisy_policy(scale), t, k, horizon))(tasks, key)
    ref, finished = reference(tasks, key, scale, horizon)
    np.testing.assert_array_equal(np.asarray(ours["finished"]), finished.astype(np.float32))
    for k, value in ref.items():
        np.testing.assert_allclose(np.asarray(ours[k]), value, rtol=1e-6, atol=1e-6, err_msg=k)

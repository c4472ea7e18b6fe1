"""Held-out evaluation with the paper's metrics.

`evaluate(cfg, state, key)` runs one episode per held-out task with the student's mean action
and the full time limit, and reports the env's episode metrics (navigation: success, progress,
length of successful episodes, return, speed; quadruped: success, distance, footstep
efficiency, return) per seed, with their mean and standard deviation over seeds.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gacl_jax import domains
from gacl_jax.agents import networks, ppo
from gacl_jax.config import Config

DEFAULT_NUM_TASKS = 1000


def held_out_tasks(cfg: Config, num_tasks: int = DEFAULT_NUM_TASKS, reference: Any = None) -> Any:
    """`num_tasks` tasks from the deployment generator under a reserved seed, with any task that
    also appears in `reference` (the training set T_real) removed."""
    return _held_out(domains.make(cfg, reference), num_tasks)


def _held_out(domain: domains.Domain, num_tasks: int) -> Any:
    tasks = domain.env.sample_target_tasks(jax.random.PRNGKey(domains.HELD_OUT_SEED), num_tasks)
    keep = ~_appears_in(tasks, domain.reference)
    if keep.all():
        return tasks
    return jax.tree.map(lambda x: x[np.flatnonzero(keep)], tasks)


def _appears_in(tasks: Any, reference: Any) -> np.ndarray:
    """bool [n]: task i equals (in every map cell) some reference task."""
    a = _task_bytes(tasks)
    b = set(_task_bytes(reference))
    return np.array([x in b for x in a], bool)


def _task_bytes(tasks: Any) -> list[bytes]:
    leaf = tasks.grid if hasattr(tasks, "grid") else np.concatenate(
        [np.asarray(tasks.floor).reshape(len(tasks.floor), -1), np.asarray(tasks.ceiling).reshape(len(tasks.ceiling), -1)], 1)
    arr = np.asarray(leaf)
    return [row.tobytes() for row in arr.reshape(arr.shape[0], -1)]


def run_episodes(env, act_fn, tasks: Any, key: jax.Array, episode_length: int) -> dict:
    """One episode per task (leading axis [n]); returns the env's episode metrics [n] of the
    first episode each env finishes (the time limit guarantees one)."""
    n = jax.tree.leaves(tasks)[0].shape[0]
    k_reset, k_act = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, n), tasks)

    def step(carry, step_key):
        state, finished, recorded = carry
        state = jax.vmap(env.step)(state, act_fn(state.obs, step_key))
        first_end = (state.done > 0) & ~finished
        recorded = jax.tree.map(lambda r, m: jnp.where(first_end, m, r), recorded, state.metrics)
        return (state, finished | first_end, recorded), None

    recorded = jax.tree.map(jnp.zeros_like, state.metrics)
    (state, finished, recorded), _ = jax.lax.scan(step, (state, jnp.zeros(n, bool), recorded),
                                                  jax.random.split(k_act, episode_length))
    recorded["finished"] = finished.astype(jnp.float32)
    return recorded


def evaluate(cfg: Config, state: Any, key: jax.Array, tasks: Any = None, num_tasks: int = DEFAULT_NUM_TASKS,
             reference: Any = None) -> dict:
    """The paper's metrics of the student in `state` (a TrainState, with or without a leading
    seed axis) on `tasks` (default: `held_out_tasks`).

    Returns {'per_seed': {metric: [seeds]}, 'mean': {metric: float}, 'std': {metric: float},
    'num_tasks': int}. `steps_success` is the mean episode length of the successful episodes.
    """
    from gacl_jax.train import raw_key

    domain = domains.make(cfg, reference)
    env = domain.env
    if tasks is None:
        tasks = _held_out(domain, num_tasks)
    network = networks.make_network(cfg.student, env.action_size)
    episode_length = env.config.episode_length
    student = state.student
    seeded = np.ndim(state.step) == 1

    def one_seed(agent_state, k):
        def act_fn(obs, _):
            return ppo.act(cfg.student, network, agent_state, obs, k, deterministic=True)[0]

        m = run_episodes(env, act_fn, tasks, k, episode_length)
        success = m["success"]
        summary = {name: jnp.mean(x) for name, x in m.items()}
        summary["steps_success"] = jnp.sum(m["length"] * success) / jnp.maximum(jnp.sum(success), 1.0)
        return summary

    key = raw_key(key)
    if seeded and np.shape(state.step)[0] > 1:
        summary = jax.jit(jax.vmap(one_seed))(student, jax.random.split(key, np.shape(state.step)[0]))
    elif seeded:
        summary = jax.tree.map(lambda x: x[None], jax.jit(one_seed)(jax.tree.map(lambda x: x[0], student), key))
    else:
        summary = jax.tree.map(lambda x: x[None], jax.jit(one_seed)(student, key))
    per_seed = {k: np.asarray(v) for k, v in summary.items()}
    return {"per_seed": per_seed,
            "mean": {k: float(v.mean()) for k, v in per_seed.items()},
            "std": {k: float(v.std()) for k, v in per_seed.items()},
            "num_tasks": int(jax.tree.leaves(tasks)[0].shape[0])}

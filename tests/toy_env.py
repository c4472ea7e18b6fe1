"""A tiny pure-JAX env following envs/base.py: a damped 2D point mass that must reach a goal.

The task is the goal (`PointTask(goal [2])`); the episode starts near the origin, so the goal's
distance from the origin is the task's difficulty (far goals take more of the time limit). A
synthetic student env for PPO and curriculum tests: cheap, jittable, auto-resetting (envs.base.auto_reset) to
`state.next_task`, terminating on success and truncating at `episode_length` steps.

obs [4]: goal - position (2), velocity (2). action [2]: force, clipped to [-1, 1].
reward: -0.1 * distance to the goal each step, +1 on reaching it (within `goal_radius`).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from gacl_jax.envs.base import State, auto_reset


@struct.dataclass
class PointTask:
    goal: jax.Array  # float32 [2]


@struct.dataclass
class PointData:
    pos: jax.Array  # [2]
    vel: jax.Array  # [2]
    episode_return: jax.Array  # [] return so far
    steps: jax.Array  # int32 []


@dataclasses.dataclass(frozen=True)
class PointMassEnv:
    episode_length: int = 32
    goal_radius: float = 0.1
    goal_range: float = 1.0  # target tasks: goals uniform in [-goal_range, goal_range]^2
    start_noise: float = 0.05
    dt: float = 0.1

    observation_size: int = 4
    action_size: int = 2

    def _obs(self, data: PointData, task: PointTask) -> jax.Array:
        return jnp.concatenate([task.goal - data.pos, data.vel])

    def reset(self, key: jax.Array, task: PointTask) -> State:
        key, start_key = jax.random.split(key)
        pos = jax.random.uniform(start_key, (2,), minval=-self.start_noise, maxval=self.start_noise)
        data = PointData(pos=pos, vel=jnp.zeros(2), episode_return=jnp.zeros(()), steps=jnp.zeros((), jnp.int32))
        zero = jnp.zeros(())
        obs = self._obs(data, task)
        return State(data=data, obs=obs, reward=zero, done=zero,
                     metrics={"return": zero, "length": zero, "success": zero},
                     info={"truncation": zero, "final_obs": obs, "steps": data.steps, "rng": key},
                     task=task, next_task=task)

    def step(self, state: State, action: jax.Array) -> State:
        d = state.data
        force = jnp.clip(action, -1.0, 1.0)
        vel = d.vel + self.dt * (4.0 * force - 2.0 * d.vel)
        pos = jnp.clip(d.pos + self.dt * vel, -2.0, 2.0)
        dist = jnp.linalg.norm(state.task.goal - pos)
        success = (dist < self.goal_radius).astype(jnp.float32)
        reward = -0.1 * dist + success
        steps = d.steps + 1
        truncation = (1.0 - success) * (steps >= self.episode_length).astype(jnp.float32)
        done = jnp.maximum(success, truncation)
        data = PointData(pos=pos, vel=vel, episode_return=d.episode_return + reward, steps=steps)
        final_obs = self._obs(data, state.task)
        metrics = {"return": data.episode_return, "length": steps.astype(jnp.float32), "success": success}

        rng, reset_key = jax.random.split(state.info["rng"])
        stepped = State(data=data, obs=final_obs, reward=reward, done=done, metrics=metrics,
                        info={"truncation": truncation, "final_obs": final_obs, "steps": steps, "rng": rng},
                        task=state.task, next_task=state.next_task)
        fresh = self.reset(reset_key, state.next_task)
        return auto_reset(done, stepped, fresh.replace(info=dict(fresh.info, rng=rng)))

    def sample_target_tasks(self, key: jax.Array, n: int) -> PointTask:
        return PointTask(goal=jax.random.uniform(key, (n, 2), minval=-self.goal_range, maxval=self.goal_range))


def reset_batch(env: PointMassEnv, key: jax.Array, num_envs: int) -> State:
    """num_envs envs on target tasks: State with leading axis [num_envs]."""
    task_key, reset_key = jax.random.split(key)
    tasks = env.sample_target_tasks(task_key, num_envs)
    return jax.vmap(env.reset)(jax.random.split(reset_key, num_envs), tasks)

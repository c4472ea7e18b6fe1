"""The environment interface shared by every domain: Brax-style pure reset/step over a State.

A task (a `NavTask` or `TerrainTask` pytree) is kept apart from the env state (as in JaxUED):
`reset(key, task)` starts an episode on a task, and `step` auto-resets to `state.next_task`
when an episode ends, so a curriculum sets the next task between steps without touching the
env's internals.

Every env's `step` ends in the same auto-reset, `auto_reset(done, stepped, fresh)`: the env
computes `stepped` (the state after this step, as if the episode went on) and `fresh` (the next
episode's start on `next_task`, usually its own `reset`; navigation builds it from the scene it
cached for `next_task` instead, so the auto-reset does not scan a second map), and
`auto_reset` picks between them. The episode's return and length metrics are kept by
`episode_totals`.
"""
from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gacl_jax import validation as v


@struct.dataclass
class State:
    """One environment's state (add a leading batch axis under vmap).

    data:      the MJX `Data` of the physics.
    obs:       float32 [obs_size], the observation after this step (after an auto-reset: the
               first observation of the new episode).
    reward:    float32 [], reward of the last step.
    done:      float32 [], 1.0 if the episode ended at this step (terminated or truncated).
    metrics:   dict of float32 [] per-episode statistics; when `done` is 1 they describe the
               episode that just ended (success, return, length, ...).
    info:      dict; always holds 'truncation' (float32 [], 1.0 when the episode was cut by the
               time limit rather than terminated), 'final_obs' (float32 [obs_size], the last
               observation of the episode that ended, for bootstrapping truncated episodes;
               equals `obs` when not done), 'steps' (int32 [], steps into the current episode)
               and 'rng' (the env's key).
    task:      the task the current episode runs.
    next_task: the task the next auto-reset starts (by default the same task again).
    """

    data: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict
    task: Any
    next_task: Any


class Env(Protocol):
    """What every gacl-jax environment provides."""

    observation_size: int
    action_size: int

    def reset(self, key: jax.Array, task: Any) -> State: ...

    def step(self, state: State, action: jax.Array) -> State: ...

    def sample_target_tasks(self, key: jax.Array, n: int) -> Any: ...


def episode_totals(state: State, reward: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(return, length), float32 [] each, of the episode after this step: `state.metrics`'
    'return' and 'length' so far, restarted from 0 where `state` ended an episode (its `done`),
    plus this step's `reward` and 1. One env (no batch axis); vmap for a batch."""
    start = state.done > 0
    return (jnp.where(start, 0.0, state.metrics["return"]) + reward,
            jnp.where(start, 0.0, state.metrics["length"]) + 1.0)


def auto_reset(done: jax.Array, stepped: State, fresh: State) -> State:
    """The state a step returns, for one env (no batch axis; vmap for a batch).

    done:    float32 [], 1.0 where this step ended the episode.
    stepped: the state after this step as if the episode went on: this step's obs, reward,
             done, metrics and info ('truncation', and 'final_obs' equal to its obs).
    fresh:   the next episode's start on `stepped.next_task` (the env's `reset`, or the same
             built another way: navigation's from its scene cache). Its data, obs, task and
             info are used; its info must have exactly stepped's keys and leaf shapes.

    Where `done` is 0: `stepped`. Where 1: fresh's data, obs, task and info, with stepped's
    reward, done, metrics, next_task and info 'truncation' and 'final_obs' (those describe the
    episode that ended). Both are computed and selected leaf by leaf (as under vmap anyway)."""
    ended = stepped.replace(data=fresh.data, obs=fresh.obs, task=fresh.task,
                            info=dict(fresh.info, truncation=stepped.info["truncation"],
                                      final_obs=stepped.info["final_obs"]))
    return jax.tree.map(lambda a, b: jnp.where(done > 0, a, b), ended, stepped)


def check_task_fields(task: Any, kind: type, shapes: dict[str, tuple]) -> bool:
    """TaskError unless `task` has every field of `shapes` with exactly that shape (one task, no
    batch axis), naming the field and, for a batch, saying to vmap. `kind` is the task class
    named in the message. Returns False where a field is traced (under jit or vmap: the shapes
    were checked by the tracing), True where the values are concrete and can be checked further."""
    for name, shape in shapes.items():
        if not hasattr(task, name):
            raise v.TaskError(f"task: has no field {name!r}; expected a {kind.__module__}.{kind.__name__}, "
                              f"got {type(task).__name__}")
        value = getattr(task, name)
        if isinstance(value, jax.core.Tracer):
            return False
        got = np.shape(value)
        if got != shape:
            hint = " (reset takes one task; vmap it over a batch)" if got[1:] == shape else ""
            raise v.TaskError(f"task.{name}: expected shape {shape}, got {got}{hint}")
    return True


def check_step_input(state: State, action: Any, observation_size: int, action_size: int) -> None:
    """ValueError unless `state` is one env's (obs [observation_size]) and `action` has shape
    [action_size]: `step` takes one env; a batch goes through `jax.vmap(env.step)`."""
    obs = np.shape(state.obs)
    if obs != (observation_size,):
        batch = f"a batch {list(obs[:-1])} of envs" if obs[-1:] == (observation_size,) else "not one env's"
        raise ValueError(f"step: the state is {batch} (obs shape {obs}), but step takes one env's state: "
                         f"vmap it over a batch, jax.vmap(env.step)(states, actions [n, {action_size}])")
    if np.shape(action) != (action_size,):
        raise ValueError(f"step: action must have shape ({action_size},) per env (vmap step over a batch), "
                         f"got {np.shape(action)}")


def render_poses(model, qpos: np.ndarray, height: int, width: int, camera=None) -> np.ndarray:
    """Frames uint8 [T, height, width, 3] of a C MuJoCo `model` posed at each row of qpos
    [T, nq] (offscreen: needs MUJOCO_GL=egl or osmesa). The renderer is closed here, since its
    destructor errors at interpreter exit."""
    import mujoco

    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, height=height, width=width)
    try:
        frames = []
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            if camera is None:
                renderer.update_scene(data)
            else:
                renderer.update_scene(data, camera=camera)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    return np.stack(frames).astype(np.uint8)

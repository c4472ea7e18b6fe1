"""Interop both ways with brax and MuJoCo Playground.

Ours as theirs (a fixed task set picks each episode's task, since their `reset(rng)` takes none):
  BraxTaskEnv(env, tasks)    a gacl-jax env as a `brax.envs.Env`: brax's wrappers
                             (`training.wrap`, including its `randomization_fn`) and trainers
                             (`brax.training.agents.ppo.train`) run on it.
  PlaygroundEnv(env, tasks)  the same with MuJoCo Playground's `mjx_env.MjxEnv` interface
                             (reset(rng), step, xml_path, action_size, observation_size, mj_model,
                             mjx_model, dt, sim_dt, n_substeps, unwrapped; State with data, obs,
                             reward, done, metrics, info), written here without importing
                             Playground.
Theirs as ours:
  TaskAdapter(env, apply_task, sample_tasks, ...)
                             a brax `PipelineEnv` as a gacl-jax env (envs/base.py) whose task sets
                             its physics through `apply_task(sys, task) -> sys` (a friction, a
                             body mass, ...): a student env for make_train through a hand-made
                             `domains.Domain` without a codec (methods base, manual, dr).
And `brax_trainer_compat()`, for brax's trainers on jax >= 0.10 (see there).

Episode ends. Our envs end episodes themselves (termination and their own time limit) and
auto-reset; brax's `EpisodeWrapper` and `AutoResetWrapper` do both on top. BraxTaskEnv reports
only terminations as `done`, so brax's time limit makes the truncations (info['truncation'],
which brax's PPO bootstraps): pass brax an `episode_length` no longer than the env's own
(`BraxTaskEnv.episode_length`). brax's AutoResetWrapper returns an env to the first state of its
reset, so each brax env keeps the task it drew at `reset` (as brax's own randomisation keeps a
model per env); tasks are drawn anew whenever brax resets.
"""
from __future__ import annotations

import contextlib
import copy
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs import base as brax_base
from flax import struct

from gacl_jax import validation as v
from gacl_jax.envs.base import State, auto_reset, episode_totals


_BRAX_COUNTS = ("length",)  # episode metrics brax's EpisodeWrapper keeps itself under these names


def _num_tasks(tasks: Any) -> int:
    leaves = jax.tree.leaves(tasks)
    if not leaves or np.ndim(leaves[0]) == 0:
        raise v.TaskError("tasks: expected a task pytree with a leading axis [N]")
    n = int(np.shape(leaves[0])[0])
    if n == 0 or any(np.shape(x)[:1] != (n,) for x in leaves):
        raise v.TaskError(f"tasks: every field needs the same leading axis N >= 1, got "
                          f"{[np.shape(x) for x in leaves]}")
    return n


def _draw_task(tasks: Any, num_tasks: int, key: jax.Array) -> tuple[jax.Array, Any]:
    """(index int32 [], the task at a uniformly drawn index)."""
    index = jax.random.randint(key, (), 0, num_tasks)
    return index, jax.tree.map(lambda x: x[index], tasks)


# ---- ours as brax's -------------------------------------------------------------------------


class BraxTaskEnv(brax_base.Env):
    """A gacl-jax env as a `brax.envs.Env`; `reset(rng)` draws a task from `tasks` [N].

    brax State: pipeline_state = our State (physics data, task, our episode statistics), obs and
    reward ours, done = our termination (not our time limit: module docstring),
    info['task_index'] = the drawn task's index in `tasks`, and metrics = the per-step changes of
    our episode statistics (0 at reset): brax's wrappers sum metrics over an episode
    (EpisodeWrapper's info['episode_metrics'], EvalWrapper's eval/episode_*), and those sums are
    then our statistics where brax's episode ends (return, success, ...; less their value at
    reset, which is 0 for all but navigation's `progress`). Our 'length' is left out: brax's
    EpisodeWrapper counts it under that name itself.
    """

    def __init__(self, env, tasks: Any):
        self.env, self.tasks = env, tasks
        self.num_tasks = _num_tasks(tasks)

    def reset(self, rng: jax.Array) -> brax_base.State:
        k_task, k_env = jax.random.split(rng)
        index, task = _draw_task(self.tasks, self.num_tasks, k_task)
        s = self.env.reset(k_env, task)
        return brax_base.State(pipeline_state=s, obs=s.obs, reward=s.reward, done=s.done,
                               metrics=jax.tree.map(jnp.zeros_like, _for_brax(s.metrics)), info={"task_index": index})

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        before = state.pipeline_state
        s = self.env.step(before, action)
        terminated = s.done * (1.0 - s.info["truncation"])
        # statistics restart after an episode end (ours: state.done; brax's: it restores the reset state)
        so_far = jax.tree.map(lambda m: jnp.where(before.done > 0, 0.0, m), _for_brax(before.metrics))
        changes = jax.tree.map(jnp.subtract, _for_brax(s.metrics), so_far)
        # update, not replace: brax's wrappers add their own metrics (EvalWrapper's 'reward')
        return state.replace(pipeline_state=s, obs=s.obs, reward=s.reward, done=terminated,
                             metrics={**state.metrics, **changes})

    @property
    def observation_size(self) -> int:
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def episode_length(self) -> int:
        """The wrapped env's own time limit (give brax's wrappers no longer one)."""
        config = getattr(self.env, "config", None)
        return int(config.episode_length if config is not None else self.env.episode_length)

    # brax's DomainRandomizationVmapWrapper (training.wrap's randomization_fn) swaps
    # `unwrapped.sys`: our envs build every step's model from their `sys`, so it works here too.
    @property
    def sys(self):
        return self.env.sys

    @sys.setter
    def sys(self, value):
        self.env.sys = value


def _for_brax(metrics: dict) -> dict:
    return {k: x for k, x in metrics.items() if k not in _BRAX_COUNTS}


@contextlib.contextmanager
def brax_trainer_compat():
    """Run brax 0.14's trainers (ppo, sac, apg) on jax >= 0.10.

    They call `jax.device_put_replicated`, which jax 0.10 removed. Inside this block `jax` has
    it again with its old meaning (a copy of the pytree per device, stacked on a new leading axis
    and sharded over those devices). This sets an attribute on the `jax` module for the block's
    duration only, and only where jax lacks it; nothing else is changed.
    """
    if hasattr(jax, "device_put_replicated"):
        yield
        return
    jax.device_put_replicated = _device_put_replicated
    try:
        yield
    finally:
        del jax.device_put_replicated


def _device_put_replicated(x: Any, devices: list) -> Any:
    mesh = jax.sharding.Mesh(np.array(devices), ("replica",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("replica"))
    return jax.tree.map(lambda a: jax.device_put(jnp.broadcast_to(a, (len(devices),) + jnp.shape(a)), sharding), x)


# ---- ours as MuJoCo Playground's --------------------------------------------------------------


@struct.dataclass
class PlaygroundState:
    """The fields of MuJoCo Playground's `mjx_env.State`: data (mjx.Data), obs, reward, done,
    metrics, info. info holds our State's info plus 'task' and 'next_task'."""

    data: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict
    info: dict


class PlaygroundEnv:
    """A gacl-jax MJX env (one with `xml_path`, mj_model and sys, or a wrapper of one) with the interface of
    MuJoCo Playground's `mjx_env.MjxEnv`; `reset(rng)` draws a task from `tasks` [N]. Episodes
    end and auto-reset as in our env (Playground's training wrappers reset on `done` too)."""

    def __init__(self, env, tasks: Any):
        self.env, self.tasks = env, tasks
        self.num_tasks = _num_tasks(tasks)

    def reset(self, rng: jax.Array) -> PlaygroundState:
        k_task, k_env = jax.random.split(rng)
        _, task = _draw_task(self.tasks, self.num_tasks, k_task)
        return _to_playground(self.env.reset(k_env, task))

    def step(self, state: PlaygroundState, action: jax.Array) -> PlaygroundState:
        info = {k: x for k, x in state.info.items() if k not in ("task", "next_task")}
        ours = State(data=state.data, obs=state.obs, reward=state.reward, done=state.done, metrics=state.metrics,
                     info=info, task=state.info["task"], next_task=state.info["next_task"])
        return _to_playground(self.env.step(ours, action))

    @property
    def xml_path(self) -> str:
        """The MJCF the model was compiled from: the base env's `xml_path` (our envs then size
        and place its heightfields)."""
        if not hasattr(self._base, "xml_path"):
            raise AttributeError(f"xml_path: {type(self._base).__name__} has no xml_path (the MJCF its model "
                                 "is compiled from)")
        return str(self._base.xml_path)

    @property
    def _base(self):
        env = self.env
        while hasattr(env, "env"):  # through wrappers such as randomisation.PhysicsRandomised
            env = env.env
        return env

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def observation_size(self) -> int:
        return self.env.observation_size

    @property
    def mj_model(self):
        return self.env.mj_model

    @property
    def mjx_model(self):
        return self.env.sys

    @property
    def dt(self) -> float:
        """Control timestep (s)."""
        return float(self.env.config.control_dt)

    @property
    def sim_dt(self) -> float:
        return float(self.env.mj_model.opt.timestep)

    @property
    def n_substeps(self) -> int:
        return int(self.env.n_substeps)

    @property
    def unwrapped(self) -> "PlaygroundEnv":
        return self


def _to_playground(s: State) -> PlaygroundState:
    return PlaygroundState(data=s.data, obs=s.obs, reward=s.reward, done=s.done, metrics=s.metrics,
                           info={**s.info, "task": s.task, "next_task": s.next_task})


# ---- brax's as ours ---------------------------------------------------------------------------


class TaskAdapter:
    """A brax `PipelineEnv` as a gacl-jax env (envs/base.py) whose task sets its physics.

    apply_task(sys, task) -> sys writes one task (a pytree without batch axis) into brax's
        System, e.g. `sys.replace(geom_friction=...)`; it is applied to `self.sys`, the nominal
        model (which `randomisation.PhysicsRandomised` scales first, so a task that scales a
        field composes with the randomisation and one that sets a field overrides it).
    sample_tasks(key, n) -> tasks [n]: `sample_target_tasks`, the deployment distribution.
    episode_length: the time limit (a truncation); brax's `done` is the termination.
    return_range: (low, high) bounds of an episode's return, which make_train's teacher
        normalises by; needed for training only.

    state.data is the brax State (pipeline_state and brax's own info and metrics); metrics are
    'return' and 'length' of the episode (valid where done). Auto-reset to `state.next_task`
    costs one brax reset per step (as with every env under vmap, both branches run).
    """

    def __init__(self, env: brax_base.Env, apply_task: Callable[[Any, Any], Any],
                 sample_tasks: Callable[[jax.Array, int], Any], episode_length: int = 1000,
                 return_range: tuple[float, float] | None = None):
        if not isinstance(env, brax_base.Env) or env.unwrapped is not env or not hasattr(env, "sys"):
            raise TypeError(f"TaskAdapter takes an unwrapped brax PipelineEnv (it keeps its own time limit and "
                            f"auto-reset), got {type(env).__name__}")
        v.positive("episode_length", episode_length, integer=True)
        if return_range is not None:
            low, high = return_range
            v.require(np.isfinite([low, high]).all() and low < high, "return_range",
                      f"must be finite (low, high) with low < high, got {return_range!r}")
        self.brax_env, self.apply_task, self.sample_tasks = env, apply_task, sample_tasks
        self.episode_length, self._return_range = episode_length, return_range
        self.sys = env.sys
        self.observation_size = int(jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape[-1])
        self.action_size = int(env.action_size)

    def _on_task(self, task: Any) -> brax_base.Env:
        """The brax env with `task` applied to `self.sys` (a per-call view: only `sys` differs)."""
        env = copy.copy(self.brax_env)
        env.sys = self.apply_task(self.sys, task)
        return env

    def reset(self, key: jax.Array, task: Any) -> State:
        key, k_env = jax.random.split(key)
        bs = self._on_task(task).reset(k_env)
        obs = jnp.asarray(bs.obs, jnp.float32)
        zero = jnp.float32(0.0)
        info = {"truncation": zero, "final_obs": obs, "steps": jnp.int32(0), "rng": key}
        return State(data=bs, obs=obs, reward=zero, done=zero, metrics={"return": zero, "length": zero}, info=info,
                     task=task, next_task=task)

    def step(self, state: State, action: jax.Array) -> State:
        bs = self._on_task(state.task).step(state.data, action)
        obs = jnp.asarray(bs.obs, jnp.float32)
        reward = jnp.asarray(bs.reward, jnp.float32)
        steps = state.info["steps"] + 1
        terminated = bs.done > 0
        truncated = (steps >= self.episode_length) & ~terminated
        done = (terminated | truncated).astype(jnp.float32)
        episode_return, length = episode_totals(state, reward)
        rng, k_reset = jax.random.split(state.info["rng"])
        info = {"truncation": truncated.astype(jnp.float32), "final_obs": obs, "steps": steps, "rng": rng}
        metrics = {"return": episode_return, "length": length}
        stepped = State(data=bs, obs=obs, reward=reward, done=done, metrics=metrics, info=info, task=state.task,
                        next_task=state.next_task)
        fresh = self.reset(k_reset, state.next_task)
        # the env's key goes on from this step's split in either branch (not the reset's own)
        return auto_reset(done, stepped, fresh.replace(info=dict(fresh.info, rng=rng)))

    def sample_target_tasks(self, key: jax.Array, n: int) -> Any:
        return self.sample_tasks(key, n)

    def return_range(self, task: Any) -> tuple[jax.Array, jax.Array]:
        """(low [], high []) of `return_range`, the same for every task."""
        if self._return_range is None:
            raise v.ConfigError("return_range: TaskAdapter(..., return_range=(low, high)) is needed to train with "
                                "make_train (the teacher normalises returns by it)")
        low, high = self._return_range
        return jnp.float32(low), jnp.float32(high)

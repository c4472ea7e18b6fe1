"""Held-out evaluation with the paper's metrics.

`evaluate(cfg, state, key)` runs one episode per held-out task with the student's mean action
and the full time limit, and reports the env's episode metrics per seed (every field of the
env's `State.metrics`, plus steps_success, the mean length of the successful episodes, and
finished), with their mean, standard deviation, interquartile mean and 95 % interval over seeds.
Tables list the domain's `DomainSpec.metrics` first. `per_task=True` keeps each task's episode
metrics too, and `by_difficulty` splits them into groups of the domain's task difficulty: where
along the difficulty axis one policy beats another.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gacl_jax import domains
from gacl_jax.agents import networks, ppo
from gacl_jax.config import Config
from gacl_jax.validation import ConfigError

DEFAULT_NUM_TASKS = 1000


def held_out_tasks(cfg: Config, num_tasks: int = DEFAULT_NUM_TASKS, reference: Any = None,
                   level: float | None = None) -> Any:
    """`num_tasks` tasks from the deployment generator under a reserved seed, with any task that
    also appears in `reference` (the training set T_real) removed. `level` (quadruped only, in
    [0, 1]): all tasks at that terrain difficulty level instead of levels drawn from U(0, 1); the
    same seed gives the same terrain features at every level, only their amplitudes differ."""
    if level is not None:
        if not domains.get(cfg.env).has_levels:
            raise ConfigError(f"level: difficulty levels belong to the quadruped's terrain generator (a domain "
                              f"with DomainSpec.has_levels), not to {cfg.env!r}")
        if not 0.0 <= float(level) <= 1.0:
            raise ConfigError(f"level: must be in [0, 1], got {level}")
    return _held_out(domains.make(cfg, reference), num_tasks, level)


def _held_out(domain: domains.Domain, num_tasks: int, level: float | None = None) -> Any:
    key = jax.random.PRNGKey(domains.HELD_OUT_SEED)
    if level is None:
        tasks = domain.env.sample_target_tasks(key, num_tasks)
    else:
        tasks = domain.env.sample_target_tasks(key, num_tasks, level=level)
    keep = ~_appears_in(domain.codec, tasks, domain.reference)
    if keep.all():
        return tasks
    return jax.tree.map(lambda x: x[np.flatnonzero(keep)], tasks)


def _appears_in(codec, tasks: Any, reference: Any) -> np.ndarray:
    """bool [n]: task i's image (`codec.to_image`: its map) equals some reference task's."""
    a = _image_bytes(codec, tasks)
    b = set(_image_bytes(codec, reference))
    return np.array([x in b for x in a], bool)


def _image_bytes(codec, tasks: Any) -> list[bytes]:
    arr = np.asarray(codec.to_image(tasks))
    return [row.tobytes() for row in arr.reshape(arr.shape[0], -1)]


def run_episodes(env, act_fn, tasks: Any, key: jax.Array, episode_length: int, hidden: Any = None) -> dict:
    """One episode per task (leading axis [n]) with actions `act_fn(states [n], key) -> [n, A]`;
    returns the env's episode metrics [n] of the first episode each env finishes (the time
    limit guarantees one). With `hidden` (a recurrent policy's initial state, leading axis [n]),
    `act_fn(states, hidden, key) -> (actions, hidden)`, the state zeroed after every done.
    Stops as soon as every env has finished an episode (a while loop over at most
    `episode_length` steps; step t always draws the same key, so the result does not depend
    on when the loop stops)."""
    n = jax.tree.leaves(tasks)[0].shape[0]
    k_reset, k_act = jax.random.split(key)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, n), tasks)
    step_keys = jax.random.split(k_act, episode_length)

    def step(carry):
        t, state, hidden, finished, recorded = carry
        step_key = step_keys[t]
        if hidden is None:
            action = act_fn(state, step_key)
        else:
            action, hidden = act_fn(state, hidden, step_key)
        state = jax.vmap(env.step)(state, action)
        hidden = jax.tree.map(lambda h: jnp.where((state.done > 0).reshape((n,) + (1,) * (h.ndim - 1)), 0.0, h),
                              hidden)
        first_end = (state.done > 0) & ~finished
        recorded = jax.tree.map(lambda r, m: jnp.where(first_end, m, r), recorded, state.metrics)
        return t + 1, state, hidden, finished | first_end, recorded

    def running(carry):
        t, _, _, finished, _ = carry
        return (t < episode_length) & ~jnp.all(finished)

    recorded = jax.tree.map(jnp.zeros_like, state.metrics)
    _, state, _, finished, recorded = jax.lax.while_loop(
        running, step, (jnp.int32(0), state, hidden, jnp.zeros(n, bool), recorded))
    recorded["finished"] = finished.astype(jnp.float32)
    return recorded


def rollout(env, policy, task: Any, key: jax.Array, steps: int) -> np.ndarray:
    """qpos [t, nq] of one env (unbatched `task`) under `policy(obs) -> action` from its reset
    to its first episode end (at most `steps` steps), for `env.render`."""

    @jax.jit
    def run(key):
        state = env.reset(key, task)

        def step(state, _):
            state = env.step(state, policy(state.obs))
            return state, (state.data.qpos, state.done)

        _, (qpos, done) = jax.lax.scan(step, state, None, length=steps)
        return state.data.qpos, qpos, done

    first, qpos, done = jax.device_get(run(key))
    ended = np.flatnonzero(done > 0)
    # after the step that ends an episode the state is already the next episode's start
    last = ended[0] if len(ended) else steps
    return np.concatenate([first[None], qpos[:last]], 0)


def _summarise(m: dict) -> dict:
    """Episode metrics [n] -> their means; steps_success is the mean length of the successes."""
    success = m["success"]
    summary = {name: jnp.mean(x) for name, x in m.items()}
    summary["steps_success"] = jnp.sum(m["length"] * success) / jnp.maximum(jnp.sum(success), 1.0)
    return summary


def evaluate(cfg: Config, state: Any, key: jax.Array, tasks: Any = None, num_tasks: int = DEFAULT_NUM_TASKS,
             reference: Any = None, deterministic: bool = True) -> dict:
    """The paper's metrics of the student in `state` (a TrainState, with or without a leading
    seed axis) on `tasks` (default: `held_out_tasks`). The student acts with its policy's mean
    (`deterministic`, the default) or, with deterministic=False, samples its Gaussian as in
    training (each step's key split from `key`): a gap between the two shows a policy whose
    mean has drifted from what its noisy actions do.

    Returns `report(per_seed)`: {'per_seed': {metric: [seeds]}, 'mean', 'std', 'iqm', 'ci95'
    (each {metric: ...}), 'num_tasks'}.
    """
    return evaluate_student(cfg, state.student, key, seed_axis=np.ndim(state.step) == 1, tasks=tasks,
                            num_tasks=num_tasks, reference=reference, deterministic=deterministic)


def evaluate_student(cfg: Config, student: Any, key: jax.Array, seed_axis: bool, tasks: Any = None,
                     num_tasks: int = DEFAULT_NUM_TASKS, reference: Any = None, per_task: bool = False,
                     deterministic: bool = True) -> dict:
    """`evaluate` for the student's agent state alone (`seed_axis`: it has a leading seed axis),
    as `experiment.load_agents` returns it from a run folder. per_task: the report also holds
    'per_task', {metric: float [seeds, n]}, each task's episode metrics (`by_difficulty`)."""
    from gacl_jax.train import raw_key

    domain = domains.make(cfg, reference)
    env = domain.env
    if tasks is None:
        tasks = _held_out(domain, num_tasks)
    network = networks.make_network(cfg.student, env.action_size)
    episode_length = env.config.episode_length

    def one_seed(agent_state, k):
        if network.is_recurrent:
            def act_fn(states, hidden, step_key):
                action, _, _, hidden = ppo.act(cfg.student, network, agent_state, states.obs, step_key,
                                               deterministic=deterministic, hidden=hidden)
                return action, hidden

            n = jax.tree.leaves(tasks)[0].shape[0]
            return run_episodes(env, act_fn, tasks, k, episode_length, network.zero_hidden((n,)))

        def act_fn(states, step_key):
            return ppo.act(cfg.student, network, agent_state, states.obs, step_key, deterministic=deterministic)[0]

        return run_episodes(env, act_fn, tasks, k, episode_length)

    key = raw_key(key)
    seeds = jax.tree.leaves(student)[0].shape[0] if seed_axis else 1
    if seeds > 1:
        episodes = jax.jit(jax.vmap(one_seed))(student, jax.random.split(key, seeds))
    else:
        agent = jax.tree.map(lambda x: x[0], student) if seed_axis else student
        episodes = jax.tree.map(lambda x: x[None], jax.jit(one_seed)(agent, key))
    return _report_episodes(episodes, per_task)


def _report_episodes(episodes: dict, per_task: bool) -> dict:
    """Episode metrics {name: [seeds, n]} -> `report` of their per-seed summaries, with
    'per_task' (the metrics themselves, as NumPy arrays) when per_task."""
    episodes = {k: np.asarray(v) for k, v in episodes.items()}
    summary = jax.vmap(_summarise)(episodes)
    out = report({k: np.asarray(v) for k, v in summary.items()}, int(episodes["success"].shape[1]))
    if per_task:
        out["per_task"] = episodes
    return out


def evaluate_controller(cfg: Config, name: str, key: jax.Array, tasks: Any = None,
                        num_tasks: int = DEFAULT_NUM_TASKS, reference: Any = None, per_task: bool = False) -> dict:
    """The metrics of a navigation controller that needs no learning (`gacl_jax.controllers`:
    straight_line, path_follower) on `tasks` (default: `held_out_tasks`); a `report` of one
    "seed" (with 'per_task' [1, n] when per_task, as `evaluate_student`)."""
    from gacl_jax import controllers
    from gacl_jax.controllers import CONTROLLERS
    from gacl_jax.train import raw_key

    domain = domains.make(cfg, reference)
    if name not in domains.get(cfg.env).controllers:
        raise ConfigError(f"controller: {name!r} does not drive env {cfg.env!r} (its controllers: "
                          f"{domains.get(cfg.env).controllers or 'none'}; the navigation env has {CONTROLLERS})")
    if tasks is None:
        tasks = _held_out(domain, num_tasks)
    act = controllers.make(name, domain.env)
    episodes = jax.jit(lambda k: run_episodes(domain.env, act, tasks, k, domain.env.config.episode_length))(raw_key(key))
    return _report_episodes({k: np.asarray(v)[None] for k, v in episodes.items()}, per_task)


def by_difficulty(per_task: dict, difficulty: Any, groups: int) -> list[dict]:
    """Split an evaluation's tasks into `groups` groups of the task difficulty (a domain's
    `difficulty(tasks)`, float [n]) and report each on its own: the tasks ranked by difficulty,
    ties by their order, and cut into groups as equal in size as n allows (difficulty often ties,
    e.g. at 0 for open BARN maps, so quantile edges could leave groups empty).

    per_task: {metric: [seeds, n]} (`evaluate_student(..., per_task=True)['per_task']`). Returns
    one dict per group, easiest first: 'low' and 'high' (its tasks' least and greatest
    difficulty), 'num_tasks', and 'report' (`report` of each seed's metric means over the
    group's tasks; steps_success, the mean length of the group's successes)."""
    difficulty = np.asarray(difficulty, np.float64)
    n = int(per_task["success"].shape[1])
    if difficulty.shape != (n,):
        raise ValueError(f"difficulty: shape {difficulty.shape}, but the evaluation has {n} tasks")
    if not np.isfinite(difficulty).all():
        raise ValueError(f"difficulty: {int((~np.isfinite(difficulty)).sum())} of {n} tasks have none (NaN); "
                         "this domain's difficulty does not rank them")
    if not 1 <= groups <= n:
        raise ValueError(f"groups: {groups}, but it must lie in [1, {n}] (the number of tasks)")
    order = np.argsort(difficulty, kind="stable")
    out = []
    for members in np.array_split(order, groups):
        episodes = {k: np.asarray(v)[:, members] for k, v in per_task.items()}
        out.append({"low": float(difficulty[members].min()), "high": float(difficulty[members].max()),
                    "num_tasks": int(members.size), "report": _report_episodes(episodes, per_task=False)})
    return out


def report(per_seed: dict, num_tasks: int, resamples: int = 2000) -> dict:
    """Per-seed metrics {name: [seeds]} -> mean, std, interquartile mean (the middle 50 % of
    seeds, as rliable reports) and a 95 % percentile bootstrap interval of the mean over seeds."""
    rng = np.random.default_rng(0)
    out = {"per_seed": per_seed, "mean": {}, "std": {}, "iqm": {}, "ci95": {}, "num_tasks": num_tasks}
    for name, values in per_seed.items():
        x = np.asarray(values, np.float64)
        means = x[rng.integers(0, len(x), (resamples, len(x)))].mean(1)
        out["mean"][name] = float(x.mean())
        out["std"][name] = float(x.std())
        out["iqm"][name] = float(_interquartile_mean(x))
        out["ci95"][name] = [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]
    return out


def json_report(report: dict) -> dict:
    """`report` as json.dumps takes it: its per-seed arrays as lists (the rest is plain floats)."""
    return {**report, "per_seed": {k: np.asarray(v).tolist() for k, v in report["per_seed"].items()}}


def format_report(report: dict, metrics: tuple[str, ...], seeds: int) -> str:
    """`report` (of `seeds` seeds) as an aligned text table, one metric a line: `metrics` (a
    domain's `DomainSpec.metrics`) first, then the report's other fields; the mean over seeds
    with `± std`, or the value alone for one seed."""
    first = [m for m in metrics if m in report["mean"]]
    rest = sorted(m for m in report["mean"] if m not in first)
    width = max(map(len, first + rest))

    def line(m):
        spread = f" ± {report['std'][m]:.3f}" if seeds > 1 else ""
        return f"  {m:<{width}}  {report['mean'][m]:>9.3f}{spread}"

    return "\n".join([*map(line, first), *([f"  {'-' * width}"] if rest else []), *map(line, rest)])


def _interquartile_mean(x: np.ndarray) -> float:
    """Mean of the sorted values with int(n / 4) cut from each end (scipy's trim_mean(x, 0.25))."""
    x = np.sort(x)
    cut = int(0.25 * len(x))
    return x[cut:len(x) - cut].mean()

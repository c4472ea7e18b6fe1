"""A third domain registered from outside the package: the point mass of toy_env.py.

The proof that a domain is one registration (tests/test_domains.py): every curriculum trains on
it through `gacl_jax.make_train` and experiments/evaluate.py evaluates it, with no edit to
gacl_jax. Importing this module registers it as "toy".

Task: `PointTask(goal [2])`. Its image is the goal, divided by the target range, in two
channels constant over a 4 x 4 grid (C = 2), with a Gaussian likelihood; a decoded image
becomes the goal of its channel means, clipped to the target range (the repair). Difficulty:
the goal's distance from the origin, where every episode starts. The reference set holds goals
within half the target range, so held-out tasks are harder on average.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from toy_env import PointMassEnv, PointTask

from gacl_jax import domains
from gacl_jax.validation import TaskError

NAME = "toy"
SIDE = 4  # image side: a multiple of 2 ** len(vae.widths) at the tiny preset (widths (8, 16))
NOISE_STD = 0.1  # the likelihood's std, in units of the target range


@dataclasses.dataclass(frozen=True)
class ToyEnv(PointMassEnv):
    """The point mass with what make_train and evaluate read beyond envs/base.py's Env."""

    @property
    def config(self):
        """The env is its own config: evaluate reads `env.config.episode_length`."""
        return self

    def return_range(self, task):
        """(low, high) of an episode's return: every step at the arena's largest distance
        (4 sqrt 2), or the goal reached at once."""
        return jnp.float32(-0.1 * 4 * np.sqrt(2) * self.episode_length), jnp.float32(1.0)


ENV = ToyEnv(episode_length=16)


def _goals(key, n, radius):
    return PointTask(goal=jax.random.uniform(key, (n, 2), minval=-radius, maxval=radius))


@dataclasses.dataclass(frozen=True)
class ToyCodec:
    goal_range: float = ENV.goal_range
    name: str = NAME
    shape: tuple[int, int] = (SIDE, SIDE)
    channels: int = 2
    flip_axes: tuple[int, ...] = ()  # a mirrored image is the same goal: nothing to augment

    def check(self, tasks):
        goal = getattr(tasks, "goal", None)
        if goal is None or np.ndim(goal) != 2 or np.shape(goal)[1] != 2 or np.shape(goal)[0] < 1:
            raise TaskError(f"tasks: expected a PointTask batch with goal [n, 2], got {type(tasks).__name__}")
        if not isinstance(goal, jax.core.Tracer) and not np.isfinite(np.asarray(goal)).all():
            raise TaskError("tasks.goal: must be finite")

    def to_image(self, tasks):
        g = tasks.goal.astype(jnp.float32) / self.goal_range
        return jnp.broadcast_to(g[:, None, None, :], (g.shape[0], SIDE, SIDE, 2))

    def nll(self, out, target):
        return (0.5 * ((out - target) / NOISE_STD) ** 2).sum((1, 2, 3))

    def loss(self, out, target):
        return self.nll(out, target)

    def reconstruction(self, out):
        return out.mean((1, 2)) * self.goal_range

    def to_tasks(self, out, reference, key):
        raw = self.reconstruction(out)
        goal = jnp.clip(raw, -self.goal_range, self.goal_range)
        repaired = jnp.any(jnp.abs(goal - raw) > 1e-6, axis=1)
        return PointTask(goal=goal), {"repaired": repaired, "replaced": jnp.zeros_like(repaired)}

    def random_images(self, key, n):
        return self.to_image(_goals(key, n, self.goal_range))

    def generator_images(self, key, n):
        return self.to_image(ENV.sample_target_tasks(key, n))

    def direct_writer(self, reference):
        def write(action, key):
            return self.to_tasks(jnp.broadcast_to(action[:, None, None, :], (action.shape[0], SIDE, SIDE, 2)),
                                 reference, key)

        return 2, write


def check_reference(cfg, tasks):
    if not isinstance(tasks, PointTask):
        raise TaskError(f"reference: expected a PointTask batch, got {type(tasks).__name__}")
    ToyCodec().check(tasks)
    return tasks


SPEC = domains.DomainSpec(
    make_env=lambda cfg: ENV,
    default_reference=lambda cfg, key, n: _goals(key, n, ENV.goal_range / 2),
    check_reference=check_reference,
    difficulty=lambda cfg, tasks: jnp.linalg.norm(tasks.goal, axis=-1),
    codec=lambda cfg: ToyCodec(),
    metrics=("success", "return"),
)
domains.register(NAME, SPEC)

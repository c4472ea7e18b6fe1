"""The "quadruped" domain: a legged robot in a corridor between a floor and a ceiling heightmap
(envs/quadruped.py).

Task: `terrain.TerrainTask` (floor, ceiling float32 [nx, ny] in metres on
`TerrainConfig.grid_shape`; start, goal). Its image has C = 2 channels, floor / vae.floor_scale
and ceiling / vae.ceiling_scale, with a Gaussian likelihood of std vae.height_noise_std
(normalised units). Any decoded heightmap is made valid by `terrain.make_tasks` (clipping,
clearance, a flat start area); nothing is replaced. Difficulty: `terrain.difficulty`'s D_loc;
the generator has difficulty levels in [0, 1].
"""
from __future__ import annotations

import dataclasses
from typing import Any

import distrax
import jax
import jax.numpy as jnp
import numpy as np

from gacl_jax import domains
from gacl_jax import validation as v
from gacl_jax.tasks import reference as ref_lib
from gacl_jax.tasks import terrain

METRICS = ("success", "distance", "footstep_efficiency", "return")


@dataclasses.dataclass(frozen=True)
class TerrainCodec:
    """`domains.TaskCodec` of floor and ceiling heightmaps. floor_scale, ceiling_scale: metres
    per unit of the image's two channels; height_noise_std: std of the Gaussian likelihood in
    those units."""

    terrain: terrain.TerrainConfig
    floor_scale: float
    ceiling_scale: float
    height_noise_std: float
    name: str = "quadruped"
    channels: int = 2
    flip_axes: tuple[int, ...] = (2,)  # a corridor mirrored across its width is a corridor

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(int(s) for s in self.terrain.grid_shape)

    def check(self, tasks: Any) -> None:
        for name in ("floor", "ceiling"):
            if not hasattr(tasks, name):
                raise v.TaskError(f"tasks: expected a TerrainTask batch for env 'quadruped', got {type(tasks).__name__}")
            shape = tuple(getattr(tasks, name).shape)
            if len(shape) != 3 or shape[1:] != self.shape or shape[0] < 1:
                raise v.TaskError(f"tasks.{name}: expected shape [n, {self.shape[0]}, {self.shape[1]}] with n >= 1 "
                                  f"(a batch; add a leading axis for one task), got {shape}")
        if not any(isinstance(a, jax.core.Tracer) for a in (tasks.floor, tasks.ceiling)):
            terrain.check_heightmaps(np.asarray(tasks.floor), np.asarray(tasks.ceiling), self.terrain)

    def to_image(self, tasks: Any) -> jax.Array:
        return jnp.stack([tasks.floor / self.floor_scale, tasks.ceiling / self.ceiling_scale], axis=-1)

    def nll(self, out, target):
        return -distrax.Normal(out, self.height_noise_std).log_prob(target).sum((1, 2, 3))

    def loss(self, out, target):
        return self.nll(out, target)

    def _heights(self, out):
        """Image [n, nx, ny, 2] -> heights in metres, same shape."""
        return out * jnp.array([self.floor_scale, self.ceiling_scale])

    def reconstruction(self, out):
        """Heights in metres float32 [n, 2, nx, ny] (floor, ceiling)."""
        return jnp.moveaxis(self._heights(out), -1, 1)

    def to_tasks(self, out, reference, key):
        return tasks_from_heights(self.terrain, self._heights(out))

    def random_images(self, key, n):
        return self.to_image(terrain.random_terrain(key, n, self.terrain))

    def generator_images(self, key, n):
        return self.to_image(terrain.generate(key, n, self.terrain))

    def direct_writer(self, reference):
        """A coarse floor and ceiling heightmap (a quarter of the grid along each axis, in image
        units), upsampled bilinearly and made valid by `terrain.make_tasks`."""
        nx, ny = self.terrain.grid_shape
        coarse = (max(2, nx // 4), max(2, ny // 4), 2)
        scale = jnp.array([self.floor_scale, self.ceiling_scale])

        def write(action, key):
            heights = action.reshape((-1,) + coarse) * scale
            heights = jax.image.resize(heights, (heights.shape[0], nx, ny, 2), "linear")
            return tasks_from_heights(self.terrain, heights)

        return coarse[0] * coarse[1] * 2, write


def tasks_from_heights(config: terrain.TerrainConfig, heights):
    """Heights float32 [n, nx, ny, 2] (floor, ceiling; metres) -> (valid TerrainTask [n], stats)
    through `terrain.make_tasks` (clipping, clearance, start area). stats: 'repaired' bool [n]
    (some height changed by more than 1e-6 m), 'replaced' all False. Jittable."""
    floor, ceiling = heights[..., 0], heights[..., 1]
    tasks = terrain.make_tasks(floor, ceiling, config)
    changed = (jnp.abs(tasks.floor - floor) > 1e-6) | (jnp.abs(tasks.ceiling - ceiling) > 1e-6)
    repaired = jnp.any(changed, axis=(1, 2))
    return tasks, {"repaired": repaired, "replaced": jnp.zeros_like(repaired)}


def check_reference(cfg, tasks):
    """A TerrainTask [n], n >= 1, whose heightmaps pass `terrain.check_heightmaps` for
    `cfg.terrain`, with finite start [n, 3] and goal [n, 2]."""
    arrays = ref_lib.check_batch(tasks, terrain.TerrainTask, ("floor", "ceiling"), "quadruped")
    n = arrays["floor"].shape[0]
    try:
        terrain.check_heightmaps(arrays["floor"], arrays["ceiling"], cfg.terrain)
    except v.TaskError as e:
        raise v.TaskError(f"reference: {e}") from e
    ref_lib.check_numbers(arrays, {"start": (n, 3), "goal": (n, 2)})
    return tasks


def draw_task(fig, position, task):
    """Floor and ceiling as 3D surfaces (floor brown, ceiling translucent blue)."""
    ax = fig.add_subplot(*position, projection="3d")
    floor, ceiling = np.asarray(task["floor"]), np.asarray(task["ceiling"])
    xs, ys = np.meshgrid(np.arange(floor.shape[0]), np.arange(floor.shape[1]), indexing="ij")
    ax.plot_surface(xs, ys, floor, color="saddlebrown", linewidth=0, antialiased=False)
    ax.plot_surface(xs, ys, ceiling, color="steelblue", alpha=0.35, linewidth=0, antialiased=False)
    ax.set_axis_off()
    return ax


def _make_env(cfg):
    from gacl_jax.envs.quadruped import QuadrupedEnv

    return QuadrupedEnv(cfg.quadruped, terrain_config=cfg.terrain)


SPEC = domains.DomainSpec(
    make_env=_make_env,
    default_reference=lambda cfg, key, n: terrain.generate(key, n, cfg.terrain),
    check_reference=check_reference,
    difficulty=lambda cfg, tasks: jax.vmap(lambda t: terrain.difficulty(t, cfg.terrain)["D_loc"])(tasks),
    codec=lambda cfg: TerrainCodec(cfg.terrain, cfg.vae.floor_scale, cfg.vae.ceiling_scale, cfg.vae.height_noise_std),
    metrics=METRICS,
    draw_task=draw_task,
    has_levels=True,
)

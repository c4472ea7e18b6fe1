"""The two domains behind one face: the env, the reference set, and how hard a task is.

`make(cfg, reference)` returns a `Domain` for `cfg.env`; train.py, evaluate.py and the
curricula use it so that none of them branches on the env.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp

from gacl_jax import envs
from gacl_jax import validation as v
from gacl_jax.config import Config

REFERENCE_SEED = 20250101  # the generated default reference set T_real
HELD_OUT_SEED = 777_000_777  # evaluation tasks: a reserved seed, never used for training
# The methods that need nothing of a domain but its env, reference tasks and difficulty; the
# others decode or write nav / quadruped tasks (a task VAE, PAIRED's direct writer).
CUSTOM_METHODS = ("base", "manual", "dr")


@dataclasses.dataclass(frozen=True)
class Domain:
    """env: the Env; reference: the reference task set [N]; difficulty(tasks [S]) -> [S] (D_nav
    for navigation, D_loc for the quadruped)."""

    cfg: Config
    env: envs.Env
    reference: Any
    difficulty: Callable[[Any], jax.Array]

    def difficulty_metrics(self, tasks: Any, grounded: jax.Array) -> dict:
        """Mean difficulty of the tasks that ran, overall and split into teacher and grounded."""
        d = self.difficulty(tasks)
        ok = jnp.isfinite(d)
        g = grounded & ok
        t = (~grounded) & ok

        def mean(mask):
            return jnp.sum(jnp.where(mask, d, 0.0)) / jnp.maximum(jnp.sum(mask), 1)

        return {"difficulty": mean(ok), "difficulty_grounded": mean(g), "difficulty_teacher": mean(t)}

    def direct_writer(self) -> tuple[int, Callable]:
        """PAIRED's task writer without a VAE: (action size A, decode(action [S, A], key) ->
        (tasks [S], stats)). Navigation: one obstacle logit per cell (obstacle where > 0), then the
        VAE decoder's repair (walls, cleared start and goal, a carved path; a reference task where
        still unsolvable). Quadruped: a coarse floor and ceiling heightmap (a quarter of the grid
        along each axis, in units of the VAE's height scales), upsampled bilinearly and made valid
        by `terrain.make_tasks`."""
        from gacl_jax.tasks import barn, vae

        cfg = self.cfg
        if cfg.env == "nav":
            def decode(action, key):
                grids = (action.reshape(-1, barn.GRID_SIZE, barn.GRID_SIZE) > 0).astype(jnp.uint8)
                return vae.tasks_from_grids(cfg, grids, self.reference, key)

            return barn.GRID_SIZE * barn.GRID_SIZE, decode

        nx, ny = cfg.terrain.grid_shape
        coarse = (max(2, nx // 4), max(2, ny // 4), 2)
        scale = jnp.array([cfg.vae.floor_scale, cfg.vae.ceiling_scale])

        def decode(action, key):
            heights = action.reshape((-1,) + coarse) * scale
            heights = jax.image.resize(heights, (heights.shape[0], nx, ny, 2), "linear")
            return vae.tasks_from_heights(cfg, heights)

        return coarse[0] * coarse[1] * 2, decode


def make_env(cfg: Config) -> envs.Env:
    """The env of `cfg.env` with its config sections (its task generator's too: cfg.barn or
    cfg.terrain, so that `sample_target_tasks`, dr and the held-out tasks follow them)."""
    if cfg.env == "nav":
        return envs.make("nav", cfg.nav, barn_config=cfg.barn)
    return envs.make("quadruped", cfg.quadruped, terrain_config=cfg.terrain)


def make(cfg: Config, reference: Any = None) -> Domain:
    """The domain of `cfg.env`, with `reference` (default: generated with a fixed seed; a user's
    set is checked by `tasks.reference.check_reference`: TaskError names what is wrong)."""
    if reference is not None:
        from gacl_jax.tasks import reference as ref_lib

        reference = ref_lib.check_reference(cfg, reference)
    if cfg.env == "nav":
        from gacl_jax.tasks import barn

        env = make_env(cfg)
        if reference is None:
            from gacl_jax.tasks import reference as ref_lib

            reference = ref_lib.generated_reference(jax.random.PRNGKey(REFERENCE_SEED), cfg.reference_size, cfg.barn)

        def difficulty(tasks):
            return jax.vmap(lambda g: barn.difficulty(g)["D_nav"])(tasks.grid)

        return Domain(cfg, env, reference, difficulty)

    from gacl_jax.tasks import terrain

    env = make_env(cfg)
    if reference is None:
        reference = terrain.generate(jax.random.PRNGKey(REFERENCE_SEED), cfg.reference_size, cfg.terrain)

    def difficulty(tasks):
        return jax.vmap(lambda t: terrain.difficulty(t, cfg.terrain)["D_loc"])(tasks)

    return Domain(cfg, env, reference, difficulty)


def check_custom(cfg: Config, domain: Domain, reference: Any = None) -> None:
    """ConfigError unless `domain`, a user's own (e.g. over `envs.wrappers.TaskAdapter`), can
    train with cfg.method."""
    v.require(isinstance(domain, Domain), "domain", f"must be a domains.Domain, got {type(domain).__name__}")
    v.require(reference is None, "reference", "give the reference tasks inside the custom domain, not beside it")
    v.require(cfg.method in CUSTOM_METHODS, "method", f"must be one of {CUSTOM_METHODS} with a custom domain (the "
              f"others decode or write nav / quadruped tasks), got {cfg.method!r}")

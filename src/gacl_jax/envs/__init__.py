"""Environments: `make("nav")` and `make("quadruped")`."""
from __future__ import annotations

from gacl_jax.envs import lidar
from gacl_jax.envs.base import Env, State

ENV_NAMES = ("nav", "quadruped")


def make(name: str, config=None, **kwargs) -> Env:
    """Build an environment by name; `config` is its env config (defaults when None); other
    keyword arguments go to the env (nav takes `barn_config`, the quadruped `terrain_config`:
    the generator of their `sample_target_tasks`)."""
    if name == "nav":
        from gacl_jax.envs.navigation import NavEnv

        return NavEnv(config, **kwargs)
    if name == "quadruped":
        from gacl_jax.envs.quadruped import QuadrupedEnv

        return QuadrupedEnv(config, **kwargs)
    raise ValueError(f"unknown env {name!r}; expected one of {ENV_NAMES}")


__all__ = ["Env", "State", "make", "lidar", "ENV_NAMES"]

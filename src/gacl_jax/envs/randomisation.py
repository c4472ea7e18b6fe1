"""Physics domain randomisation: per-env friction, mass and motor strength, redrawn every episode.

`randomised(env, cfg.physics)` wraps an env (envs/base.py) that builds its physics from its own
`sys` attribute, the nominal `mjx.Model` (NavEnv, QuadrupedEnv and `wrappers.TaskAdapter` do).
Every episode start draws `PhysicsParams` (three scales, uniform in the configured ranges) into
`state.info['physics']`, and every step runs the wrapped env with `sys` replaced by
`randomised_model(sys, params)`. Under vmap every env gets its own model fields: the way brax's
`DomainRandomizationVmapWrapper` swaps `sys`, but redrawn at each episode rather than fixed per
env index. It is independent of the curriculum: the task (maps, terrain) still comes from the
curriculum and is written into the randomised model by the env as before.

What a scale does (for the same control; the fields match `mujoco.mj_setConst`'s):
  friction: geom_friction[:, 0] (sliding) of every geom; a contact takes the larger of its two
            geoms' frictions, so it scales too.
  mass:     body_mass, body_inertia and body_subtreemass: a uniformly denser robot. The
            constraint solver's reference inverse weights (body_invweight0, dof_invweight0,
            which set how soft contacts are) stay the nominal model's, as in MuJoCo
            Playground's randomisers.
  motor:    actuator_gainprm[:, :3] and actuator_biasprm[:, :3]: the force of every actuator
            with fixed or affine gain and bias (motors, position and velocity servos) times the
            scale; ctrlrange and forcerange stay.
A reset needs no model (both envs' resets set only qpos/qvel), so the first observation of an
episode does not depend on the physics that the episode then runs. NavEnv's reset also keeps its
data template's mass matrix until the position stage that ends the first substep, so an
episode's first substep (of five) still moves the nominal mass; the motor scale acts at once.
"""
from __future__ import annotations

import copy
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gacl_jax import validation as v
from gacl_jax.envs.base import State

SCALES = ("friction", "mass", "motor")
PARAMS_KEY = "physics"  # state.info entry: this episode's PhysicsParams
RNG_KEY = "physics_rng"  # state.info entry: the key of the next draw
_PHYSICS_STREAM = 0x5EED  # fold_in tag: physics draws never reuse the env's own keys
_AFFINE = (0, 1)  # mjGAIN_FIXED / mjGAIN_AFFINE and mjBIAS_NONE / mjBIAS_AFFINE


@dataclasses.dataclass(frozen=True)
class PhysicsRandomisation:
    """Ranges (low, high) of the per-env scales of the nominal physics, drawn uniformly at every
    episode start (module docstring). (1.0, 1.0) keeps a quantity nominal; with all three at
    (1.0, 1.0), the default, the hook is off and the env runs unwrapped."""

    friction: tuple = (1.0, 1.0)
    mass: tuple = (1.0, 1.0)
    motor: tuple = (1.0, 1.0)

    def __post_init__(self):
        for name in SCALES:
            r = getattr(self, name)
            v.require(isinstance(r, tuple) and len(r) == 2
                      and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in r),
                      f"physics.{name}", f"must be a pair (low, high) of finite numbers, got {r!r}")
            v.require(0 < r[0] <= r[1], f"physics.{name}", f"must satisfy 0 < low <= high, got {r!r}")

    @property
    def active(self) -> bool:
        return any(tuple(getattr(self, name)) != (1.0, 1.0) for name in SCALES)


@struct.dataclass
class PhysicsParams:
    """One env's scales of the nominal physics, float32 [] each (a leading axis under vmap)."""

    friction: jax.Array
    mass: jax.Array
    motor: jax.Array


def sample(key: jax.Array, cfg: PhysicsRandomisation) -> PhysicsParams:
    """One draw of the three scales, each uniform in its range (exactly 1 for a (1, 1) range)."""
    low = jnp.array([getattr(cfg, n)[0] for n in SCALES], jnp.float32)
    high = jnp.array([getattr(cfg, n)[1] for n in SCALES], jnp.float32)
    u = jax.random.uniform(key, (len(SCALES),), jnp.float32, low, high)
    return PhysicsParams(*(u[i] for i in range(len(SCALES))))


def randomised_model(sys, params: PhysicsParams):
    """`sys` (an mjx.Model, or brax's mjx System) with the scales of `params` applied (module
    docstring). Jittable; vmap it over params for per-env models."""
    return sys.replace(
        geom_friction=sys.geom_friction.at[:, 0].multiply(params.friction),
        body_mass=sys.body_mass * params.mass,
        body_inertia=sys.body_inertia * params.mass,
        body_subtreemass=sys.body_subtreemass * params.mass,
        actuator_gainprm=sys.actuator_gainprm.at[:, :3].multiply(params.motor),
        actuator_biasprm=sys.actuator_biasprm.at[:, :3].multiply(params.motor),
    )


class PhysicsRandomised:
    """`env` with randomised physics every episode (module docstring); every other attribute
    (observation_size, return_range, sample_target_tasks, ...) is the wrapped env's."""

    def __init__(self, env, cfg: PhysicsRandomisation):
        v.require(isinstance(cfg, PhysicsRandomisation), "physics",
                  f"must be a PhysicsRandomisation, got {type(cfg).__name__}")
        v.require("sys" in vars(env), "physics",
                  f"randomisation needs an env that builds its physics from its own `sys` attribute (an "
                  f"mjx.Model); {type(env).__name__} has none")
        gain, bias = np.asarray(env.sys.actuator_gaintype), np.asarray(env.sys.actuator_biastype)
        v.require(cfg.motor == (1.0, 1.0) or (np.isin(gain, _AFFINE).all() and np.isin(bias, _AFFINE).all()),
                  "physics.motor", "scales actuators with fixed or affine gain and bias only; this model has others")
        self.env, self.cfg = env, cfg

    def __getattr__(self, name):
        if name in ("env", "cfg"):  # not yet set (copy, unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, key: jax.Array, task) -> State:
        """The wrapped env's reset on the same key, plus this episode's draw in info."""
        state = self.env.reset(key, task)
        k_draw, k_next = jax.random.split(jax.random.fold_in(key, _PHYSICS_STREAM))
        return _with_physics(state, sample(k_draw, self.cfg), k_next)

    def step(self, state: State, action: jax.Array) -> State:
        """The wrapped env's step on this episode's physics; a new draw where an episode ended."""
        params, key = state.info[PARAMS_KEY], state.info[RNG_KEY]
        inner = state.replace(info={k: x for k, x in state.info.items() if k not in (PARAMS_KEY, RNG_KEY)})
        physics_env = copy.copy(self.env)  # a per-call view: only its `sys` differs
        physics_env.sys = randomised_model(self.env.sys, params)
        out = physics_env.step(inner, action)
        k_draw, k_next = jax.random.split(key)
        params = jax.tree.map(lambda new, old: jnp.where(out.done > 0, new, old), sample(k_draw, self.cfg), params)
        return _with_physics(out, params, k_next)


def _with_physics(state: State, params: PhysicsParams, key: jax.Array) -> State:
    return state.replace(info={**state.info, PARAMS_KEY: params, RNG_KEY: key})


def randomised(env, cfg: PhysicsRandomisation):
    """`env` itself when `cfg` is off (every range (1, 1)), else `PhysicsRandomised(env, cfg)`."""
    return PhysicsRandomised(env, cfg) if cfg.active else env

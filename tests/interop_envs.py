"""Small envs and tasks for the interop tests: a brax cart, and an obstacle-free navigation task.

The cart: a tiny brax env on a frictionless rail, pushed by one motor.

MJX backend, one slide joint, no contacts: cheap to compile. From rest under a constant control
u (clipped to [-1, 1]) with mass m and actuator gain g, MuJoCo's semi-implicit Euler gives, after
n physics steps of h seconds, v_n = n h a and x_n = h^2 a n (n + 1) / 2 with a = g u / m: the
closed form the tests compare with. `CartTask(mass)` scales the cart's nominal 1 kg.

obs [2]: position, velocity. reward: -|x - END|. done (terminated): |x| > END, the rail's end.
Also the shared jitted `reset_batch` / `run` (one compile per env object across test modules).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import PipelineEnv, State
from brax.io import mjcf
from flax import struct

from gacl_jax.envs import wrappers
from gacl_jax.tasks import barn

XML = """
<mujoco model="cart">
  <option timestep="0.02" integrator="Euler"/>
  <worldbody>
    <body name="cart">
      <joint name="x" type="slide" axis="1 0 0"/>
      <geom type="box" size="0.1 0.1 0.1" mass="1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x" gear="1" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""
N_FRAMES = 5  # physics steps per env step
TIMESTEP = 0.02
CART_BODY = 1
END = 0.25  # metres: the rail ends at |x| = END (termination)


@struct.dataclass
class CartTask:
    mass: jax.Array  # float32 [], times the nominal 1 kg


class Cart(PipelineEnv):
    def __init__(self):
        super().__init__(mjcf.loads(XML), backend="mjx", n_frames=N_FRAMES)

    def reset(self, rng: jax.Array) -> State:
        ps = self.pipeline_init(jnp.zeros(1), jnp.zeros(1))
        zero = jnp.float32(0.0)
        return State(pipeline_state=ps, obs=self._obs(ps), reward=zero, done=zero)

    def step(self, state: State, action: jax.Array) -> State:
        ps = self.pipeline_step(state.pipeline_state, action)
        x = ps.q[0]
        return state.replace(pipeline_state=ps, obs=self._obs(ps), reward=-jnp.abs(x - END),
                             done=(jnp.abs(x) > END).astype(jnp.float32))

    def _obs(self, ps) -> jax.Array:
        return jnp.concatenate([ps.q, ps.qd]).astype(jnp.float32)


def apply_mass(sys, task: CartTask):
    """The cart's mass (and inertia) times task.mass."""
    return sys.replace(body_mass=sys.body_mass.at[CART_BODY].multiply(task.mass),
                       body_inertia=sys.body_inertia.at[CART_BODY].multiply(task.mass))


def sample_masses(key: jax.Array, n: int) -> CartTask:
    return CartTask(mass=jax.random.uniform(key, (n,), minval=0.5, maxval=2.0))


def closed_form_x(u: float, mass: float, gain: float = 1.0, env_steps: int = 1) -> float:
    """Position after `env_steps` env steps from rest under constant control u (module doc)."""
    n = N_FRAMES * env_steps
    a = gain * max(-1.0, min(1.0, u)) / mass
    return TIMESTEP ** 2 * a * n * (n + 1) / 2


EPISODE_LENGTH = 6


@functools.lru_cache(maxsize=None)
def adapter() -> wrappers.TaskAdapter:
    """The cart as a gacl-jax env: the task is its mass; one object per test session."""
    return wrappers.TaskAdapter(Cart(), apply_mass, sample_masses, episode_length=EPISODE_LENGTH,
                                return_range=(-END * EPISODE_LENGTH, 0.0))


@functools.partial(jax.jit, static_argnums=0)
def reset_batch(env, keys: jax.Array, tasks):
    """vmapped env.reset over keys [B] and tasks [B]."""
    return jax.vmap(env.reset)(keys, tasks)


@functools.partial(jax.jit, static_argnums=0)
def run(env, state, actions: jax.Array):
    """The states after each vmapped step of actions [T, B, act]: a State with axes [T, B]."""
    def step(s, a):
        s = jax.vmap(env.step)(s, a)
        return s, s

    return jax.lax.scan(step, state, actions)[1]


def open_nav_task() -> barn.NavTask:
    """An empty BARN field (walls only) with the straight path along the middle row."""
    path = np.full((barn.MAX_PATH, 2), -1, np.int32)
    path[:barn.GRID_SIZE] = np.stack([np.full(barn.GRID_SIZE, 15), np.arange(barn.GRID_SIZE)], -1)
    return barn.NavTask(grid=jnp.zeros((barn.GRID_SIZE, barn.GRID_SIZE), jnp.uint8),
                        start=jnp.asarray(barn.START_POSE, jnp.float32), goal=jnp.asarray(barn.GOAL_XY, jnp.float32),
                        path=jnp.asarray(path), path_length=jnp.int32(barn.GRID_SIZE))

"""Actor-critic networks (Flax linen): a Gaussian policy and a value function as separate MLPs,
optionally behind a shared recurrent (GRU) torso.

This module knows nothing of PPO: `make_network` reads the network's fields of any settings
object (`NetworkSettings`: ppo.PPOConfig is one), and ppo.py imports ACTIVATIONS from here.
"""
from __future__ import annotations

from typing import Callable, Protocol

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from gacl_jax import validation as v

ACTIVATIONS = {"tanh": nn.tanh, "relu": nn.relu, "silu": nn.silu, "elu": nn.elu}


class NetworkSettings(Protocol):
    """The fields `make_network` reads (ppo.PPOConfig has them)."""

    hidden_sizes: tuple[int, ...]
    activation: str
    init_log_std: float
    recurrent: str  # "none" or "gru"
    recurrent_size: int


def orthogonal(scale: float) -> Callable:
    """`nn.initializers.orthogonal(scale)` that stays unbatched under `jax.vmap` (a loop instead).

    The initialiser takes a QR decomposition (LAPACK geqrf/orgqr on the CPU). Under `vmap` over
    seeds that QR is one batched LAPACK call, and jaxlib 0.10's CPU LAPACK kernels split a batch
    over XLA's intra-op thread pool and block until it is done: when XLA runs as many such calls
    at once as the pool has threads (the layers of the student, antagonist and teacher are
    independent), every pool thread waits for work queued behind itself and `jit(vmap(train))`
    hangs with all threads idle. `sequential_vmap` runs one unbatched QR per seed, as a one-seed
    run does, so every seed gets bit-identical weights; it only costs a loop at initialisation.
    """
    base = nn.initializers.orthogonal(scale)

    def init(key: jax.Array, shape: tuple[int, ...], dtype=jnp.float32) -> jax.Array:
        return jax.custom_batching.sequential_vmap(lambda k: base(k, shape, dtype))(key)

    return init


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs over the same (normalised) observation, PureJaxRL-style.

    Orthogonal initialisation: sqrt(2) for hidden layers, 0.01 for the action mean (so the initial
    policy is nearly centred), 1.0 for the value. The log standard deviation is a
    state-independent parameter `log_std` [action_dim]. `hidden_sizes=()` gives linear heads.

    Layer names (the keys of `params['params']`): actor_hidden_{i}, actor_mean, log_std,
    critic_hidden_{i}, critic_value.

    Recurrent (`recurrent_size` H > 0, PureJaxRL's recurrent PPO): a shared torso, the first
    hidden layer (`torso`, hidden_sizes[0]; none when hidden_sizes=()) then a flax GRUCell
    (`gru`), feeds actor and critic MLPs over hidden_sizes[1:]; the call takes and returns the
    hidden state [..., H] (one step; the caller resets it at episode ends).
    """

    action_dim: int
    hidden_sizes: tuple[int, ...] = (256, 256)
    activation: str = "tanh"
    init_log_std: float = -0.5
    recurrent_size: int = 0

    @property
    def is_recurrent(self) -> bool:
        return self.recurrent_size > 0

    def zero_hidden(self, batch_shape: tuple[int, ...] = ()) -> jax.Array:
        """The hidden state at an episode start: zeros [*batch_shape, H]."""
        return jnp.zeros((*batch_shape, self.recurrent_size), jnp.float32)

    @nn.compact
    def __call__(self, obs: jax.Array, hidden: jax.Array | None = None):
        """obs [..., obs_dim] -> (MultivariateNormalDiag with batch shape [...] over
        [action_dim], value [...]); recurrent: (obs, hidden [..., H]) -> (dist, value, hidden)."""
        v.require(self.activation in ACTIVATIONS, "activation",
                  f"must be one of {tuple(ACTIVATIONS)}, got {self.activation!r}")
        v.require((hidden is not None) == self.is_recurrent, "hidden",
                  "must be given exactly when the network is recurrent (recurrent_size > 0)")
        act = ACTIVATIONS[self.activation]
        hidden_init = orthogonal(np.sqrt(2.0))
        head_sizes = self.hidden_sizes
        if self.is_recurrent:
            if head_sizes:
                obs = act(nn.Dense(head_sizes[0], kernel_init=hidden_init, name="torso")(obs))
                head_sizes = head_sizes[1:]
            hidden, obs = nn.GRUCell(self.recurrent_size, recurrent_kernel_init=orthogonal(1.0), name="gru")(hidden, obs)

        x = obs
        for i, size in enumerate(head_sizes):
            x = act(nn.Dense(size, kernel_init=hidden_init, name=f"actor_hidden_{i}")(x))
        mean = nn.Dense(self.action_dim, kernel_init=orthogonal(0.01), name="actor_mean")(x)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_dim,))
        dist = distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))

        y = obs
        for i, size in enumerate(head_sizes):
            y = act(nn.Dense(size, kernel_init=hidden_init, name=f"critic_hidden_{i}")(y))
        value = jnp.squeeze(nn.Dense(1, kernel_init=orthogonal(1.0), name="critic_value")(y), -1)
        if self.is_recurrent:
            return dist, value, hidden
        return dist, value


def make_network(cfg: NetworkSettings, action_dim: int) -> ActorCritic:
    """The actor-critic described by `cfg` (hidden_sizes, activation, init_log_std, recurrent,
    recurrent_size)."""
    v.positive("action_dim", action_dim, integer=True)
    return ActorCritic(action_dim=action_dim, hidden_sizes=tuple(cfg.hidden_sizes), activation=cfg.activation,
                       init_log_std=cfg.init_log_std,
                       recurrent_size=cfg.recurrent_size if cfg.recurrent == "gru" else 0)

"""PPO as pure functions: rollout, GAE with truncation, clipped loss, minibatch epochs.

One implementation serves the student, the antagonist and the teacher: each is a `PPOConfig`,
an `ActorCritic` (networks.py) and an `AgentState`. Style after PureJaxRL's
ppo_continuous_action.py; the differences are the truncation-aware GAE (time limits bootstrap
from the critic of the final observation), running observation statistics kept in the agent
state, and an optional per-sample policy mask.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, ClassVar

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from gacl_jax import validation as v
from gacl_jax.agents.networks import ACTIVATIONS, ActorCritic

_VAR_EPS = 1e-8  # added to the running variance before the square root
RECURRENT = ("none", "gru")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """One PPO agent (student, antagonist or teacher).

    anneal_lr decays the learning rate linearly to 0 over `anneal_updates` calls of `update`
    (each is update_epochs * num_minibatches optimiser steps). Observations are normalised by
    running statistics and clipped to +-obs_clip when normalize_obs. recurrent="gru" puts a GRU of
    recurrent_size units in the network (networks.ActorCritic): the rollout carries its hidden
    state, and the update re-runs it over each env's window, minibatches splitting the envs.
    target_kl (None: off) stops an update early, as Stable-Baselines3's target_kl does: once a
    minibatch's approx_kl to the rollout's policy exceeds 1.5 * target_kl, that step and every
    later one of the update are skipped (parameters and optimiser state kept), so one update
    cannot carry the policy far from the one that collected the data.
    """

    learning_rate: float = 3e-4
    update_epochs: int = 5
    num_minibatches: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    clip_value: bool = True
    normalize_obs: bool = True
    normalize_advantages: bool = True
    hidden_sizes: tuple[int, ...] = (256, 256)
    activation: str = "tanh"
    init_log_std: float = -0.5
    anneal_lr: bool = False
    anneal_updates: int = 0
    obs_clip: float = 10.0
    normalize_returns: bool = False
    recurrent: str = "none"
    recurrent_size: int = 128
    target_kl: float | None = None

    # Fields added since runs were first saved: name -> the value every run before it ran with
    # (Config.from_dict fills it into an older config.json; see config.upgrade_fields).
    ADDED: ClassVar[dict[str, Any]] = {"target_kl": None}

    def __post_init__(self):
        v.positive("learning_rate", self.learning_rate)
        v.positive("update_epochs", self.update_epochs, integer=True)
        v.positive("num_minibatches", self.num_minibatches, integer=True)
        v.in_range("gamma", self.gamma, 0.0, 1.0)
        v.in_range("gae_lambda", self.gae_lambda, 0.0, 1.0)
        v.in_range("clip_eps", self.clip_eps, 0.0, 1.0)
        v.require(self.clip_eps > 0, "clip_eps", f"must be > 0, got {self.clip_eps!r}")
        v.non_negative("vf_coef", self.vf_coef)
        v.non_negative("ent_coef", self.ent_coef)
        v.positive("max_grad_norm", self.max_grad_norm)
        for name in ("clip_value", "normalize_obs", "normalize_advantages", "normalize_returns", "anneal_lr"):
            v.require(isinstance(getattr(self, name), bool), name, f"must be a bool, got {getattr(self, name)!r}")
        v.require(isinstance(self.hidden_sizes, tuple)
                  and all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in self.hidden_sizes),
                  "hidden_sizes", f"must be a tuple of positive integers, got {self.hidden_sizes!r}")
        v.one_of("activation", self.activation, tuple(ACTIVATIONS))
        v.in_range("init_log_std", self.init_log_std, -20.0, 5.0)
        v.require(isinstance(self.anneal_updates, int) and not isinstance(self.anneal_updates, bool)
                  and self.anneal_updates >= 0, "anneal_updates", f"must be an integer >= 0, got {self.anneal_updates!r}")
        v.require(not self.anneal_lr or self.anneal_updates > 0, "anneal_updates",
                  "must be > 0 when anneal_lr is on (the number of update calls to anneal over)")
        v.positive("obs_clip", self.obs_clip)
        v.one_of("recurrent", self.recurrent, RECURRENT)
        v.positive("recurrent_size", self.recurrent_size, integer=True)
        if self.target_kl is not None:
            v.positive("target_kl", self.target_kl)


@struct.dataclass
class Coefficients:
    """The fields of a PPOConfig that enter the compiled program only as numbers: Python floats
    (`of(cfg)`), or traced float32 [] where a sweep vmaps over them (train.py). Passing them
    apart from the frozen, validated PPOConfig keeps tracers out of it."""

    learning_rate: Any
    gamma: Any
    gae_lambda: Any
    clip_eps: Any
    vf_coef: Any
    ent_coef: Any
    max_grad_norm: Any

    @classmethod
    def of(cls, cfg: PPOConfig) -> "Coefficients":
        return cls(**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cls)})


def check_batch(cfg: PPOConfig, num_steps: int, num_envs: int, field_prefix: str = "ppo") -> None:
    """Raise ConfigError naming `{field_prefix}.num_minibatches` unless it divides num_steps * num_envs
    (recurrent: num_envs, since minibatches split the envs)."""
    if cfg.recurrent != "none":
        v.require(num_envs % cfg.num_minibatches == 0, f"{field_prefix}.num_minibatches",
                  f"must divide num_envs = {num_envs} (a recurrent agent's minibatches split the envs), "
                  f"got {cfg.num_minibatches}")
        return
    batch = num_steps * num_envs
    v.require(batch % cfg.num_minibatches == 0, f"{field_prefix}.num_minibatches",
              f"must divide the batch of num_steps * num_envs = {num_steps} * {num_envs} = {batch}, "
              f"got {cfg.num_minibatches}")


# ---- state ----------------------------------------------------------------------------------


@struct.dataclass
class RunningStats:
    """Observation statistics over every observation seen: mean [obs], var [obs] (population),
    count [] (float32)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array


@struct.dataclass
class AgentState:
    """params (flax), opt_state (optax), obs_stats, return_stats (RunningStats of the value
    targets, shape [1]; used when cfg.normalize_returns), updates (int32 [], calls of `update`
    so far)."""

    params: Any
    opt_state: Any
    obs_stats: RunningStats
    return_stats: RunningStats
    updates: jax.Array


@struct.dataclass
class Transition:
    """A rollout, leading axes [T, B]. obs [T, B, obs] (raw, before normalisation), action
    [T, B, act] (unclipped sample), log_prob, value, reward, terminated, truncated (float32 {0,1};
    done = terminated or truncated), bootstrap_value (critic of the final observation where
    truncated, ignored elsewhere): [T, B]. env_metrics: the env's `State.metrics` after each step
    (dict of [T, B]; where done, the statistics of the episode that just ended). hidden
    (recurrent only, else None): the hidden state [T, B, H] the policy acted from at each step
    (zero at episode starts)."""

    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    bootstrap_value: jax.Array
    env_metrics: dict = struct.field(default_factory=dict)
    hidden: Any = None


@struct.dataclass
class RolloutState:
    """A recurrent agent's side of a rollout: env_state (batched env State [B]) and the hidden
    state hidden [B, H] the policy acts from at the next step."""

    env_state: Any
    hidden: jax.Array


@struct.dataclass
class LossBatch:
    """The samples one PPO loss sees, leading axis [N]: obs (normalised) [N, obs], action
    [N, act], log_prob, value (behaviour policy and critic), advantage, target (value target),
    policy_mask ({0,1}: 0 drops the sample from the policy and entropy terms): [N].
    Recurrent: N env windows, every field [N, T, ...], plus hidden [N, H] (the state at the
    window start) and reset [N, T] ({0,1}: 1 where the previous step ended an episode)."""

    obs: jax.Array
    action: jax.Array
    log_prob: jax.Array
    value: jax.Array
    advantage: jax.Array
    target: jax.Array
    policy_mask: jax.Array
    hidden: Any = None
    reset: Any = None


# ---- observation statistics -----------------------------------------------------------------
# Hand-written rather than brax's running_statistics: the agent state's contract is a flat
# (mean, var, count) and the update is the few lines of Chan et al.'s parallel algorithm.


def init_stats(obs_size: int) -> RunningStats:
    """Empty statistics (count 0; mean 0 and var 1 until the first update)."""
    return RunningStats(jnp.zeros(obs_size, jnp.float32), jnp.ones(obs_size, jnp.float32), jnp.zeros((), jnp.float32))


def update_stats(stats: RunningStats, obs: jax.Array) -> RunningStats:
    """Merge a batch obs [..., obs] into stats (Chan et al. parallel mean/variance)."""
    x = obs.reshape(-1, obs.shape[-1]).astype(jnp.float32)
    n = jnp.float32(x.shape[0])
    batch_mean = x.mean(0)
    batch_var = x.var(0)
    count = stats.count + n
    delta = batch_mean - stats.mean
    mean = stats.mean + delta * (n / count)
    m2 = stats.var * stats.count + batch_var * n + jnp.square(delta) * (stats.count * n / count)
    return RunningStats(mean, m2 / count, count)


def _standardise(stats: RunningStats, x: jax.Array) -> jax.Array:
    return (x - stats.mean) / jnp.sqrt(stats.var + _VAR_EPS)


def _unstandardise(stats: RunningStats, x: jax.Array) -> jax.Array:
    return x * jnp.sqrt(stats.var + _VAR_EPS) + stats.mean


def normalize(cfg: PPOConfig, stats: RunningStats, obs: jax.Array) -> jax.Array:
    """obs [..., obs] -> float32 [..., obs], standardised and clipped when cfg.normalize_obs."""
    obs = obs.astype(jnp.float32)
    if not cfg.normalize_obs:
        return obs
    return jnp.clip(_standardise(stats, obs), -cfg.obs_clip, cfg.obs_clip)


# ---- acting ---------------------------------------------------------------------------------


def make_optimizer(cfg: PPOConfig, coefficients: Coefficients | None = None) -> optax.GradientTransformation:
    """clip_by_global_norm(max_grad_norm) then Adam (eps 1e-5), the learning rate linearly
    annealed to 0 when cfg.anneal_lr; learning_rate and max_grad_norm from `coefficients`
    (default: cfg's own)."""
    coef = Coefficients.of(cfg) if coefficients is None else coefficients
    lr = coef.learning_rate
    if cfg.anneal_lr:
        lr = optax.linear_schedule(coef.learning_rate, 0.0, cfg.anneal_updates * cfg.update_epochs * cfg.num_minibatches)
    return optax.chain(optax.clip_by_global_norm(coef.max_grad_norm), optax.adam(lr, eps=1e-5))


def init_agent(cfg: PPOConfig, network: ActorCritic, key: jax.Array, obs_size: int) -> AgentState:
    """Fresh parameters, optimiser state and empty observation statistics."""
    v.positive("obs_size", obs_size, integer=True)
    obs = jnp.zeros((obs_size,), jnp.float32)
    params = network.init(key, obs, network.zero_hidden()) if network.is_recurrent else network.init(key, obs)
    return AgentState(params=params, opt_state=make_optimizer(cfg).init(params), obs_stats=init_stats(obs_size),
                      return_stats=init_stats(1), updates=jnp.zeros((), jnp.int32))


def _apply(cfg: PPOConfig, network: ActorCritic, agent_state: AgentState, obs: jax.Array, hidden):
    """The network on normalised obs: (dist, value) or, recurrent, (dist, value, hidden); the
    value in reward units (the critic's standardised output mapped back when normalize_returns)."""
    v.require((hidden is not None) == network.is_recurrent, "hidden",
              "must be given (a [..., recurrent_size] array) exactly when the network is recurrent")
    obs = normalize(cfg, agent_state.obs_stats, obs)
    dist, val, *hidden = network.apply(agent_state.params, obs, hidden) if network.is_recurrent \
        else network.apply(agent_state.params, obs)
    if cfg.normalize_returns:
        val = _unstandardise(agent_state.return_stats, val[..., None])[..., 0]
    return (dist, val, *hidden)


def act(cfg: PPOConfig, network: ActorCritic, agent_state: AgentState, obs: jax.Array, key: jax.Array,
        deterministic: bool = False, hidden: jax.Array | None = None) -> tuple[jax.Array, ...]:
    """obs [..., obs] (raw) -> (action [..., act], log_prob [...], value [...]). The action is a
    sample of the Gaussian (its mean when `deterministic`), unclipped. A recurrent network also
    takes hidden [..., H] (reset by the caller at episode starts) and returns the next hidden
    state as a fourth output."""
    dist, val, *next_hidden = _apply(cfg, network, agent_state, obs, hidden)
    if deterministic:
        action = dist.mode()
        return action, dist.log_prob(action), val, *next_hidden
    action, log_prob = dist.sample_and_log_prob(seed=key)
    return action, log_prob, val, *next_hidden


def value(cfg: PPOConfig, network: ActorCritic, agent_state: AgentState, obs: jax.Array,
          hidden: jax.Array | None = None) -> jax.Array:
    """obs [..., obs] (raw) (recurrent: and hidden [..., H]) -> the critic's value [...]."""
    return _apply(cfg, network, agent_state, obs, hidden)[1]


def rollout(cfg: PPOConfig, network: ActorCritic, agent_state: AgentState, env, env_state, key: jax.Array,
            num_steps: int) -> tuple[Any, Transition, jax.Array]:
    """Run the policy for num_steps on a batch of env states (leading axis [B]).

    env follows envs/base.py (auto-reset; State.done, info['truncation'], info['final_obs']).
    Returns (env_state after the last step, Transition [T, B], last_value [B] = critic of the
    last observation, to bootstrap the cut at the end of the rollout).

    Recurrent network: env_state is a RolloutState (to continue a rollout) or a batched env
    State of fresh episodes (the hidden state starts at zeros), and the first output is the
    RolloutState after the last step. The hidden state is reset to zeros after every done.
    """
    v.positive("num_steps", num_steps, integer=True)
    if network.is_recurrent and not isinstance(env_state, RolloutState):
        env_state = RolloutState(env_state, network.zero_hidden(env_state.obs.shape[:1]))
    state = env_state.env_state if network.is_recurrent else env_state
    chex.assert_rank(state.obs, 2, custom_message="rollout: env_state.obs must be batched [B, obs]")

    def step(carry, step_key):
        state, hidden = (carry.env_state, carry.hidden) if network.is_recurrent else (carry, None)
        action, log_prob, val, *next_hidden = act(cfg, network, agent_state, state.obs, step_key, hidden=hidden)
        next_hidden = next_hidden[0] if network.is_recurrent else None
        next_state = jax.vmap(env.step)(state, action)
        done = next_state.done.astype(jnp.float32)
        truncated = done * next_state.info["truncation"].astype(jnp.float32)
        transition = Transition(
            obs=state.obs, action=action, log_prob=log_prob, value=val,
            reward=next_state.reward.astype(jnp.float32), terminated=done - truncated, truncated=truncated,
            bootstrap_value=value(cfg, network, agent_state, next_state.info["final_obs"], next_hidden),
            env_metrics=next_state.metrics, hidden=hidden)
        if network.is_recurrent:
            next_state = RolloutState(next_state, jnp.where(done[:, None] > 0, 0.0, next_hidden))
        return next_state, transition

    env_state, transitions = jax.lax.scan(step, env_state, jax.random.split(key, num_steps))
    if network.is_recurrent:
        return env_state, transitions, value(cfg, network, agent_state, env_state.env_state.obs, env_state.hidden)
    return env_state, transitions, value(cfg, network, agent_state, env_state.obs)


# ---- learning -------------------------------------------------------------------------------


def gae(rewards: jax.Array, values: jax.Array, terminated: jax.Array, truncated: jax.Array,
        bootstrap_values: jax.Array, last_value: jax.Array, gamma: float, lam: float) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation with time limits. All inputs [T, B], last_value [B].

    The next value at step t is 0 if terminated[t], bootstrap_values[t] if truncated[t], else
    values[t+1] (last_value at t = T-1). The trace is cut at every done. Returns (advantages
    [T, B], returns = advantages + values [T, B]).
    """
    chex.assert_equal_shape([rewards, values, terminated, truncated, bootstrap_values],
                            custom_message="gae: rewards, values, terminated, truncated, bootstrap_values must share [T, B]")
    chex.assert_shape(last_value, values.shape[1:], custom_message="gae: last_value must be [B]")
    next_values = jnp.concatenate([values[1:], last_value[None]], axis=0)
    next_values = jnp.where(truncated > 0, bootstrap_values, next_values)
    next_values = jnp.where(terminated > 0, 0.0, next_values)
    deltas = rewards + gamma * next_values - values
    continues = 1.0 - jnp.maximum(terminated, truncated)

    def backward(next_advantage, x):
        delta, cont = x
        advantage = delta + gamma * lam * cont * next_advantage
        return advantage, advantage

    _, advantages = jax.lax.scan(backward, jnp.zeros_like(last_value), (deltas, continues), reverse=True)
    return advantages, advantages + values


def ppo_loss(cfg: PPOConfig, network: ActorCritic, params, batch: LossBatch,
             coefficients: Coefficients | None = None) -> tuple[jax.Array, dict]:
    """Clipped surrogate (over policy_mask) + vf_coef * (clipped) value loss (over all samples)
    - ent_coef * entropy (over policy_mask), clip_eps, vf_coef and ent_coef from `coefficients`
    (default: cfg's own). Returns (total [], dict of float32 [] terms)."""
    coef = Coefficients.of(cfg) if coefficients is None else coefficients
    if network.is_recurrent:
        log_prob, entropy_all, new_value = _unroll(network, params, batch)
    else:
        dist, new_value = network.apply(params, batch.obs)
        log_prob, entropy_all = dist.log_prob(batch.action), dist.entropy()
    log_ratio = log_prob - batch.log_prob
    ratio = jnp.exp(log_ratio)
    mask = batch.policy_mask
    denom = jnp.maximum(mask.sum(), 1.0)

    def masked_mean(x):
        return (mask * x).sum() / denom

    surrogate = jnp.minimum(ratio * batch.advantage,
                            jnp.clip(ratio, 1.0 - coef.clip_eps, 1.0 + coef.clip_eps) * batch.advantage)
    policy_loss = -masked_mean(surrogate)
    entropy = masked_mean(entropy_all)

    value_error = jnp.square(new_value - batch.target)
    if cfg.clip_value:
        clipped_value = batch.value + jnp.clip(new_value - batch.value, -coef.clip_eps, coef.clip_eps)
        value_error = jnp.maximum(value_error, jnp.square(clipped_value - batch.target))
    value_loss = 0.5 * value_error.mean()

    total = policy_loss + coef.vf_coef * value_loss - coef.ent_coef * entropy
    return total, {
        "policy_loss": policy_loss,
        "value_loss": value_loss,
        "entropy": entropy,
        "approx_kl": masked_mean((ratio - 1.0) - log_ratio),
        "clip_frac": masked_mean((jnp.abs(ratio - 1.0) > coef.clip_eps).astype(jnp.float32)),
    }


def _unroll(network: ActorCritic, params, batch: LossBatch) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Re-run the recurrence over N env windows (batch fields [N, T, ...], hidden [N, H]), resetting
    the hidden state where batch.reset: (log_prob of batch.action, entropy, value), each [N, T]."""

    def step(hidden, x):
        obs, action, reset = x
        hidden = jnp.where(reset[:, None] > 0, 0.0, hidden)
        dist, val, hidden = network.apply(params, obs, hidden)
        return hidden, (dist.log_prob(action), dist.entropy(), val)

    time_major = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), (batch.obs, batch.action, batch.reset))
    _, out = jax.lax.scan(step, batch.hidden, time_major)
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out)


def _normalize_advantages(advantages: jax.Array, mask: jax.Array) -> jax.Array:
    """Standardise over the samples the policy loss sees (mask 1)."""
    n = jnp.maximum(mask.sum(), 1.0)
    mean = (mask * advantages).sum() / n
    var = (mask * jnp.square(advantages - mean)).sum() / n
    return (advantages - mean) / (jnp.sqrt(var) + 1e-8)


def _check_transitions(transitions: Transition, last_value: jax.Array, policy_mask, obs_size: int) -> None:
    """Shape checks at trace time, so a mismatch is a clear error rather than one inside XLA."""
    t = transitions
    chex.assert_rank(t.reward, 2, custom_message="update: transitions.reward must be [T, B]")
    shape = t.reward.shape
    chex.assert_shape([t.log_prob, t.value, t.terminated, t.truncated, t.bootstrap_value], shape,
                      custom_message="update: log_prob, value, terminated, truncated, bootstrap_value must be [T, B]")
    chex.assert_shape(t.obs, (*shape, obs_size), custom_message=f"update: transitions.obs must be [T, B, {obs_size}]")
    chex.assert_rank(t.action, 3, custom_message="update: transitions.action must be [T, B, act]")
    chex.assert_shape(t.action, (*shape, None), custom_message="update: transitions.action must be [T, B, act]")
    chex.assert_shape(last_value, shape[1:], custom_message="update: last_value must be [B]")
    if policy_mask is not None:
        chex.assert_shape(policy_mask, shape, custom_message="update: policy_mask must be [T, B]")


def update(cfg: PPOConfig, network: ActorCritic, agent_state: AgentState, transitions: Transition,
           last_value: jax.Array, key: jax.Array, policy_mask: jax.Array | None = None,
           shard_minibatches: Callable[[Any], Any] | None = None,
           coefficients: Coefficients | None = None) -> tuple[AgentState, dict]:
    """One PPO update from a rollout: GAE -> advantage normalisation -> update_epochs passes of
    num_minibatches shuffled minibatches of the T*B samples (recurrent network: of the B env
    windows, the recurrence re-run over each from transitions.hidden[0]).

    The loss normalises observations with the statistics that collected them (so the first
    ratio is exactly 1); the statistics then absorb transitions.obs (when cfg.normalize_obs).
    policy_mask [T, B] ({0,1}, optional) drops samples from the policy and entropy terms and
    the advantage statistics; the value loss keeps every sample.
    shard_minibatches (optional; train.py's sharding over devices) places each epoch's shuffled
    minibatches [num_minibatches, n, ...], splitting axis 1, so every device computes the
    gradient of its share of a minibatch and XLA all-reduces them.
    coefficients: the numeric hyperparameters (default: cfg's own; a sweep's traced values).
    Returns (agent_state, metrics): float32 [] policy_loss, value_loss, entropy, approx_kl,
    clip_frac, grad_norm (before clipping; means over minibatch steps; value_loss in the
    critic's standardised units when normalize_returns), explained_variance
    (of the returns by the rollout's values; 0 when the returns are constant), kl_stopped (the
    share of minibatch steps that cfg.target_kl skipped; 0 when it is None) and nonfinite
    (1.0 if any loss, gradient or resulting parameter was NaN/inf).
    """
    _check_transitions(transitions, last_value, policy_mask, agent_state.obs_stats.mean.shape[0])
    num_steps, num_envs = transitions.reward.shape
    v.require(network.is_recurrent == (cfg.recurrent != "none"), "recurrent",
              f"is {cfg.recurrent!r} but the network has recurrent_size={network.recurrent_size}")
    check_batch(cfg, num_steps, num_envs)
    if network.is_recurrent:
        chex.assert_shape(transitions.hidden, (num_steps, num_envs, network.recurrent_size),
                          custom_message="update: transitions.hidden must be [T, B, recurrent_size]")
    coef = Coefficients.of(cfg) if coefficients is None else coefficients
    t = transitions
    advantages, returns = gae(t.reward, t.value, t.terminated, t.truncated, t.bootstrap_value, last_value,
                              coef.gamma, coef.gae_lambda)
    mask = jnp.ones_like(t.reward) if policy_mask is None else policy_mask.astype(jnp.float32)
    if cfg.normalize_advantages:
        advantages = _normalize_advantages(advantages, mask)
    # normalize_returns: the critic learns in standardised units. Its old predictions are the
    # rollout's values standardised by the statistics that produced them (its raw outputs); the
    # targets are standardised by the same statistics, or at the first update (no statistics
    # yet) by the first batch's own. The statistics absorb the targets after the update.
    old_values, targets, return_stats = t.value, returns, agent_state.return_stats
    if cfg.normalize_returns:
        return_stats = update_stats(agent_state.return_stats, returns[..., None])
        first = agent_state.return_stats.count == 0
        target_stats = jax.tree.map(lambda fresh, old: jnp.where(first, fresh, old), return_stats,
                                    agent_state.return_stats)
        old_values = _standardise(agent_state.return_stats, t.value[..., None])[..., 0]
        targets = _standardise(target_stats, returns[..., None])[..., 0]
    batch = LossBatch(obs=normalize(cfg, agent_state.obs_stats, t.obs), action=t.action, log_prob=t.log_prob,
                      value=old_values, advantage=advantages, target=targets, policy_mask=mask)
    if network.is_recurrent:
        # env-major windows [B, T, ...]; the recurrence restarts at zeros after every done
        done = t.terminated + t.truncated
        reset = jnp.concatenate([jnp.zeros_like(done[:1]), done[:-1]], axis=0)
        batch = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), batch.replace(reset=reset))
        batch, size = batch.replace(hidden=t.hidden[0]), num_envs
    else:
        size = num_steps * num_envs
        batch = jax.tree.map(lambda x: x.reshape((size,) + x.shape[2:]), batch)

    tx = make_optimizer(cfg, coef)
    grad_fn = jax.value_and_grad(functools.partial(ppo_loss, cfg, network, coefficients=coef), has_aux=True)

    def minibatch_step(carry, minibatch):
        params, opt_state, stopped = carry
        (loss, terms), grads = grad_fn(params, minibatch)
        updates, new_opt_state = tx.update(grads, opt_state, params)
        grad_norm = optax.tree.norm(grads)
        new_params = optax.apply_updates(params, updates)
        if cfg.target_kl is not None:  # skip this step and the rest of the update (class doc)
            stopped = stopped | (terms["approx_kl"] > 1.5 * cfg.target_kl)
            new_params, new_opt_state = jax.tree.map(lambda old, new: jnp.where(stopped, old, new),
                                                     (params, opt_state), (new_params, new_opt_state))
        terms = {**terms, "grad_norm": grad_norm, "kl_stopped": stopped.astype(jnp.float32),
                 "nonfinite": 1.0 - (jnp.isfinite(loss) & jnp.isfinite(grad_norm)).astype(jnp.float32)}
        return (new_params, new_opt_state, stopped), terms

    def epoch(carry, epoch_key):
        order = jax.random.permutation(epoch_key, size)
        minibatches = jax.tree.map(lambda x: x[order].reshape((cfg.num_minibatches, -1) + x.shape[1:]), batch)
        if shard_minibatches is not None:
            minibatches = shard_minibatches(minibatches)
        return jax.lax.scan(minibatch_step, carry, minibatches)

    (params, opt_state, _), terms = jax.lax.scan(epoch, (agent_state.params, agent_state.opt_state, jnp.asarray(False)),
                                                 jax.random.split(key, cfg.update_epochs))
    params_finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(p)) for p in jax.tree.leaves(params)]))
    metrics = {k: x.mean() for k, x in terms.items() if k != "nonfinite"}
    metrics["nonfinite"] = jnp.maximum(terms["nonfinite"].max(), 1.0 - params_finite.astype(jnp.float32))
    returns_var = returns.var()
    metrics["explained_variance"] = jnp.where(returns_var > 0, 1.0 - (returns - t.value).var() / returns_var, 0.0)

    obs_stats = update_stats(agent_state.obs_stats, t.obs) if cfg.normalize_obs else agent_state.obs_stats
    new_state = AgentState(params=params, opt_state=opt_state, obs_stats=obs_stats, return_stats=return_stats,
                           updates=agent_state.updates + 1)
    return new_state, jax.tree.map(lambda x: x.astype(jnp.float32), metrics)

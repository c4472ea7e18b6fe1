"""The teacher's MDP: state history, proposals, grounding, the functional transition buffer.

One teacher step per outer step, for S task slots at once (one per env):

    ts = init_teacher(cfg.teacher, cfg.curriculum, key, S, latent_dim, "gacl")
    proposal = propose(cfg.teacher, cfg.curriculum, ts, key)  # z ~ pi(. | s_T), bounded to the VAE's region
    grounded = ground(key, ts.epsilon, S)         # these slots run a reference task instead
    ... decode z, run student and antagonist, regret [S] ...
    ts = observe(ts, proposal, regret, recorded_latent, student_return_norm, grounded, key)
    ts, metrics = maybe_update(cfg.teacher, cfg.curriculum, ts, key)  # PPO every H_T teacher steps

Each function takes the sections it reads, the teacher's PPOConfig (`teacher`) and the
CurriculumConfig (`c`), not the whole Config.

The teacher's state s_T is its history of the last k (task latent, normalised student return)
pairs per slot. Which method runs (gacl, its ablations, clutr, paired) is data in the state
(`TeacherSwitches`, `epsilon`), not Python branches, so those methods share one compiled program.
"""
from __future__ import annotations

import dataclasses

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from gacl_jax import validation as v
from gacl_jax.agents import networks, ppo
from gacl_jax.jaxutil import at_most_once


# ---- which method: traced switches ------------------------------------------------------------


@struct.dataclass
class TeacherSwitches:
    """A method's teacher as data (bool [] each), so methods share one compiled program."""

    noise_input: jax.Array    # the teacher sees only N(0, I) noise (clutr, paired)
    noise_latents: jax.Array  # the history's latents are replaced by N(0, I) (gacl_no_task)
    noise_returns: jax.Array  # the history's returns are replaced by U(0, 1) (gacl_no_performance)
    episodic: jax.Array       # every teacher step ends its episode (clutr, paired)
    mask_grounded: jax.Array  # grounded slots are left out of the policy loss (curriculum.teacher_mask_grounded)


# method -> (switches that are on, grounded with epsilon). Every other method has no teacher.
_METHODS = {
    "gacl": ((), True),
    "gacl_no_grounding": ((), False),
    "gacl_no_task": (("noise_latents",), True),
    "gacl_no_performance": (("noise_returns",), True),
    "clutr": (("noise_input", "episodic"), False),
    "paired": (("noise_input", "episodic"), False),
}
TEACHER_METHODS = tuple(_METHODS)
TEACHER_GROUNDS = {method: grounds for method, (_, grounds) in _METHODS.items()}  # method -> grounds with epsilon


def teacher_switches(method: str, mask_grounded: bool) -> TeacherSwitches:
    """The switches of `method` (one of TEACHER_METHODS), with curriculum.teacher_mask_grounded."""
    v.one_of("method", method, TEACHER_METHODS)
    on, _ = _METHODS[method]
    flags = {f.name: jnp.asarray(f.name in on) for f in dataclasses.fields(TeacherSwitches)}
    flags["mask_grounded"] = jnp.asarray(mask_grounded)
    return TeacherSwitches(**flags)


# ---- the state history: a functional ring buffer ---------------------------------------------


@struct.dataclass
class History:
    """The last k (latent, normalised return) pairs per slot: latents [S, k, L], returns [S, k],
    valid bool [S, k]; index int32 [] is the entry the next push writes (all slots push
    together). Entries never written are zeros with valid False."""

    latents: jax.Array
    returns: jax.Array
    valid: jax.Array
    index: jax.Array


def empty_history(num_slots: int, history: int, latent_dim: int) -> History:
    return History(latents=jnp.zeros((num_slots, history, latent_dim), jnp.float32),
                   returns=jnp.zeros((num_slots, history), jnp.float32),
                   valid=jnp.zeros((num_slots, history), bool), index=jnp.zeros((), jnp.int32))


def push(history: History, z: jax.Array, r: jax.Array) -> History:
    """Record latent z [S, L] and normalised return r [S], overwriting the oldest entry."""
    chex.assert_shape(z, (history.latents.shape[0], history.latents.shape[2]),
                      custom_message="push: z must be [S, L]")
    chex.assert_shape(r, history.returns.shape[:1], custom_message="push: r must be [S]")
    i = history.index
    return History(latents=history.latents.at[:, i].set(z.astype(jnp.float32)),
                   returns=history.returns.at[:, i].set(r.astype(jnp.float32)),
                   valid=history.valid.at[:, i].set(True),
                   index=(i + 1) % history.latents.shape[1])


def observation(history: History) -> jax.Array:
    """The teacher's state [S, k*(L+2)]: per entry (latent [L], return, valid flag), newest first."""
    k = history.latents.shape[1]
    newest_first = (history.index - 1 - jnp.arange(k)) % k
    entries = jnp.concatenate([history.latents[:, newest_first], history.returns[:, newest_first, None],
                               history.valid[:, newest_first, None].astype(jnp.float32)], axis=-1)
    return entries.reshape(entries.shape[0], -1)


def teacher_observation(history: History, switches: TeacherSwitches, key: jax.Array) -> jax.Array:
    """`observation(history)` [S, k*(L+2)] after the method's ablation: noise_latents puts fresh
    N(0, I) draws in place of the valid entries' latents, noise_returns fresh U(0, 1) draws in
    place of their returns; noise_input replaces the whole observation by N(0, I) (clutr)."""
    latent_key, return_key, input_key = jax.random.split(key, 3)
    valid = history.valid.astype(jnp.float32)
    latents = jnp.where(switches.noise_latents,
                        jax.random.normal(latent_key, history.latents.shape) * valid[..., None], history.latents)
    returns = jnp.where(switches.noise_returns, jax.random.uniform(return_key, history.returns.shape) * valid,
                        history.returns)
    obs = observation(history.replace(latents=latents, returns=returns))
    return jnp.where(switches.noise_input, jax.random.normal(input_key, obs.shape), obs)


# ---- the teacher's transition buffer ---------------------------------------------------------


@struct.dataclass
class TeacherBuffer:
    """H_T teacher steps for S slots: transitions `ppo.Transition` [H_T, S], grounded bool
    [H_T, S]; index int32 [] in [0, H_T] counts the rows written since the last update (the
    next push writes row index % H_T)."""

    transitions: ppo.Transition
    grounded: jax.Array
    index: jax.Array


def empty_buffer(horizon: int, num_slots: int, obs_size: int, latent_dim: int) -> TeacherBuffer:
    def zeros(*shape):
        return jnp.zeros((horizon, num_slots) + shape, jnp.float32)

    transitions = ppo.Transition(obs=zeros(obs_size), action=zeros(latent_dim), log_prob=zeros(), value=zeros(),
                                 reward=zeros(), terminated=zeros(), truncated=zeros(), bootstrap_value=zeros())
    return TeacherBuffer(transitions=transitions, grounded=jnp.zeros((horizon, num_slots), bool),
                         index=jnp.zeros((), jnp.int32))


def push_transition(buffer: TeacherBuffer, transition: ppo.Transition, grounded: jax.Array) -> TeacherBuffer:
    """Write one teacher step (`transition` fields [S, ...], grounded [S]) at row index % H_T."""
    horizon = buffer.grounded.shape[0]
    row = buffer.index % horizon
    transitions = jax.tree.map(lambda rows, x: rows.at[row].set(x), buffer.transitions, transition)
    return TeacherBuffer(transitions=transitions, grounded=buffer.grounded.at[row].set(grounded), index=row + 1)


# ---- the teacher network ---------------------------------------------------------------------


class HistoryGRU(nn.Module):
    """A GRU over the window's k entries (oldest to newest), then an ActorCritic head on its
    last state: obs [..., k*entry_size] -> (distribution over [action_dim], value [...])."""

    action_dim: int
    entry_size: int
    gru_size: int
    hidden_sizes: tuple[int, ...]
    activation: str
    init_log_std: float

    @nn.compact
    def __call__(self, obs: jax.Array):
        batch_shape = obs.shape[:-1]
        entries = obs.reshape((-1, obs.shape[-1] // self.entry_size, self.entry_size))[:, ::-1]
        states = nn.RNN(nn.GRUCell(self.gru_size, name="gru"))(entries)  # [N, k, gru_size]
        head = networks.ActorCritic(self.action_dim, self.hidden_sizes, self.activation, self.init_log_std, name="head")
        return head(states[:, -1].reshape(batch_shape + (self.gru_size,)))


def teacher_network(teacher: ppo.PPOConfig, c, action_dim: int) -> nn.Module:
    """The teacher's actor-critic (c.teacher_network of the CurriculumConfig `c`, layers of its
    PPOConfig `teacher`), acting in [action_dim] (the VAE latent, L)."""
    if c.teacher_network == "gru":
        return HistoryGRU(action_dim=action_dim, entry_size=action_dim + 2, gru_size=c.teacher_gru_size,
                          hidden_sizes=tuple(teacher.hidden_sizes), activation=teacher.activation,
                          init_log_std=teacher.init_log_std)
    return networks.make_network(teacher, action_dim)


# ---- the teacher ------------------------------------------------------------------------------


@struct.dataclass
class TeacherState:
    """agent (the teacher's PPO state), history, buffer, last_obs [S, k*(L+2)] (the state the
    next proposal acts in and the next update bootstraps from), epsilon float32 [],
    switches (the method and the loss mask, as data)."""

    agent: ppo.AgentState
    history: History
    buffer: TeacherBuffer
    last_obs: jax.Array
    epsilon: jax.Array
    switches: TeacherSwitches


@struct.dataclass
class Proposal:
    """One teacher step for S slots: obs [S, k*(L+2)], z_raw [S, L] (the Gaussian sample the
    buffer stores), z [S, L] (bounded: what the VAE decodes), log_prob [S], value [S]."""

    obs: jax.Array
    z_raw: jax.Array
    z: jax.Array
    log_prob: jax.Array
    value: jax.Array


def observation_size(c, action_dim: int) -> int:
    """k * (action_dim + 2): the teacher's state size (k = c.history)."""
    return c.history * (action_dim + 2)


def action_size(ts: TeacherState) -> int:
    """The teacher's action size (L), read from its state."""
    return ts.history.latents.shape[-1]


def init_teacher(teacher: ppo.PPOConfig, c, key: jax.Array, num_slots: int, action_dim: int,
                 method: str) -> TeacherState:
    """A fresh teacher of `method` (one of TEACHER_METHODS; a method built on a teacher names
    it: gacl_plr's is gacl's) over `num_slots` slots, acting in [action_dim] (the VAE latent;
    PAIRED writes tasks directly)."""
    v.positive("num_slots", num_slots, integer=True)
    v.positive("action_dim", action_dim, integer=True)
    ppo.check_batch(teacher, c.teacher_horizon, num_slots, "teacher")
    switches = teacher_switches(method, c.teacher_mask_grounded)
    agent_key, obs_key = jax.random.split(key)
    history = empty_history(num_slots, c.history, action_dim)
    obs_size = observation_size(c, action_dim)
    return TeacherState(
        agent=ppo.init_agent(teacher, teacher_network(teacher, c, action_dim), agent_key, obs_size),
        history=history,
        buffer=empty_buffer(c.teacher_horizon, num_slots, obs_size, action_dim),
        last_obs=teacher_observation(history, switches, obs_key),
        epsilon=jnp.asarray(c.epsilon if TEACHER_GROUNDS[method] else 0.0, jnp.float32),
        switches=switches)


def bound_latent(bound: float, z: jax.Array) -> jax.Array:
    """Clip z [..., L] to the box [-bound, bound]^L around the prior (curriculum.latent_bound)."""
    return jnp.clip(z, -bound, bound)


def propose(teacher: ppo.PPOConfig, c, ts: TeacherState, key: jax.Array) -> Proposal:
    """Sample the teacher's latents for every slot from its policy at ts.last_obs."""
    z_raw, log_prob, value = ppo.act(teacher, teacher_network(teacher, c, action_size(ts)), ts.agent, ts.last_obs, key)
    return Proposal(obs=ts.last_obs, z_raw=z_raw, z=bound_latent(c.latent_bound, z_raw), log_prob=log_prob,
                    value=value)


def ground(key: jax.Array, epsilon: jax.Array, num_slots: int) -> jax.Array:
    """bool [S]: which slots run a reference task this step, each Bernoulli(epsilon)."""
    return jax.random.bernoulli(key, epsilon, (num_slots,))


def reference_indices(key: jax.Array, num_slots: int, num_references: int) -> jax.Array:
    """int32 [S]: a uniform reference task for every slot (used where grounded)."""
    return jax.random.randint(key, (num_slots,), 0, num_references)


def where_grounded(grounded: jax.Array, reference, generated):
    """Per slot, the reference pytree's entry where grounded [S], else the generated one's
    (tasks, latents: any pytrees whose leaves share the leading axis S)."""
    def select(r, g):
        return jnp.where(grounded.reshape(grounded.shape + (1,) * (g.ndim - 1)), r, g)

    return jax.tree.map(select, reference, generated)


def observe(ts: TeacherState, proposal: Proposal, regret: jax.Array, recorded_latent: jax.Array,
            student_return_norm: jax.Array, grounded: jax.Array, key: jax.Array) -> TeacherState:
    """Close one teacher step: store (s_T, z_raw, reward = regret [S]) in the buffer, push the
    latent that actually ran (recorded_latent [S, L]: the bounded z, or where grounded the
    reference task's encoded mean) with the student's normalised return [S] into the history,
    and compute the next state. Done flags: never for gacl*, every step for clutr/paired."""
    num_slots = ts.last_obs.shape[0]
    chex.assert_shape([regret, student_return_norm, grounded], (num_slots,),
                      custom_message="observe: regret, student_return_norm, grounded must be [S]")
    chex.assert_shape(recorded_latent, (num_slots, ts.history.latents.shape[2]),
                      custom_message="observe: recorded_latent must be [S, L]")
    zeros = jnp.zeros((num_slots,), jnp.float32)
    transition = ppo.Transition(obs=proposal.obs, action=proposal.z_raw, log_prob=proposal.log_prob,
                                value=proposal.value, reward=regret.astype(jnp.float32),
                                terminated=zeros + ts.switches.episodic, truncated=zeros, bootstrap_value=zeros)
    history = push(ts.history, recorded_latent, student_return_norm)
    return ts.replace(buffer=push_transition(ts.buffer, transition, grounded), history=history,
                      last_obs=teacher_observation(history, ts.switches, key))


def maybe_update(teacher: ppo.PPOConfig, c, ts: TeacherState, key: jax.Array) -> tuple[TeacherState, dict]:
    """When the buffer holds H_T steps, one PPO update (GAE bootstrapped from the critic at
    ts.last_obs, the newest state) and an empty buffer; otherwise nothing. Returns (ts,
    metrics): ppo.update's metrics (zeros when skipped) and `updated` (float32 [] 0/1).

    The update runs through `jaxutil.at_most_once`, not a cond: under vmap (seeds, sweeps) a
    cond whose predicate is batched computes both branches, so every outer step would pay the
    update; this runs it only when some batch member's buffer is full (the members step in
    lockstep, so 1 in H_T steps)."""
    network = teacher_network(teacher, c, action_size(ts))

    def update(ts):
        last_value = ppo.value(teacher, network, ts.agent, ts.last_obs)
        policy_mask = 1.0 - (ts.buffer.grounded & ts.switches.mask_grounded).astype(jnp.float32)
        agent, metrics = ppo.update(teacher, network, ts.agent, ts.buffer.transitions, last_value, key,
                                    policy_mask=policy_mask)
        return ts.replace(agent=agent, buffer=ts.buffer.replace(index=jnp.zeros((), jnp.int32))), metrics

    skipped = jax.tree.map(lambda m: jnp.zeros(m.shape, m.dtype), jax.eval_shape(update, ts)[1])
    full = ts.buffer.index == ts.buffer.grounded.shape[0]
    ts, metrics = at_most_once(full, lambda carry: update(carry[0]), (ts, skipped))
    return ts, {**metrics, "updated": full.astype(jnp.float32)}


def policy_summary(teacher: ppo.PPOConfig, c, ts: TeacherState) -> dict:
    """What the teacher's policy is now, at its current states ts.last_obs (float32 [] each):
    policy_entropy, the mean entropy of its Gaussians (nats; it falls as the teacher commits), and
    policy_mean_norm, the norm of its mean latent averaged over the slots (0 at initialisation,
    whose output layer is near zero: how far the teacher has moved from the prior's centre)."""
    network = teacher_network(teacher, c, action_size(ts))
    dist, _ = network.apply(ts.agent.params, ppo.normalize(teacher, ts.agent.obs_stats, ts.last_obs))
    return {"policy_entropy": jnp.mean(dist.entropy()),
            "policy_mean_norm": jnp.linalg.norm(jnp.mean(dist.mean(), axis=0))}


def adapt_epsilon(c, epsilon: jax.Array, ref_return: jax.Array, teacher_return: jax.Array) -> jax.Array:
    """The next grounding probability (float32 []) under the CurriculumConfig `c`: epsilon itself
    unless c.adaptive_epsilon.

    Rule: epsilon += epsilon_rate * (teacher_return - ref_return), clipped to [epsilon_min,
    epsilon_max], where both are the student's mean normalised returns this outer step on
    teacher tasks and on reference tasks. The student falling behind on the reference tasks
    (the deployment domain) grounds more; the student doing better there than on the teacher's
    tasks hands more slots to the teacher. A non-finite gap (e.g. no grounded slot this step, a
    mean over none) leaves epsilon as it is, and epsilon = 0 stays 0 (methods that never ground).
    """
    if not c.adaptive_epsilon:
        return epsilon
    gap = teacher_return - ref_return
    adapted = jnp.clip(epsilon + c.epsilon_rate * gap, c.epsilon_min, c.epsilon_max)
    return jnp.where(jnp.isfinite(gap) & (epsilon > 0), adapted, epsilon).astype(jnp.float32)

"""The teacher's MDP: state history, proposals, grounding, the functional transition buffer.

One teacher step per outer step, for S task slots at once (one per env):

    proposal = propose(cfg, ts, key)              # z ~ pi(. | s_T), bounded to the VAE's region
    grounded = ground(key, ts.epsilon, S)         # these slots run a reference task instead
    ... decode z, run student and antagonist, regret [S] ...
    ts = observe(cfg, ts, proposal, regret, recorded_latent, student_return_norm, grounded, key)
    ts, metrics = maybe_update(cfg, ts, key)      # PPO every H_T teacher steps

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
from gacl_jax.curriculum import regret as regret_lib


@dataclasses.dataclass(frozen=True)
class CurriculumConfig:
    """The teacher's MDP, grounding and regret.

    epsilon: probability that a slot runs a real reference task instead of the teacher's.
        0.25 by default: the middle of the {0.1, 0.25, 0.5} sweep; a quarter of every batch
        keeps the student's data anchored to the deployment distribution (the paper's
        grounding argument) while three quarters still follow the teacher, so the teacher
        keeps most of its samples and the curriculum most of its pull.
    history: k, how many past (latent, return) pairs the teacher sees.
    teacher_horizon: H_T, teacher steps per PPO update (1 = Algorithm 1 read literally). 2 by
        default: at the paper's teacher settings and 5000 outer steps the teacher learned best
        with it against synthetic students (experiments/teacher_check.py; figures in
        benchmarks/RESULTS.md): smaller H_T updates more often on fewer samples, larger fewer times.
    regret: the estimator's name (regret.ESTIMATORS).
    latent_bound: the teacher's latent is clipped to the box [-latent_bound, latent_bound]^L
        around the VAE prior N(0, I) (per coordinate: 3 prior standard deviations hold 99.7%
        of the prior in any dimension, which a ball of fixed radius does not). The buffer
        stores the raw sample and its log-prob; only the task sees the clipped one.
    teacher_network: "mlp" (ActorCritic over the flattened window) or "gru" (a GRU reads the
        window oldest to newest; an ActorCritic head reads its last state).
    teacher_gru_size: the GRU's state size.
    teacher_mask_grounded: drop grounded slots from the teacher's policy loss (on by default:
        their task was not the teacher's action, so their regret says nothing of the sampled
        latent stored in the buffer); the critic still learns from them, since grounding is part
        of the teacher's environment.
    adaptive_epsilon: adapt epsilon by `adapt_epsilon`'s rule, epsilon_rate per outer step,
        within [epsilon_min, epsilon_max].
    plr_*, accel_*: the level buffer of plr, accel and gacl_plr (curriculum/plr.py documents
        each and its default): plr_capacity levels, replay probability plr_replay_prob once
        plr_min_fill of the buffer is filled, rank temperature plr_temperature (beta), staleness
        weight plr_staleness (rho), score plr_score ("pvl" or "max_mc"), plr_robust (the
        student learns only from replayed levels), plr_deduplicate, plr_new_levels ("prior" or
        "reference"), accel_edit_std (ACCEL's Gaussian edit step in latent space).
    """

    epsilon: float = 0.25
    history: int = 1
    teacher_horizon: int = 2
    regret: str = "flexible"
    latent_bound: float = 3.0
    teacher_network: str = "mlp"
    teacher_gru_size: int = 64
    teacher_mask_grounded: bool = True
    adaptive_epsilon: bool = False
    epsilon_min: float = 0.05
    epsilon_max: float = 0.75
    epsilon_rate: float = 0.01
    plr_capacity: int = 256
    plr_replay_prob: float = 0.5
    plr_min_fill: float = 0.5
    plr_temperature: float = 0.3
    plr_staleness: float = 0.3
    plr_score: str = "pvl"
    plr_robust: bool = True
    plr_deduplicate: bool = True
    plr_new_levels: str = "prior"
    accel_edit_std: float = 0.1

    def __post_init__(self):
        v.in_range("curriculum.epsilon", self.epsilon, 0.0, 1.0)
        v.positive("curriculum.history", self.history, integer=True)
        v.positive("curriculum.teacher_horizon", self.teacher_horizon, integer=True)
        v.one_of("curriculum.regret", self.regret, tuple(regret_lib.ESTIMATORS))
        v.positive("curriculum.latent_bound", self.latent_bound)
        v.one_of("curriculum.teacher_network", self.teacher_network, ("mlp", "gru"))
        v.positive("curriculum.teacher_gru_size", self.teacher_gru_size, integer=True)
        for name in ("teacher_mask_grounded", "adaptive_epsilon"):
            v.require(isinstance(getattr(self, name), bool), f"curriculum.{name}",
                      f"must be a bool, got {getattr(self, name)!r}")
        # epsilon_min > 0: the rule keeps epsilon = 0 at 0 (methods without grounding).
        v.in_range("curriculum.epsilon_min", self.epsilon_min, 0.0, 1.0)
        v.require(self.epsilon_min > 0, "curriculum.epsilon_min", f"must be > 0, got {self.epsilon_min!r}")
        v.in_range("curriculum.epsilon_max", self.epsilon_max, self.epsilon_min, 1.0)
        v.positive("curriculum.epsilon_rate", self.epsilon_rate)
        if self.adaptive_epsilon:
            v.in_range("curriculum.epsilon", self.epsilon, self.epsilon_min, self.epsilon_max)
        v.positive("curriculum.plr_capacity", self.plr_capacity, integer=True)
        for name in ("plr_replay_prob", "plr_min_fill", "plr_staleness"):
            v.in_range(f"curriculum.{name}", getattr(self, name), 0.0, 1.0)
        v.positive("curriculum.plr_temperature", self.plr_temperature)
        v.one_of("curriculum.plr_score", self.plr_score, ("pvl", "max_mc"))
        for name in ("plr_robust", "plr_deduplicate"):
            v.require(isinstance(getattr(self, name), bool), f"curriculum.{name}",
                      f"must be a bool, got {getattr(self, name)!r}")
        v.one_of("curriculum.plr_new_levels", self.plr_new_levels, ("prior", "reference"))
        v.positive("curriculum.accel_edit_std", self.accel_edit_std)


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


def teacher_switches(cfg) -> tuple[TeacherSwitches, bool]:
    """(switches, whether the method grounds) for `cfg.method`, one of TEACHER_METHODS."""
    v.one_of("method", cfg.method, TEACHER_METHODS)
    on, grounds = _METHODS[cfg.method]
    flags = {f.name: jnp.asarray(f.name in on) for f in dataclasses.fields(TeacherSwitches)}
    flags["mask_grounded"] = jnp.asarray(cfg.curriculum.teacher_mask_grounded)
    return TeacherSwitches(**flags), grounds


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


def teacher_network(cfg, action_dim: int) -> nn.Module:
    """The teacher's actor-critic for a `Config`, acting in [action_dim] (the VAE latent, L)."""
    c = cfg.curriculum
    if c.teacher_network == "gru":
        t = cfg.teacher
        return HistoryGRU(action_dim=action_dim, entry_size=action_dim + 2, gru_size=c.teacher_gru_size,
                          hidden_sizes=tuple(t.hidden_sizes), activation=t.activation, init_log_std=t.init_log_std)
    return networks.make_network(cfg.teacher, action_dim)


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


def observation_size(cfg, action_dim: int) -> int:
    """k * (action_dim + 2): the teacher's state size."""
    return cfg.curriculum.history * (action_dim + 2)


def action_size(ts: TeacherState) -> int:
    """The teacher's action size (L), read from its state."""
    return ts.history.latents.shape[-1]


def init_teacher(cfg, key: jax.Array, num_slots: int, action_dim: int | None = None) -> TeacherState:
    """A fresh teacher for `cfg.method` (one of TEACHER_METHODS) over `num_slots` slots, acting
    in [action_dim] (default: the VAE latent, cfg.vae.latent_dim; PAIRED writes tasks directly)."""
    v.positive("num_slots", num_slots, integer=True)
    action_dim = cfg.vae.latent_dim if action_dim is None else action_dim
    v.positive("action_dim", action_dim, integer=True)
    c = cfg.curriculum
    ppo.check_batch(cfg.teacher, c.teacher_horizon, num_slots, "teacher")
    switches, grounds = teacher_switches(cfg)
    agent_key, obs_key = jax.random.split(key)
    history = empty_history(num_slots, c.history, action_dim)
    obs_size = observation_size(cfg, action_dim)
    return TeacherState(
        agent=ppo.init_agent(cfg.teacher, teacher_network(cfg, action_dim), agent_key, obs_size),
        history=history,
        buffer=empty_buffer(c.teacher_horizon, num_slots, obs_size, action_dim),
        last_obs=teacher_observation(history, switches, obs_key),
        epsilon=jnp.asarray(c.epsilon if grounds else 0.0, jnp.float32),
        switches=switches)


def bound_latent(cfg, z: jax.Array) -> jax.Array:
    """Clip z [..., L] to the box [-latent_bound, latent_bound]^L around the prior."""
    return jnp.clip(z, -cfg.curriculum.latent_bound, cfg.curriculum.latent_bound)


def propose(cfg, ts: TeacherState, key: jax.Array) -> Proposal:
    """Sample the teacher's latents for every slot from its policy at ts.last_obs."""
    z_raw, log_prob, value = ppo.act(cfg.teacher, teacher_network(cfg, action_size(ts)), ts.agent, ts.last_obs, key)
    return Proposal(obs=ts.last_obs, z_raw=z_raw, z=bound_latent(cfg, z_raw), log_prob=log_prob, value=value)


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


def observe(cfg, ts: TeacherState, proposal: Proposal, regret: jax.Array, recorded_latent: jax.Array,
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


def maybe_update(cfg, ts: TeacherState, key: jax.Array) -> tuple[TeacherState, dict]:
    """When the buffer holds H_T steps, one PPO update (GAE bootstrapped from the critic at
    ts.last_obs, the newest state) and an empty buffer; otherwise nothing. Returns (ts,
    metrics): ppo.update's metrics (zeros when skipped) and `updated` (float32 [] 0/1).

    The update sits in a while loop that runs at most once, not in a cond: under vmap (seeds,
    sweeps) a cond whose predicate is batched computes both branches, so every outer step would
    pay the H_T-step update; the loop runs only when some batch member's buffer is full (the
    members step in lockstep, so 1 in H_T steps). Its body reads the state through the loop's
    carry, so XLA cannot hoist it out of the loop."""
    network = teacher_network(cfg, action_size(ts))

    def update(ts):
        last_value = ppo.value(cfg.teacher, network, ts.agent, ts.last_obs)
        policy_mask = 1.0 - (ts.buffer.grounded & ts.switches.mask_grounded).astype(jnp.float32)
        agent, metrics = ppo.update(cfg.teacher, network, ts.agent, ts.buffer.transitions, last_value, key,
                                    policy_mask=policy_mask)
        return ts.replace(agent=agent, buffer=ts.buffer.replace(index=jnp.zeros((), jnp.int32))), metrics

    def once(carry):
        _, ts, _ = carry
        return (jnp.bool_(False), *update(ts))

    skipped = jax.tree.map(lambda m: jnp.zeros(m.shape, m.dtype), jax.eval_shape(update, ts)[1])
    full = ts.buffer.index == ts.buffer.grounded.shape[0]
    _, ts, metrics = jax.lax.while_loop(lambda carry: carry[0], once, (full, ts, skipped))
    return ts, {**metrics, "updated": full.astype(jnp.float32)}


def policy_summary(cfg, ts: TeacherState) -> dict:
    """What the teacher's policy is now, at its current states ts.last_obs (float32 [] each):
    policy_entropy, the mean entropy of its Gaussians (nats; it falls as the teacher commits), and
    policy_mean_norm, the norm of its mean latent averaged over the slots (0 at initialisation,
    whose output layer is near zero: how far the teacher has moved from the prior's centre)."""
    network = teacher_network(cfg, action_size(ts))
    dist, _ = network.apply(ts.agent.params, ppo.normalize(cfg.teacher, ts.agent.obs_stats, ts.last_obs))
    return {"policy_entropy": jnp.mean(dist.entropy()),
            "policy_mean_norm": jnp.linalg.norm(jnp.mean(dist.mean(), axis=0))}


def adapt_epsilon(cfg, epsilon: jax.Array, ref_return: jax.Array, teacher_return: jax.Array) -> jax.Array:
    """The next grounding probability (float32 []), when cfg.curriculum.adaptive_epsilon.

    Rule: epsilon += epsilon_rate * (teacher_return - ref_return), clipped to [epsilon_min,
    epsilon_max], where both are the student's mean normalised returns this outer step on
    teacher tasks and on reference tasks. The student falling behind on the reference tasks
    (the deployment domain) grounds more; the student doing better there than on the teacher's
    tasks hands more slots to the teacher. A non-finite gap (e.g. no grounded slot this step, a
    mean over none) leaves epsilon as it is, and epsilon = 0 stays 0 (methods that never ground).
    """
    if not cfg.curriculum.adaptive_epsilon:
        return epsilon
    c = cfg.curriculum
    gap = teacher_return - ref_return
    adapted = jnp.clip(epsilon + c.epsilon_rate * gap, c.epsilon_min, c.epsilon_max)
    return jnp.where(jnp.isfinite(gap) & (epsilon > 0), adapted, epsilon).astype(jnp.float32)

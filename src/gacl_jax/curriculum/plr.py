"""Prioritized Level Replay over the task VAE's latent space: plr, accel and gacl_plr.

A level buffer keeps the levels (tasks) on which the student's estimated regret (the level's
score) was highest. Every outer step, each task slot on its own

    replays  (probability p, once the buffer is filled enough): a buffer level drawn with
             P = (1 - rho) * P_S + rho * P_C,   P_S(i) ~ (1 / rank_i) ** (1 / beta),
             P_C(i) = staleness_i / sum_j staleness_j          (`replay_probabilities`)
    or runs a NEW level: a latent from the prior N(0, I), clipped to the teacher's box
             (curriculum.latent_bound) and decoded by the frozen VAE, or a reference task
             (curriculum.plr.new_levels); gacl_plr: the GACL teacher's proposal.

rank_i is the rank of level i's score among the filled entries (1 = highest), staleness_i the
outer steps since it last ran. Every level that ran gets its score refreshed; a new level takes
the place of the lowest-scoring entry when its score is higher (`record`). Scores
(curriculum.plr.score): "pvl", the positive value loss (the mean of the positive GAE
advantages over the window), or "max_mc", the best discounted return the student ever reached
on the level minus the critic's value of the level's first observation. (ACCEL's max-MC
averages R_max - V(s_t) over the window's steps; `Results` carries V only at the first
observation, from where the level's returns are measured.)

Methods:
- plr: robust PLR (Jiang, Dennis, Parker-Holder, Foerster, Grefenstette, Rocktaeschel 2021,
  "Replay-Guided Adversarial Environment Design"): the student's policy learns only from
  replayed levels, new ones are only scored (curriculum.plr.robust; off: PLR with every
  level in the update). The decision is per slot, not per batch: the proposal's per-slot
  `student_mask` (curriculum/base.py) is the agents' policy mask in `ppo.update`. The actor
  and critic are separate networks (agents/networks.py), so the policy gets no gradient from
  new levels; the critic still fits them, which keeps the values their scores use calibrated.
  (Adam's momentum still moves the policy a little on a step where no slot replays.)
- accel: ACCEL (Parker-Holder, Jiang, Dennis, Samvelyan, Foerster, Grefenstette, Rocktaeschel
  2022, "Evolving Curricula with Regret-Based Environment Design"): PLR plus edits. Every
  replayed level (drawn by the priority, so high regret) leaves a child, its latent moved by
  a Gaussian step of std curriculum.plr.edit_std (then clipped to the box). The child runs
  on its slot's next new-level draw, is scored like any new level and enters the buffer by
  its score. ACCEL edits the replayed batch and evaluates the children in the same
  iteration; here the children wait one outer step, so no slot runs twice.
- gacl_plr: the GACL teacher proposes the new levels (with grounding: a reference task with
  probability epsilon), PLR curates: each slot replays a buffer level with probability p. The
  teacher learns from the slots it wrote: replayed slots, like grounded ones, record the level
  that ran in the teacher's history and are left out of its policy loss (the teacher's
  `mask_grounded` switch is on). Student and antagonist follow robust PLR's mask, as in
  REPAIRED (PAIRED with robust PLR, from the robust PLR paper).

plr and accel share one compiled program (edits are a traced switch in the state). Everything
is pure and jittable with fixed shapes; the buffer lives in the curriculum state that
train.py's scan carries.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from gacl_jax import validation as v
from gacl_jax.curriculum import base, methods
from gacl_jax.curriculum import teacher as teacher_lib
from gacl_jax.curriculum.regret import AgentScores
from gacl_jax.jaxutil import masked_mean


@dataclasses.dataclass(frozen=True)
class PLRSettings:
    """The level buffer of plr, accel and gacl_plr (`curriculum.plr` of a Config).

    Defaults are robust PLR's MiniGrid settings where they have one: replay probability
    replay_prob p = 0.5, rank prioritisation with temperature beta = 0.3, staleness weight
    staleness rho = 0.3, score "pvl" (positive value loss; or "max_mc").
    capacity: buffer entries C. Robust PLR held 4000; 256 here because a level's expected wait
        between replays is C / (p S) outer steps, and with 4000 it outlasts a short run. A larger
        buffer suits the paper's size (S = 128, 5000 outer steps).
    min_fill: replays start once this share of the buffer is filled, so the first ones choose
        among many scored levels, not the first batch.
    robust: the student learns only from replayed levels (robust PLR); off: from every level.
    deduplicate: a level equal to a buffer entry (a reference task drawn twice, two decodes
        repaired into the same map) visits that entry instead of taking a second one (64-bit
        fingerprints, an [S, C] comparison per step).
    new_levels: "prior" (decoded N(0, I) latents) or "reference" (reference tasks; plr only).
    edit_std: accel's Gaussian edit step in latent space, small enough that a child is a near
        neighbour of its parent that is still a new level, as ACCEL's few-cell edits are.
    """

    capacity: int = 256
    replay_prob: float = 0.5
    min_fill: float = 0.5
    temperature: float = 0.3
    staleness: float = 0.3
    score: str = "pvl"
    robust: bool = True
    deduplicate: bool = True
    new_levels: str = "prior"
    edit_std: float = 0.1

    def __post_init__(self):
        v.positive("curriculum.plr.capacity", self.capacity, integer=True)
        for name in ("replay_prob", "min_fill", "staleness"):
            v.in_range(f"curriculum.plr.{name}", getattr(self, name), 0.0, 1.0)
        v.positive("curriculum.plr.temperature", self.temperature)
        v.one_of("curriculum.plr.score", self.score, ("pvl", "max_mc"))
        for name in ("robust", "deduplicate"):
            v.require(isinstance(getattr(self, name), bool), f"curriculum.plr.{name}",
                      f"must be a bool, got {getattr(self, name)!r}")
        v.one_of("curriculum.plr.new_levels", self.new_levels, ("prior", "reference"))
        v.positive("curriculum.plr.edit_std", self.edit_std)


# ---- levels and their fingerprints ------------------------------------------------------------


@struct.dataclass
class Levels:
    """A batch of levels, leading axis n: tasks (a task pytree [n]), latents float32 [n, L] (the
    latent a level was decoded from; a reference task's encoded mean), is_reference bool [n]."""

    tasks: Any
    latents: jax.Array
    is_reference: jax.Array


def _fmix32(h: jax.Array) -> jax.Array:
    """MurmurHash3's 32-bit finaliser (an invertible mix of every input bit), on uint32."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def _words(x: jax.Array, n: int) -> jax.Array:
    """A leaf [n, ...] as uint32 words [n, m], one per element, bit for bit."""
    x = x.reshape(n, -1)
    if x.dtype == jnp.bool_:
        x = x.astype(jnp.uint8)
    unsigned = {1: jnp.uint8, 2: jnp.uint16, 4: jnp.uint32}.get(x.dtype.itemsize)
    if unsigned is None:
        raise v.TaskError(f"fingerprint: task leaves must have 1-, 2- or 4-byte types, got {x.dtype}")
    return jax.lax.bitcast_convert_type(x, unsigned).astype(jnp.uint32)


def fingerprint(tasks: Any) -> jax.Array:
    """uint32 [n, 2]: a 64-bit hash of each task's every leaf (the buffer's duplicate check).

    Hand-written because JAX has no array hash: each word is salted by its position, mixed with
    `_fmix32` and summed, twice with independent salts. Equal tasks always agree; two different
    tasks collide with probability about 2^-64.
    """
    leaves = jax.tree.leaves(tasks)
    n = leaves[0].shape[0]
    words = jnp.concatenate([_words(x, n) for x in leaves], axis=1)
    position = jnp.arange(words.shape[1], dtype=jnp.uint32)
    hashes = [jnp.sum(_fmix32(words ^ _fmix32(position * jnp.uint32(0x9E3779B9) + jnp.uint32(salt))), axis=1)
              for salt in (0x243F6A88, 0x85A308D3)]
    return jnp.stack(hashes, axis=1)


# ---- the level buffer -------------------------------------------------------------------------


@struct.dataclass
class LevelBuffer:
    """C entries, unordered: levels [C], fingerprints uint32 [C, 2], scores float32 [C],
    max_returns float32 [C] (the best discounted return the student reached on the level),
    staleness int32 [C] (outer steps since the level last ran), filled bool [C]. An entry not
    filled holds placeholder values and is never drawn."""

    levels: Levels
    fingerprints: jax.Array
    scores: jax.Array
    max_returns: jax.Array
    staleness: jax.Array
    filled: jax.Array


def empty_buffer(example: Levels, capacity: int) -> LevelBuffer:
    """A buffer of `capacity` empty entries shaped like the level batch `example`."""
    v.positive("capacity", capacity, integer=True)
    levels = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape[1:], x.dtype), example)
    return LevelBuffer(levels=levels, fingerprints=jnp.zeros((capacity, 2), jnp.uint32),
                       scores=jnp.zeros(capacity, jnp.float32), max_returns=jnp.zeros(capacity, jnp.float32),
                       staleness=jnp.zeros(capacity, jnp.int32), filled=jnp.zeros(capacity, bool))


def replay_probabilities(buffer: LevelBuffer, temperature: float, staleness_coef: float) -> jax.Array:
    """float32 [C]: (1 - rho) * P_S + rho * P_C over the filled entries (zeros when none is).

    P_S(i) ~ (1 / rank_i) ** (1 / temperature), rank 1 for the highest score (ties: the lower
    index ranks first); P_C(i) ~ staleness_i, uniform over the filled entries when all are 0.
    """
    capacity = buffer.scores.shape[0]
    filled = buffer.filled
    order = jnp.argsort(-jnp.where(filled, buffer.scores, -jnp.inf), stable=True)
    rank = jnp.zeros(capacity, jnp.float32).at[order].set(jnp.arange(1, capacity + 1, dtype=jnp.float32))
    by_score = jax.nn.softmax(jnp.where(filled, -jnp.log(rank) / temperature, -jnp.inf))
    staleness = jnp.where(filled, buffer.staleness, 0).astype(jnp.float32)
    num_filled = jnp.sum(filled)
    by_staleness = jnp.where(staleness.sum() > 0, staleness / jnp.maximum(staleness.sum(), 1.0),
                             filled / jnp.maximum(num_filled, 1))
    probabilities = (1.0 - staleness_coef) * by_score + staleness_coef * by_staleness
    return jnp.where(num_filled > 0, probabilities, 0.0)


def resolve_visits(buffer: LevelBuffer, fingerprints: jax.Array, replay: jax.Array, index: jax.Array,
                   deduplicate: bool) -> tuple[jax.Array, jax.Array]:
    """Which buffer entry each slot's level is, given fingerprints uint32 [S, 2], replay bool
    [S] and the replayed entries index int32 [S].

    Returns (visit int32 [S]: the entry the slot ran, -1 for a level not in the buffer;
    candidate bool [S]: the slot's level may enter the buffer). With `deduplicate`, a new level
    equal to a filled entry visits that entry, and of equal new levels only the first slot's
    is a candidate; without, every new level is a candidate.
    """
    visit = jnp.where(replay, index, -1)
    if not deduplicate:
        return visit, ~replay
    same_entry = jnp.all(fingerprints[:, None] == buffer.fingerprints[None], axis=-1) & buffer.filled[None]
    visit = jnp.where(replay, index, jnp.where(same_entry.any(1), jnp.argmax(same_entry, 1), -1))
    new = visit < 0
    slots = jnp.arange(replay.shape[0])
    same_earlier_slot = (jnp.all(fingerprints[:, None] == fingerprints[None], axis=-1) & new[None]
                         & (slots[None] < slots[:, None]))
    return visit, new & ~same_earlier_slot.any(1)


def level_scores(score: str, buffer: LevelBuffer, visit: jax.Array, student: AgentScores
                 ) -> tuple[jax.Array, jax.Array]:
    """(scores [S], best_return [S]) of the slots' levels: best_return is the best discounted
    return the student has reached on the level (the window's best, or the entry's record where
    visit [S] names one); the score is "pvl" (positive value loss) or "max_mc" (best_return
    minus the critic's value of the first observation)."""
    best_return = jnp.where(visit >= 0, jnp.maximum(buffer.max_returns[visit], student.max_return),
                            student.max_return)
    if score == "pvl":
        return student.positive_value_loss, best_return
    return best_return - student.first_value, best_return


def record(buffer: LevelBuffer, levels: Levels, fingerprints: jax.Array, visit: jax.Array, candidate: jax.Array,
           scores: jax.Array, max_returns: jax.Array) -> tuple[LevelBuffer, jax.Array]:
    """The buffer after one outer step's S levels ran (all arguments [S], as `resolve_visits`
    gives them; scores and max_returns float32 [S]).

    Visited entries take the mean score of the slots that ran them (the latest score, as in
    PLR), their best return and staleness 0; every other entry ages by one. Then the C
    highest-scoring of (entries, candidates) stay: a candidate replaces the lowest-scoring
    entry when its score is higher (an empty entry always). Non-finite scores change nothing.
    Returns (buffer, inserted bool [S]).
    """
    capacity, num_slots = buffer.scores.shape[0], scores.shape[0]
    finite = jnp.isfinite(scores)
    entry = jnp.where((visit >= 0) & finite, visit, capacity)  # `capacity`: dropped by the scatters
    total = jnp.zeros(capacity, jnp.float32).at[entry].add(scores, mode="drop")
    count = jnp.zeros(capacity, jnp.float32).at[entry].add(1.0, mode="drop")
    visited = count > 0
    kept = LevelBuffer(levels=buffer.levels, fingerprints=buffer.fingerprints,
                       scores=jnp.where(visited, total / jnp.maximum(count, 1.0), buffer.scores),
                       max_returns=buffer.max_returns.at[entry].max(max_returns, mode="drop"),
                       staleness=jnp.where(visited, 0, buffer.staleness + 1), filled=buffer.filled)
    arrivals = LevelBuffer(levels=levels, fingerprints=fingerprints, scores=scores.astype(jnp.float32),
                           max_returns=max_returns.astype(jnp.float32), staleness=jnp.zeros(num_slots, jnp.int32),
                           filled=candidate & finite)
    pool = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), kept, arrivals)
    # top_k puts the lower index first among equal keys: on a tie the entry already there stays
    best, pick = jax.lax.top_k(jnp.where(pool.filled, pool.scores, -jnp.inf), capacity)
    new = jax.tree.map(lambda x: x[pick], pool)
    filled = best > -jnp.inf
    new = new.replace(filled=filled, staleness=jnp.where(filled, new.staleness, 0))
    inserted = jnp.zeros(num_slots, bool).at[jnp.where(pick >= capacity, pick - capacity, num_slots)].set(
        True, mode="drop")
    return new, inserted


# ---- the curriculum ---------------------------------------------------------------------------


@struct.dataclass
class PLRState:
    """buffer; children float32 [S, L] and has_child bool [S]: accel's edits of the latents
    each slot replayed last step; edits bool [] (accel, as data); teacher (gacl_plr's
    TeacherState, else None)."""

    buffer: LevelBuffer
    children: jax.Array
    has_child: jax.Array
    edits: jax.Array
    teacher: Any


@struct.dataclass
class PLRProposal(base.Proposal):
    """One outer step, S slots: grounded (a reference task runs) and student_mask (robust PLR:
    the replayed slots; else every slot) as base.Proposal; levels [S] (what runs), replay bool
    [S], index int32 [S] (the entry a replaying slot runs), child bool [S] (accel: the slot runs
    a child), decoded, decode_repaired, decode_replaced bool [S] (the slot ran a fresh decode,
    and how it went), teacher (gacl_plr's TeacherProposal, else None)."""

    levels: Levels
    replay: jax.Array
    index: jax.Array
    child: jax.Array
    decoded: jax.Array
    decode_repaired: jax.Array
    decode_replaced: jax.Array
    teacher: Any


class PLRCurriculum:
    """plr, accel or gacl_plr (the module docstring) over `reference` [N].

    reference_latents [N, L]: the encoded means of the reference tasks (zeros without a VAE).
    latent_bound: the box new latents and children are clipped to (curriculum.latent_bound).
    edits: accel's edits on (a traced switch in the state, so plr and accel share a program).
    decode(z [S, L], key) -> (tasks [S], stats {'repaired', 'replaced': bool [S]}): the frozen
    VAE decoder (None for plr over reference tasks only). teacher: gacl_plr's
    TeacherCurriculum (it proposes the new levels), else None.
    """

    def __init__(self, settings: PLRSettings, reference: Any, reference_latents: jax.Array, num_slots: int,
                 latent_bound: float, edits: bool = False, decode: Callable | None = None,
                 teacher: methods.TeacherCurriculum | None = None):
        v.require(decode is not None or (settings.new_levels == "reference" and not edits and teacher is None),
                  "method", f"{'gacl_plr' if teacher is not None else 'accel' if edits else 'plr'} with "
                  f"curriculum.plr.new_levels={settings.new_levels!r} needs the VAE decoder")
        v.require(not (edits and teacher is not None), "method", "accel's edits and gacl_plr's teacher do not combine")
        self.settings, self.latent_bound, self.edits = settings, latent_bound, edits
        self.reference, self.reference_latents = reference, reference_latents
        self.num_slots, self.decode, self.teacher = num_slots, decode, teacher
        self.num_reference = int(reference_latents.shape[0])
        self.min_fill = max(1, math.ceil(settings.min_fill * settings.capacity))
        self.needs_antagonist = teacher is not None

    def _reference_levels(self, index: jax.Array) -> Levels:
        return Levels(base.take(self.reference, index), self.reference_latents[index],
                      jnp.ones(index.shape, bool))

    def init(self, key):
        latent_dim = self.reference_latents.shape[1]
        teacher = None
        if self.teacher is not None:
            teacher = self.teacher.init(key)
            teacher = teacher.replace(switches=teacher.switches.replace(mask_grounded=jnp.asarray(True)))
        return PLRState(buffer=empty_buffer(self._reference_levels(jnp.zeros(1, jnp.int32)), self.settings.capacity),
                        children=jnp.zeros((self.num_slots, latent_dim), jnp.float32),
                        has_child=jnp.zeros(self.num_slots, bool), edits=jnp.asarray(self.edits),
                        teacher=teacher)

    def _new_levels(self, state: PLRState, key: jax.Array):
        """(levels [S], child, decoded, repaired, replaced bool [S], teacher proposal) of this
        step's new-level draws."""
        s = self.num_slots
        none = jnp.zeros(s, bool)
        if self.teacher is not None:
            tasks, tp = self.teacher.propose(state.teacher, key)
            return (Levels(tasks, tp.recorded_latent, tp.grounded), none, ~tp.grounded, tp.decode_repaired,
                    tp.decode_replaced, tp)
        k_ref, k_prior, k_dec = jax.random.split(key, 3)
        reference = self._reference_levels(teacher_lib.reference_indices(k_ref, s, self.num_reference))
        if self.decode is None:
            return reference, none, none, none, none, None
        child = state.has_child & state.edits
        prior = teacher_lib.bound_latent(self.latent_bound, jax.random.normal(k_prior, state.children.shape))
        z = jnp.where(child[:, None], state.children, prior)
        tasks, stats = self.decode(z, k_dec)
        decoded = jnp.ones(s, bool) if self.settings.new_levels == "prior" else child
        levels = teacher_lib.where_grounded(~decoded, reference, Levels(tasks, z, none))
        return levels, child, decoded, stats["repaired"] & decoded, stats["replaced"] & decoded, None

    def propose(self, state: PLRState, key):
        c = self.settings
        k_replay, k_index, k_new = jax.random.split(key, 3)
        buffer = state.buffer
        capacity = buffer.scores.shape[0]
        probabilities = replay_probabilities(buffer, c.temperature, c.staleness)
        replay = jax.random.bernoulli(k_replay, c.replay_prob, (self.num_slots,)) & (
            jnp.sum(buffer.filled) >= self.min_fill)
        index = jax.random.choice(k_index, capacity, (self.num_slots,),
                                  p=jnp.where(buffer.filled.any(), probabilities, 1.0 / capacity))
        new, child, decoded, repaired, replaced, tp = self._new_levels(state, k_new)
        levels = teacher_lib.where_grounded(replay, base.take(buffer.levels, index), new)
        student_mask = replay if c.robust else base.all_slots(self.num_slots)
        proposal = PLRProposal(grounded=levels.is_reference, student_mask=student_mask, levels=levels, replay=replay,
                               index=index, child=child & ~replay, decoded=decoded & ~replay,
                               decode_repaired=repaired & ~replay, decode_replaced=replaced & ~replay, teacher=tp)
        return levels.tasks, proposal

    def observe(self, state: PLRState, proposal: PLRProposal, results: base.Results, key):
        c = self.settings
        k_teacher, k_edit = jax.random.split(key)
        buffer = state.buffer
        fingerprints = fingerprint(proposal.levels.tasks)
        visit, candidate = resolve_visits(buffer, fingerprints, proposal.replay, proposal.index, c.deduplicate)
        scores, best_return = level_scores(c.score, buffer, visit, results.student)
        buffer, inserted = record(buffer, proposal.levels, fingerprints, visit, candidate, scores, best_return)

        edit = jax.random.normal(k_edit, state.children.shape) * c.edit_std
        children = teacher_lib.bound_latent(self.latent_bound, proposal.levels.latents + edit)
        state = state.replace(buffer=buffer, children=children, has_child=proposal.replay & state.edits)
        metrics = {}
        if self.teacher is not None:
            tp = proposal.teacher
            tp = tp.replace(grounded=tp.grounded | proposal.replay,
                            recorded_latent=jnp.where(proposal.replay[:, None], proposal.levels.latents,
                                                      tp.recorded_latent))
            teacher, metrics = self.teacher.observe(state.teacher, tp, results, k_teacher)
            state = state.replace(teacher=teacher)
        else:
            metrics["decode_repaired"] = masked_mean(proposal.decode_repaired.astype(jnp.float32), proposal.decoded)
            metrics["decode_replaced"] = masked_mean(proposal.decode_replaced.astype(jnp.float32), proposal.decoded)

        def share(x):
            return jnp.mean(x.astype(jnp.float32))

        metrics.update({
            "plr/replay_share": share(proposal.replay),
            "plr/child_share": share(proposal.child),
            "plr/inserted": jnp.sum(inserted).astype(jnp.float32),
            "plr/buffer_size": jnp.sum(buffer.filled).astype(jnp.float32),
            "plr/buffer_score": masked_mean(buffer.scores, buffer.filled),
            "plr/buffer_score_max": jnp.max(jnp.where(buffer.filled, buffer.scores, -jnp.inf)),
            "plr/buffer_staleness": masked_mean(buffer.staleness.astype(jnp.float32), buffer.filled),
            "plr/buffer_reference_share": masked_mean(buffer.levels.is_reference.astype(jnp.float32), buffer.filled),
        })
        return state, metrics


# ---- the methods ------------------------------------------------------------------------------


def _build(method: str, cfg, domain, vae_params, verbose: bool) -> PLRCurriculum:
    """plr, accel or gacl_plr for `cfg` over `domain`: the frozen task VAE's latent space (none
    for plr over reference tasks), gacl_plr's teacher proposing the new levels."""
    settings, num_slots, reference = cfg.curriculum.plr, cfg.num_envs, domain.reference
    common = dict(num_slots=num_slots, latent_bound=cfg.curriculum.latent_bound, edits=method == "accel")
    if method == "plr" and settings.new_levels == "reference":
        num_reference = jax.tree.leaves(reference)[0].shape[0]
        return PLRCurriculum(settings, reference, jnp.zeros((num_reference, cfg.vae.latent_dim)), **common)
    decode, latents = methods.task_vae(cfg, domain, vae_params, verbose)
    teacher = None
    if method == "gacl_plr":
        teacher = methods.TeacherCurriculum(cfg, "gacl", decode, reference, latents, num_slots, cfg.vae.latent_dim)
    return PLRCurriculum(settings, reference, latents, decode=decode, teacher=teacher, **common)


def _set_teacher_epsilon(state: PLRState, epsilon: jax.Array) -> PLRState:
    return state.replace(teacher=methods.set_epsilon(state.teacher, epsilon))


METHODS = (base.Method("plr", functools.partial(_build, "plr")),
           base.Method("accel", functools.partial(_build, "accel")),
           base.Method("gacl_plr", functools.partial(_build, "gacl_plr"), set_epsilon=_set_teacher_epsilon))

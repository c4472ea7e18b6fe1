"""Curricula behind one interface: where each outer step's tasks come from, and what is learnt.

A curriculum is three pure functions over its own state pytree (`init`, `propose`, `observe`),
so the training loop in train.py never branches on the method, and a new curriculum is one
class in one file:

    state = curriculum.init(key)
    tasks, proposal = curriculum.propose(state, key)        # tasks: a task pytree [S]
    ...  student (and antagonist) run on the tasks  ...
    state, metrics = curriculum.observe(state, proposal, results, key)

Methods (`Config.method`):
- gacl, gacl_no_grounding, gacl_no_task, gacl_no_performance, clutr: `TeacherCurriculum` — a PPO
  teacher acting in the task VAE's latent space with regret as reward; the ablations and CLUTR
  are settings of it (epsilon, teacher input, done flags), see curriculum/teacher.py.
- paired: the same teacher writing the task directly (a grid of obstacle logits, or a coarse
  heightmap), no VAE.
- base: reference tasks uniformly. manual: reference tasks sorted by difficulty, the pool
  growing in equal stages. dr: the deployment generator (an oracle: it samples the evaluation
  distribution).
- plr, accel, gacl_plr: a prioritised level buffer over the VAE's latent space (robust PLR,
  ACCEL's edits, GACL's teacher proposing the new levels), see curriculum/plr.py.
"""
from __future__ import annotations

import os
import pathlib
from typing import Any, Callable, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from gacl_jax.curriculum import teacher as teacher_lib
from gacl_jax.curriculum.regret import AgentScores


@struct.dataclass
class Results:
    """What the student and antagonist did on the proposed tasks (leading axis S = task slots).

    student, antagonist: AgentScores [S] (antagonist is the student's where there is none).
    student_return_norm: float32 [S], the student's mean episode return on the task, normalised
        to [0, 1] over the task's achievable range.
    """

    student: AgentScores
    antagonist: AgentScores
    student_return_norm: jax.Array


class Curriculum(Protocol):
    needs_antagonist: bool

    def init(self, key: jax.Array) -> Any: ...

    def propose(self, state: Any, key: jax.Array) -> tuple[Any, Any]: ...

    def observe(self, state: Any, proposal: Any, results: Results, key: jax.Array) -> tuple[Any, dict]: ...


def take(tasks: Any, index: jax.Array) -> Any:
    """Tasks at `index` ([S] ints) from a task batch."""
    return jax.tree.map(lambda x: x[index], tasks)


def _masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of x over mask (NaN where the mask is empty)."""
    count = jnp.sum(mask)
    return jnp.where(count > 0, jnp.sum(jnp.where(mask, x, 0.0)) / jnp.maximum(count, 1), jnp.nan)


def _no_observation(state, proposal, results, key):
    return state, {}


@struct.dataclass
class _Empty:
    pass


@struct.dataclass
class Grounding:
    """The proposal of a curriculum without a teacher: which slots run reference tasks."""

    grounded: jax.Array  # bool [S]


class BaseCurriculum:
    """Base RL: every slot draws a reference task uniformly at random."""

    needs_antagonist = False

    def __init__(self, reference: Any, num_slots: int):
        self.reference, self.num_slots = reference, num_slots
        self.num_reference = jax.tree.leaves(reference)[0].shape[0]

    def init(self, key):
        return _Empty()

    def propose(self, state, key):
        index = jax.random.randint(key, (self.num_slots,), 0, self.num_reference)
        return take(self.reference, index), Grounding(jnp.ones(self.num_slots, bool))

    observe = staticmethod(_no_observation)


class ManualCurriculum:
    """A hand-made curriculum: reference tasks sorted by difficulty; the pool the student draws
    from grows in `num_stages` equal stages over training (stage s of S uses the easiest s/S)."""

    needs_antagonist = False

    def __init__(self, reference: Any, difficulty: jax.Array, num_slots: int, num_outer_steps: int,
                 num_stages: int):
        order = jnp.argsort(difficulty)
        self.reference = take(reference, order)
        self.num_reference = int(order.shape[0])
        self.num_slots, self.num_outer_steps, self.num_stages = num_slots, num_outer_steps, num_stages

    def init(self, key):
        return {"step": jnp.int32(0)}

    def pool_size(self, step: jax.Array) -> jax.Array:
        stage = jnp.minimum(step * self.num_stages // self.num_outer_steps, self.num_stages - 1) + 1
        return jnp.maximum(1, (self.num_reference * stage) // self.num_stages)

    def propose(self, state, key):
        index = jax.random.randint(key, (self.num_slots,), 0, self.pool_size(state["step"]))
        return take(self.reference, index), Grounding(jnp.ones(self.num_slots, bool))

    def observe(self, state, proposal, results, key):
        return {"step": state["step"] + 1}, {"manual_pool": self.pool_size(state["step"]).astype(jnp.float32)}


class GeneratorCurriculum:
    """Domain randomisation over the deployment generator: an oracle (it samples the
    distribution that evaluation uses)."""

    needs_antagonist = False

    def __init__(self, sample_tasks: Callable[[jax.Array, int], Any], num_slots: int):
        self.sample_tasks, self.num_slots = sample_tasks, num_slots

    def init(self, key):
        return _Empty()

    def propose(self, state, key):
        return self.sample_tasks(key, self.num_slots), Grounding(jnp.zeros(self.num_slots, bool))

    observe = staticmethod(_no_observation)


@struct.dataclass
class TeacherProposal:
    proposal: teacher_lib.Proposal
    grounded: jax.Array          # bool [S]
    recorded_latent: jax.Array   # float32 [S, L], what the teacher's state records
    decode_repaired: jax.Array   # bool [S]
    decode_replaced: jax.Array   # bool [S]


class TeacherCurriculum:
    """A PPO teacher whose action is decoded into a task (GACL, its ablations, CLUTR, PAIRED).

    decode(action [S, A], key) -> (tasks [S], stats {'repaired', 'replaced': bool [S]}) turns the
    bounded action into valid tasks (the frozen VAE decoder, or PAIRED's direct writer);
    reference_latents [N, A] are the encoded means of the reference tasks, recorded in the
    teacher's state when a slot is grounded (PAIRED never grounds: zeros).
    """

    needs_antagonist = True

    def __init__(self, cfg, decode, reference: Any, reference_latents: jax.Array, num_slots: int,
                 action_dim: int, regret_fn):
        self.cfg, self.decode, self.reference = cfg, decode, reference
        self.reference_latents = reference_latents
        self.num_reference = int(reference_latents.shape[0])
        self.num_slots, self.action_dim, self.regret_fn = num_slots, action_dim, regret_fn

    def init(self, key):
        return teacher_lib.init_teacher(self.cfg, key, self.num_slots, action_dim=self.action_dim)

    def propose(self, state, key):
        k_prop, k_dec, k_ground, k_ref = jax.random.split(key, 4)
        proposal = teacher_lib.propose(self.cfg, state, k_prop)
        tasks, stats = self.decode(proposal.z, k_dec)
        grounded = teacher_lib.ground(k_ground, state.epsilon, self.num_slots)
        index = teacher_lib.reference_indices(k_ref, self.num_slots, self.num_reference)
        tasks = teacher_lib.where_grounded(grounded, take(self.reference, index), tasks)
        recorded = jnp.where(grounded[:, None], self.reference_latents[index], proposal.z)
        return tasks, TeacherProposal(proposal, grounded, recorded, stats["repaired"], stats["replaced"])

    def observe(self, state, tp: TeacherProposal, results: Results, key):
        k_obs, k_upd = jax.random.split(key)
        regret = self.regret_fn(results.student, results.antagonist)
        state = teacher_lib.observe(self.cfg, state, tp.proposal, regret, tp.recorded_latent,
                                    results.student_return_norm, tp.grounded, k_obs)
        state, metrics = teacher_lib.maybe_update(self.cfg, state, k_upd)
        metrics.update(teacher_lib.policy_summary(self.cfg, state))
        ret_teacher = _masked_mean(results.student_return_norm, ~tp.grounded)
        ret_ground = _masked_mean(results.student_return_norm, tp.grounded)
        state = state.replace(epsilon=teacher_lib.adapt_epsilon(self.cfg, state.epsilon, ret_ground, ret_teacher))
        metrics = {f"teacher/{k}": v for k, v in metrics.items()}
        metrics.update({
            "regret": jnp.mean(regret),
            "epsilon": state.epsilon,
            "decode_repaired": jnp.mean(tp.decode_repaired.astype(jnp.float32)),
            "decode_replaced": jnp.mean(tp.decode_replaced.astype(jnp.float32)),
            "student_return_norm_teacher": ret_teacher,
            "student_return_norm_grounded": ret_ground,
        })
        return state, metrics


VAE_SEED = 4242  # key of the VAE pretraining when make_train trains one


def vae_cache_dir() -> pathlib.Path:
    """Where make_train keeps the VAEs it pretrains ($GACL_JAX_VAE_CACHE, else ~/.cache/gacl_jax/vae);
    a VAE is reused only for the same env, VAE config, reference set and key."""
    return pathlib.Path(os.environ.get("GACL_JAX_VAE_CACHE", pathlib.Path.home() / ".cache" / "gacl_jax" / "vae"))


def task_vae(cfg, domain, vae_params=None, verbose: bool = False) -> tuple[Callable, jax.Array]:
    """(decode(z [S, L], key) -> (tasks [S], stats), reference latents [N, L] (encoded means))
    of the frozen task VAE `vae_params` over `domain`'s codec, pretrained here on its reference
    set when None."""
    from gacl_jax.tasks import vae

    vc, codec, reference = vae.training_config(cfg), domain.codec, domain.reference
    if vae_params is not None:
        check_vae_params(vc, codec, vae_params)
    if vae_params is None:
        vae_params = vae.pretrained_vae(vc, codec, reference, jax.random.PRNGKey(VAE_SEED),
                                        cache_dir=vae_cache_dir(), verbose=verbose)
    latents, _ = vae.encode(vc, codec, vae_params, reference)

    def decode(z, key):
        return vae.decode(vc, codec, vae_params, z, reference=reference, key=key)

    return decode, latents


def check_vae_params(vc, codec, vae_params) -> None:
    """ConfigError naming `vae.latent_dim` (or `vae.widths` for another architecture) unless
    `vae_params` have the shapes that `vc` builds over `codec`; checked before anything compiles."""
    from gacl_jax import validation as v
    from gacl_jax.tasks import vae

    want = jax.eval_shape(lambda: vae.init_params(vc, codec, jax.random.key(0)))
    try:  # the decoder's first dense layer reads the latent
        latent = jnp.shape(vae_params["params"]["decoder"]["Dense_0"]["kernel"])[0]
    except (KeyError, TypeError, IndexError):
        latent = None
    v.require(latent == vc.latent_dim, "vae.latent_dim",
              f"the given vae_params decode latents of size {latent}, the config has latent_dim={vc.latent_dim}")
    same = jax.tree.structure(want) == jax.tree.structure(vae_params) and all(
        a.shape == jnp.shape(b) for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(vae_params)))
    v.require(same, "vae.widths", "the given vae_params have another architecture than cfg.vae (widths / hidden)")


def make_curriculum(cfg, domain, vae_params=None, verbose: bool = False) -> Curriculum:
    """The curriculum of `cfg.method` over `domain` (see the module docstring)."""
    from gacl_jax.curriculum import plr, regret

    num_slots, reference = cfg.num_envs, domain.reference
    if cfg.method == "base":
        return BaseCurriculum(reference, num_slots)
    if cfg.method == "manual":
        return ManualCurriculum(reference, domain.difficulty(reference), num_slots, cfg.num_outer_steps,
                                cfg.manual_stages)
    if cfg.method == "dr":
        return GeneratorCurriculum(domain.env.sample_target_tasks, num_slots)
    regret_fn = regret.get(cfg.curriculum.regret)
    if cfg.method == "paired":
        action_dim, decode = domain.direct_writer()
        return TeacherCurriculum(cfg, decode, reference, jnp.zeros((1, action_dim)), num_slots, action_dim, regret_fn)
    if cfg.method in plr.METHODS:
        latent_space = task_vae(cfg, domain, vae_params, verbose) if plr.needs_vae(cfg) else None
        return plr.make_plr_curriculum(cfg, reference, num_slots, latent_space, regret_fn)
    decode, latents = task_vae(cfg, domain, vae_params, verbose)
    return TeacherCurriculum(cfg, decode, reference, latents, num_slots, cfg.vae.latent_dim, regret_fn)

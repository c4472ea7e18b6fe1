"""The curricula without a level buffer: base, manual, dr and the teacher methods.

Methods (`Config.method`; curriculum/base.py says what a curriculum provides, registry.py
names them all):
- gacl, gacl_no_grounding, gacl_no_task, gacl_no_performance, clutr: `TeacherCurriculum`, a PPO
  teacher acting in the task VAE's latent space with regret as reward; the ablations and CLUTR
  are settings of it (epsilon, teacher input, done flags), see curriculum/teacher.py.
- paired: the same teacher writing the task directly (a grid of obstacle logits, or a coarse
  heightmap), no VAE.
- base: reference tasks uniformly. manual: reference tasks sorted by difficulty, the pool
  growing in equal stages (`Config.manual_stages`). dr: the deployment generator (an oracle: it
  samples the evaluation distribution).
plr, accel and gacl_plr are in curriculum/plr.py.
"""
from __future__ import annotations

import functools
import os
import pathlib
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from gacl_jax.curriculum import base
from gacl_jax.curriculum import regret as regret_lib
from gacl_jax.curriculum import teacher as teacher_lib
from gacl_jax.jaxutil import masked_mean


def _no_observation(state, proposal, results, key):
    return state, {}


@struct.dataclass
class _Empty:
    pass


def _reference_proposal(num_slots: int) -> base.Proposal:
    """Every slot grounded (a reference task) and learnt from."""
    return base.Proposal(grounded=jnp.ones(num_slots, bool), student_mask=base.all_slots(num_slots))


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
        return base.take(self.reference, index), _reference_proposal(self.num_slots)

    observe = staticmethod(_no_observation)


class ManualCurriculum:
    """A hand-made curriculum: reference tasks sorted by difficulty; the pool the student draws
    from grows in `num_stages` equal stages over training (stage s of S uses the easiest s/S)."""

    needs_antagonist = False

    def __init__(self, reference: Any, difficulty: jax.Array, num_slots: int, num_outer_steps: int,
                 num_stages: int):
        order = jnp.argsort(difficulty)
        self.reference = base.take(reference, order)
        self.num_reference = int(order.shape[0])
        self.num_slots, self.num_outer_steps, self.num_stages = num_slots, num_outer_steps, num_stages

    def init(self, key):
        return {"step": jnp.int32(0)}

    def pool_size(self, step: jax.Array) -> jax.Array:
        stage = jnp.minimum(step * self.num_stages // self.num_outer_steps, self.num_stages - 1) + 1
        return jnp.maximum(1, (self.num_reference * stage) // self.num_stages)

    def propose(self, state, key):
        index = jax.random.randint(key, (self.num_slots,), 0, self.pool_size(state["step"]))
        return base.take(self.reference, index), _reference_proposal(self.num_slots)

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
        proposal = base.Proposal(grounded=jnp.zeros(self.num_slots, bool), student_mask=base.all_slots(self.num_slots))
        return self.sample_tasks(key, self.num_slots), proposal

    observe = staticmethod(_no_observation)


@struct.dataclass
class TeacherProposal(base.Proposal):
    """grounded, student_mask (every slot) as base.Proposal; proposal (the teacher's step),
    recorded_latent float32 [S, L] (what the teacher's state records), decode_repaired,
    decode_replaced bool [S]."""

    proposal: teacher_lib.Proposal
    recorded_latent: jax.Array
    decode_repaired: jax.Array
    decode_replaced: jax.Array


class TeacherCurriculum:
    """A PPO teacher whose action is decoded into a task (GACL, its ablations, CLUTR, PAIRED).

    method: which teacher (teacher.TEACHER_METHODS: its switches and whether it grounds; gacl_plr
    runs gacl's). decode(action [S, A], key) -> (tasks [S], stats {'repaired', 'replaced': bool
    [S]}) turns the bounded action into valid tasks (the frozen VAE decoder, or PAIRED's direct
    writer); reference_latents [N, A] are the encoded means of the reference tasks, recorded in
    the teacher's state when a slot is grounded (PAIRED never grounds: zeros). The teacher's
    reward is the regret of cfg.curriculum.regret.
    """

    needs_antagonist = True

    def __init__(self, cfg, method: str, decode, reference: Any, reference_latents: jax.Array, num_slots: int,
                 action_dim: int):
        self.cfg, self.method, self.decode, self.reference = cfg, method, decode, reference
        self.reference_latents = reference_latents
        self.num_reference = int(reference_latents.shape[0])
        self.num_slots, self.action_dim = num_slots, action_dim
        self.regret_fn = regret_lib.get(cfg.curriculum.regret)

    def init(self, key):
        return teacher_lib.init_teacher(self.cfg.teacher, self.cfg.curriculum, key, self.num_slots, self.action_dim,
                                        self.method)

    def propose(self, state, key):
        k_prop, k_dec, k_ground, k_ref = jax.random.split(key, 4)
        proposal = teacher_lib.propose(self.cfg.teacher, self.cfg.curriculum, state, k_prop)
        tasks, stats = self.decode(proposal.z, k_dec)
        grounded = teacher_lib.ground(k_ground, state.epsilon, self.num_slots)
        index = teacher_lib.reference_indices(k_ref, self.num_slots, self.num_reference)
        tasks = teacher_lib.where_grounded(grounded, base.take(self.reference, index), tasks)
        recorded = jnp.where(grounded[:, None], self.reference_latents[index], proposal.z)
        return tasks, TeacherProposal(grounded=grounded, student_mask=base.all_slots(self.num_slots),
                                      proposal=proposal, recorded_latent=recorded,
                                      decode_repaired=stats["repaired"], decode_replaced=stats["replaced"])

    def observe(self, state, tp: TeacherProposal, results: base.Results, key):
        k_obs, k_upd = jax.random.split(key)
        regret = self.regret_fn(results.student, results.antagonist)
        state = teacher_lib.observe(state, tp.proposal, regret, tp.recorded_latent,
                                    results.student_return_norm, tp.grounded, k_obs)
        state, metrics = teacher_lib.maybe_update(self.cfg.teacher, self.cfg.curriculum, state, k_upd)
        metrics.update(teacher_lib.policy_summary(self.cfg.teacher, self.cfg.curriculum, state))
        ret_teacher = masked_mean(results.student_return_norm, ~tp.grounded)
        ret_ground = masked_mean(results.student_return_norm, tp.grounded)
        state = state.replace(epsilon=teacher_lib.adapt_epsilon(self.cfg.curriculum, state.epsilon, ret_ground,
                                                                ret_teacher))
        # metrics["nonfinite"] (ppo.update's) becomes base.NONFINITE_METRIC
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


def set_epsilon(state: teacher_lib.TeacherState, epsilon: jax.Array) -> teacher_lib.TeacherState:
    """A teacher's state with grounding probability `epsilon` (float32 [])."""
    return state.replace(epsilon=epsilon)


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


# ---- the methods ------------------------------------------------------------------------------


def _build_base(cfg, domain, vae_params, verbose):
    return BaseCurriculum(domain.reference, cfg.num_envs)


def _build_manual(cfg, domain, vae_params, verbose):
    return ManualCurriculum(domain.reference, domain.difficulty(domain.reference), cfg.num_envs, cfg.num_outer_steps,
                            cfg.manual_stages)


def _build_dr(cfg, domain, vae_params, verbose):
    return GeneratorCurriculum(domain.env.sample_target_tasks, cfg.num_envs)


def _build_teacher(method: str, cfg, domain, vae_params, verbose):
    """A teacher method in the task VAE's latent space (paired: writing tasks directly)."""
    if method == "paired":
        action_dim, decode = domain.direct_writer()
        latents = jnp.zeros((1, action_dim))
    else:
        decode, latents = task_vae(cfg, domain, vae_params, verbose)
        action_dim = cfg.vae.latent_dim
    return TeacherCurriculum(cfg, method, decode, domain.reference, latents, cfg.num_envs, action_dim)


METHODS = (
    *(base.Method(name, functools.partial(_build_teacher, name), set_epsilon=set_epsilon if grounds else None)
      for name, grounds in teacher_lib.TEACHER_GROUNDS.items()),
    base.Method("base", _build_base),
    base.Method("manual", _build_manual),
    base.Method("dr", _build_dr),
)

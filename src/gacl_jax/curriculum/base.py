"""What a curriculum is: the protocol train.py drives, what it hands back, and how a method is named.

A curriculum is three pure functions over its own state pytree, so the training loop never
branches on the method:

    state = curriculum.init(key)
    tasks, proposal = curriculum.propose(state, key)   # tasks: a task pytree [S]; proposal: a Proposal
    ...  student (and antagonist) run on the tasks  ...
    state, metrics = curriculum.observe(state, proposal, results, key)

A method is a name and a `Method`: how to build its curriculum from a `Config` and a domain, and
(for methods that ground) how a sweep sets the grounding probability. curriculum/registry.py
maps names to Methods; `Config.method` must be one of them. Adding a method is one file with
its curriculum, its settings (a frozen dataclass, if it has any) and its `Method`, plus its
entry in the registry (or `registry.register` from the caller's own code).

What train.py relies on, beyond the three functions:
- `needs_antagonist`: whether an antagonist agent trains beside the student (its scores then
  come in `Results.antagonist`; without one they are the student's).
- the proposal is a `Proposal` (a subclass with the method's own fields): `grounded` feeds the
  difficulty metrics split by origin, `student_mask` is the student's (and antagonist's)
  policy mask in `ppo.update`.
- observe's metrics are float32 scalars, logged under their names. A curriculum that trains a
  network of its own reports under NONFINITE_METRIC whether any of its losses, gradients or
  parameters went NaN or inf (1.0) this step; train.py folds it into the run's `nonfinite`.
And of the env: `env.return_range(task) -> (low, high)`, the task's achievable return range,
which `Results.student_return_norm` is normalised over.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from gacl_jax.curriculum.regret import AgentScores

NONFINITE_METRIC = "teacher/nonfinite"


@struct.dataclass
class Results:
    """What the student and antagonist did on the proposed tasks (leading axis S = task slots).

    student, antagonist: AgentScores [S] (antagonist is the student's where there is none).
    student_return_norm: float32 [S], the student's mean episode return on the task, normalised
        to [0, 1] over the task's achievable range (`env.return_range`).
    """

    student: AgentScores
    antagonist: AgentScores
    student_return_norm: jax.Array


@struct.dataclass
class Proposal:
    """The part of every proposal that train.py reads (methods subclass it with their own fields).

    grounded: bool [S], the slot runs a reference task.
    student_mask: bool [S], the slots whose transitions the agents' policies learn from (all
        but robust PLR's new levels; their critics learn from every slot).
    """

    grounded: jax.Array
    student_mask: jax.Array


class Curriculum(Protocol):
    """The interface train.py drives (see the module docstring)."""

    needs_antagonist: bool

    def init(self, key: jax.Array) -> Any: ...

    def propose(self, state: Any, key: jax.Array) -> tuple[Any, Proposal]: ...

    def observe(self, state: Any, proposal: Proposal, results: Results, key: jax.Array) -> tuple[Any, dict]: ...


@dataclasses.dataclass(frozen=True)
class Method:
    """A curriculum method as the registry knows it.

    name: `Config.method`'s value.
    build(cfg, domain, vae_params, verbose) -> Curriculum: the method's curriculum for a Config
        over a `domains.Domain` (vae_params: a trained task VAE or None, for methods that use
        one; verbose: print the VAE's pretraining).
    set_epsilon(state, epsilon float32 []) -> state: the curriculum state with its grounding
        probability replaced (a sweep over `curriculum.epsilon`); None for methods that never
        ground.
    """

    name: str
    build: Callable[..., Curriculum]
    set_epsilon: Callable[[Any, jax.Array], Any] | None = None

    @property
    def grounds(self) -> bool:
        return self.set_epsilon is not None


def take(tasks: Any, index: jax.Array) -> Any:
    """Tasks at `index` ([S] ints) from a task batch."""
    return jax.tree.map(lambda x: x[index], tasks)


def all_slots(num_slots: int) -> jax.Array:
    """bool [S], every slot: the student mask of a method that learns from every task."""
    return jnp.ones(num_slots, bool)

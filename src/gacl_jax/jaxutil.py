"""Two JAX idioms the library uses in several places, written once.

`masked_mean`: a mean over the entries a mask selects, with a stated value where it selects none
(a metric over no slot is NaN, a loss term over no sample 0).

`at_most_once`: run a function only when a traced predicate holds, without `lax.cond`. Under
`vmap` (seeds, sweeps) a cond whose predicate is batched becomes a select that computes both
branches every time; a `while_loop` whose body clears the predicate runs the body once when some
batch member needs it and not at all otherwise.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp


def masked_mean(x: jax.Array, mask: jax.Array, axis: int | None = None, empty: Any = jnp.nan) -> jax.Array:
    """The mean of x over the entries where mask is true (a bool or {0, 1} mask of x's shape),
    reduced over `axis` (all axes for None); `empty` (a scalar, or an array of the result's
    shape) where the mask selects nothing."""
    count = jnp.sum(mask, axis=axis)
    total = jnp.sum(jnp.where(mask, x, 0.0), axis=axis)
    return jnp.where(count > 0, total / jnp.maximum(count, 1), empty)


def at_most_once(needed: jax.Array, fn: Callable[[Any], Any], x: Any) -> Any:
    """fn(x) where the bool [] `needed` is true, else x itself (fn maps x to a pytree of the same
    structure, shapes and dtypes), as a while loop that runs at most once (the module docstring).

    fn reads x through the loop's carry, so its work depends on the loop and XLA's loop-invariant
    code motion cannot hoist it out to run on every call."""

    def body(carry):
        return jnp.bool_(False), fn(carry[1])

    return jax.lax.while_loop(lambda carry: carry[0], body, (needed, x))[1]

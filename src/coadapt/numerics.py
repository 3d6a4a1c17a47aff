"""Sums whose bits do not depend on the batch around them.

XLA's CPU ``reduce`` vectorises over the axes it keeps, so one seed's sum can round
differently in a batch of 5 seeds and in a batch of 10. :func:`fixed_order_sum` adds in an
order set by the summed axis alone: a training run's numbers then do not depend on how its
seeds are sharded (docs/configuration.md; tests/learn/test_trainer.py).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax


def fixed_order_sum(x: jax.Array, axis: int = 0) -> jax.Array:
    """``x.sum(axis)`` as a pairwise tree of elementwise adds (element ``k`` plus element
    ``k + n // 2``, repeated; an odd one out is carried to the next level), which XLA neither
    reorders nor vectorises across the kept axes. Like ``jnp.sum``, it counts booleans in
    int32, widens small integers to int32 and accumulates low-precision floats in float32."""
    x = jnp.moveaxis(jnp.asarray(x), axis, 0)
    out_dtype = jax.eval_shape(jnp.sum, jax.ShapeDtypeStruct((0,), x.dtype)).dtype
    acc_dtype = jnp.float32 if jnp.issubdtype(out_dtype, jnp.floating) else out_dtype
    x = x.astype(jnp.promote_types(acc_dtype, out_dtype))
    if x.shape[0] == 0:
        return jnp.zeros(x.shape[1:], out_dtype)
    while x.shape[0] > 1:
        half = x.shape[0] // 2
        paired = x[:half] + x[half : 2 * half]
        x = jnp.concatenate([paired, x[2 * half :]]) if x.shape[0] % 2 else paired
    return x[0].astype(out_dtype)


def fixed_order_mean(x: jax.Array, axis: int = 0) -> jax.Array:
    """``x.mean(axis)`` by :func:`fixed_order_sum`."""
    return fixed_order_sum(x, axis) / jnp.asarray(x).shape[axis]


def clip_by_global_norm(max_norm: float) -> optax.GradientTransformation:
    """``optax.clip_by_global_norm`` with the norm summed by :func:`fixed_order_sum` (real
    parameters only, as the trainer's are)."""

    def update(updates: Any, state: optax.EmptyState, params: Any = None) -> tuple:
        del params
        leaves = jax.tree_util.tree_leaves(updates)
        if not leaves:
            return updates, state
        squares = [fixed_order_sum(jnp.ravel(u * u)) for u in leaves]
        squared = fixed_order_sum(jnp.stack(squares))
        within = jnp.sqrt(squared) < max_norm
        # As optax does: the branch that is not taken never divides by a zero norm, nor
        # differentiates the square root at zero.
        divisor = jnp.sqrt(jnp.where(within, 1.0, squared))
        clipped = jax.tree_util.tree_map(
            lambda u: jax.lax.select(within, u, (u / divisor.astype(u.dtype)) * max_norm), updates
        )
        return clipped, state

    return optax.GradientTransformation(lambda params: optax.EmptyState(), update)

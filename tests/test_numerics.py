"""Fixed-order sums: the same bits whatever batch surrounds them (coadapt.numerics)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from coadapt.numerics import clip_by_global_norm, fixed_order_mean, fixed_order_sum


@pytest.mark.parametrize("n", [0, 1, 2, 5, 32, 33, 400])
def test_fixed_order_sum_is_the_sum(n: int) -> None:
    x = np.random.default_rng(n).normal(size=(3, n, 4)).astype(np.float32)
    np.testing.assert_allclose(fixed_order_sum(x, axis=1), x.sum(axis=1), rtol=1e-5, atol=1e-5)
    if n:
        np.testing.assert_allclose(fixed_order_mean(x, axis=-2), x.mean(axis=1), rtol=1e-5)


def test_the_order_is_pairwise_from_the_halves() -> None:
    """Element k is added to element k + n // 2: in float32, (1e8 + -1e8) + (1 + 1) is 2,
    where adding left to right loses the first one (1e8 + 1 rounds back to 1e8) and gives 1."""
    x = jnp.array([1e8, 1.0, -1e8, 1.0], jnp.float32)
    assert float(fixed_order_sum(x)) == 2.0


def test_a_seed_sums_to_the_same_bits_in_any_batch_of_seeds() -> None:
    """The bias gradient's shape in the trainer: seeds x agents x batch x features."""
    x = np.random.default_rng(0).normal(size=(10, 4, 32, 5)).astype(np.float32) * 10
    total = jax.jit(jax.vmap(lambda v: fixed_order_sum(v, axis=1)))
    every = np.asarray(total(x))
    for n in (1, 2, 3, 5):
        np.testing.assert_array_equal(np.asarray(total(x[:n])), every[:n])


def test_clipping_by_the_global_norm_matches_optax() -> None:
    grads = {"a": jnp.arange(6.0).reshape(2, 3), "b": jnp.array([3.0, -4.0])}
    for max_norm in (1.0, 100.0):
        ours, _ = clip_by_global_norm(max_norm).update(grads, optax.EmptyState())
        theirs, _ = optax.clip_by_global_norm(max_norm).update(grads, optax.EmptyState())
        leaves = zip(
            jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(theirs), strict=True
        )
        for a, b in leaves:
            np.testing.assert_allclose(a, b, rtol=1e-6)
    norm = np.sqrt(sum(float((v**2).sum()) for v in grads.values()))
    clipped, _ = clip_by_global_norm(1.0).update(grads, optax.EmptyState())
    assert np.sqrt(sum(float((v**2).sum()) for v in clipped.values())) == pytest.approx(1.0)
    assert norm > 1.0


def test_clipping_leaves_zero_and_small_gradients_exactly_as_they_are() -> None:
    """Under the limit the updates pass through bit for bit; all-zero gradients too, without
    a 0/0 in the branch that is not taken (it would be a NaN under jax_debug_nans)."""
    small = {"w": jnp.array([0.3, -0.4], jnp.float32)}
    zeros = {"w": jnp.zeros(3, jnp.float32)}
    clip = clip_by_global_norm(1.0)
    for grads in (small, zeros):
        out, _ = jax.jit(clip.update)(grads, optax.EmptyState())
        np.testing.assert_array_equal(out["w"], grads["w"])
    grad_of_norm = jax.grad(lambda g: clip.update({"w": g}, optax.EmptyState())[0]["w"].sum())
    assert np.isfinite(np.asarray(grad_of_norm(zeros["w"]))).all()

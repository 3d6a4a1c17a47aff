"""Agent Q-networks: one MLP per agent (the paper's), or one shared MLP with an agent one-hot."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from coadapt.numerics import fixed_order_sum


@jax.custom_vjp
def dense(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> jax.Array:
    """``x @ kernel + bias`` over any leading axes: ``nn.Dense``'s arithmetic, with a
    backward pass laid out for XLA's CPU dot (see ``_dense_bwd``)."""
    return x @ kernel + bias


def _dense_fwd(x: jax.Array, kernel: jax.Array, bias: jax.Array) -> tuple:
    return x @ kernel + bias, (x, kernel)


def _dense_bwd(residuals: tuple, g: jax.Array) -> tuple:
    x, kernel = residuals
    rows = x.reshape(-1, x.shape[-1])
    g_rows = g.reshape(-1, g.shape[-1])
    # The kernel's gradient contracts the batch: with the inputs materialised feature-major
    # (the barrier keeps XLA from folding the transpose back into the dot), XLA's CPU dot
    # runs this contraction about 2.7x faster for the trainer's 40 networks x 32 x 128 x 128
    # (benchmarks/profile_episode.py; README, "Performance").
    rows_t = jax.lax.optimization_barrier(rows.T)
    # The bias's gradient sums the batch in a fixed order: XLA's reduce would round it
    # differently for different numbers of seeds (coadapt.numerics).
    return g @ kernel.T, rows_t @ g_rows, fixed_order_sum(g_rows, axis=0)


dense.defvjp(_dense_fwd, _dense_bwd)


class Dense(nn.Module):
    """``nn.Dense`` (the same parameters, names and initialisation) computed by :func:`dense`."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features), jnp.float32
        )
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        return dense(x, kernel, bias)


class QNetwork(nn.Module):
    """MLP ``obs -> Q(obs, .)``: ``len(hidden)`` ReLU layers, then a linear head.

    The paper (section "Models and Hyperparameters"): two hidden layers of 128 ReLU units.
    """

    hidden: Sequence[int]
    n_actions: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        # Every hidden width gets its own layer; tests check the built parameter shapes.
        for i, width in enumerate(self.hidden):
            x = nn.relu(Dense(width, name=f"hidden_{i}")(x))
        return Dense(self.n_actions, name="head")(x)


class AgentNetworks:
    """All agents' Q-networks as one stacked parameter tree (leading axis: agent).

    ``apply(params, obs)`` maps a shared observation ``(..., obs_dim)`` to ``(..., n, A)``.
    """

    def __init__(
        self, n_agents: int, obs_dim: int, n_actions: int, hidden: Sequence[int], share: bool
    ):
        self.n_agents = n_agents
        self.obs_dim = obs_dim
        self.n_actions = n_actions
        self.share = share
        self.net = QNetwork(hidden=tuple(hidden), n_actions=n_actions)
        self.in_dim = obs_dim + (n_agents if share else 0)

    def init(self, key: jax.Array) -> Any:
        dummy = jnp.zeros((self.in_dim,), jnp.float32)
        if self.share:
            return self.net.init(key, dummy)
        return jax.vmap(lambda k: self.net.init(k, dummy))(jax.random.split(key, self.n_agents))

    def apply(self, params: Any, obs: jax.Array) -> Any:
        if self.share:
            ids = jnp.eye(self.n_agents, dtype=obs.dtype)
            tiled = jnp.broadcast_to(
                obs[..., None, :], (*obs.shape[:-1], self.n_agents, obs.shape[-1])
            )
            ids = jnp.broadcast_to(ids, (*obs.shape[:-1], self.n_agents, self.n_agents))
            return self.net.apply(params, jnp.concatenate([tiled, ids], axis=-1))
        q: Any = jax.vmap(self.net.apply, in_axes=(0, None))(params, obs)  # (n, ..., A)
        return jnp.moveaxis(q, 0, -2)

    def epsilon_greedy(self, params: Any, eps: jax.Array | float) -> Any:
        """A :data:`coadapt.env.rollout.Policy`: each agent acts greedily on its Q, or with
        probability ``eps`` uniformly at random (``eps = 0``: the greedy test, evaluation)."""

        def act(keys: jax.Array, obs: jax.Array, state: Any) -> jax.Array:
            k_explore, k_random = keys[0], keys[1]
            greedy = jnp.argmax(self.apply(params, obs), axis=-1)
            random_action = jax.random.randint(k_random, (self.n_agents,), 0, self.n_actions)
            explore = jax.random.uniform(k_explore, (self.n_agents,)) < eps
            return jnp.where(explore, random_action, greedy).astype(jnp.int32)

        return act

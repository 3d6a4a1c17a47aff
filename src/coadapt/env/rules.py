"""The grid world's rules, once: effective actions, pushes, moves, consumption and penalty.

Every function is pure, jit- and vmap-safe, and has no Python control flow on traced values.
The training loop, the PettingZoo/Gymnasium wrappers, the renderer and the exact solver all go
through :func:`resolve_moves` and :func:`consume_and_reward` (via :func:`coadapt.env.core.step`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

UP, DOWN, LEFT, RIGHT, IDLE = 0, 1, 2, 3, 4
N_ACTIONS = 5
ACTION_NAMES = ("up", "down", "left", "right", "idle")
#: Row/column offsets per action; rows are numbered from the top, so up lowers the row.
#: A NumPy constant: a JAX array here would run (and compile) an op at import, so that even a
#: command refused before any work wrote a compile-cache entry.
DELTAS = np.array([[-1, 0], [1, 0], [0, -1], [0, 1], [0, 0]], dtype=np.int32)

# Malfunction kinds, as data so that changing them never recompiles.
HEALTHY, IMMOBILE, ONE_WAY, ERRATIC = 0, 1, 2, 3
MALFUNCTION_NAMES = ("none", "immobile", "one-way", "erratic")


def effective_actions(
    key: jax.Array,
    actions: jax.Array,
    kind: jax.Array,
    direction: jax.Array,
    prob: jax.Array,
) -> jax.Array:
    """Override chosen actions by each agent's malfunction (docs/environment.md, rule 1, "Effective action").

    ``immobile``: always idle. ``one-way``: any move but ``direction`` becomes idle.
    ``erratic``: with probability ``prob`` a uniformly random action replaces the choice.
    """
    n = actions.shape[0]
    k_flip, k_act = jax.random.split(key)
    flip = jax.random.uniform(k_flip, (n,)) < prob
    random_action = jax.random.randint(k_act, (n,), 0, N_ACTIONS)
    erratic = jnp.where(flip, random_action, actions)
    one_way = jnp.where(actions == direction, actions, IDLE)
    out = jnp.where(kind == IMMOBILE, IDLE, actions)
    out = jnp.where(kind == ONE_WAY, one_way, out)
    out = jnp.where(kind == ERRATIC, erratic, out)
    return out.astype(jnp.int32)


def _same_cell(a: jax.Array, b: jax.Array) -> jax.Array:
    """``[i, j]``: cell ``a[i]`` equals cell ``b[j]``."""
    return jnp.all(a[:, None, :] == b[None, :, :], axis=-1)


def resolve_moves(positions: jax.Array, actions: jax.Array, height: int, width: int) -> jax.Array:
    """New positions after one step of moves and pushes (docs/environment.md, rules 2 and 3, "Push" and "Moves").

    ``actions`` are effective actions. An agent moving toward an adjacent idle agent pushes it
    one cell on (the pusher stays); two pushers of one agent cancel. Moves off the grid, moves
    or pushes that share a target cell, and swaps all fail. A move into a cell whose occupant
    stays fails; one whose occupant leaves succeeds, chains resolved to a fixed point (cycles of
    three or more agents therefore rotate).
    """
    n = positions.shape[0]
    eye = jnp.eye(n, dtype=bool)
    delta = jnp.asarray(DELTAS)[actions]
    moving = actions != IDLE
    target = positions + delta
    # push_mat[i, j]: i moves into the cell of j, and j is idle.
    push_mat = moving[:, None] & _same_cell(target, positions) & ~moving[None, :] & ~eye
    n_pushers = push_mat.sum(axis=0)
    is_pusher = push_mat.any(axis=1)
    pushed = n_pushers == 1
    push_delta = jnp.einsum("ij,ik->jk", push_mat.astype(jnp.int32), delta)
    dest = jnp.where(pushed[:, None], positions + push_delta, positions)
    dest = jnp.where((moving & ~is_pusher)[:, None], target, dest)
    on_grid = (dest[:, 0] >= 0) & (dest[:, 0] < height) & (dest[:, 1] >= 0) & (dest[:, 1] < width)
    dest = jnp.where(on_grid[:, None], dest, positions)
    wants = jnp.any(dest != positions, axis=1)
    # Same-target conflicts: every agent that targets a contested cell stays.
    shared = _same_cell(dest, dest) & wants[:, None] & wants[None, :] & ~eye
    # Swaps: i goes to j's cell while j goes to i's.
    into = _same_cell(dest, positions) & ~eye
    swap = (into & into.T & wants[:, None] & wants[None, :]).any(axis=1)
    go = wants & ~shared.any(axis=1) & ~swap

    def block(_: int, go: jax.Array) -> jax.Array:
        # An agent whose target holds an agent that stays is blocked, and then stays itself.
        return go & ~(into & ~go[None, :]).any(axis=1)

    go = jax.lax.fori_loop(0, n, block, go)
    return jnp.where(go[:, None], dest, positions)


def consume_and_reward(
    positions: jax.Array,
    resources: jax.Array,
    consumed: jax.Array,
    resource_reward: jax.Array,
    step_penalty: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Consumption, then the penalty (docs/environment.md, rules 4 and 5, "Consumption" and "Penalty").

    An agent on an unconsumed resource consumes it for ``+resource_reward``. Then, with U the
    resources left, every agent not standing on a resource cell (consumed or not) gets
    ``-step_penalty * U``. Returns ``(rewards, consumed, eaten_per_agent, on_resource)``.
    """
    at = _same_cell(positions, resources)  # [agent, resource]
    eaten = at & ~consumed[None, :]
    eaten_per_agent = eaten.sum(axis=1)
    consumed = consumed | eaten.any(axis=0)
    left = (~consumed).sum()
    on_resource = at.any(axis=1)
    rewards = resource_reward * eaten_per_agent - step_penalty * left * (~on_resource)
    return rewards.astype(jnp.float32), consumed, eaten_per_agent.astype(jnp.int32), on_resource

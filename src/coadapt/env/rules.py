"""The grid world's rules, once: effective actions, pushes, moves, consumption and penalty.

The malfunction kinds are declared here, once (:data:`MALFUNCTION_KINDS`, one
:class:`MalfunctionKind` each: its name, its override of the chosen actions, its argument,
whether it is random); :func:`register_malfunction` adds one (docs/extending.md).

Every function is pure, jit- and vmap-safe, and has no Python control flow on traced values.
The training loop, the PettingZoo/Gymnasium wrappers, the renderer and the exact solver all go
through :func:`resolve_moves` and :func:`consume_and_reward` (via :func:`coadapt.env.core.step`).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from coadapt.errors import UserError

UP, DOWN, LEFT, RIGHT, IDLE = 0, 1, 2, 3, 4
N_ACTIONS = 5
ACTION_NAMES = ("up", "down", "left", "right", "idle")
#: Row/column offsets per action; rows are numbered from the top, so up lowers the row.
#: A NumPy constant: a JAX array here would run (and compile) an op at import, so that even a
#: command refused before any work wrote a compile-cache entry.
DELTAS = np.array([[-1, 0], [1, 0], [0, -1], [0, 1], [0, 0]], dtype=np.int32)

# -- Malfunction kinds: declared once, here -----------------------------------------------------
# A kind is a row of MALFUNCTION_KINDS; its code (its index) is what an agent's malfunction holds
# as data, so changing an agent's malfunction never recompiles. The grammar and its readback
# (env/malfunctions.py) and the exact solver's determinism check (solver/) read the rows.


class Draws(NamedTuple):
    """The random draws of one step, one of each per agent, for the kinds that are random."""

    uniform: jax.Array  # (n,) float32 in [0, 1)
    action: jax.Array  # (n,) int32: a uniformly random action, 0..4


#: ``override(actions, direction, prob, draws) -> actions``: the effective actions were every
#: agent of this kind, from the chosen actions and each agent's own ``direction`` and ``prob``.
Override = Callable[[jax.Array, jax.Array, jax.Array, Draws], jax.Array]


@dataclass(frozen=True)
class MalfunctionKind:
    """One malfunction kind: its name in the grammar, the override of the chosen actions,
    its argument (the text after ``name:``) and whether it draws at random.

    ``argument`` is None (``immobile``), ``"direction"`` (``one-way:up``: the agent's
    ``direction``, an action) or ``"probability"`` (``erratic:0.3``: its ``prob``, in [0, 1]).
    ``random``: the override reads ``draws`` (with a ``"probability"`` argument, only when
    ``prob > 0``); a kind that is not random must give the same actions for every key, as the
    exact solver takes it to.
    """

    name: str
    override: Override
    argument: Literal["direction", "probability"] | None = None
    random: bool = False

    @property
    def form(self) -> str:
        """How it is written: ``immobile``, ``one-way:<up|down|left|right>``, ``erratic:<p>``."""
        if self.argument == "direction":
            return f"{self.name}:<up|down|left|right>"
        if self.argument == "probability":
            return f"{self.name}:<p>"
        return self.name

    def stochastic(self, prob: float) -> bool:
        """Whether an agent of this kind with this ``prob`` acts at random."""
        return self.random and (self.argument != "probability" or prob > 0)


#: Every kind, in code order (code 0 is healthy). Add one with :func:`register_malfunction`.
MALFUNCTION_KINDS: list[MalfunctionKind] = []
#: The names that mean healthy besides ``none`` (the healthy kind's own name).
HEALTHY_ALIASES = ("healthy", "")
_NAME = re.compile(r"[a-z][a-z0-9_-]*\Z")


def register_malfunction(kind: MalfunctionKind) -> int:
    """Add a kind to the grammar and the rules; returns its code.

    Register at import time, before any step is compiled: a jitted step traces the kinds
    known when it compiles, so registering clears JAX's in-memory compilation caches.
    """
    names = {k.name for k in MALFUNCTION_KINDS}
    if not _NAME.match(kind.name) or kind.name in names or kind.name in HEALTHY_ALIASES:
        raise UserError(
            f"malfunction kind {kind.name!r}: a name must be new and lower case (letters, digits, "
            f"'-' or '_'); taken: {', '.join(sorted(names | {'healthy'}))}"
        )
    if kind.argument not in (None, "direction", "probability"):
        raise UserError(
            f"malfunction kind {kind.name!r}: argument {kind.argument!r}; use None, "
            "'direction' or 'probability'"
        )
    MALFUNCTION_KINDS.append(kind)
    jax.clear_caches()
    return len(MALFUNCTION_KINDS) - 1


def kind_of(code: int) -> MalfunctionKind:
    """The kind of a code (an agent's ``Malfunctions.kind``)."""
    return MALFUNCTION_KINDS[code]


def _healthy(actions: jax.Array, direction: jax.Array, prob: jax.Array, draws: Draws) -> jax.Array:
    return actions


def _immobile(actions: jax.Array, direction: jax.Array, prob: jax.Array, draws: Draws) -> jax.Array:
    return jnp.full_like(actions, IDLE)  # it can still be pushed (resolve_moves)


def _one_way(actions: jax.Array, direction: jax.Array, prob: jax.Array, draws: Draws) -> jax.Array:
    return jnp.where(actions == direction, actions, IDLE)


def _erratic(actions: jax.Array, direction: jax.Array, prob: jax.Array, draws: Draws) -> jax.Array:
    return jnp.where(draws.uniform < prob, draws.action, actions)


HEALTHY = register_malfunction(MalfunctionKind("none", _healthy))
IMMOBILE = register_malfunction(MalfunctionKind("immobile", _immobile))
ONE_WAY = register_malfunction(MalfunctionKind("one-way", _one_way, argument="direction"))
ERRATIC = register_malfunction(
    MalfunctionKind("erratic", _erratic, argument="probability", random=True)
)


def effective_actions(
    key: jax.Array,
    actions: jax.Array,
    kind: jax.Array,
    direction: jax.Array,
    prob: jax.Array,
) -> jax.Array:
    """Override chosen actions by each agent's malfunction (docs/environment.md, rule 1, "Effective action").

    Each agent gets the override of its kind (:data:`MALFUNCTION_KINDS`): ``immobile``,
    always idle; ``one-way``, any move but ``direction`` becomes idle; ``erratic``, with
    probability ``prob`` a uniformly random action replaces the choice. A code past the
    table acts healthy. The draws are made once per step, whatever the kinds.
    """
    n = actions.shape[0]
    k_flip, k_act = jax.random.split(key)
    draws = Draws(
        uniform=jax.random.uniform(k_flip, (n,)),
        action=jax.random.randint(k_act, (n,), 0, N_ACTIONS),
    )
    out = actions
    for code, spec in enumerate(MALFUNCTION_KINDS):  # static: the table, read as it traces
        if code != HEALTHY:
            out = jnp.where(kind == code, spec.override(actions, direction, prob, draws), out)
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

"""The exact solver's instance: state codes, joint actions and batched ``core.step`` calls.

A node of the search is ``(state, time)``; a state's code packs each agent's cell and the
consumed bit mask (see :class:`_Instance`). Expansion is the environment's own
:func:`coadapt.env.core.step`, ``jax.jit(jax.vmap(...))`` over states times joint actions, so
the solver holds no second copy of the rules (``coadapt.env.solver``'s docstring).
"""

from __future__ import annotations

import itertools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from coadapt.env import core, rules
from coadapt.errors import CoadaptError

#: Transitions (states x joint actions) per device call, at most.
MAX_TRANSITIONS_PER_CALL = 1 << 16
# Small batches padded to the large size before the small size is worth its compilation.
_SMALL_BATCHES_BEFORE_COMPILING = 32
# The key for core.step; deterministic malfunctions ignore it.
_STEP_KEY_SEED = 0


@jax.jit
def _effective_of_uniform(params: core.EnvParams) -> jax.Array:
    """``[a, k]``: agent ``k``'s effective action when every agent chooses ``a`` (as in step)."""
    m = params.malfunctions
    key = jax.random.PRNGKey(_STEP_KEY_SEED)
    uniform = jnp.repeat(jnp.arange(rules.N_ACTIONS, dtype=jnp.int32)[:, None], m.kind.shape[0], 1)
    return jax.vmap(lambda a: rules.effective_actions(key, a, m.kind, m.direction, m.prob))(uniform)


def distinct_joint_actions(params: core.EnvParams) -> np.ndarray:
    """One chosen action per distinct effective action of each agent, as joint actions (A, n).

    An immobile agent's five actions all act as idle, so expanding one of them is enough. The
    representative of a class is the action that is its own effect where there is one (idle for
    an immobile agent), else the first.
    """
    effective = np.asarray(_effective_of_uniform(params))  # [action, agent]
    per_agent: list[list[int]] = []
    for k in range(params.n_agents):
        choices: list[int] = []
        for e in sorted(set(effective[:, k].tolist())):
            members = [a for a in range(rules.N_ACTIONS) if effective[a, k] == e]
            choices.append(e if e in members else members[0])
        per_agent.append(choices)
    joint = np.asarray(list(itertools.product(*per_agent)), dtype=np.int32)
    return joint.reshape(-1, params.n_agents)


def _step_one(
    positions: jax.Array,
    consumed: jax.Array,
    time: jax.Array,
    actions: jax.Array,
    params: core.EnvParams,
) -> tuple[jax.Array, ...]:
    state = core.EnvState(positions=positions, consumed=consumed, time=time)
    _, new, rewards, terminated, truncated, info = core.step(
        jax.random.PRNGKey(_STEP_KEY_SEED), state, actions, params
    )
    cells = new.positions[:, 0] * params.width + new.positions[:, 1]
    bits = jnp.arange(params.n_resources, dtype=jnp.int32)
    mask = jnp.sum(new.consumed.astype(jnp.int32) << bits)
    return cells, mask, rewards, terminated, truncated, info["resources_left"]


@jax.jit
def _expand(
    params: core.EnvParams,
    joint_actions: jax.Array,
    positions: jax.Array,
    consumed: jax.Array,
    time: jax.Array,
) -> tuple[jax.Array, ...]:
    """``core.step`` for every state (B) times every joint action (A): arrays of (B, A, ...).

    Returns new cells, consumed bit masks, rewards, terminated, truncated and resources left.
    """
    over_actions = jax.vmap(_step_one, in_axes=(None, None, None, 0, None))
    over_states = jax.vmap(over_actions, in_axes=(0, 0, 0, None, None))
    return over_states(positions, consumed, time, joint_actions, params)  # type: ignore[no-any-return]


class _Instance:
    """One instance's fixed search data: state codes, joint actions and device batch sizes.

    A state's code packs each agent's cell (base ``H*W``) and the consumed bit mask; a node's
    key adds the time.
    """

    def __init__(self, params: core.EnvParams) -> None:
        self.params = params
        self.n = params.n_agents
        self.r = params.n_resources
        self.width = params.width
        self.cells = params.height * params.width
        self.horizon = params.max_steps + 1
        capacity = float(self.cells) ** self.n * 2.0**self.r * self.horizon
        if self.r > 30 or capacity >= 2.0**62:
            raise CoadaptError(
                f"the {params.height}x{params.width} grid with {self.n} agents and {self.r} "
                "resources is too large for the exact solver; use a smaller layout"
            )
        self.place = self.cells ** np.arange(self.n, dtype=np.int64)
        self.mask_place = np.int64(self.cells**self.n)
        self.joint_actions = distinct_joint_actions(params)
        self.joint_actions_device = jnp.asarray(self.joint_actions)
        self.n_joint = int(self.joint_actions.shape[0])
        largest = max(1, MAX_TRANSITIONS_PER_CALL // self.n_joint)
        largest = 1 << (largest.bit_length() - 1)
        # Two fixed batch sizes, as each compilation costs about a second of CPU: far more than
        # padding a few small batches. The small one is only compiled once small batches recur.
        self.batch_sizes = sorted({max(1, largest // 16), largest})
        self.small_batches = 0
        _, start = core.reset(jax.random.PRNGKey(_STEP_KEY_SEED), params)
        self.start_cells = np.asarray(start.positions[:, 0] * params.width + start.positions[:, 1])

    def encode(self, cells: np.ndarray, mask: np.ndarray) -> np.ndarray:
        # A loop over the few agents: numpy's integer matmul is far slower.
        code = mask.astype(np.int64) * self.mask_place
        for k in range(self.n):
            code += cells[:, k].astype(np.int64) * self.place[k]
        return code

    def decode(self, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(positions (B, n, 2), consumed (B, R))``."""
        cells = (codes[:, None] // self.place[None, :]) % self.cells
        mask = codes // self.mask_place
        positions = np.stack([cells // self.width, cells % self.width], axis=-1).astype(np.int32)
        bits = np.arange(self.r, dtype=np.int64)[None, :]
        consumed = ((mask[:, None] >> bits) & 1).astype(bool)
        return positions, consumed

    def expand(self, codes: np.ndarray, times: np.ndarray) -> tuple[Any, ...]:
        """Dispatch one device call for up to ``batch_sizes[-1]`` states (not waited for)."""
        rows = codes.size
        size = self.batch_sizes[-1]
        if rows <= self.batch_sizes[0]:
            self.small_batches += 1
            if self.small_batches > _SMALL_BATCHES_BEFORE_COMPILING:
                size = self.batch_sizes[0]
        positions, consumed = self.decode(codes)
        pad = size - rows
        return _expand(  # type: ignore[no-any-return]
            self.params,
            self.joint_actions_device,
            jnp.asarray(np.pad(positions, ((0, pad), (0, 0), (0, 0)))),
            jnp.asarray(np.pad(consumed, ((0, pad), (0, 0)))),
            jnp.asarray(np.pad(times, (0, pad)).astype(np.int32)),
        )

    def replay_returns(self, plan_indices: list[int]) -> np.ndarray:
        """Per-agent returns of a plan (indices into ``joint_actions``) through ``core.step``."""
        code = self.encode(self.start_cells[None], np.zeros(1))
        time = np.zeros(1, np.int64)
        total = np.zeros(self.n, np.float64)
        for index in plan_indices:
            cells, mask, rewards, terminated, truncated, _ = (
                np.asarray(x)[0, index] for x in self.expand(code, time)
            )
            total += rewards.astype(np.float64)
            code = self.encode(cells[None], mask)
            time = time + 1
            if terminated or truncated:
                break
        return total

"""The exact solver's instance and budget: state codes, joint actions, batched ``core.step``
calls, and what one solve may spend (states, seconds) in each of its phases.

A node of the search is ``(state, time)``; a state's code packs each agent's cell and the
consumed bit mask (see :class:`_Instance`). Expansion is the environment's own
:func:`coadapt.env.core.step`, ``jax.jit(jax.vmap(...))`` over states times joint actions, so
the solver holds no second copy of the rules (``coadapt.solver``'s docstring).
"""

from __future__ import annotations

import inspect
import time as clock
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from coadapt.env import core, rules
from coadapt.errors import SolverBudgetError, UserError

#: Transitions (states x joint actions) per device call, at most. Joint actions are split in
#: blocks when one state has more (seven or more healthy agents).
MAX_TRANSITIONS_PER_CALL = 1 << 16
# Small batches padded to the large size before the small size is worth its compilation.
_SMALL_BATCHES_BEFORE_COMPILING = 32
# The key for core.step; deterministic malfunctions ignore it.
_STEP_KEY_SEED = 0
#: Seconds between progress reports.
PROGRESS_EVERY = 10.0
#: The share of the time budget that one device call and its host work may take: past it the
#: search takes fewer states per call. Two calls are in flight, so the search notices the end
#: of its time at most about twice this share late.
CALL_SHARE = 0.05
# Seconds one compilation of the expansion is guessed to take before one was measured.
_COMPILE_GUESS = 2.0
# Seconds each shape of the expansion took to compile (with its first call), by shape; jit's
# own cache is process-wide too, so an instance of a shape seen before compiles nothing.
_COMPILE_SECONDS: dict[tuple[Any, ...], float] = {}


def _takes_phase(progress: Callable[..., None]) -> bool:
    """Whether ``progress`` takes ``(states, seconds, phase)`` rather than ``(states, seconds)``."""
    try:
        inspect.signature(progress).bind(0, 0.0, "searching")
    except (TypeError, ValueError):  # two arguments only, or no signature to read
        return False
    return True


@dataclass
class Budget:
    """What one solve may spend over all its phases and searches: expanded states and wall
    seconds counted from ``began``.

    The phases are ``building`` (the instance), ``compiling`` (the jitted expansion, once per
    batch shape), ``searching``, ``replaying`` (a plan through ``core.step``) and ``bounding``
    (the tour bound of a weighted search). Each checks the clock at least once per device call
    or short stretch of host work. ``progress(states, seconds, phase)`` (or ``progress(states,
    seconds)``) is called about every ``every`` seconds in every phase, the first time after
    ``every`` (a quick solve says nothing), and at once on a change of phase after that.
    """

    max_states: int
    max_seconds: float | None = None
    progress: Callable[..., None] | None = None
    every: float = field(default_factory=lambda: PROGRESS_EVERY)
    began: float = field(default_factory=clock.perf_counter)
    #: States charged to the budget: each level of a search before it is expanded.
    visited: int = 0
    #: States whose expansion is done (what progress reports).
    expanded: int = 0
    phase: str = "building"
    last_report: float = 0.0
    reported: bool = False
    with_phase: bool = field(init=False, default=False)

    def __post_init__(self) -> None:
        self.with_phase = self.progress is not None and _takes_phase(self.progress)

    def elapsed(self) -> float:
        return clock.perf_counter() - self.began

    def remaining(self) -> float:
        """Seconds left (``inf`` without a time budget)."""
        return np.inf if self.max_seconds is None else self.max_seconds - self.elapsed()

    def call_allowance(self) -> float:
        """Seconds one device call and its host work may take (``inf`` without a time budget)."""
        return np.inf if self.max_seconds is None else CALL_SHARE * self.max_seconds

    def enter(self, phase: str) -> str:
        """Start ``phase``; the phase left (to come back to)."""
        left, self.phase = self.phase, phase
        self.tick(report=self.reported and phase != left)
        return left

    def spend(self, states: int) -> None:
        """Charge a level of ``states`` states before it is expanded (refused past the limit)."""
        if self.visited + states > self.max_states:
            raise SolverBudgetError(
                f"the exact solver hit its state budget (max_states={self.max_states} expanded "
                f"states): {self.visited} expanded in {self.elapsed():.1f} s and its next level "
                f"has {states} more; use a smaller layout or max_steps, or raise max_states "
                "(--max-states)"
            )
        self.visited += states
        self.tick()

    def advance(self, states: int) -> None:
        """``states`` more states expanded (for progress)."""
        self.expanded += states

    def tick(self, report: bool = False) -> None:
        """Refuse past the time budget; report progress when due (or ``report``)."""
        elapsed = self.elapsed()
        if self.max_seconds is not None and elapsed > self.max_seconds:
            raise SolverBudgetError(
                f"the exact solver hit its time budget ({self.max_seconds:g} s budget, "
                f"max_seconds={self.max_seconds:g}) while {self.phase}, after {self.expanded} "
                f"expanded states in {elapsed:.1f} s; use a smaller layout or max_steps, or "
                "raise max_seconds (--max-seconds)"
            )
        if self.progress is not None and (report or elapsed - self.last_report >= self.every):
            self.last_report, self.reported = elapsed, True
            if self.with_phase:
                self.progress(self.expanded, elapsed, self.phase)
            else:
                self.progress(self.expanded, elapsed)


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
    an immobile agent), else the first. Rows are in ``itertools.product`` order (agent 0's
    choice varies slowest).
    """
    effective = np.asarray(_effective_of_uniform(params))  # [action, agent]
    per_agent: list[list[int]] = []
    for k in range(params.n_agents):
        choices: list[int] = []
        for e in sorted(set(effective[:, k].tolist())):
            members = [a for a in range(rules.N_ACTIONS) if effective[a, k] == e]
            choices.append(e if e in members else members[0])
        per_agent.append(choices)
    grids = np.meshgrid(*(np.asarray(c, np.int32) for c in per_agent), indexing="ij")
    return np.stack([g.reshape(-1) for g in grids], axis=1).reshape(-1, params.n_agents)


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
    key adds the time. Joint actions come in ``n_blocks`` blocks of ``block`` (one block but
    for seven or more healthy agents), so that no device call exceeds
    ``MAX_TRANSITIONS_PER_CALL`` transitions. With a ``budget`` the construction and every
    device call check its clock, and a compilation is a phase of its own.
    """

    def __init__(self, params: core.EnvParams, budget: Budget | None = None) -> None:
        self.params = params
        self.budget = budget
        self.n = params.n_agents
        self.r = params.n_resources
        self.width = params.width
        self.cells = params.height * params.width
        self.horizon = params.max_steps + 1
        capacity = float(self.cells) ** self.n * 2.0**self.r * self.horizon
        if self.r > 30 or capacity >= 2.0**62:
            raise UserError(
                f"the {params.height}x{params.width} grid with {self.n} agents and {self.r} "
                "resources is too large for the exact solver; use a smaller layout"
            )
        self.place = self.cells ** np.arange(self.n, dtype=np.int64)
        self.mask_place = np.int64(self.cells**self.n)
        self.joint_actions = distinct_joint_actions(params)
        self.n_joint = int(self.joint_actions.shape[0])
        self._tick()
        self.n_blocks = -(-self.n_joint // MAX_TRANSITIONS_PER_CALL)
        self.block = -(-self.n_joint // self.n_blocks)
        self.action_blocks = []
        for b in range(self.n_blocks):
            rows = self.joint_actions[b * self.block : (b + 1) * self.block]
            # The last block is padded with its last action; the padding's results are dropped.
            pad = np.repeat(rows[-1:], self.block - rows.shape[0], axis=0)
            self.action_blocks.append(jnp.asarray(np.concatenate([rows, pad])))
            self._tick()
        largest = max(1, MAX_TRANSITIONS_PER_CALL // self.block)
        largest = 1 << (largest.bit_length() - 1)
        # Two fixed batch sizes, as each compilation costs about a second of CPU: far more than
        # padding a few small batches. The small one is only compiled once small batches recur.
        self.batch_sizes = sorted({max(1, largest // 16), largest})
        #: States per device call: the large size, or the small one once calls run long.
        self.rows_per_call = self.batch_sizes[-1]
        self.small_batches = 0
        leaves, treedef = jax.tree_util.tree_flatten(params)
        self._signature = (treedef, tuple(jax.typeof(x) for x in leaves), self.block, self.n)
        _, start = core.reset(jax.random.PRNGKey(_STEP_KEY_SEED), params)
        self.start_cells = np.asarray(start.positions[:, 0] * params.width + start.positions[:, 1])
        self._tick()

    def _tick(self) -> None:
        if self.budget is not None:
            self.budget.tick()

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

    def shrink(self) -> None:
        """Fewer states per device call from now on (a call ran past its share of the time),
        where the small size is compiled or its compilation is affordable: padded to the large
        size, a small batch would take as long."""
        if self.rows_per_call > self.batch_sizes[0] and self._affordable(self.batch_sizes[0]):
            self.rows_per_call = self.batch_sizes[0]
            self.small_batches = max(self.small_batches, _SMALL_BATCHES_BEFORE_COMPILING)

    def _affordable(self, size: int) -> bool:
        """Whether the expansion of ``size`` states is compiled, or its compilation fits the
        time left twice over (else the batch is padded to a compiled size: the same result)."""
        if (*self._signature, size) in _COMPILE_SECONDS or self.budget is None:
            return True
        guess = _COMPILE_SECONDS.get((*self._signature, self.batch_sizes[-1]), _COMPILE_GUESS)
        return self.budget.remaining() > 2.0 * guess

    def expand(self, codes: np.ndarray, times: np.ndarray, block: int = 0) -> tuple[Any, ...]:
        """Dispatch one device call for up to ``batch_sizes[-1]`` states times the joint actions
        of ``block`` (not waited for, unless it compiles)."""
        rows = codes.size
        size = self.batch_sizes[-1]
        if rows <= self.batch_sizes[0] < size:
            self.small_batches += 1
            if self.small_batches > _SMALL_BATCHES_BEFORE_COMPILING and self._affordable(
                self.batch_sizes[0]
            ):
                size = self.batch_sizes[0]
        positions, consumed = self.decode(codes)
        pad = size - rows
        args = (
            self.params,
            self.action_blocks[block],
            jnp.asarray(np.pad(positions, ((0, pad), (0, 0), (0, 0)))),
            jnp.asarray(np.pad(consumed, ((0, pad), (0, 0)))),
            jnp.asarray(np.pad(times, (0, pad)).astype(np.int32)),
        )
        key = (*self._signature, size)
        if key in _COMPILE_SECONDS:
            return _expand(*args)  # type: ignore[no-any-return]
        # A new shape compiles now, which no clock check can cut short: timed, as its own phase.
        left = self.budget.enter("compiling") if self.budget is not None else None
        began = clock.perf_counter()
        outputs = jax.block_until_ready(_expand(*args))
        _COMPILE_SECONDS[key] = clock.perf_counter() - began
        if self.budget is not None and left is not None:
            self.budget.tick()  # still compiling, as a refusal now would say
            self.budget.enter(left)
        return outputs  # type: ignore[no-any-return]

    def replay_returns(self, plan_indices: list[int]) -> np.ndarray:
        """Per-agent returns of a plan (indices into ``joint_actions``) through ``core.step``."""
        code = self.encode(self.start_cells[None], np.zeros(1))
        time = np.zeros(1, np.int64)
        total = np.zeros(self.n, np.float64)
        for index in plan_indices:
            block, column = divmod(index, self.block)
            cells, mask, rewards, terminated, truncated, _ = (
                np.asarray(x)[0, column] for x in self.expand(code, time, block)
            )
            self._tick()
            total += rewards.astype(np.float64)
            code = self.encode(cells[None], mask)
            time = time + 1
            if terminated or truncated:
                break
        return total

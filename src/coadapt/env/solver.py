"""The exact solver of small grid-world instances: the best joint plan and its returns.

Without ``erratic`` malfunctions the environment is deterministic, so the best team return is
a shortest path in the joint state space of ``(positions, consumed, time)``. States are
expanded with the environment's own :func:`coadapt.env.core.step`, batched with
``jax.jit(jax.vmap(...))`` over many states times every joint action, so the solver holds no
second copy of the rules.

Cost rewriting. Let ``c_j = sum_i w_ij`` be the coefficient of agent ``j``'s reward in the
relational team reward (paper, eq. 2; ``c_j = 1`` without weights), ``rho`` the resource
reward and ``U`` the resources left. For any potential ``Phi`` of the state with ``Phi = 0`` at
termination, the weighted return of an episode ``s_0 .. s_T`` with rewards ``r_t`` is::

    sum_t c . r_t = Phi(s_0) - [ sum_t cost_t + Phi(s_T) ],   cost_t = Phi(s_{t-1}) - Phi(s_t) - c . r_t

so maximizing the return is a uniform-cost (Dijkstra) search as long as every ``cost_t >= 0``,
with the terminal cost ``Phi(s_T)`` on truncation. With ``Phi = rho * c_max * U`` (``c_max =
max_j c_j``)::

    cost_t = rho * sum_{j eats} (c_max - c_j) + penalty * U_t * sum_{j off a resource} c_j >= 0

This is tight when all ``c_j`` are equal (no weights, or ``self``). Under a support network
every consumption by an unsupported agent costs ``rho * (c_max - c_j)``, so the search must
rule out many more cheap detours first (see :func:`solve` for sizes). The weighted search
starts from the unweighted optimum, valued under the weights, as its bound, and is an A*
search with an admissible bound on the cost to come (:class:`_TourBound`): the supported
agents must travel, one cell per step at most, to whatever they are to eat.

Ties between plans of equal weighted return go to the better unweighted team return, then to
the shorter plan. Nodes ``(state, time)`` are deduplicated keeping the cheapest; ``time`` is
part of a node because truncation at ``max_steps`` depends on it.
"""

from __future__ import annotations

import itertools
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from coadapt.env import core, rules
from coadapt.errors import CoadaptError

#: Transitions (states x joint actions) per device call, at most.
MAX_TRANSITIONS_PER_CALL = 1 << 16
#: Default limit on expanded states (all runs together); the paper's instances need far fewer.
DEFAULT_MAX_STATES = 2_000_000
# Costs are rounded to this many decimals so that equal-cost paths compare equal despite
# floating-point summation order (weights need not be integers).
_COST_DECIMALS = 9
# A step cost below this is not rounding noise: the cost rewriting no longer holds.
_NEGATIVE_COST_TOLERANCE = 1e-4
# Device calls in flight while the host processes the previous results.
_LOOKAHEAD = 2
# Small batches padded to the large size before the small size is worth its compilation.
_SMALL_BATCHES_BEFORE_COMPILING = 32
# The key for core.step; deterministic malfunctions ignore it.
_STEP_KEY_SEED = 0


@dataclass(frozen=True)
class Solution:
    """The best plan of an instance (optionally under relational weights) and its returns.

    ``agent_returns`` and ``team_return`` are the plan's unweighted returns (team = their sum);
    ``weighted_return = sum_j c_j * agent_returns[j]`` with ``c_j = sum_i w_ij`` (eq. 2), the
    objective the plan maximizes. ``plan`` holds one joint action (agent order) per step.
    """

    team_return: float
    agent_returns: tuple[float, ...]
    weighted_return: float
    length: int
    plan: list[tuple[int, ...]]
    visited_states: int
    coefficients: tuple[float, ...] = field(compare=False)


def reward_coefficients(weights: Any, n_agents: int) -> np.ndarray:
    """``c_j = sum_i w_ij``: agent ``j``'s coefficient in the team reward (paper, eq. 2).

    ``weights`` is ``None`` (all ones), an ``(n, n)`` matrix or anything with a ``.weights``
    matrix, such as :class:`coadapt.relations.RelationalNetwork`.
    """
    if weights is None:
        return np.ones(n_agents, np.float64)
    matrix = np.asarray(getattr(weights, "weights", weights), dtype=np.float64)
    if matrix.shape != (n_agents, n_agents):
        raise CoadaptError(
            f"relational weights have shape {matrix.shape}; give an {n_agents}x{n_agents} matrix"
        )
    if not np.all(np.isfinite(matrix)) or np.any(matrix < 0):
        raise CoadaptError("relational weights must be finite and nonnegative (paper: in [0, 1])")
    return matrix.sum(axis=0)


def check_deterministic(params: core.EnvParams) -> None:
    """Refuse instances whose transitions are random (an ``erratic`` agent with ``p > 0``)."""
    kind = np.asarray(params.malfunctions.kind)
    prob = np.asarray(params.malfunctions.prob)
    erratic = np.flatnonzero((kind == rules.ERRATIC) & (prob > 0))
    if erratic.size:
        agents = ", ".join(f"agent_{k}" for k in erratic)
        raise CoadaptError(
            f"the exact solver needs a deterministic environment but {agents} is erratic; "
            "use immobile, one-way or no malfunction"
        )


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


class _Table:
    """A sorted int64 key -> float64 columns map, looked up and updated in numpy batches."""

    def __init__(self, n_columns: int) -> None:
        self.keys = np.zeros(0, np.int64)
        self.values = np.zeros((0, n_columns), np.float64)

    def lookup(self, keys: np.ndarray) -> np.ndarray:
        """The stored values; rows of missing keys are ``+inf``."""
        values = np.full((keys.size, self.values.shape[1]), np.inf)
        if self.keys.size:
            pos = np.minimum(np.searchsorted(self.keys, keys), self.keys.size - 1)
            found = self.keys[pos] == keys
            values[found] = self.values[pos[found]]
        return values

    def store(self, keys: np.ndarray, values: np.ndarray) -> None:
        """Set ``keys`` (distinct) to ``values``, inserting the missing ones."""
        pos = np.searchsorted(self.keys, keys)
        found = np.zeros(keys.size, bool)
        if self.keys.size:
            clipped = np.minimum(pos, self.keys.size - 1)
            found = self.keys[clipped] == keys
            self.values[clipped[found]] = values[found]
        self.keys = np.insert(self.keys, pos[~found], keys[~found])
        self.values = np.insert(self.values, pos[~found], values[~found], axis=0)


def _lex_le(a0: Any, a1: Any, b0: Any, b1: Any) -> Any:
    """``(a0, a1) <= (b0, b1)`` lexicographically, elementwise."""
    return (a0 < b0) | ((a0 == b0) & (a1 <= b1))


@dataclass
class _Plan:
    """A complete plan as the search sees it: returns (weighted, plain), length, actions."""

    weighted: float
    plain: float
    length: int
    indices: list[int]

    def beats(self, other: _Plan | None) -> bool:
        if other is None:
            return True
        return (self.weighted, self.plain, -self.length) > (
            other.weighted,
            other.plain,
            -other.length,
        )


#: The tour bound (weighted searches) is built for at most this many resources.
MAX_RESOURCES_FOR_TOUR_BOUND = 5


class _TourBound:
    """An admissible lower bound on the cost still to come under unequal weights (A*).

    Write ``c_top = c_max`` for the top agents and ``c_rest`` for the largest other coefficient.
    Of the ``U`` resources left, say the top agents eat ``m``: each of the other ``U - m`` costs
    at least ``rho * (c_max - c_rest)`` (eaten by another agent, or left at truncation). A top
    agent ``j`` that eats ``r_1 .. r_k`` in this order travels at most one cell per step (moves
    and pushes alike), so the visit fits in the steps left only if the Manhattan tour does, and
    every step that ends off a resource cell costs it ``penalty * c_j * U`` with ``U`` at least
    its own targets still uneaten: ``>= penalty * c_j * sum_i off(r_{i-1}, r_i) * (k - i + 1)``,
    where ``off(a, b)`` is the fewest non-resource cells entered on a path from ``a`` to ``b``.
    The bound is the least total over ``m`` and over the top agents' shares of ``m``.
    """

    def __init__(self, inst: _Instance, coeff: np.ndarray) -> None:
        params = inst.params
        self.inst = inst
        self.rho = float(params.resource_reward)
        self.penalty = float(params.step_penalty)
        c_max = float(coeff.max())
        self.top = np.flatnonzero(coeff >= c_max)
        self.top_coeff = coeff[self.top]
        self.consume_gap = self.rho * (c_max - float(coeff[coeff < c_max].max()))
        self.table = self._tour_table(params)  # [cell, mask, k, steps left] -> weighted offs

    @staticmethod
    def _tour_table(params: core.EnvParams) -> np.ndarray:
        height, width, n_res = params.height, params.width, params.n_resources
        n_cells, horizon = height * width, params.max_steps + 1
        resources = [int(r) * width + int(c) for r, c in np.asarray(params.resources).tolist()]
        is_resource = np.zeros(n_cells, bool)
        is_resource[resources] = True
        rows, cols = np.divmod(np.arange(n_cells), width)
        manhattan = np.abs(rows[:, None] - rows[None, :]) + np.abs(cols[:, None] - cols[None, :])
        # off[a, b]: the fewest non-resource cells entered on a 4-neighbour path (0-1 costs).
        off = np.full((n_cells, n_cells), np.inf)
        for source in range(n_cells):
            dist = off[source]
            dist[source] = 0.0
            frontier = deque([source])
            while frontier:
                cell = frontier.popleft()
                r, c = divmod(cell, width)
                for nr, nc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
                    if 0 <= nr < height and 0 <= nc < width:
                        nxt = nr * width + nc
                        step = 0.0 if is_resource[nxt] else 1.0
                        if dist[cell] + step < dist[nxt]:
                            dist[nxt] = dist[cell] + step
                            # 0-1 BFS: free steps go first.
                            frontier.appendleft(nxt) if step == 0.0 else frontier.append(nxt)
        table = np.full((n_cells, 2**n_res, n_res + 1, horizon), np.inf)
        table[:, :, 0, :] = 0.0
        for mask in range(2**n_res):
            left = [i for i in range(n_res) if not (mask >> i) & 1]
            for k in range(1, len(left) + 1):
                for order in itertools.permutations(left, k):
                    cells = [resources[i] for i in order]
                    for start in range(n_cells):
                        length, cost, here = 0, 0.0, start
                        for i, cell in enumerate(cells):
                            length += int(manhattan[here, cell])
                            cost += off[here, cell] * (k - i)
                            here = cell
                        if length < horizon:
                            slot = table[start, mask, k, length:]
                            np.minimum(slot, cost, out=slot)
        return table

    def __call__(self, codes: np.ndarray, times: np.ndarray) -> np.ndarray:
        """Lower bounds for nodes ``(codes, times)``."""
        inst = self.inst
        positions, consumed = inst.decode(codes)
        mask = (consumed.astype(np.int64) << np.arange(inst.r, dtype=np.int64)).sum(axis=1)
        left = inst.r - consumed.sum(axis=1)
        steps_left = inst.params.max_steps - times
        shares = None  # [node, m]: the least penalty of the top agents eating m together
        for j, c_j in zip(self.top, self.top_coeff, strict=True):
            cells = positions[:, j, 0] * inst.width + positions[:, j, 1]
            own = self.penalty * c_j * self.table[cells, mask, :, steps_left]
            if shares is None:
                shares = own
            else:  # min-plus convolution over the split of m between agents
                combined = np.full_like(shares, np.inf)
                for a in range(inst.r + 1):
                    for b in range(inst.r + 1 - a):
                        np.minimum(
                            combined[:, a + b], shares[:, a] + own[:, b], out=combined[:, a + b]
                        )
                shares = combined
        assert shares is not None
        m = np.arange(inst.r + 1)[None, :]
        rest = self.consume_gap * (left[:, None] - m)
        total = np.where(m <= left[:, None], shares + rest, np.inf)
        return np.round(total.min(axis=1), _COST_DECIMALS)


def _search(
    inst: _Instance,
    coeff: np.ndarray,
    incumbent: _Plan | None,
    max_states: int,
    bound: _TourBound | None = None,
) -> tuple[_Plan | None, int]:
    """One uniform-cost search under the reward coefficients ``coeff``: a plan that beats
    ``incumbent`` (or None) and the number of expanded states. With a ``bound`` on the cost to
    come it is A*: nodes are taken by cost plus bound, and a node reached more cheaply after its
    expansion is expanded again, so an admissible bound keeps the search exact."""
    params = inst.params
    n, n_res, n_joint, horizon = inst.n, inst.r, inst.n_joint, inst.horizon
    rho = float(params.resource_reward)
    c_max = float(coeff.max())
    phi0 = rho * c_max * n_res  # the potential at the start
    plain0 = rho * n_res

    # Every node ever queued: its parent node and joint action (index = node id).
    node_parent: list[np.ndarray] = [np.full(1, -1, np.int64)]
    node_action: list[np.ndarray] = [np.full(1, -1, np.int64)]
    n_nodes = 1

    start_code = inst.encode(inst.start_cells[None], np.zeros(1))
    exact = _Table(2)  # (code, time) -> the cheapest (cost, plain) queued
    exact.store(start_code * horizon, np.zeros((1, 2)))
    open_code, open_time = start_code, np.zeros(1, np.int64)
    open_cost, open_plain, open_id = np.zeros(1), np.zeros(1), np.zeros(1, np.int64)
    # The key a node is taken by: its cost plus the bound on the cost still to come.
    open_key = np.zeros(1) if bound is None else bound(start_code, open_time)

    def as_cost(plan: _Plan) -> tuple[float, float, int]:
        return (
            round(phi0 - plan.weighted, _COST_DECIMALS),
            round(plain0 - plan.plain, _COST_DECIMALS),
            plan.length,
        )

    best = as_cost(incumbent) if incumbent is not None else None
    best_node: tuple[int, int] | None = None  # (parent node id, joint action index)
    visited = 0

    while open_code.size:
        low_cost = open_key.min()
        low_plain = open_plain[open_key == low_cost].min()
        take = (open_key == low_cost) & (open_plain == low_plain)
        if best is not None:
            if (low_cost, low_plain) > best[:2]:
                break
            if (low_cost, low_plain) == best[:2]:
                # At the best cost only nodes that can still end sooner matter.
                take &= open_time + 1 < best[2]
                if not take.any():
                    break
        b_code, b_time = open_code[take], open_time[take]
        b_cost, b_plain, b_id = open_cost[take], open_plain[take], open_id[take]
        keep = ~take
        open_code, open_time, open_key = open_code[keep], open_time[keep], open_key[keep]
        open_cost, open_plain, open_id = open_cost[keep], open_plain[keep], open_id[keep]
        # Stale entries: the node was queued again, more cheaply, after these.
        same = exact.lookup(b_code * horizon + b_time)
        fresh = (same[:, 0] == b_cost) & (same[:, 1] == b_plain)
        b_code, b_time = b_code[fresh], b_time[fresh]
        b_cost, b_plain, b_id = b_cost[fresh], b_plain[fresh], b_id[fresh]
        visited += b_code.size
        if visited > max_states:
            raise CoadaptError(
                f"the exact search passed max_states={max_states} expanded states; use a "
                "smaller layout or max_steps, or raise max_states (--max-states)"
            )
        b_left = n_res - inst.decode(b_code)[1].sum(axis=1)

        chunk = inst.batch_sizes[-1]
        chunk_starts = list(range(0, b_code.size, chunk))
        pending: deque[tuple[int, tuple[Any, ...]]] = deque()
        dispatched = 0
        while dispatched < len(chunk_starts) or pending:
            # JAX dispatch is asynchronous: the device works on the next chunks meanwhile.
            while dispatched < len(chunk_starts) and len(pending) < _LOOKAHEAD:
                start = chunk_starts[dispatched]
                stop = start + chunk
                pending.append((start, inst.expand(b_code[start:stop], b_time[start:stop])))
                dispatched += 1
            lo, outputs = pending.popleft()
            hi = min(lo + chunk, b_code.size)
            rows = hi - lo
            cells_d, mask_d, rewards_d, term_d, trunc_d, left_d = outputs
            cells = np.asarray(cells_d)[:rows].reshape(rows * n_joint, n)
            mask = np.asarray(mask_d)[:rows].reshape(-1)
            rewards = np.asarray(rewards_d, dtype=np.float64)[:rows].reshape(rows * n_joint, n)
            terminated = np.asarray(term_d)[:rows].reshape(-1)
            truncated = np.asarray(trunc_d)[:rows].reshape(-1)
            left = np.asarray(left_d)[:rows].reshape(-1).astype(np.int64)
            slot = np.repeat(np.arange(lo, hi), n_joint)  # the parent's index in the batch
            action = np.tile(np.arange(n_joint, dtype=np.int64), rows)
            phi = rho * c_max * left
            step_cost = rho * c_max * b_left[slot] - phi - rewards @ coeff
            step_plain = rho * (b_left[slot] - left) - rewards.sum(axis=1)
            if (
                step_cost.size
                and min(step_cost.min(), step_plain.min()) < -_NEGATIVE_COST_TOLERANCE
            ):
                raise RuntimeError(
                    "a step cost is negative: the rewards no longer fit the solver's cost "
                    "rewriting (see coadapt.env.solver's docstring)"
                )
            cost = np.round(b_cost[slot] + np.maximum(step_cost, 0.0), _COST_DECIMALS)
            plain = np.round(b_plain[slot] + np.maximum(step_plain, 0.0), _COST_DECIMALS)
            time = b_time[slot] + 1

            # Complete episodes: the terminal cost is what the potential still promised.
            done = terminated | truncated
            if done.any():
                final_cost = np.round(cost[done] + phi[done], _COST_DECIMALS)
                final_plain = np.round(plain[done] + rho * left[done], _COST_DECIMALS)
                i = np.lexsort((time[done], final_plain, final_cost))[0]
                candidate = (float(final_cost[i]), float(final_plain[i]), int(time[done][i]))
                if best is None or candidate < best:
                    best = candidate
                    where = np.flatnonzero(done)[i]
                    best_node = (int(b_id[slot[where]]), int(action[where]))

            live = ~done
            if best is not None:
                # Branch and bound: a node costlier than the best complete plan cannot win.
                live &= _lex_le(cost, plain, best[0], best[1])
            code = inst.encode(cells[live], mask[live])
            cost, plain, time = cost[live], plain[live], time[live]
            slot, action = slot[live], action[live]
            key = code * horizon + time
            # The cheapest child per node; the first in a stable order on ties.
            order = np.lexsort((plain, cost, key))
            first = np.ones(order.size, bool)
            first[1:] = key[order][1:] != key[order][:-1]
            pick = order[first]
            # Keep only improvements on what was queued before.
            same = exact.lookup(key[pick])
            pick = pick[~_lex_le(same[:, 0], same[:, 1], cost[pick], plain[pick])]
            if bound is None:
                key_pick = cost[pick]
            else:
                key_pick = np.round(cost[pick] + bound(code[pick], time[pick]), _COST_DECIMALS)
                if best is not None:
                    promising = _lex_le(key_pick, plain[pick], best[0], best[1])
                    pick, key_pick = pick[promising], key_pick[promising]
            if pick.size == 0:
                continue
            exact.store(key[pick], np.stack([cost[pick], plain[pick]], axis=1))
            node_parent.append(b_id[slot[pick]])
            node_action.append(action[pick])
            open_code = np.concatenate([open_code, code[pick]])
            open_time = np.concatenate([open_time, time[pick]])
            open_key = np.concatenate([open_key, key_pick])
            open_cost = np.concatenate([open_cost, cost[pick]])
            open_plain = np.concatenate([open_plain, plain[pick]])
            open_id = np.concatenate([open_id, np.arange(n_nodes, n_nodes + pick.size)])
            n_nodes += pick.size

    if best_node is None or best is None:
        return None, visited
    parents = np.concatenate(node_parent)
    actions = np.concatenate(node_action)
    indices = [best_node[1]]
    node = best_node[0]
    while parents[node] >= 0:
        indices.append(int(actions[node]))
        node = int(parents[node])
    indices.reverse()
    plan = _Plan(
        weighted=round(phi0 - best[0], _COST_DECIMALS),
        plain=round(plain0 - best[1], _COST_DECIMALS),
        length=best[2],
        indices=indices,
    )
    return plan, visited


def solve(
    params: core.EnvParams,
    weights: Any = None,
    max_states: int = DEFAULT_MAX_STATES,
) -> Solution:
    """The joint plan with the best (weighted) team return, by exact uniform-cost search.

    ``weights`` is ``None`` (every agent's reward counts once, as in VDN), an ``(n, n)`` matrix
    ``w_ij`` or a :class:`coadapt.relations.RelationalNetwork` (paper eq. 2: agent ``j``'s
    reward counts ``sum_i w_ij`` times). ``max_states`` bounds the expanded states; past it a
    :class:`CoadaptError` is raised. Erratic malfunctions are refused (not deterministic).

    Sizes on the paper's world (25 steps): 324 expanded states without malfunction, 156 with
    ``agent_3`` immobile (a few seconds, mostly compilation); under ``support:agent_3`` about
    100k with ``agent_3`` immobile (about 15 s of CPU) and far more with every agent healthy.
    """
    check_deterministic(params)
    coeff = reward_coefficients(weights, params.n_agents)
    if float(params.resource_reward) < 0 or float(params.step_penalty) < 0:
        raise CoadaptError("the exact solver needs a nonnegative resource reward and step penalty")
    inst = _Instance(params)
    ones = np.ones(params.n_agents)
    plan, visited = _search(inst, ones, None, max_states)
    assert plan is not None  # every episode ends by max_steps
    if not np.allclose(coeff, 1.0):
        # The unweighted optimum, valued under the weights, bounds the weighted search.
        returns = inst.replay_returns(plan.indices)
        plan = _Plan(float(coeff @ returns), plan.plain, plan.length, plan.indices)
        if not np.allclose(coeff, coeff[0]):
            bound = (
                _TourBound(inst, coeff)
                if params.n_resources <= MAX_RESOURCES_FOR_TOUR_BOUND
                else None
            )
            found, count = _search(inst, coeff, plan, max_states - visited, bound)
            visited += count
            if found is not None and found.beats(plan):
                plan = found
    returns = inst.replay_returns(plan.indices)
    weighted = float(coeff @ returns)
    if abs(weighted - plan.weighted) > 1e-3 * max(1.0, abs(weighted)):
        raise RuntimeError(  # pragma: no cover - guards the cost rewriting
            f"the replayed weighted return {weighted} differs from the search's {plan.weighted}"
        )
    return Solution(
        team_return=float(returns.sum()),
        agent_returns=tuple(float(x) for x in returns),
        weighted_return=weighted,
        length=len(plan.indices),
        plan=[tuple(int(a) for a in inst.joint_actions[i]) for i in plan.indices],
        visited_states=visited,
        coefficients=tuple(float(c) for c in coeff),
    )
